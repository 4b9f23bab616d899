"""An independent reading of binary wire formats v1 and v2, written from the tables in issue 2
(v1) and docs/protocol.md (v2) only.

Nothing here imports edgerange: COBS, the CRCs and the field layout are coded from their
definitions, so tests can check the product's encoder and decoder against it.
"""

from __future__ import annotations

import struct

HEADER_FMT = "<BBHI"  # version, type, seq, t_ms
RECORD_FMT = "<HBBhhhHHBB"  # track_id, class_id, conf, x, y, z, range, sigma, method, flags
HEARTBEAT_FMT = "<HHHH"  # status, fps_x10, latency_ms, dropped
RECORD_KEYS = ("track_id", "class_id", "conf_u8", "x_mm", "y_mm", "z_mm", "range_mm", "sigma_mm",
               "method", "flags")
METHODS = {"none": 0, "known_size": 1, "ground_plane": 2, "row_curve": 3, "stereo": 4,
           "depth_map": 5, "pnp": 6, "fused": 7}


def crc_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, one bit at a time: poly 0x1021, init 0xFFFF, MSB first, no xorout."""
    crc = 0xFFFF
    for byte in data:
        for bit in range(7, -1, -1):
            top = (crc >> 15) & 1
            crc = (crc << 1) & 0xFFFF
            if top ^ ((byte >> bit) & 1):
                crc ^= 0x1021
    return crc


def crc32c_bitwise(data: bytes) -> int:
    """CRC-32C (Castagnoli), one bit at a time: reflected poly 0x82F63B78, init and xorout
    0xFFFFFFFF, LSB first."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def cobs_stuff(data: bytes) -> bytes:
    """COBS encoder in the classic 'code pointer' style (not the product's split-based one)."""
    out = bytearray([0])
    code_at, code = 0, 1
    for i, byte in enumerate(data):
        if byte == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
            continue
        out.append(byte)
        code += 1
        # A full block (254 data bytes) closes without an implied zero; a new block opens only
        # if more data follows.
        if code == 0xFF and i + 1 < len(data):
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_unstuff(frame: bytes) -> bytes:
    """COBS decoder as a byte-wise state machine; raises ValueError on malformed frames."""
    out = bytearray()
    remaining = 0  # data bytes left in the current block
    code = 0
    for byte in frame:
        if byte == 0:
            raise ValueError("zero inside a COBS frame")
        if remaining == 0:
            if code and code != 0xFF:
                out.append(0)
            code = byte
            remaining = code - 1
        else:
            out.append(byte)
            remaining -= 1
    if remaining:
        raise ValueError("COBS frame ends inside a block")
    if code == 0:
        raise ValueError("empty COBS frame")
    return bytes(out)


def split_frames(stream: bytes) -> list[bytes]:
    """Non-empty frames between 0x00 delimiters; trailing bytes without a delimiter are ignored."""
    parts = stream.split(b"\x00")
    return [p for p in parts[:-1] if p]


# version -> (header bytes, CRC bytes)
LAYOUT = {1: (8, 2), 2: (10, 4)}


def body_of(packet: bytes) -> bytes:
    """The body of one full packet (COBS + one trailing 0x00), its length (v2) and CRC checked."""
    if not packet.endswith(b"\x00") or b"\x00" in packet[:-1]:
        raise ValueError("a packet is COBS bytes followed by exactly one 0x00")
    body = cobs_unstuff(packet[:-1])
    if body[0] == 1:
        (crc,) = struct.unpack("<H", body[-2:])
        if crc != crc_bitwise(body[:-2]):
            raise ValueError("CRC-16 mismatch")
    elif body[0] == 2:
        (length,) = struct.unpack_from("<H", body, 8)
        (crc,) = struct.unpack("<I", body[-4:])
        if length != len(body):
            raise ValueError("v2 length mismatch")
        if crc != crc32c_bitwise(body[:-4]):
            raise ValueError("CRC-32C mismatch")
    else:
        raise ValueError(f"unknown version {body[0]}")
    return body


def payload_of(body: bytes) -> bytes:
    """The payload of a checked body (between the header and the CRC of its version)."""
    head, crc = LAYOUT[body[0]]
    return body[head:-crc]


def decode(packet: bytes) -> dict:
    """Decode a full packet into a plain dict following the tables."""
    body = body_of(packet)
    version, ptype, seq, t_ms = struct.unpack_from(HEADER_FMT, body, 0)
    out = {"version": version, "type": ptype, "seq": seq, "t_ms": t_ms, "body_len": len(body)}
    payload = payload_of(body)
    if ptype == 1:
        count = payload[0]
        if len(payload) != 1 + 16 * count:
            raise ValueError("TARGETS length mismatch")
        out["count"] = count
        out["records"] = [
            dict(zip(RECORD_KEYS, struct.unpack_from(RECORD_FMT, payload, 1 + 16 * i)))
            for i in range(count)
        ]
    elif ptype == 2:
        if len(payload) != 8:
            raise ValueError("HEARTBEAT length mismatch")
        out.update(zip(("status", "fps_x10", "latency_ms", "dropped"),
                       struct.unpack(HEARTBEAT_FMT, payload)))
    else:
        raise ValueError(f"unknown type {ptype}")
    return out


def build(ptype: int, seq: int, t_ms: int, payload: bytes, *, version: int = 1,
          crc_xor: int = 0, layout: int = 0, length_delta: int = 0) -> bytes:
    """A full packet built from the tables; ``crc_xor`` spoils the CRC on purpose,
    ``length_delta`` the v2 length field. ``layout`` (1 or 2) is the version whose layout is
    used, ``version`` by default (layout 1 for a version byte that is neither)."""
    layout = layout or (2 if version == 2 else 1)
    body = struct.pack(HEADER_FMT, version, ptype, seq, t_ms)
    if layout == 1:
        body += payload
        body += struct.pack("<H", crc_bitwise(body) ^ crc_xor)
    else:
        body += struct.pack("<H", 10 + len(payload) + 4 + length_delta) + payload
        body += struct.pack("<I", crc32c_bitwise(body) ^ crc_xor)
    return cobs_stuff(body) + b"\x00"


def targets_payload(records: list[tuple]) -> bytes:
    return bytes([len(records)]) + b"".join(struct.pack(RECORD_FMT, *r) for r in records)
