"""Text wire format: one ASCII line per packet, NMEA-style, for humans and Arduino sketches.

::

    $EDGT,<seq>,<t_ms>,<count>{,<track_id>,<class_id>,<conf>,<x_mm>,<y_mm>,<z_mm>,<range_mm>,<sigma_mm>,<method>,<flags>}*XXXX\\r\\n
    $EDGH,<seq>,<t_ms>,<status>,<fps_x10>,<latency_ms>,<dropped>*XXXX\\r\\n

Every field is a decimal integer (only x/y/z may carry a ``-``), with the same meaning and range as
in the binary format; ``conf`` is 0..255 (confidence = conf/255). An empty field means unknown: a
target without a position has x, y, z, range and sigma all empty. ``XXXX`` is the CRC-16/CCITT-FALSE
of every byte between ``$`` and ``*``, as four uppercase hex digits (a CRC, unlike an XOR, catches
swapped characters). See docs/protocol.md.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

from edge.errors import ProtocolError
from edge.protocol.crc import crc16_ccitt_false
from edge.protocol.framing import StreamDecoder
from edge.protocol.packets import (
    HeartbeatPacket,
    TargetsPacket,
    WireTarget,
    heartbeat_fields,
    wire_targets,
)
from edge.types import Target

__all__ = [
    "TALKER_TARGETS",
    "TALKER_HEARTBEAT",
    "ChecksumError",
    "checksum",
    "encode_targets_line",
    "encode_wire_targets_line",
    "encode_heartbeat_line",
    "parse_line",
    "LineSplitter",
]

TALKER_TARGETS = "EDGT"
TALKER_HEARTBEAT = "EDGH"
_RECORD_FIELDS = 10
_HEARTBEAT_FIELDS = 6
MAX_LINE_BYTES = 16384
_HEX_DIGITS = frozenset("0123456789abcdefABCDEF")

Packet = Union[TargetsPacket, HeartbeatPacket]


class ChecksumError(ProtocolError):
    """A line's ``*XXXX`` checksum does not match its content."""


def checksum(content: str) -> int:
    """CRC-16/CCITT-FALSE of the bytes of ``content`` (the text between ``$`` and ``*``)."""
    return crc16_ccitt_false(content.encode("ascii"))


def _sentence(content: str) -> bytes:
    return f"${content}*{checksum(content):04X}\r\n".encode("ascii")


def _opt(value: Optional[int]) -> str:
    return "" if value is None else str(value)


def encode_wire_targets_line(seq: int, t_ms: int, records: Sequence[WireTarget]) -> bytes:
    """One ``$EDGT`` line from records already in wire units and order."""
    fields = [TALKER_TARGETS, str(seq & 0xFFFF), str(t_ms & 0xFFFFFFFF), str(len(records))]
    for r in records:
        pos = r.has_position
        fields += [
            str(r.track_id), str(r.class_id), str(r.confidence_u8),
            str(r.x_mm) if pos else "", str(r.y_mm) if pos else "", str(r.z_mm) if pos else "",
            _opt(r.range_mm), _opt(r.sigma_mm) if pos else "",
            str(r.method_code), str(r.flags),
        ]
    return _sentence(",".join(fields))


def encode_targets_line(seq: int, t_ms: int, targets: Sequence[Target], max_targets: int = 8) -> bytes:
    """One ``$EDGT`` line: same ordering, rounding and clamping rules as the binary format."""
    return encode_wire_targets_line(seq, t_ms, wire_targets(targets, max_targets))


def encode_heartbeat_line(
    seq: int,
    t_ms: int,
    status_bits: int,
    fps: Optional[float],
    latency_ms: Optional[float],
    dropped_frames: int,
) -> bytes:
    """One ``$EDGH`` line: same fields as the binary HEARTBEAT."""
    status, fps_x10, latency, dropped = heartbeat_fields(status_bits, fps, latency_ms, dropped_frames)
    return _sentence(",".join([TALKER_HEARTBEAT, str(seq & 0xFFFF), str(t_ms & 0xFFFFFFFF),
                               str(status), str(fps_x10), str(latency), str(dropped)]))


def _int(field: str, name: str, lo: int, hi: int, *, optional: bool = False) -> Optional[int]:
    if field == "":
        if optional:
            return None
        raise ProtocolError(f"field {name} is empty")
    body = field[1:] if field[0] == "-" else field
    if not body.isdigit() or not body.isascii() or (field[0] == "-" and lo >= 0):
        raise ProtocolError(f"field {name}: {field!r} is not a decimal integer in {lo}..{hi}")
    value = int(field)
    if not lo <= value <= hi:
        raise ProtocolError(f"field {name}: {value} is outside {lo}..{hi}")
    return value


def _parse_record(f: Sequence[str], i: int) -> WireTarget:
    p = f"target {i} "
    pos = [f[3], f[4], f[5], f[6]]
    if any(pos) and not all(pos):
        raise ProtocolError(f"{p}x, y, z and range must be all known or all empty, got {pos}")
    if f[7] and not f[6]:
        raise ProtocolError(f"{p}has a sigma but no range")
    known = bool(f[6])
    return WireTarget(
        track_id=_int(f[0], p + "track_id", 0, 0xFFFF),
        class_id=_int(f[1], p + "class_id", 0, 0xFF),
        confidence_u8=_int(f[2], p + "conf", 0, 0xFF),
        x_mm=_int(f[3], p + "x_mm", -32768, 32767) if known else 0,
        y_mm=_int(f[4], p + "y_mm", -32768, 32767) if known else 0,
        z_mm=_int(f[5], p + "z_mm", -32768, 32767) if known else 0,
        range_mm=_int(f[6], p + "range_mm", 0, 0xFFFE, optional=True),
        sigma_mm=_int(f[7], p + "sigma_mm", 0, 0xFFFE, optional=True),
        method_code=_int(f[8], p + "method", 0, 0xFF),
        flags=_int(f[9], p + "flags", 0, 0xFF),
    )


def parse_line(line: Union[str, bytes]) -> Packet:
    """Parse one line (with or without its ``\\r\\n``). Raises :class:`ProtocolError` (a
    :class:`ChecksumError` for a checksum mismatch)."""
    if isinstance(line, (bytes, bytearray)):
        try:
            line = bytes(line).decode("ascii")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"line is not ASCII: {exc}") from exc
    text = line.rstrip("\r\n")
    if not text.startswith("$"):
        raise ProtocolError(f"line does not start with '$': {text[:40]!r}")
    star = text.rfind("*")
    if star < 0 or len(text) - star != 5:
        raise ProtocolError(f"line has no '*XXXX' CRC-16 at its end: {text[-10:]!r}")
    content, hh = text[1:star], text[star + 1:]
    if not content.isascii() or not hh.isascii():
        raise ProtocolError("line is not ASCII")
    if not all(c in _HEX_DIGITS for c in hh):
        raise ProtocolError(f"checksum {hh!r} is not four hex digits")
    want = int(hh, 16)
    got = checksum(content)
    if got != want:
        raise ChecksumError(f"checksum mismatch: line says {hh}, content gives {got:04X}")
    fields = content.split(",")
    talker = fields[0]
    if talker == TALKER_TARGETS:
        if len(fields) < 4:
            raise ProtocolError(f"$EDGT line has {len(fields)} fields, needs at least 4")
        seq = _int(fields[1], "seq", 0, 0xFFFF)
        t_ms = _int(fields[2], "t_ms", 0, 0xFFFFFFFF)
        count = _int(fields[3], "count", 0, 0xFF)
        rest = fields[4:]
        if len(rest) != count * _RECORD_FIELDS:
            raise ProtocolError(
                f"$EDGT count {count} needs {count * _RECORD_FIELDS} target fields, got {len(rest)}"
            )
        targets = tuple(
            _parse_record(rest[i * _RECORD_FIELDS:(i + 1) * _RECORD_FIELDS], i) for i in range(count)
        )
        return TargetsPacket(seq, t_ms, targets)
    if talker == TALKER_HEARTBEAT:
        if len(fields) != 1 + _HEARTBEAT_FIELDS:
            raise ProtocolError(f"$EDGH line has {len(fields)} fields, needs {1 + _HEARTBEAT_FIELDS}")
        names = ("seq", "t_ms", "status", "fps_x10", "latency_ms", "dropped")
        highs = (0xFFFF, 0xFFFFFFFF, 0xFFFF, 0xFFFF, 0xFFFF, 0xFFFF)
        values = [_int(v, n, 0, hi) for v, n, hi in zip(fields[1:], names, highs)]
        return HeartbeatPacket(*values)
    raise ProtocolError(f"unknown sentence {talker!r}")


class LineSplitter(StreamDecoder):
    """A pure stream splitter for the text format: bytes in, decoded packets out.

    Bytes before a ``$`` are discarded (counted in ``bytes_discarded``); a line ends at ``\\n``.
    An empty line (nothing, or only ``\\r``, spaces and tabs: the ``\\r\\n`` the sender writes
    after every opening of the link) is no data: counted in ``bytes_idle``, not as discarded.
    Bad lines are counted (``checksum_errors``, ``format_errors``) and dropped; a line longer than
    ``max_line_bytes`` is dropped up to the next ``\\n`` and counted as an overflow.
    """

    delimiter = 0x0A

    def __init__(self, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        super().__init__(max_line_bytes)
        self.checksum_errors = 0
        self.format_errors = 0

    @property
    def errors(self) -> int:
        return self.checksum_errors + self.format_errors + self.overflows

    def feed(self, data: bytes) -> list[Packet]:
        return super().feed(data)

    def _decode_frame(self, frame: bytes) -> Optional[Packet]:
        if not frame.strip(b"\r \t"):
            return None  # an empty line: the link's preamble, or a blank line between packets
        dollar = frame.find(b"$")
        if dollar < 0:
            self._bad_bytes += len(frame)
            return None
        self._bad_bytes += dollar
        try:
            return parse_line(frame[dollar:])
        except ChecksumError:
            self.checksum_errors += 1
        except ProtocolError:
            self.format_errors += 1
        self._bad_bytes += len(frame) - dollar
        return None
