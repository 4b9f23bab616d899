"""Binary wire formats v1 and v2: COBS-framed, CRC-protected, little-endian (docs/protocol.md).

Each packet is ``COBS(body) + b"\\x00"``.

* v2 body: ``u8 version=2, u8 type, u16 seq, u32 t_ms, u16 body_len, payload, u32 crc`` where
  ``body_len`` is the length of the whole body (header and CRC included) and the CRC is CRC-32C
  (Castagnoli) of every body byte before it.
* v1 body: ``u8 version=1, u8 type, u16 seq, u32 t_ms, payload, u16 crc`` with a CRC-16/CCITT-FALSE.
  A CRC-16 over the decoded body misses some multi-byte errors that two bit flips in COBS code
  bytes make; v2 is what is sent by default, v1 stays decodable.

TARGETS payload: ``u8 count`` then ``count`` 16-byte records; HEARTBEAT payload: 8 bytes.
The rules for unknowns, clamping and ordering live in :mod:`edge.protocol.packets`.
"""

from __future__ import annotations

import struct
from typing import Optional, Sequence, Union

from edge.errors import ProtocolError
from edge.protocol.cobs import CobsError, cobs_decode, cobs_encode
from edge.protocol.crc import crc16_ccitt_false, crc32c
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
    "VERSIONS",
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

VERSION = 2  # what the encoders send unless told otherwise
VERSIONS = (1, 2)
TYPE_TARGETS = 1
TYPE_HEARTBEAT = 2
DELIMITER = b"\x00"

_HEADER = struct.Struct("<BBHI")  # version, type, seq, t_ms (both versions)
_LENGTH = struct.Struct("<H")  # v2: body_len, right after the v1 header
_RECORD = struct.Struct("<HBBhhhHHBB")  # 16 bytes
_HEARTBEAT = struct.Struct("<HHHH")
_CRC16 = struct.Struct("<H")
_CRC32 = struct.Struct("<I")
# version -> (header bytes, CRC bytes)
_LAYOUT = {1: (_HEADER.size, _CRC16.size), 2: (_HEADER.size + _LENGTH.size, _CRC32.size)}
# Largest frame a Packetizer must hold: 255 records, plus COBS overhead.
MAX_FRAME_BYTES = 4200


class CrcError(ProtocolError):
    """A frame decoded from COBS but its CRC does not match."""


def _check_version(version: int) -> None:
    if version not in VERSIONS:
        raise ValueError(f"binary wire version must be one of {VERSIONS}, got {version!r}")


def _frame(version: int, ptype: int, seq: int, t_ms: int, payload: bytes) -> bytes:
    header = _HEADER.pack(version, ptype, seq & 0xFFFF, t_ms & 0xFFFFFFFF)
    if version == 1:
        body = header + payload
        body += _CRC16.pack(crc16_ccitt_false(body))
    else:
        head_len, crc_len = _LAYOUT[2]
        body = header + _LENGTH.pack(head_len + len(payload) + crc_len) + payload
        body += _CRC32.pack(crc32c(body))
    return cobs_encode(body) + DELIMITER


def encode_wire_targets(seq: int, t_ms: int, records: Sequence[WireTarget], *,
                        version: int = VERSION) -> bytes:
    """A full TARGETS packet (COBS + delimiter) from records already in wire units and order."""
    _check_version(version)
    if len(records) > 255:
        raise ValueError(f"a TARGETS packet holds at most 255 records, got {len(records)}")
    parts = [bytes((len(records),))]
    for r in records:
        parts.append(_RECORD.pack(
            r.track_id, r.class_id, r.confidence_u8, r.x_mm, r.y_mm, r.z_mm,
            UNKNOWN_U16 if r.range_mm is None else r.range_mm,
            UNKNOWN_U16 if r.sigma_mm is None else r.sigma_mm,
            r.method_code, r.flags,
        ))
    return _frame(version, TYPE_TARGETS, seq, t_ms, b"".join(parts))


def encode_targets(seq: int, t_ms: int, targets: Sequence[Target], max_targets: int = 8, *,
                   version: int = VERSION) -> bytes:
    """A full TARGETS packet: nearest first, unknown range last, at most ``max_targets``.

    ``seq`` wraps at 65536 and ``t_ms`` at 2**32. Raises ``ValueError`` for a target no rule
    can carry (see :func:`edge.protocol.packets.wire_targets`) or an unknown ``version``.
    """
    _check_version(version)
    return encode_wire_targets(seq, t_ms, wire_targets(targets, max_targets), version=version)


def encode_heartbeat(
    seq: int,
    t_ms: int,
    status_bits: int,
    fps: Optional[float],
    latency_ms: Optional[float],
    dropped_frames: int,
    *,
    version: int = VERSION,
) -> bytes:
    """A full HEARTBEAT packet. ``fps`` goes as round(fps*10) and ``latency_ms`` rounded, both
    saturating at 65535 (unknown latency: 65535; unknown fps: 0); ``dropped_frames`` wraps."""
    _check_version(version)
    fields = heartbeat_fields(status_bits, fps, latency_ms, dropped_frames)
    return _frame(version, TYPE_HEARTBEAT, seq, t_ms, _HEARTBEAT.pack(*fields))


def _payload(body: bytes, versions: Sequence[int]) -> tuple[int, bytes]:
    """Check length, version and CRC of a body; return its type and payload."""
    n = len(body)
    if n == 0:
        raise ProtocolError("packet body is empty")
    version = body[0]
    if version not in VERSIONS or version not in versions:
        raise ProtocolError(f"unsupported protocol version {version} (this decoder reads "
                            f"{', '.join(str(v) for v in versions)})")
    head_len, crc_len = _LAYOUT[version]
    if n < head_len + crc_len:
        raise ProtocolError(f"v{version} packet body of {n} bytes is shorter than the "
                            f"{head_len + crc_len}-byte minimum")
    if version == 1:
        (crc_wire,) = _CRC16.unpack_from(body, n - crc_len)
        crc = crc16_ccitt_false(body[: n - crc_len])
    else:
        (body_len,) = _LENGTH.unpack_from(body, _HEADER.size)
        if body_len != n:
            raise ProtocolError(f"v2 packet says its body is {body_len} bytes, got {n}")
        (crc_wire,) = _CRC32.unpack_from(body, n - crc_len)
        crc = crc32c(body[: n - crc_len])
    if crc != crc_wire:
        width = 2 + 2 * crc_len
        raise CrcError(f"v{version} CRC mismatch: packet says {crc_wire:#0{width}x}, "
                       f"body gives {crc:#0{width}x}")
    return body[1], body[head_len: n - crc_len]


def decode_body(body: bytes, versions: Sequence[int] = VERSIONS) -> Union[TargetsPacket, HeartbeatPacket]:
    """Decode a COBS-decoded body (CRC included) of any of ``versions``. Raises
    :class:`ProtocolError` (:class:`CrcError` for a CRC mismatch)."""
    ptype, payload = _payload(body, versions)
    _, _, seq, t_ms = _HEADER.unpack_from(body, 0)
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


def decode_packet(frame: bytes, versions: Sequence[int] = VERSIONS) -> Union[TargetsPacket, HeartbeatPacket]:
    """Decode one frame (COBS bytes without the ``0x00`` delimiter) of any of ``versions``.

    Raises :class:`ProtocolError` (:class:`~edge.protocol.cobs.CobsError` or :class:`CrcError`
    for those cases) for bad COBS, bad CRC, a wrong version, an unknown type or a length mismatch.
    """
    return decode_body(cobs_decode(frame), versions)


class Packetizer(StreamDecoder):
    """A pure stream splitter: bytes in, decoded packets out.

    Frames end at ``0x00``. Empty frames (consecutive zeros, used as a resync preamble) are
    skipped silently. A frame that does not decode is counted and dropped; the stream
    resynchronises at the next ``0x00``. A frame growing past ``max_frame_bytes`` without a
    delimiter is discarded up to the next ``0x00`` and counted as an overflow. ``versions``
    are the protocol versions accepted (both by default; ``(2,)`` refuses v1 frames, whose
    CRC-16 is the weaker check).
    """

    delimiter = 0x00

    def __init__(self, max_frame_bytes: int = MAX_FRAME_BYTES, versions: Sequence[int] = VERSIONS) -> None:
        super().__init__(max_frame_bytes)
        for v in versions:
            _check_version(v)
        self.versions = tuple(versions)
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
            return decode_packet(frame, self.versions)
        except CobsError:
            self.cobs_errors += 1
        except CrcError:
            self.crc_errors += 1
        except ProtocolError:
            self.format_errors += 1
        self._bad_bytes += len(frame)
        return None
