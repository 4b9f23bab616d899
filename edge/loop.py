"""The overlapped loop (``pipeline.overlap``): session.run in an inference thread, everything else
on the loop's thread while it runs.

:class:`OverlappedLoop` is one :meth:`edge.pipeline.Pipeline.run` in that mode: it uses the
pipeline's stages, clock and bookkeeping (heartbeats, faults, stage times, the ranging half)
directly, and keeps the state of the run in its own named fields.

The loop's thread takes the newest frame, letterboxes it and queues it for the inference thread
(at most one queued and one in inference: frames are never queued up, the camera's newest-frame
policy drops the rest), then decodes, ranges, tracks, encodes and sends the frame inferred
before, in frame order, and keeps the heartbeats. The next frame is taken just in time: when the
running inference is expected to end (its running average) minus what taking and preparing a
frame takes, so the frame is as fresh as it can be without the inference thread waiting for it;
when that thread is idle, a frame is taken at once, before the frame just inferred is ranged.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import queue
import sys
import threading
from dataclasses import dataclass
from typing import Callable, Iterator, NamedTuple, Optional, Union

import numpy as np

from edge.errors import CameraError
from edge.types import Detections, Frame

log = logging.getLogger("edge.pipeline")  # what it logs is the pipeline's


def source_ended(source) -> None:
    """Log the end of ``source``; a CameraError where it ended as a failure (a file source
    that gave no frame at all: a set-up error, exit 2)."""
    failure = getattr(source, "failure", None)
    if failure:
        raise CameraError(f"{source.name}: {failure} (each file or pair it skipped is logged above)")
    log.info("source %s ended", source.name)

OVERLAP_SWITCH_INTERVAL_S = 0.0005  # the GIL switch interval the overlapped loop is measured with
_END = object()  # end marker on the overlapped loop's queues


@contextlib.contextmanager
def overlap_switch_interval(overlap: bool) -> Iterator[None]:
    """Run the block (a process's loop) with the GIL switch interval the overlapped loop needs,
    at most :data:`OVERLAP_SWITCH_INTERVAL_S`, when ``overlap``; restored after. The ranging
    work holds the GIL in many short numpy calls: with the default 5 ms interval the inference
    thread, back from session.run, could wait that long for it. The interval is process-wide,
    so only a process's entry point sets it, around the loop it starts."""
    if not overlap:
        yield
        return
    before = sys.getswitchinterval()
    sys.setswitchinterval(min(before, OVERLAP_SWITCH_INTERVAL_S))
    try:
        yield
    finally:
        sys.setswitchinterval(before)


class DetectSteps(NamedTuple):
    """The three steps of a staged detector (:class:`edge.interfaces.StagedDetector`)."""

    prepare_input: Callable[[np.ndarray], tuple[object, object]]
    infer: Callable[[object], object]
    decode: Callable[[object, object], Detections]


def detect_steps(detector) -> Optional[DetectSteps]:
    """The steps of a staged detector; None for one that only has ``detect`` (the inference
    thread then runs the whole of it)."""
    if not detector.staged:
        return None
    return DetectSteps(detector.prepare_input, detector.infer, detector.decode)


@dataclass
class Detected:
    """One frame through the detection half: what the ranging half needs, and its timings.
    ``work_ns``: time spent on it so far (waits between threads not counted)."""

    frame: Frame
    dets: Detections
    work_ns: int
    stage_ns: dict[str, int]


@dataclass
class InFlight:
    """A frame between the overlapped loop's threads: prepared on the loop's thread, inferred by
    the inference thread (``out``, or the ``error`` it raised), decoded and ranged on the loop's
    thread again."""

    frame: Frame
    inp: object  # what the inference thread is given: a blob, or the image for detect()
    box: object  # the letterbox that maps boxes back (None with detect())
    work_ns: int
    stage_ns: dict[str, int]
    out: object = None
    error: Optional[BaseException] = None
    infer_ns: int = 0  # the inference thread's time on it


class Busy(NamedTuple):
    """The running inference: which run's inference thread, and since when (ns)."""

    token: object
    start_ns: int


class InferenceWatch:
    """What the pipeline knows of the inference threads: the running inference (the heartbeat
    reads it to tell a hung detector) and a thread of an earlier run still inside session.run."""

    def __init__(self) -> None:
        self.busy: Optional[Busy] = None
        self.lingering: Optional[threading.Thread] = None
        self._lock = threading.Lock()

    def stamp(self, token: object, t_ns: int) -> None:
        with self._lock:
            self.busy = Busy(token, t_ns)

    def clear(self, token: object) -> None:
        """Clear the stamp of ``token``'s thread (never another run's)."""
        with self._lock:
            if self.busy is not None and self.busy.token is token:
                self.busy = None


class CaptureWatch:
    """Whether a source's own capture thread took a frame within a time window (its
    ``stats.captured`` rose): a loop slower than the camera timeout (a frame taking 1.5 s to
    range) leaves the camera delivering between the frames it processes. A rise seen at a look is
    dated at the look before it (the capture came after that), so the answer never claims a
    frame more recent than it was. A count that restarts (a reopened camera) counts from that
    source's first frame. Safe from several threads (the heartbeat, the status page)."""

    def __init__(self) -> None:
        self._seen = -1
        self._last_look_ns: Optional[int] = None
        self._rose_ns: Optional[int] = None
        self._lock = threading.Lock()

    def rose_within(self, source, now_ns: int, window_ns: int) -> bool:
        stats = getattr(source, "stats", None)
        captured = None if stats is None else stats.captured
        if captured is None:
            return False
        with self._lock:
            if captured > self._seen >= 0 and self._last_look_ns is not None:
                self._rose_ns = self._last_look_ns
            self._seen, self._last_look_ns = captured, now_ns
            return self._rose_ns is not None and now_ns - self._rose_ns <= window_ns


class _Go(enum.Enum):
    """What the loop does after a step: go round again, or stop."""

    AGAIN = 1
    DONE = 2


class OverlappedLoop:
    """One run of the overlapped loop over ``pipeline`` (an :class:`edge.pipeline.Pipeline`);
    :meth:`run` returns the frames processed."""

    def __init__(self, pipeline, stop: threading.Event, max_frames: Optional[int],
                 on_tick: Optional[Callable[[int], None]]) -> None:
        self.p = pipeline
        self.stop = stop
        self.max_frames = max_frames
        self.on_tick = on_tick
        self.steps = detect_steps(pipeline.detector)
        self.synchronous = bool(pipeline.source.synchronous)  # read() renders or decodes
        self.to_infer: queue.Queue[object] = queue.Queue()
        self.inferred: queue.Queue[object] = queue.Queue()
        self.halt = threading.Event()  # tells the inference thread to end
        self.failure: Optional[BaseException] = None  # what ended the inference thread
        self.token = object()  # this run's inference thread, in the busy stamp
        self.worker: Optional[threading.Thread] = None
        self.processed = 0  # frames sent
        self.in_flight = 0  # frames taken and not yet back from the inference thread
        self.queued = 0  # frames put on to_infer
        self.picked = 0  # frames the inference thread has taken from to_infer
        self.ended = False  # the source ended
        self.prev_loop_ns: Optional[int] = None
        self.est_run_ns: Optional[float] = None  # running average of an inference
        self.est_take_ns = 0.0  # running average of taking and preparing a frame

    # ----- the run ----------------------------------------------------------------------------
    def run(self) -> int:
        if not self._await_lingering():
            return 0
        self.worker = threading.Thread(target=self._infer_loop, name="edge-detect", daemon=True)
        self.worker.start()
        try:
            self._loop()
        finally:
            self._end_worker()
        if self.failure is not None:
            raise self.failure
        return self.processed

    def _loop(self) -> None:
        while not self.stop.is_set():
            wait_s = self.p._tick(self.on_tick)
            collect_s = self._feed(wait_s)
            if collect_s is _Go.AGAIN:
                continue
            if collect_s is _Go.DONE:
                return
            if self.in_flight == 0:
                if not self._feeding():
                    return
                if collect_s > 0:
                    self.stop.wait(collect_s)  # max_fps rest
                continue
            item = self._collect(collect_s)
            if item is _Go.AGAIN:
                continue
            if item is _Go.DONE or self._send(item):
                return

    def _feed(self, wait_s: float) -> Union[float, _Go]:
        """Take a frame when one is due; else how long to wait for an inferred frame (s)."""
        if not (self._feeding() and self.in_flight < 2):
            return wait_s
        d = self._delay_ns(self.p._clock())
        if d > 0:
            return min(wait_s, d / 1e9)  # (inf: wait_s)
        if self._take(wait_s if self.in_flight == 0 else 0.002):
            return _Go.AGAIN
        if self.in_flight == 0:
            return _Go.DONE if self.ended else _Go.AGAIN
        return 0.002  # no new frame yet: look for a result, then read again

    def _collect(self, timeout_s: float) -> Union[InFlight, _Go]:
        """The next frame back from the inference thread; DONE when that thread has ended."""
        try:
            item = self.inferred.get(timeout=max(timeout_s, 0.0005))
        except queue.Empty:
            return _Go.AGAIN if self.worker.is_alive() else _Go.DONE
        return _Go.DONE if item is _END else item

    def _send(self, item: InFlight) -> bool:
        """Decode, range and send an inferred frame; True once ``max_frames`` were sent."""
        self.in_flight -= 1
        if item.error is None:
            est = self.est_run_ns
            self.est_run_ns = float(item.infer_ns) if est is None else est + 0.2 * (item.infer_ns - est)
        if self.in_flight == 0 and self._feeding() and self.p._next_frame_ns <= self.p._clock():
            self._take(0.0)  # the inference thread is idle: give it the next frame first
        got = self._decode(item)
        if got is not None and self.p._range_half(got) is not None:
            self.processed += 1
            self.prev_loop_ns = self.p._count_loop(self.prev_loop_ns)
        return self.max_frames is not None and self.processed >= self.max_frames

    def _end_worker(self) -> None:
        self.halt.set()
        self.to_infer.put(_END)
        self.worker.join(timeout=0.5)
        if self.worker.is_alive():  # stuck in session.run: the next run waits for it
            log.warning("the inference thread is still busy after the loop stopped")
            self.p._inference.lingering = self.worker

    def _await_lingering(self) -> bool:
        """Wait (ticking, heartbeats going on) for an inference thread of an earlier run that
        was still in session.run when that run stopped: it may be using an input buffer this
        run would prepare into. False when stopped meanwhile."""
        watch = self.p._inference
        t = watch.lingering
        while t is not None and t.is_alive():
            if self.stop.is_set():
                return False
            self.p._tick(self.on_tick)
            t.join(0.05)
        watch.lingering = None
        return True

    # ----- taking frames ----------------------------------------------------------------------
    def _feeding(self) -> bool:
        return not self.ended and (self.max_frames is None or self.processed + self.in_flight < self.max_frames)

    def _take(self, timeout_s: float) -> bool:
        """Read the newest frame, prepare it, queue it; False when no frame came."""
        p, clock = self.p, self.p._clock
        t0 = clock()
        frame = p.source.read(timeout_s)
        if frame is None:
            if not self.ended and p.source.ended:
                source_ended(p.source)
                self.ended = True
            return False
        t1 = clock()
        if p.min_period_ns:
            p._next_frame_ns = t1 + p.min_period_ns
        item = self._prepare(frame)
        if item is not None:
            item.stage_ns["wait"] = t1 - t0
            self.est_take_ns += 0.2 * ((clock() - (t0 if self.synchronous else t1)) - self.est_take_ns)
            self.to_infer.put(item)
            self.in_flight += 1
            self.queued += 1
        return True

    def _delay_ns(self, now: int) -> float:
        """How long to wait before taking the next frame (0: now)."""
        d = float(self.p._next_frame_ns - now)  # pipeline.max_fps
        if self.in_flight != 1:
            return d
        if self.est_run_ns is None:
            return math.inf  # no inference timed yet: wait for the first one to end
        busy = self.p._inference.busy
        if self.picked < self.queued:
            start = now  # queued: it starts as soon as the thread takes it
        elif busy is not None and busy.token is self.token:
            start = busy.start_ns
        else:
            return d  # done already: the inference thread is idle
        margin_ns = 0.5e6 + 0.05 * self.est_run_ns
        return max(d, start + self.est_run_ns - self.est_take_ns - margin_ns - now)

    # ----- the detection half, across the two threads ------------------------------------------
    def _prepare(self, frame: Frame) -> Optional[InFlight]:
        """The loop thread's part before inference: rectify (``prepare``), letterbox and blob."""
        p, clock = self.p, self.p._clock
        t_start = clock()
        stage_ns: dict[str, int] = {}
        frame = p._rectify(frame, t_start, stage_ns)
        if frame is None:
            return None
        inp, box = frame.image, None
        if self.steps is not None:
            t1 = clock()
            try:
                inp, box = self.steps.prepare_input(frame.image)
            except Exception as exc:
                p._detector_fault(frame, exc)
                return None
            stage_ns["preprocess"] = clock() - t1
        return InFlight(frame, inp, box, clock() - t_start, stage_ns)

    def _infer_loop(self) -> None:
        """The inference thread: infer what is queued until halted or handed the end marker."""
        watch = self.p._inference
        try:
            while not self.halt.is_set():
                try:
                    item = self.to_infer.get(timeout=0.05)
                except queue.Empty:
                    continue
                if item is _END:
                    return
                watch.stamp(self.token, self.p._clock())  # before the count: never "taken, not busy"
                self.picked += 1
                self._infer(item)
                watch.clear(self.token)
                self.inferred.put(item)
        except BaseException as exc:  # handed to the loop's thread, which raises it
            self.failure = exc
            self.inferred.put(_END)

    def _infer(self, item: InFlight) -> None:
        """The inference thread's part: session.run (or the whole detect())."""
        clock = self.p._clock
        t0 = clock()
        try:
            if self.steps is not None:
                item.out = self.steps.infer(item.inp)
            else:
                item.out = self.p.detector.detect(item.inp)
                self.p._detector_timing(item.stage_ns)
        except Exception as exc:
            item.error = exc
        dt = clock() - t0
        item.work_ns += dt
        item.infer_ns = dt
        if self.steps is not None:
            item.stage_ns["run"] = dt

    def _decode(self, item: InFlight) -> Optional[Detected]:
        """Back on the loop's thread: decode + NMS, then the frame goes on as in the one-thread
        loop."""
        p = self.p
        if item.error is not None:
            p._detector_fault(item.frame, item.error)
            return None
        dets = item.out
        if self.steps is not None:
            t0 = p._clock()
            try:
                dets = self.steps.decode(item.out, item.box)
            except Exception as exc:
                p._detector_fault(item.frame, exc)
                return None
            dt = p._clock() - t0
            item.stage_ns["postprocess"] = dt
            item.work_ns += dt
        p._detector_ok = True
        item.stage_ns["detect"] = item.work_ns - item.stage_ns.get("prepare", 0)
        return Detected(item.frame, dets, item.work_ns, item.stage_ns)
