"""Binary wire format v1: COBS-framed, CRC-16 protected, little-endian (docs/protocol.md).

Each packet is ``COBS(body) + b"\\x00"``. Body: ``u8 version=1, u8 type, u16 seq, u32 t_ms,
payload, u16 crc`` where the CRC is CRC-16/CCITT-FALSE of every body byte before it.
TARGETS payload: ``u8 count`` then ``count`` 16-byte records; HEARTBEAT payload: 8 bytes.
The rules for unknowns, clamping and ordering live in :mod:`edge.protocol.packets`.
"""

from __future__ import annotations

import struct
from typing import Optional, Sequence, Union

from edge.errors import ProtocolError
from edge.protocol.cobs import CobsError, cobs_decode, cobs_encode, crc16_ccitt_false
from edge.protocol.framing import StreamDecoder
from edge.protocol.packets import (
    UNKNOWN_U16,
    HeartbeatPacket,
    TargetsPacket,
    WireTarget,
    heartbeat_fields,
    wire_targets,
)
from edge.types import Target

__all__ = [
    "VERSION",
    "TYPE_TARGETS",
    "TYPE_HEARTBEAT",
    "CrcError",
    "encode_targets",
    "encode_wire_targets",
    "encode_heartbeat",
    "decode_body",
    "decode_packet",
    "Packetizer",
]

VERSION = 1
TYPE_TARGETS = 1
TYPE_HEARTBEAT = 2
DELIMITER = b"\x00"

_HEADER = struct.Struct("<BBHI")  # version, type, seq, t_ms
_RECORD = struct.Struct("<HBBhhhHHBB")  # 16 bytes
_HEARTBEAT = struct.Struct("<HHHH")
_CRC = struct.Struct("<H")
_MIN_BODY = _HEADER.size + _CRC.size
# Largest frame a Packetizer must hold: 255 records, plus COBS overhead.
MAX_FRAME_BYTES = 4200


class CrcError(ProtocolError):
    """A frame decoded from COBS but its CRC-16 does not match."""


def _frame(body_without_crc: bytes) -> bytes:
    body = body_without_crc + _CRC.pack(crc16_ccitt_false(body_without_crc))
    return cobs_encode(body) + DELIMITER


def encode_wire_targets(seq: int, t_ms: int, records: Sequence[WireTarget]) -> bytes:
    """A full TARGETS packet (COBS + delimiter) from records already in wire units and order."""
    if len(records) > 255:
        raise ValueError(f"a TARGETS packet holds at most 255 records, got {len(records)}")
    parts = [_HEADER.pack(VERSION, TYPE_TARGETS, seq & 0xFFFF, t_ms & 0xFFFFFFFF),
             bytes((len(records),))]
    for r in records:
        parts.append(_RECORD.pack(
            r.track_id, r.class_id, r.confidence_u8, r.x_mm, r.y_mm, r.z_mm,
            UNKNOWN_U16 if r.range_mm is None else r.range_mm,
            UNKNOWN_U16 if r.sigma_mm is None else r.sigma_mm,
            r.method_code, r.flags,
        ))
    return _frame(b"".join(parts))


def encode_targets(seq: int, t_ms: int, targets: Sequence[Target], max_targets: int = 8) -> bytes:
    """A full TARGETS packet: nearest first, unknown range last, at most ``max_targets``.

    ``seq`` wraps at 65536 and ``t_ms`` at 2**32. Raises ``ValueError`` for a target no rule
    can carry (see :func:`edge.protocol.packets.wire_targets`).
    """
    return encode_wire_targets(seq, t_ms, wire_targets(targets, max_targets))


def encode_heartbeat(
    seq: int,
    t_ms: int,
    status_bits: int,
    fps: Optional[float],
    latency_ms: Optional[float],
    dropped_frames: int,
) -> bytes:
    """A full HEARTBEAT packet. ``fps`` goes as round(fps*10) and ``latency_ms`` rounded, both
    saturating at 65535 (unknown latency: 65535; unknown fps: 0); ``dropped_frames`` wraps."""
    fields = heartbeat_fields(status_bits, fps, latency_ms, dropped_frames)
    header = _HEADER.pack(VERSION, TYPE_HEARTBEAT, seq & 0xFFFF, t_ms & 0xFFFFFFFF)
    return _frame(header + _HEARTBEAT.pack(*fields))


def decode_body(body: bytes) -> Union[TargetsPacket, HeartbeatPacket]:
    """Decode a COBS-decoded body (CRC included). Raises :class:`ProtocolError`."""
    n = len(body)
    if n < _MIN_BODY:
        raise ProtocolError(f"packet body of {n} bytes is shorter than the {_MIN_BODY}-byte minimum")
    (crc_wire,) = _CRC.unpack_from(body, n - _CRC.size)
    crc = crc16_ccitt_false(body[: n - _CRC.size])
    if crc != crc_wire:
        raise CrcError(f"CRC mismatch: packet says {crc_wire:#06x}, body gives {crc:#06x}")
    version, ptype, seq, t_ms = _HEADER.unpack_from(body, 0)
    if version != VERSION:
        raise ProtocolError(f"unsupported protocol version {version} (this decoder reads {VERSION})")
    payload = body[_HEADER.size: n - _CRC.size]
    if ptype == TYPE_TARGETS:
        if not payload:
            raise ProtocolError("TARGETS packet has no count byte")
        count = payload[0]
        expected = 1 + count * _RECORD.size
        if len(payload) != expected:
            raise ProtocolError(
                f"TARGETS packet with count {count} needs a {expected}-byte payload, got {len(payload)}"
            )
        targets = []
        for i in range(count):
            (tid, cid, conf, x, y, z, rng, sig, meth, flags) = _RECORD.unpack_from(
                payload, 1 + i * _RECORD.size)
            targets.append(WireTarget(
                tid, cid, conf, x, y, z,
                None if rng == UNKNOWN_U16 else rng,
                None if sig == UNKNOWN_U16 else sig,
                meth, flags,
            ))
        return TargetsPacket(seq, t_ms, tuple(targets))
    if ptype == TYPE_HEARTBEAT:
        if len(payload) != _HEARTBEAT.size:
            raise ProtocolError(
                f"HEARTBEAT payload must be {_HEARTBEAT.size} bytes, got {len(payload)}"
            )
        return HeartbeatPacket(seq, t_ms, *_HEARTBEAT.unpack(payload))
    raise ProtocolError(f"unknown packet type {ptype}")


def decode_packet(frame: bytes) -> Union[TargetsPacket, HeartbeatPacket]:
    """Decode one frame (COBS bytes without the ``0x00`` delimiter).

    Raises :class:`ProtocolError` (:class:`~edge.protocol.cobs.CobsError` or :class:`CrcError`
    for those cases) for bad COBS, bad CRC, a wrong version, an unknown type or a length mismatch.
    """
    return decode_body(cobs_decode(frame))


class Packetizer(StreamDecoder):
    """A pure stream splitter: bytes in, decoded packets out.

    Frames end at ``0x00``. Empty frames (consecutive zeros, used as a resync preamble) are
    skipped silently. A frame that does not decode is counted and dropped; the stream
    resynchronises at the next ``0x00``. A frame growing past ``max_frame_bytes`` without a
    delimiter is discarded up to the next ``0x00`` and counted as an overflow.
    """

    delimiter = 0x00

    def __init__(self, max_frame_bytes: int = MAX_FRAME_BYTES) -> None:
        super().__init__(max_frame_bytes)
        self.cobs_errors = 0
        self.crc_errors = 0
        self.format_errors = 0

    @property
    def errors(self) -> int:
        """Every frame that was dropped, whatever the reason."""
        return self.cobs_errors + self.crc_errors + self.format_errors + self.overflows

    def feed(self, data: bytes) -> list[Union[TargetsPacket, HeartbeatPacket]]:
        return super().feed(data)

    def _decode_frame(self, frame: bytes) -> Optional[Union[TargetsPacket, HeartbeatPacket]]:
        if not frame:
            return None
        try:
            return decode_packet(frame)
        except CobsError:
            self.cobs_errors += 1
        except CrcError:
            self.crc_errors += 1
        except ProtocolError:
            self.format_errors += 1
        self._bad_bytes += len(frame)
        return None
