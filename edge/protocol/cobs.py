"""Consistent Overhead Byte Stuffing (Cheshire & Baker, 1999).

COBS rewrites a byte string so that it contains no ``0x00``; a ``0x00`` can then delimit packets
on a byte stream. The encoding is a series of blocks ``code, data[code-1]``: each block stands for
its ``code - 1`` data bytes followed by an implied zero, except that a block with ``code = 0xFF``
(254 data bytes) has no implied zero, and the implied zero of the very last block is dropped.
Overhead: at most one byte per 254 bytes, plus one.
"""

from __future__ import annotations

from edge.errors import ProtocolError
from edge.protocol.crc import crc16_ccitt_false

# crc16_ccitt_false is re-exported for callers that take it from here with the COBS functions.
__all__ = ["CobsError", "cobs_encode", "cobs_decode", "crc16_ccitt_false"]

_MAX_RUN = 254  # data bytes in a full block (code 0xFF)


class CobsError(ProtocolError):
    """A frame is not valid COBS (a zero byte inside it, or a block running past its end)."""


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``; the result contains no ``0x00`` (the delimiter is not appended)."""
    out = bytearray()
    parts = bytes(data).split(b"\x00")
    last = len(parts) - 1
    for i, part in enumerate(parts):
        start = 0
        while len(part) - start >= _MAX_RUN:
            out.append(0xFF)
            out += part[start:start + _MAX_RUN]
            start += _MAX_RUN
        rest = part[start:]
        if i == last and part and not rest:
            # The data ends right after a full block: no zero to imply, no block needed.
            break
        out.append(len(rest) + 1)
        out += rest
    return bytes(out)


def cobs_decode(frame: bytes) -> bytes:
    """Decode one COBS frame (without its ``0x00`` delimiter).

    Raises :class:`CobsError` for an empty frame, a zero byte inside the frame, or a block whose
    code points past the end of the frame.
    """
    frame = bytes(frame)
    n = len(frame)
    if n == 0:
        raise CobsError("COBS frame is empty")
    if b"\x00" in frame:
        raise CobsError(f"COBS frame of {n} bytes contains a zero byte at offset {frame.index(0)}")
    out = bytearray()
    i = 0
    while i < n:
        code = frame[i]
        end = i + code
        if end > n:
            raise CobsError(
                f"COBS block at offset {i} (code {code}) runs past the end of the {n}-byte frame"
            )
        out += frame[i + 1:end]
        i = end
        if i < n and code != 0xFF:
            out.append(0)
    return bytes(out)
