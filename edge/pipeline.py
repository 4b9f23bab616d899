"""The loop: capture -> detect -> range -> send.

``Pipeline`` is given its stages (a frame source, a detector, per-class rangers, the mount pose,
a packet encoder and a link) and runs them one frame at a time, always on the newest frame. It
owns the packet sequence counter and the heartbeat schedule, times every stage, and never lets
one bad frame stop the loop: a detector or ranger exception skips that frame (counted, logged
once per kind at a limited rate) and the MCU gets no TARGETS for it rather than wrong ones.

``build_pipeline(config)`` assembles the stages from a validated :class:`edge.config.Config`.
"""

from __future__ import annotations

import logging
import math
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional, Protocol

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.errors import CalibrationError
from edge.protocol.packets import (
    STATUS_CAMERA_OK,
    STATUS_DETECTOR_OK,
    STATUS_LINK_OK,
    STATUS_RANGING_CALIBRATED,
)
from edge.timing import StageTimes
from edge.types import Detections, Frame, RangeResult, Target

log = logging.getLogger(__name__)



class Detector(Protocol):
    names: tuple[str, ...]

    def detect(self, image_bgr: np.ndarray) -> Detections: ...


class Ranger(Protocol):
    method: str

    def estimate(self, box_xyxy: np.ndarray, frame: Frame) -> RangeResult: ...


class Link(Protocol):
    def send(self, packet: bytes, kind: str) -> None: ...

    @property
    def is_connected(self) -> bool: ...

    def close(self) -> None: ...


class Encoder(Protocol):
    """Turns targets and heartbeats into complete wire packets."""

    def targets(self, seq: int, t_ms: int, targets: list[Target]) -> bytes: ...

    def heartbeat(self, seq: int, t_ms: int, status: int, fps: float, latency_ms: float, dropped_frames: int) -> bytes: ...


@dataclass(frozen=True)
class FrameResult:
    """What the loop did with one frame: the TARGETS packet's seq and t_ms, and the targets."""

    seq: int
    t_ms: int
    frame_seq: int
    source: str
    targets: tuple[Target, ...]
    t_capture_ns: int
    t_sent_ns: int

    def to_json_dict(self) -> dict:
        return {
            "seq": self.seq,
            "t_ms": self.t_ms,
            "source": self.source,
            "targets": [target_to_json(t) for t in self.targets],
        }


def _rounded(v: Optional[Iterable[float]], nd: int = 4) -> Optional[list[float]]:
    return None if v is None else [round(float(x), nd) for x in v]


def target_to_json(t: Target) -> dict:
    return {
        "track_id": t.track_id,
        "class": t.class_name,
        "class_id": t.class_id,
        "confidence": round(float(t.confidence), 4),
        "box_xyxy": _rounded(t.box_xyxy, 2),
        "xyz_cam_m": _rounded(t.xyz_cam_m),
        "xyz_robot_m": _rounded(t.xyz_robot_m),
        "range_m": None if t.range_m is None else round(float(t.range_m), 4),
        "sigma_m": None if t.sigma_m is None else round(float(t.sigma_m), 4),
        "method": t.method,
        "status": t.status,
    }


def sort_nearest_first(targets: Iterable[Target]) -> list[Target]:
    """Nearest first, unknown range last (stable within equal keys)."""
    return sorted(targets, key=lambda t: (t.range_m is None, t.range_m if t.range_m is not None else 0.0))


def _period_ns(rate_hz: Optional[float]) -> int:
    """The period of a rate in ns; 0 (no schedule) for a missing or non-positive rate."""
    return int(1e9 / rate_hz) if rate_hz and rate_hz > 0 else 0


class _RateLimitedLog:
    """Logs each kind of fault at most once per ``interval_s``, counting the ones it held back."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def warn(self, kind: str, msg: str, *args) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        held = self._held.pop(kind, 0)
        self._last[kind] = now
        if held:
            log.warning(msg + " (%d more since last report)", *args, held)
        else:
            log.warning(msg, *args)


@dataclass
class LoopStats:
    frames: int = 0
    targets_sent: int = 0
    heartbeats_sent: int = 0
    faults: dict[str, int] = field(default_factory=dict)

    def fault(self, kind: str) -> None:
        self.faults[kind] = self.faults.get(kind, 0) + 1  # always from the loop thread


@dataclass
class _Detected:
    """One frame through the detection half: what the ranging half needs, and its timings.
    ``work_ns``: time spent on it so far (waits between threads not counted)."""

    frame: Frame
    dets: Detections
    work_ns: int
    stage_ns: dict[str, int]


@dataclass
class _InFlight:
    """A frame between the overlapped loop's threads: prepared here, inferred by the inference
    thread (``out``, or the ``error`` it raised), decoded and ranged here again."""

    frame: Frame
    inp: object  # what the inference thread is given: a blob, or the image for detect()
    box: object  # the letterbox that maps boxes back (None with detect())
    work_ns: int
    stage_ns: dict[str, int]
    out: object = None
    error: Optional[BaseException] = None
    infer_ns: int = 0  # the inference thread's time on it


OVERLAP_SWITCH_INTERVAL_S = 0.0005  # the GIL switch interval while two loop threads run
_END = object()  # end marker on the overlapped loop's queues


class Pipeline:
    """Runs capture -> detect -> range -> send on the stages it is given."""

    def __init__(
        self,
        source,
        detector: Detector,
        rangers_for: Callable[[tuple[int, int]], dict[str, Ranger]],
        mount: MountPose,
        encoder: Encoder,
        link: Link,
        *,
        heartbeat_hz: float = 2.0,
        calibrated: bool = True,
        camera_timeout_s: float = 1.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_result: Optional[Callable[[FrameResult], None]] = None,
        prepare: Optional[Callable[[Frame], Frame]] = None,
        max_fps: Optional[float] = None,
        tracker=None,
        overlap: bool = False,
    ) -> None:
        self.source = source
        self.detector = detector
        self._rangers_for = rangers_for
        self.mount = mount
        self.encoder = encoder
        self.link = link
        self.heartbeat_period_ns = _period_ns(heartbeat_hz)
        self.calibrated = calibrated
        self.camera_timeout_ns = int(camera_timeout_s * 1e9)
        self._clock = clock_ns
        self.on_result = on_result
        self.prepare = prepare
        self.tracker = tracker  # edge.tracking.Tracker or None (track_id 0)
        self.min_period_ns = _period_ns(max_fps)
        self.overlap = bool(overlap)  # session.run in its own thread while the last frame is ranged
        self._next_frame_ns = 0
        self.times = StageTimes()
        self.stats = LoopStats()
        self._t0_ns = clock_ns()
        self._seq = 0
        self._next_heartbeat_ns = self._t0_ns
        self._last_frame_ns: Optional[int] = None
        self._detector_ok = True
        self._infer_busy: Optional[tuple[object, int]] = None  # (thread token, start ns) of a running inference
        self._busy_lock = threading.Lock()
        self._lingering: Optional[threading.Thread] = None  # an inference thread that outlived its run
        self._frames_since_setup = 0  # frames sent since the stages were (re)placed
        self._recent: deque[tuple[int, int]] = deque()  # (t_sent_ns, latency_ns) of the last second
        self._faultlog = _RateLimitedLog()
        self._link_drops_reported = self.link_drops()
        self.last_result: Optional[FrameResult] = None

    def replace_stages(self, source, detector: Detector, rangers_for: Callable[[tuple[int, int]], dict[str, Ranger]],
                       mount: MountPose, encoder: Encoder, link: Link, *, heartbeat_hz: float, calibrated: bool,
                       prepare: Optional[Callable[[Frame], Frame]] = None,
                       max_fps: Optional[float] = None, tracker=None, overlap: Optional[bool] = None) -> None:
        """Swap in the stages of a reloaded config, keeping the packet seq, clock and counters.
        ``tracker`` is the new config's (None: no track ids); ``overlap`` None keeps the mode.
        Call it between two :meth:`run` calls, never while one runs."""
        self.source, self.detector, self._rangers_for = source, detector, rangers_for
        self.prepare = prepare
        self.tracker = tracker  # a new source: yesterday's boxes mean nothing
        if tracker is not None:
            tracker.reset()
        self.min_period_ns = _period_ns(max_fps)
        self._next_frame_ns = 0
        if overlap is not None:
            self.overlap = bool(overlap)
        self.mount, self.encoder, self.link = mount, encoder, link
        self.heartbeat_period_ns = _period_ns(heartbeat_hz)
        self._next_heartbeat_ns = min(self._next_heartbeat_ns, self._clock() + self.heartbeat_period_ns)
        self.calibrated = calibrated
        self._detector_ok = True
        self._frames_since_setup = 0
        self._link_drops_reported = self.link_drops()

    # ----- clock and counters ---------------------------------------------------------------
    def _t_ms(self, t_ns: int) -> int:
        # A frame stamped before the loop started (a device clock, an early grab) is time 0,
        # never a wrapped-around 4.29e9 ms.
        return (max(0, t_ns - self._t0_ns) // 1_000_000) & 0xFFFFFFFF

    def _next_seq(self) -> int:
        s = self._seq
        self._seq = (self._seq + 1) & 0xFFFF
        return s

    # ----- heartbeat --------------------------------------------------------------------------
    def status_bits(self, now_ns: int) -> int:
        bits = 0
        if self._last_frame_ns is not None and now_ns - self._last_frame_ns <= self.camera_timeout_ns:
            bits |= STATUS_CAMERA_OK
        busy = self._infer_busy  # the overlapped loop's running inference
        hung = busy is not None and now_ns - busy[1] > self.camera_timeout_ns
        if self._detector_ok and not hung:
            bits |= STATUS_DETECTOR_OK
        if self.link.is_connected and self.link_drops() == self._link_drops_reported:
            bits |= STATUS_LINK_OK  # connected and keeping up: nothing dropped since the last heartbeat
        if self.calibrated:
            bits |= STATUS_RANGING_CALIBRATED
        return bits

    def _window(self, now_ns: int) -> None:
        while self._recent and now_ns - self._recent[0][0] > 1_000_000_000:
            self._recent.popleft()

    def fps(self, now_ns: Optional[int] = None) -> float:
        now_ns = self._clock() if now_ns is None else now_ns
        self._window(now_ns)
        return float(len(self._recent))

    def latency_ms(self, now_ns: Optional[int] = None) -> float:
        now_ns = self._clock() if now_ns is None else now_ns
        self._window(now_ns)
        if not self._recent:
            return float("nan")
        return float(np.median([lat for _, lat in self._recent])) / 1e6

    def link_drops(self) -> int:
        """Packets the link lost (queue full, stale, or lost in a failed or timed-out write)
        since it was opened; 0 without stats."""
        stats = getattr(self.link, "stats", None)
        return sum(int(getattr(stats, k, 0) or 0) for k in ("dropped_full", "dropped_stale", "write_timeouts", "write_errors"))

    def dropped_frames(self) -> int:
        stats = getattr(self.source, "stats", None)
        return int(getattr(stats, "dropped", 0) or 0) if stats is not None else 0

    def maybe_heartbeat(self, now_ns: Optional[int] = None) -> bool:
        now_ns = self._clock() if now_ns is None else now_ns
        if not self.heartbeat_period_ns or now_ns < self._next_heartbeat_ns:
            return False
        latency = self.latency_ms(now_ns)
        pkt = self.encoder.heartbeat(
            self._next_seq(), self._t_ms(now_ns), self.status_bits(now_ns),
            self.fps(now_ns), None if latency != latency else latency, self.dropped_frames(),
        )
        self._link_drops_reported = self.link_drops()
        self.link.send(pkt, "heartbeat")
        self.stats.heartbeats_sent += 1
        # Keep the schedule without bursts after a stall.
        self._next_heartbeat_ns = max(self._next_heartbeat_ns + self.heartbeat_period_ns, now_ns)
        return True

    # ----- one frame ----------------------------------------------------------------------
    def range_detections(self, dets: Detections, frame: Frame) -> list[Target]:
        """Range every detection, all boxes of a class in one batched call where the ranger
        has ``estimate_many``; a failing ranger marks its boxes ``error`` and nothing else."""
        rangers = self._rangers_for(frame.shape_hw)
        results: list[Optional[RangeResult]] = [None] * len(dets)
        for cid in np.unique(dets.class_id):
            idx = np.flatnonzero(dets.class_id == cid)
            name = dets.class_name(int(idx[0]))
            ranger = rangers.get(name)
            if ranger is None:
                for i in idx:
                    results[i] = RangeResult.fail("none", "no_ranging_configured")
                continue
            got = None
            many = getattr(ranger, "estimate_many", None)
            if many is not None:
                try:
                    got = list(many(dets.xyxy[idx], frame))
                    if len(got) != len(idx):
                        raise ValueError(f"{len(got)} results for {len(idx)} boxes")
                except Exception as exc:  # retried box by box below, so one bad box stays alone
                    self.stats.fault("ranging_batch_exception")
                    self._faultlog.warn("ranging_batch", "batched ranging of %s failed on frame %d: %r", name, frame.seq, exc)
                    got = None
            if got is None:
                got = [self._estimate_one(ranger, name, dets.xyxy[i], frame) for i in idx]
            for i, res in zip(idx, got):
                results[i] = res
        return sort_nearest_first(self._targets(dets, results))

    def _estimate_one(self, ranger: Ranger, name: str, box: np.ndarray, frame: Frame) -> RangeResult:
        try:
            return ranger.estimate(box, frame)
        except Exception as exc:  # one bad box never kills the loop
            self.stats.fault("ranging_exception")
            self._faultlog.warn("ranging", "ranging %s failed on frame %d: %r", name, frame.seq, exc)
            return RangeResult.fail(getattr(ranger, "method", "none"), "error")

    def _targets(self, dets: Detections, results: list[RangeResult]) -> list[Target]:
        """Targets of one frame: the robot-frame position and range of every ranged box in one
        vectorised step; a non-finite position is sent as unknown (``non_finite``)."""
        n = len(dets)
        boxes = np.asarray(dets.xyxy, dtype=np.float64).reshape(n, 4).tolist()
        confs = np.asarray(dets.confidence, dtype=np.float64).tolist()
        cids = np.asarray(dets.class_id).astype(int).tolist()
        ok = [i for i in range(n) if results[i].ok]
        geo: dict[int, tuple] = {}
        if ok:
            xyz_cam = np.array([results[i].xyz_cam_m for i in ok], dtype=np.float64).reshape(len(ok), 3)
            finite = np.isfinite(xyz_cam).all(axis=1)
            xyz_robot = self.mount.cam_to_robot(xyz_cam)
            range_m = np.sqrt(np.einsum("ij,ij->i", xyz_cam, xyz_cam))
            for i, cam, rob, r, fin in zip(ok, xyz_cam.tolist(), xyz_robot.tolist(),
                                        range_m.tolist(), finite.tolist()):
                geo[i] = (cam, rob, r) if fin else None
        out = []
        for i in range(n):
            res = results[i]
            name, box = dets.class_name(i), tuple(boxes[i])
            if i not in geo:
                out.append(Target(name, cids[i], confs[i], box, method=res.method, status=res.status))
                continue
            g = geo[i]
            if g is None:
                out.append(Target(name, cids[i], confs[i], box, method=res.method, status="non_finite"))
                continue
            sigma = None if res.sigma_m is None or not np.isfinite(res.sigma_m) else float(res.sigma_m)
            out.append(Target(name, cids[i], confs[i], box, xyz_cam_m=tuple(g[0]), xyz_robot_m=tuple(g[1]),
                              range_m=g[2], sigma_m=sigma, method=res.method, status="ok"))
        return out

    def process(self, frame: Frame) -> Optional[FrameResult]:
        """Detect, range and send one frame. Returns None when the frame was skipped."""
        got = self._detect_half(frame)
        return None if got is None else self._range_half(got)

    def _detect_half(self, frame: Frame) -> Optional[_Detected]:
        """Prepare and detect one frame; None when it was skipped (fault counted and logged)."""
        t_start = self._clock()
        stage_ns: dict[str, int] = {}
        frame = self._rectify(frame, t_start, stage_ns)
        if frame is None:
            return None
        try:
            dets = self.detector.detect(frame.image)
            self._detector_ok = True
        except Exception as exc:
            self._detector_fault(frame, exc)
            return None
        t_det = self._clock()
        self._detector_timing(stage_ns)
        stage_ns["detect"] = t_det - t_start - stage_ns.get("prepare", 0)
        return _Detected(frame, dets, t_det - t_start, stage_ns)

    def _rectify(self, frame: Frame, t_start: int, stage_ns: dict[str, int]) -> Optional[Frame]:
        """Mark the frame as seen and run ``prepare`` (e.g. rectify a stereo pair with the cached
        maps); None when that fails (the frame is skipped)."""
        self._last_frame_ns = t_start
        if self.prepare is None:
            return frame
        try:
            frame = self.prepare(frame)
        except Exception as exc:
            self.stats.fault("prepare_exception")
            self._faultlog.warn("prepare", "preparing frame %d failed, frame skipped: %r", frame.seq, exc)
            return None
        stage_ns["prepare"] = self._clock() - t_start
        return frame

    def _detector_timing(self, stage_ns: dict[str, int]) -> None:
        """The detector's own split of its last detect() call, where it keeps one."""
        timing = getattr(self.detector, "last_timing", None)
        for k in ("preprocess_ns", "run_ns", "postprocess_ns"):
            v = getattr(timing, k, None) if timing is not None else None
            if v is not None:
                stage_ns[k[:-3]] = int(v)

    def _range_half(self, got: _Detected) -> Optional[FrameResult]:
        """Range, track, encode and send one detected frame; None when it was skipped."""
        clock = self._clock
        frame, dets = got.frame, got.dets
        for k, v in got.stage_ns.items():
            self.times.add(k, v)
        t_rng0 = clock()
        try:
            targets = self.range_detections(dets, frame)
        except CalibrationError as exc:
            if self._frames_since_setup == 0:
                # the first frame of these stages does not fit the calibration: a set-up error
                # (exit 2, at start and after a reload alike)
                raise
            # The camera came back in another mode (or a folder holds an odd image): skip it.
            self.stats.fault("frame_size")
            self._faultlog.warn("frame_size", "frame %d skipped: %s", frame.seq, exc)
            return None
        except Exception as exc:
            self.stats.fault("ranging_exception")
            self._faultlog.warn("ranging", "ranging failed on frame %d, frame skipped: %r", frame.seq, exc)
            return None
        if self.tracker is not None:
            try:
                targets = self.tracker.update(targets, frame.t_mono_ns)
            except Exception as exc:  # the targets go out untracked (track_id 0), as measured
                self.stats.fault("tracking_exception")
                self._faultlog.warn("tracking", "tracking failed on frame %d, targets sent untracked: %r", frame.seq, exc)
        t_rng = clock()
        self.times.add("range", t_rng - t_rng0)
        seq = self._seq
        t_ms = self._t_ms(frame.t_mono_ns)
        try:
            pkt = self.encoder.targets(seq, t_ms, targets)
        except Exception as exc:  # a value no wire rule can carry: skip the frame, never send junk
            self.stats.fault("encode_exception")
            self._faultlog.warn("encode", "encoding frame %d failed, frame skipped: %r", frame.seq, exc)
            return None
        t_enc = clock()
        self.times.add("encode", t_enc - t_rng)
        self._next_seq()
        self.link.send(pkt, "targets")
        t_sent = clock()
        self.times.add("send", t_sent - t_enc)
        # Work done on this frame: the detection half, then the ranging half (in the overlapped
        # loop the two halves run in different threads, so a wait between them is not counted).
        work_ns = got.work_ns + (t_sent - t_rng0)
        self.times.add("process", work_ns)
        run_ns = got.stage_ns.get("run")
        if run_ns is not None:
            # What the loop's own work adds to the detector's session.run on this very frame.
            self.times.add("overhead", work_ns - run_ns)
        self.times.add("latency", t_sent - frame.t_mono_ns)
        self._recent.append((t_sent, t_sent - frame.t_mono_ns))
        self.stats.frames += 1
        self._frames_since_setup += 1
        self.stats.targets_sent += 1
        result = FrameResult(seq, t_ms, frame.seq, frame.source, tuple(targets), frame.t_mono_ns, t_sent)
        self.last_result = result
        if self.on_result is not None:
            self.on_result(result)  # its errors end the loop (e.g. `edge run --json | head`: a closed pipe)
        return result

    def _tick(self, on_tick: Optional[Callable[[int], None]]) -> float:
        """Heartbeat and watchdog tick; returns how long the loop may wait for its next input."""
        now = self._clock()
        self.maybe_heartbeat(now)
        if on_tick is not None:
            on_tick(now)
        wait_s = 0.05
        if self.heartbeat_period_ns:
            wait_s = min(wait_s, max(0.0, (self._next_heartbeat_ns - now) / 1e9))
        return wait_s

    def _count_loop(self, prev_loop_ns: Optional[int]) -> int:
        t_now = self._clock()
        if prev_loop_ns is not None:
            self.times.add("loop", t_now - prev_loop_ns)
        return t_now

    def run(self, stop: threading.Event, max_frames: Optional[int] = None,
            on_tick: Optional[Callable[[int], None]] = None) -> int:
        """Run until ``stop`` is set, the source ends, or ``max_frames`` frames were processed.
        ``on_tick(now_ns)`` is called from the loop at least every 50 ms (the service's watchdog).

        With ``overlap`` session.run runs in a second thread while this one takes, prepares,
        ranges and sends frames (see :meth:`_run_overlapped`); packets, seq and heartbeats stay
        on this thread."""
        if self.overlap:
            return self._run_overlapped(stop, max_frames, on_tick)
        processed = 0
        prev_loop_ns: Optional[int] = None
        while not stop.is_set():
            wait_s = self._tick(on_tick)
            now = self._clock()
            if now < self._next_frame_ns:  # pipeline.max_fps: rest, then take the newest frame
                stop.wait(min(wait_s, (self._next_frame_ns - now) / 1e9))
                continue
            t0 = self._clock()
            frame = self.source.read(wait_s)
            if frame is None:
                if getattr(self.source, "ended", False):
                    log.info("source %s ended", getattr(self.source, "name", "?"))
                    break
                continue
            self.times.add("wait", self._clock() - t0)
            if self.min_period_ns:
                self._next_frame_ns = self._clock() + self.min_period_ns
            if self.process(frame) is not None:
                processed += 1
                prev_loop_ns = self._count_loop(prev_loop_ns)
            if max_frames is not None and processed >= max_frames:
                break
        return processed

    # ----- the overlapped loop ----------------------------------------------------------------
    def _split_detector(self):
        """(prepare_input, infer, decode) of a detector that offers the three steps, else None
        (then the inference thread runs the whole ``detect``)."""
        d = self.detector
        steps = tuple(getattr(d, a, None) for a in ("prepare_input", "infer", "decode"))
        return steps if all(callable(f) for f in steps) else None

    def _prepare_frame(self, frame: Frame, split) -> Optional[_InFlight]:
        """This thread's part before inference: rectify (``prepare``), letterbox and blob."""
        clock = self._clock
        t_start = clock()
        stage_ns: dict[str, int] = {}
        frame = self._rectify(frame, t_start, stage_ns)
        if frame is None:
            return None
        inp, box = frame.image, None
        if split is not None:
            t1 = clock()
            try:
                inp, box = split[0](frame.image)
            except Exception as exc:
                self._detector_fault(frame, exc)
                return None
            stage_ns["preprocess"] = clock() - t1
        return _InFlight(frame, inp, box, clock() - t_start, stage_ns)

    def _detector_fault(self, frame: Frame, exc: BaseException) -> None:
        self._detector_ok = False
        self.stats.fault("detector_exception")
        self._faultlog.warn("detector", "detector failed on frame %d, frame skipped: %r", frame.seq, exc)

    def _infer(self, item: _InFlight, split) -> None:
        """The inference thread's part: session.run (or the whole detect())."""
        t0 = self._clock()
        try:
            if split is not None:
                item.out = split[1](item.inp)
            else:
                item.out = self.detector.detect(item.inp)
                self._detector_timing(item.stage_ns)
        except Exception as exc:
            item.error = exc
        dt = self._clock() - t0
        item.work_ns += dt
        item.infer_ns = dt
        if split is not None:
            item.stage_ns["run"] = dt

    def _decode(self, item: _InFlight, split) -> Optional[_Detected]:
        """Back on this thread: decode + NMS, then the frame goes on as in the one-thread loop."""
        if item.error is not None:
            self._detector_fault(item.frame, item.error)
            return None
        dets = item.out
        if split is not None:
            t0 = self._clock()
            try:
                dets = split[2](item.out, item.box)
            except Exception as exc:
                self._detector_fault(item.frame, exc)
                return None
            dt = self._clock() - t0
            item.stage_ns["postprocess"] = dt
            item.work_ns += dt
        self._detector_ok = True
        item.stage_ns["detect"] = item.work_ns - item.stage_ns.get("prepare", 0)
        return _Detected(item.frame, dets, item.work_ns, item.stage_ns)

    def _run_overlapped(self, stop: threading.Event, max_frames: Optional[int],
                        on_tick: Optional[Callable[[int], None]]) -> int:
        """session.run in an inference thread; everything else on this thread, while it runs.

        This thread takes the newest frame, letterboxes it and queues it for the inference
        thread (at most one queued, one in inference: frames are never queued up, the camera's
        newest-frame policy drops the rest), then decodes, ranges, tracks, encodes and sends the
        frame inferred before, in frame order, and keeps the heartbeats. The next frame is taken
        just in time: when the running inference is expected to end (its running average)
        minus what taking and preparing a frame takes, so the frame is as fresh as it can be
        without the inference thread waiting for it; when that thread is idle, a frame is taken
        at once, before the frame just inferred is ranged."""
        clock = self._clock
        split = self._split_detector()
        to_infer: "queue.Queue[object]" = queue.Queue()
        inferred: "queue.Queue[object]" = queue.Queue()
        halt = threading.Event()
        failure: list[BaseException] = []
        token = object()  # this run's inference thread, in the busy stamp
        picked = [0]  # frames the inference thread has taken from the queue

        def infer_loop() -> None:
            try:
                while not halt.is_set():
                    try:
                        item = to_infer.get(timeout=0.05)
                    except queue.Empty:
                        continue
                    if item is _END:
                        return
                    self._set_busy(token, clock())  # before the count: never "taken, not busy"
                    picked[0] += 1
                    self._infer(item, split)
                    self._set_busy(token, None)
                    inferred.put(item)
            except BaseException as exc:  # handed to this thread, which raises it
                failure.append(exc)
                inferred.put(_END)

        if not self._await_lingering(stop, on_tick):
            return 0
        worker = threading.Thread(target=infer_loop, name="edge-detect", daemon=True)
        # The ranging work holds the GIL in many short numpy calls; with the default 5 ms switch
        # interval the inference thread, back from session.run, could wait that long for it.
        switch_s = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_s, OVERLAP_SWITCH_INTERVAL_S))
        worker.start()
        processed = in_flight = queued = 0
        ended = False
        prev_loop_ns: Optional[int] = None
        est_run_ns: Optional[float] = None  # running averages of an inference and of a take
        est_take_ns = 0.0
        synchronous = bool(getattr(self.source, "synchronous", False))  # read() renders or decodes

        def feeding() -> bool:
            return not ended and (max_frames is None or processed + in_flight < max_frames)

        def take(timeout_s: float) -> bool:
            """Read the newest frame, prepare it, queue it; False when no frame came."""
            nonlocal in_flight, queued, ended, est_take_ns
            t0 = clock()
            frame = self.source.read(timeout_s)
            if frame is None:
                if not ended and getattr(self.source, "ended", False):
                    log.info("source %s ended", getattr(self.source, "name", "?"))
                    ended = True
                return False
            t1 = clock()
            if self.min_period_ns:
                self._next_frame_ns = t1 + self.min_period_ns
            item = self._prepare_frame(frame, split)
            if item is not None:
                item.stage_ns["wait"] = t1 - t0
                est_take_ns += 0.2 * ((clock() - (t0 if synchronous else t1)) - est_take_ns)
                to_infer.put(item)
                in_flight += 1
                queued += 1
            return True

        def delay_ns(now: int) -> float:
            """How long to wait before taking the next frame (0: now)."""
            d = float(self._next_frame_ns - now)  # pipeline.max_fps
            if in_flight == 1 and est_run_ns is None:
                return math.inf  # no inference timed yet: wait for the first one to end
            if in_flight == 1:
                busy = self._infer_busy
                if picked[0] < queued:
                    start = now  # queued: it starts as soon as the thread takes it
                elif busy is not None and busy[0] is token:
                    start = busy[1]
                else:
                    return d  # done already: the inference thread is idle
                margin_ns = 0.5e6 + 0.05 * est_run_ns
                d = max(d, start + est_run_ns - est_take_ns - margin_ns - now)
            return d

        try:
            while not stop.is_set():
                wait_s = self._tick(on_tick)
                collect_s = wait_s
                if feeding() and in_flight < 2:
                    d = delay_ns(clock())
                    if d <= 0:
                        if take(wait_s if in_flight == 0 else 0.002):
                            continue
                        if in_flight == 0:
                            if ended:
                                break
                            continue
                        collect_s = 0.002  # no new frame yet: look for a result, then read again
                    else:
                        collect_s = min(wait_s, d / 1e9)  # (inf: wait_s)
                if in_flight == 0:
                    if not feeding():
                        break
                    if collect_s > 0:
                        stop.wait(collect_s)  # max_fps rest
                    continue
                try:
                    item = inferred.get(timeout=max(collect_s, 0.0005))
                except queue.Empty:
                    if not worker.is_alive():
                        break
                    continue
                if item is _END:
                    break
                in_flight -= 1
                if item.error is None:
                    est_run_ns = float(item.infer_ns) if est_run_ns is None else est_run_ns + 0.2 * (item.infer_ns - est_run_ns)
                if in_flight == 0 and feeding() and self._next_frame_ns <= clock():
                    take(0.0)  # the inference thread is idle: give it the next frame first
                got = self._decode(item, split)
                if got is not None and self._range_half(got) is not None:
                    processed += 1
                    prev_loop_ns = self._count_loop(prev_loop_ns)
                if max_frames is not None and processed >= max_frames:
                    break
        finally:
            halt.set()
            to_infer.put(_END)
            worker.join(timeout=0.5)
            if worker.is_alive():  # stuck in session.run: the next run waits for it
                log.warning("the inference thread is still busy after the loop stopped")
                self._lingering = worker
            sys.setswitchinterval(switch_s)
        if failure:
            raise failure[0]
        return processed

    def _set_busy(self, token: object, t_ns: Optional[int]) -> None:
        """Stamp (``t_ns``) or clear (None) the inference thread ``token``'s running inference;
        a thread clears only its own stamp."""
        with self._busy_lock:
            if t_ns is not None:
                self._infer_busy = (token, t_ns)
            elif self._infer_busy is not None and self._infer_busy[0] is token:
                self._infer_busy = None

    def _await_lingering(self, stop: threading.Event, on_tick) -> bool:
        """Wait (ticking, heartbeats going on) for an inference thread of an earlier run that
        was still in session.run when that run stopped: it may be using an input buffer this
        run would prepare into. False when stopped meanwhile."""
        t = self._lingering
        while t is not None and t.is_alive():
            if stop.is_set():
                return False
            self._tick(on_tick)
            t.join(0.05)
        self._lingering = None
        return True
