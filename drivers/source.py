"""The newest-frame machinery every capture driver shares.

A frame source (:class:`edge.interfaces.FrameSource`) is opened, read with a timeout and
closed. Capture drivers run their device in a thread of their own (:class:`ThreadedSource`) and
hand frames over through a :class:`LatestFrameGrabber`: one slot, overwritten by every new
frame, so the consumer always gets the newest frame and a frame overwritten before it was read is
counted as dropped, never queued.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from edge.errors import CameraError
from edge.types import Frame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceStats:
    """Counters of one source: frames captured by the device, frames dropped because a newer one
    replaced them before the consumer read them, and frames handed to the consumer."""

    captured: int = 0
    dropped: int = 0
    delivered: int = 0


class LatestFrameGrabber:
    """A one-slot mailbox between a capture thread and its consumer.

    ``put`` overwrites the slot (counting the overwritten, unread frame as dropped); ``get``
    waits up to a timeout for a frame newer than the last one taken. Thread-safe.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Optional[Frame] = None
        self._captured = 0
        self._dropped = 0
        self._delivered = 0
        self._finished = False

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self._frame is not None:
                self._dropped += 1
            self._frame = frame
            self._captured += 1
            self._cond.notify_all()

    def finish(self) -> None:
        """No more frames will come; wakes a waiting ``get``."""
        with self._cond:
            self._finished = True
            self._cond.notify_all()

    def get(self, timeout_s: float) -> Optional[Frame]:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while self._frame is None and not self._finished:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            frame, self._frame = self._frame, None
            if frame is not None:
                self._delivered += 1
            return frame

    @property
    def stats(self) -> SourceStats:
        with self._cond:
            return SourceStats(self._captured, self._dropped, self._delivered)


GrabFn = Callable[[], Optional[np.ndarray]]


class ThreadedSource:
    """Base of the capture drivers: a thread calls :meth:`_grab` as fast as the device delivers
    and puts each image into a :class:`LatestFrameGrabber` with ``t_mono_ns`` taken at grab
    time and an increasing ``seq``.

    Subclasses implement ``_open_device()``, ``_grab() -> (image, extras) | None`` (``None`` at
    the end of the stream) and ``_close_device()``. Exceptions inside the thread never escape:
    the source turns ``failed`` and the error is kept in ``error``.

    With ``synchronous = True`` (set before ``open``) there is no thread: each ``read`` grabs
    the next frame itself, so nothing is dropped (files and simulations read as fast as the
    consumer goes).

    :meth:`close` is bounded: it waits at most ``close_wait_s`` for the capture to leave
    ``_grab``. A device hung inside a read is never released under it (releasing a
    ``VideoCapture`` while another thread is in ``read()`` can crash the process): ``close``
    returns, the source is ``closed``, and the thread that is inside ``_grab`` releases the device
    itself when the read returns.
    """

    synchronous: bool = False
    close_wait_s: float = 0.5

    def __init__(self, name: str) -> None:
        self.name = name
        self._grabber = LatestFrameGrabber()
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._state = "new"
        self._seq = 0
        self.error: Optional[BaseException] = None
        # Who releases the device: _dev_cond guards _in_grab (a thread is inside _grab),
        # _release_pending (close() gave up waiting; the grabbing thread releases) and _released.
        self._dev_cond = threading.Condition()
        self._in_grab = False
        self._release_pending = False
        self._released = False

    # --- to implement -----------------------------------------------------------------------
    def _open_device(self) -> None:
        raise NotImplementedError

    def _grab(self) -> Optional[tuple[np.ndarray, dict]]:
        raise NotImplementedError

    def _close_device(self) -> None:
        raise NotImplementedError

    # --- FrameSource --------------------------------------------------------------------------
    def open(self) -> None:
        if self._state == "running":
            return
        if self._state == "closed":
            raise CameraError(f"{self.name}: source was closed; make a new one")
        try:
            self._open_device()
        except CameraError:
            self._state = "failed"
            raise
        except Exception as exc:  # vendor errors become CameraError at the boundary
            self._state = "failed"
            raise CameraError(f"{self.name}: cannot open: {exc}") from exc
        self._state = "running"
        self._stop.clear()
        with self._dev_cond:
            self._released = False
            self._release_pending = False
        if self.synchronous:
            return
        self._thread = threading.Thread(target=self._run, name=f"capture:{self.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                got = self._guarded_grab()
                if got is None:
                    if not self._stop.is_set():
                        log.info("%s: end of stream after %d frames", self.name, self._seq)
                        self._state = "ended"
                    break
                self._grabber.put(self._make_frame(*got))
        except Exception as exc:  # noqa: BLE001 - nothing may escape the capture thread
            self.error = exc
            if self._stop.is_set():  # a hung read that failed after close(): stay "closed"
                log.debug("%s: capture failed after close: %s", self.name, exc)
            else:
                self._state = "failed"
                log.error("%s: capture failed: %s", self.name, exc)
        finally:
            self._grabber.finish()

    def _guarded_grab(self) -> Optional[tuple[np.ndarray, dict]]:
        """``_grab`` marked as in progress; ``None`` once the device is released. If ``close``
        gave up waiting meanwhile, this thread releases the device when ``_grab`` returns."""
        with self._dev_cond:
            if self._released or self._release_pending:
                return None
            self._in_grab = True
        try:
            return self._grab()
        finally:
            with self._dev_cond:
                self._in_grab = False
                release = self._release_pending
                self._release_pending = False
                self._dev_cond.notify_all()
            if release:
                log.info("%s: the hung read returned after close(); releasing the device now", self.name)
                self._release_device()

    def _release_device(self) -> None:
        """``_close_device`` once per open; never raises."""
        with self._dev_cond:
            if self._released:
                return
            self._released = True
        try:
            self._close_device()
        except Exception as exc:  # noqa: BLE001 - closing must not raise
            log.warning("%s: error while closing: %s", self.name, exc)

    def _make_frame(self, image: np.ndarray, extras: dict) -> Frame:
        # ``extras`` may name the frame's own source (an image folder: the file)
        frame = Frame(image=image, t_mono_ns=time.monotonic_ns(), seq=self._seq, **{"source": self.name, **extras})
        self._seq += 1
        return frame

    def read(self, timeout_s: float) -> Optional[Frame]:
        if self._state == "new":
            raise CameraError(f"{self.name}: read() before open()")
        if not self.synchronous:
            return self._grabber.get(timeout_s)
        if self._state != "running":
            return None
        try:
            got = self._guarded_grab()
        except Exception as exc:  # noqa: BLE001 - same contract as the capture thread
            self.error = exc
            self._state = "failed"
            log.error("%s: capture failed: %s", self.name, exc)
            return None
        if got is None:
            log.info("%s: end of stream after %d frames", self.name, self._seq)
            self._state = "ended"
            return None
        self._grabber.put(self._make_frame(*got))
        return self._grabber.get(0.0)

    def close(self) -> None:
        """Stop capturing and release the device, waiting at most ``close_wait_s`` for a read
        in progress (see the class docstring); idempotent."""
        if self._state == "closed":
            return
        was_open = self._state != "new"
        self._stop.set()
        deadline = time.monotonic() + max(0.0, self.close_wait_s)
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
        if was_open:
            with self._dev_cond:
                while self._in_grab:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._dev_cond.wait(left)
                deferred = self._release_pending = self._in_grab
            if deferred:
                log.warning("%s: capture is stuck in a read; closed without waiting, the device is "
                            "released when the read returns", self.name)
            else:
                self._release_device()
        self._grabber.finish()
        self._state = "closed"

    @property
    def stats(self) -> SourceStats:
        return self._grabber.stats

    @property
    def state(self) -> str:
        return self._state

    @property
    def ended(self) -> bool:
        """True once the stream ended (end of a file or folder): no more frames will come."""
        return self._state == "ended"

    @property
    def finite(self) -> bool:
        """Whether the stream has an end (a video file, a folder played once): a
        :class:`~drivers.reconnect.ReconnectingSource` ends with it instead of reopening it.
        A camera that stops delivering is lost, not finished: False here."""
        return False

    def __enter__(self) -> "ThreadedSource":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Pacer:
    """Sleeps so that successive ``wait()`` calls are ``1/fps`` apart (no pacing when fps <= 0);
    it does not try to catch up after a slow frame."""

    def __init__(self, fps: float, stop: Optional[threading.Event] = None) -> None:
        self.period_s = 1.0 / fps if fps and fps > 0 else 0.0
        self._next = None
        self._stop = stop

    def wait(self) -> None:
        if self.period_s <= 0:
            return
        now = time.monotonic()
        if self._next is None:
            self._next = now
        delay = self._next - now
        if delay > 0:
            if self._stop is not None:
                self._stop.wait(delay)
            else:
                time.sleep(delay)
        self._next = max(self._next + self.period_s, time.monotonic() - self.period_s)
