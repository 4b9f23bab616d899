"""Progress of long commands on stderr, and the one live line a terminal shows.

Library code reports progress with :func:`track` (or a :class:`Progress`); nothing is written
until a command turns it on with :func:`enable` (the CLI does, for stderr), so the library stays
quiet in tests and in other programs. On a terminal the progress is one line rewritten in place;
elsewhere (a file, a pipe, journald) it is a plain line every tenth of the work and at its end.

A live line (the progress line, or the status line of ``edge run``) is erased before a log record
is written to the same terminal: :class:`ClearLiveLine` is a logging filter that does it, so log
lines start at column 0 and the live line is redrawn on its next update.
"""

from __future__ import annotations

import logging
import time
from typing import Iterable, Iterator, Optional, TextIO, TypeVar

T = TypeVar("T")

_ERASE = "\r\x1b[K"  # carriage return, then erase to the end of the line (VT100 / ECMA-48)


class LiveLine:
    """One line of a terminal rewritten in place (nothing on a stream that is not a terminal)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        isatty = getattr(stream, "isatty", None)
        self.enabled = bool(isatty and isatty())
        self.shown = False

    def show(self, text: str) -> None:
        if not self.enabled:
            return
        global _shown
        self.stream.write(_ERASE + text)
        self.stream.flush()
        self.shown = True
        _shown = self

    def clear(self) -> None:
        """Erase the line (a log record or other output follows on it)."""
        global _shown
        if self.enabled and self.shown:
            self.stream.write(_ERASE)
            self.stream.flush()
        self.shown = False
        if _shown is self:
            _shown = None

    def end(self) -> None:
        """Leave the last text on screen and move to the next line."""
        global _shown
        if self.enabled and self.shown:
            self.stream.write("\n")
            self.stream.flush()
        self.shown = False
        if _shown is self:
            _shown = None


_shown: Optional[LiveLine] = None  # the live line now on screen, if any


class ClearLiveLine(logging.Filter):
    """A handler filter that erases the live line on screen before the record is written."""

    def filter(self, record: logging.LogRecord) -> bool:
        if _shown is not None:
            _shown.clear()
        return True


_sink: Optional[TextIO] = None


def enable(stream: Optional[TextIO]) -> None:
    """Report progress on ``stream`` (None: report nothing, the default)."""
    global _sink
    _sink = stream


class Progress:
    """``label i/total note`` for a loop over ``total`` items (None: unknown count). Off a
    terminal a line every ``every`` items (default: a tenth of ``total``, or 10) and at the end."""

    def __init__(self, label: str, total: Optional[int] = None, stream: Optional[TextIO] = None,
                 min_interval_s: float = 0.1, every: Optional[int] = None) -> None:
        self.label = label
        self.total = total
        self.stream = stream if stream is not None else _sink
        self.count = 0
        self._line = LiveLine(self.stream) if self.stream is not None else None
        self._interval_s = min_interval_s
        self._last = 0.0
        self._every = max(1, every if every is not None else (total or 100) // 10)
        self._printed = 0
        self._note = ""

    def _text(self, note: str) -> str:
        of = f"/{self.total}" if self.total else ""
        return f"{self.label}: {self.count}{of}" + (f" {note}" if note else "")

    def step(self, note: str = "") -> None:
        """One item done; ``note`` says what became of it."""
        self.count += 1
        self._note = note
        if self._line is None:
            return
        if self._line.enabled:
            now = time.monotonic()
            if now - self._last >= self._interval_s or self.count == self.total:
                self._last = now
                self._line.show(self._text(note))
        elif self.count % self._every == 0 or self.count == self.total:
            self._print(note)

    def _print(self, note: str = "") -> None:
        self.stream.write(self._text(note) + "\n")
        self.stream.flush()
        self._printed = self.count

    def close(self) -> None:
        """End the live line; off a terminal, print the final count if it was not the last line."""
        if self._line is None:
            return
        if self._line.enabled:
            self._line.end()
        elif self.count and self._printed != self.count:
            self._print(self._note)


def track(items: Iterable[T], label: str, total: Optional[int] = None) -> Iterator[T]:
    """Yield ``items``, reporting one step per item (``total`` defaults to ``len(items)``)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    progress = Progress(label, total)
    try:
        for item in items:
            yield item
            progress.step()
    finally:
        progress.close()
