"""A frame source that reopens itself: unplugged cameras, read errors and stalled streams survived.

:class:`ReconnectingSource` wraps a *factory* (``() -> FrameSource``, not opened) and behaves as a
frame source (:class:`edge.interfaces.FrameSource`) that ends only with a finite source (a video
file, an image folder played once). When the current source fails, ends, raises
from ``read`` or delivers nothing for ``stall_s`` seconds, it is declared lost: ``read`` returns
``None`` at once (so the pipeline keeps sending HEARTBEATs with the camera bit cleared and no
TARGETS), and a helper thread closes the lost source and opens a new one from the factory with
exponential back-off from ``backoff_min_s`` to ``backoff_max_s`` until it works. The helper does
the closing and opening because either may block (a driver stuck in a read, a device that takes
seconds to enumerate); the loop thread only ever waits on an event with its own timeout.

The first :meth:`open` is done in the caller's thread and raises :class:`CameraError` as the
wrapped source does, so that bad input fails before the loop starts. :meth:`close` never blocks
longer than ``close_timeout_s`` (so SIGTERM stops the service within a second): the current source
is closed in a thread of its own, and a source still stuck in its close after that is left to
finish in the background (its threads are daemons).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Optional

from edge.errors import CameraError
from edge.types import Frame
from drivers.source import SourceStats

log = logging.getLogger(__name__)

__all__ = ["ReconnectStats", "ReconnectingSource"]

SourceFactory = Callable[[], object]


@dataclass(frozen=True)
class ReconnectStats:
    """``losses``: sources declared lost (by kind in ``loss_kinds``); ``reconnects``: sources
    reopened after a loss; ``open_failures``: failed reopen attempts; ``down_s``: seconds spent
    without a source in total; ``last_down_s``: how long the last outage lasted."""

    losses: int = 0
    reconnects: int = 0
    open_failures: int = 0
    down_s: float = 0.0
    last_down_s: float = 0.0
    loss_kinds: tuple[tuple[str, int], ...] = ()


class ReconnectingSource:
    """A frame source (:class:`edge.interfaces.FrameSource`) over ``factory()`` that reopens it
    when it is lost.

    ``initial`` is an already opened source to start with (the one ``build_app`` opened);
    otherwise :meth:`open` makes one. States: ``new``, ``running``, ``reconnecting``, ``closed``.
    A source that ends (``state`` "ended") is reopened from the start, unless it is ``finite``
    (a video file, a folder played once, a recording): then this one ends too (``ended``), and
    where it gave no frame at all (every file skipped), :attr:`failure` says so.
    ``synchronous`` is False: a read hands over what the inner source delivers.
    """

    synchronous = False

    def __init__(
        self,
        factory: SourceFactory,
        *,
        name: Optional[str] = None,
        initial: Optional[object] = None,
        stall_s: float = 2.0,
        backoff_min_s: float = 0.2,
        backoff_max_s: float = 5.0,
        close_timeout_s: float = 0.5,
        first_frame_s: float = 10.0,
    ) -> None:
        if close_timeout_s < 0:
            raise ValueError(f"need close_timeout_s >= 0, got {close_timeout_s}")
        if stall_s <= 0 or not 0 < backoff_min_s <= backoff_max_s:
            raise ValueError(
                f"need stall_s > 0 and 0 < backoff_min_s <= backoff_max_s, got {stall_s}, {backoff_min_s}, {backoff_max_s}"
            )
        self._factory = factory
        self.stall_s = float(stall_s)
        self.backoff_min_s = float(backoff_min_s)
        self.backoff_max_s = float(backoff_max_s)
        self.close_timeout_s = float(close_timeout_s)
        # A freshly opened source may take a while to deliver its first frame (a camera starting
        # its stream, the simulator building its scene): it gets this long before it is stalled.
        self.first_frame_s = max(float(first_frame_s), self.stall_s)
        self._had_frame = False
        self._lock = threading.Condition()
        self._inner = initial
        self.name = name or getattr(initial, "name", None) or "camera"
        self._state = "running" if initial is not None else "new"
        self._last_frame_s = time.monotonic()
        self._lost_at_s: Optional[float] = None
        self._worker: Optional[threading.Thread] = None
        self._closing = threading.Event()
        self._retired = SourceStats()  # counters of the sources already replaced
        self._losses: dict[str, int] = {}
        self._reconnects = 0
        self._open_failures = 0
        self._down_s = 0.0
        self._last_down_s = 0.0
        self._empty_losses = 0  # sources lost in a row without delivering a frame
        self.failure: Optional[str] = None  # why a finite source's end is an error (no frame at all)
        self.last_error: Optional[str] = None

    # ----- FrameSource ----------------------------------------------------------------------
    def open(self) -> None:
        with self._lock:
            if self._state == "closed":
                raise CameraError(f"{self.name}: source was closed; make a new one")
            if self._state != "new":
                return
        src = self._factory()
        src.open()  # CameraError propagates: bad input fails before the loop
        with self._lock:
            self._inner = src
            self.name = getattr(src, "name", self.name)
            self._state = "running"
            self._last_frame_s = time.monotonic()

    def start_reconnecting(self, why: str = "not opened") -> None:
        """Instead of :meth:`open`: start without a source and keep trying to open one."""
        with self._lock:
            if self._state != "new":
                return
            self._state = "running"
            self._inner = _NEVER_OPENED
        self._lose(_NEVER_OPENED, "open_failed", why)

    def read(self, timeout_s: float) -> Optional[Frame]:
        with self._lock:
            if self._state == "new":
                raise CameraError(f"{self.name}: read() before open()")
            inner = self._inner if self._state == "running" else None
            if inner is None:
                # Down: wait for the helper to bring a new source (or the timeout), then report no frame.
                if self._state != "ended":
                    self._lock.wait(max(0.0, timeout_s))
                return None
        try:
            frame = inner.read(timeout_s)
        except Exception as exc:  # noqa: BLE001 - any driver error is a lost camera, not a crash
            self._lose(inner, "read_error", f"read failed: {exc!r}")
            return None
        now = time.monotonic()
        if frame is not None:
            self._last_frame_s = now
            self._had_frame = True
            return frame
        state = getattr(inner, "state", "running")
        if state == "ended":
            if getattr(inner, "finite", False):
                # a file, folder or recording that ended without one frame will not give one
                # when reopened (every file skipped): that ends the run as a failure
                self._finish(inner, None if self._had_frame else "it ended without giving a single frame")
            else:  # a camera's stream: lost
                self._lose(inner, "ended", "end of stream" if self._had_frame else "end of stream before its first frame")
        elif state == "failed":
            err = getattr(inner, "error", None)
            if getattr(inner, "finite", False) and not self._had_frame:
                # a file source that fails before its first frame (no file decodes) fails the same when reopened
                self._finish(inner, f"it failed before giving a single frame: {err}" if err is not None
                             else "it failed before giving a single frame")
            else:
                self._lose(inner, "failed", f"capture failed: {err!r}" if err is not None else "capture failed")
        elif now - self._last_frame_s > (self.stall_s if self._had_frame else self.first_frame_s):
            self._lose(inner, "stalled", f"no frame for {now - self._last_frame_s:.1f} s")
        return None

    def close(self) -> None:
        with self._lock:
            if self._state == "closed":
                return
            self._state = "closed"
            inner, self._inner = self._inner, None
            worker = self._worker
            self._closing.set()
            self._lock.notify_all()
        deadline = time.monotonic() + self.close_timeout_s
        closer = None
        if inner is not None:
            # Off the caller's thread: a driver stuck in a read may take long to close.
            closer = threading.Thread(target=_close_quietly, args=(inner, self.name),
                                      name=f"close:{self.name}", daemon=True)
            closer.start()
        for th in (closer, worker):
            if th is not None:
                th.join(timeout=max(0.0, deadline - time.monotonic()))
        if (closer is not None and closer.is_alive()) or (worker is not None and worker.is_alive()):
            log.warning("%s: closing the camera takes longer than %.1f s; it finishes in the background",
                        self.name, self.close_timeout_s)

    @property
    def ended(self) -> bool:
        """True once a finite source (a video file, a folder played once) reached its end."""
        return self._state == "ended"

    @property
    def state(self) -> str:
        return self._state

    @property
    def is_up(self) -> bool:
        """True while a source is open and not declared lost."""
        return self._state == "running"

    @property
    def stats(self) -> SourceStats:
        """Counters summed over every source this wrapper has opened."""
        with self._lock:
            inner, retired = self._inner, self._retired
        cur = getattr(inner, "stats", None) if inner is not None else None
        if cur is None:
            return retired
        return SourceStats(retired.captured + cur.captured, retired.dropped + cur.dropped, retired.delivered + cur.delivered)

    @property
    def reconnect_stats(self) -> ReconnectStats:
        with self._lock:
            down = self._down_s
            if self._lost_at_s is not None:
                down += time.monotonic() - self._lost_at_s
            return ReconnectStats(
                sum(self._losses.values()), self._reconnects, self._open_failures, down,
                self._last_down_s, tuple(sorted(self._losses.items())),
            )

    def __enter__(self) -> "ReconnectingSource":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----- losing and reopening -------------------------------------------------------------
    def _finish(self, inner: object, failure: Optional[str] = None) -> None:
        """A finite source ended: so does this one (``close`` closes it); ``failure`` says why
        that is an error (kept in :attr:`failure`)."""
        with self._lock:
            if self._inner is not inner or self._state != "running":
                return
            self._state = "ended"
            self.failure = failure
            self._lock.notify_all()
        if failure is None:
            log.info("%s: end of stream", self.name)

    def _lose(self, inner: object, kind: str, why: str) -> None:
        with self._lock:
            if self._inner is not inner or self._state != "running":
                return
            # A source that opens but is lost before its first frame (a folder of files that do
            # not decode, a device that opens and fails at once) is reopened after a growing
            # back-off, not at once: no busy loop of opening it.
            self._empty_losses = 0 if self._had_frame else self._empty_losses + 1
            delay_s = 0.0 if self._empty_losses <= 1 else min(
                self.backoff_min_s * 2.0 ** (self._empty_losses - 2), self.backoff_max_s)
            self._state = "reconnecting"
            self._inner = None
            self._lost_at_s = time.monotonic()
            self._losses[kind] = self._losses.get(kind, 0) + 1
            self.last_error = why
            self._retire(inner)
            self._worker = threading.Thread(target=self._reconnect, args=(inner, delay_s),
                                            name=f"reconnect:{self.name}", daemon=True)
            self._worker.start()
        never = inner is _NEVER_OPENED
        log.warning("%s: camera %s (%s); %s with back-off %.1f-%.1f s", self.name, "not there" if never else "lost",
                    why, "opening it" if never else "reopening", self.backoff_min_s, self.backoff_max_s)

    def _retire(self, inner: object) -> None:
        st = getattr(inner, "stats", None)
        if st is not None:
            r = self._retired
            self._retired = SourceStats(r.captured + st.captured, r.dropped + st.dropped, r.delivered + st.delivered)

    def _reconnect(self, lost: object, delay_s: float = 0.0) -> None:
        _close_quietly(lost, self.name)
        if delay_s > 0 and self._closing.wait(delay_s):
            return
        backoff = self.backoff_min_s
        attempt = 0
        while not self._closing.is_set():
            attempt += 1
            src = None
            try:
                src = self._factory()
                src.open()
            except Exception as exc:  # noqa: BLE001 - keep trying whatever the driver raised
                if src is not None:
                    _close_quietly(src, self.name)
                    src = None
                with self._lock:
                    self._open_failures += 1
                    self.last_error = f"reopen failed: {exc}"
                (log.warning if attempt == 1 else log.debug)("%s: reopen attempt %d failed: %s", self.name, attempt, exc)
                if self._closing.wait(backoff):
                    return
                backoff = min(backoff * 2.0, self.backoff_max_s)
                continue
            with self._lock:
                if self._state == "closed":
                    break
                now = time.monotonic()
                self._last_down_s = now - (self._lost_at_s or now)
                self._down_s += self._last_down_s
                self._lost_at_s = None
                self._inner = src
                self._state = "running"
                self._last_frame_s = now
                self._had_frame = False
                self._reconnects += 1
                self._lock.notify_all()
            log.info("%s: camera back after %.2f s (%d attempts)", self.name, self._last_down_s, attempt)
            return
        if src is not None:
            _close_quietly(src, self.name)


class _NeverOpened:
    """Placeholder for the source of a wrapper started with :meth:`start_reconnecting`."""

    name = "camera"

    def close(self) -> None:
        pass


_NEVER_OPENED = _NeverOpened()


def _close_quietly(src: object, name: str) -> None:
    try:
        src.close()
    except Exception as exc:  # noqa: BLE001 - closing a broken source must not raise
        log.debug("%s: close failed: %s", name, exc)
