"""Splitting a byte stream into frames at a delimiter byte, with a bound on frame length.

Shared by the binary :class:`~edge.protocol.binary.Packetizer` (delimiter ``0x00``) and the text
:class:`~edge.protocol.text.LineSplitter` (delimiter ``\\n``). Pure: bytes in, frames out.
"""

from __future__ import annotations

__all__ = ["DelimitedSplitter", "StreamDecoder"]


class DelimitedSplitter:
    """Collects bytes until ``delimiter`` and returns each complete frame (delimiter removed,
    empty frames included). A frame growing past ``max_frame_bytes`` is thrown away up to the
    next delimiter and counted in ``overflows``; ``bytes_discarded`` counts what was thrown away.
    """

    def __init__(self, delimiter: int, max_frame_bytes: int) -> None:
        if not 0 <= delimiter <= 255:
            raise ValueError(f"delimiter must be a byte value, got {delimiter}")
        if max_frame_bytes < 1:
            raise ValueError(f"max_frame_bytes must be positive, got {max_frame_bytes}")
        self.delimiter = int(delimiter)
        self.max_frame_bytes = int(max_frame_bytes)
        self._buf = bytearray()
        self._overflowing = False
        self.overflows = 0
        self.bytes_discarded = 0

    def split(self, data: bytes) -> list[bytes]:
        frames: list[bytes] = []
        data = bytes(data)
        start = 0
        while True:
            end = data.find(self.delimiter, start)
            if end < 0:
                self._keep(data[start:])
                return frames
            piece = data[start:end]
            start = end + 1
            if self._overflowing:
                self.bytes_discarded += len(piece) + 1
                self._overflowing = False
                continue
            if self._buf:
                frame = bytes(self._buf) + piece
                self._buf.clear()
            else:
                frame = piece
            if len(frame) > self.max_frame_bytes:
                self.overflows += 1
                self.bytes_discarded += len(frame) + 1
                continue
            frames.append(frame)

    @property
    def pending(self) -> int:
        """Bytes held for a frame whose delimiter has not come yet."""
        return len(self._buf)

    def _keep(self, chunk: bytes) -> None:
        if self._overflowing:
            self.bytes_discarded += len(chunk)
            return
        self._buf += chunk
        if len(self._buf) > self.max_frame_bytes:
            self.overflows += 1
            self.bytes_discarded += len(self._buf)
            self._buf.clear()
            self._overflowing = True


class StreamDecoder:
    """Base of the stream decoders: frames from a :class:`DelimitedSplitter`, each handed to
    :meth:`_decode_frame`, which returns a packet or ``None`` (and counts why, adding the bytes it
    threw away to ``_bad_bytes``).

    Every byte fed is counted once: ``bytes_decoded`` (the packets, delimiters included),
    ``bytes_discarded`` (frames that did not decode, with their delimiters; what overflowed; junk
    a decoder skips), ``bytes_idle`` (empty frames: a preamble, blank lines) or ``bytes_pending``
    (a frame not ended yet)."""

    delimiter: int = 0

    def __init__(self, max_frame_bytes: int) -> None:
        self._splitter = DelimitedSplitter(self.delimiter, max_frame_bytes)
        self.packets = 0
        self._bad_bytes = 0
        self.bytes_decoded = 0
        self.bytes_idle = 0

    @property
    def overflows(self) -> int:
        return self._splitter.overflows

    @property
    def bytes_discarded(self) -> int:
        return self._splitter.bytes_discarded + self._bad_bytes

    @property
    def bytes_pending(self) -> int:
        return self._splitter.pending

    def feed(self, data: bytes) -> list:
        """Bytes in (any split), decoded packets out, in stream order."""
        out = []
        for frame in self._splitter.split(data):
            bad = self._bad_bytes
            packet = self._decode_frame(frame)
            bad = self._bad_bytes - bad
            rest = len(frame) + 1 - bad  # what the decoder did not throw away, and the delimiter
            if packet is not None:
                self.packets += 1
                self.bytes_decoded += rest
                out.append(packet)
            elif bad:
                self._bad_bytes += rest
            else:
                self.bytes_idle += rest
        return out

    def _decode_frame(self, frame: bytes):
        raise NotImplementedError
