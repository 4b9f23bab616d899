"""The loop: capture -> detect -> range -> send.

``Pipeline`` is given its stages (a frame source, a detector, per-class rangers, the mount pose,
a packet encoder and a link: see :mod:`edge.interfaces`) and runs them one frame at a time,
always on the newest frame. It owns the packet sequence counter and the heartbeat schedule,
times every stage, and never lets one bad frame stop the loop: a detector or ranger exception
skips that frame (counted, logged once per kind at a limited rate) and the MCU gets no TARGETS
for it rather than wrong ones. With ``overlap`` a run is an :class:`edge.loop.OverlappedLoop`.

:func:`edge.app.build_app` assembles the stages from a validated :class:`edge.config.Config` and
:func:`edge.app.make_pipeline` the pipeline over them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable, NamedTuple, Optional

import numpy as np

from edge.camera_model import MountPose
from edge.errors import CalibrationError
from edge.interfaces import Detector, Encoder, FrameSource, Link, Ranger, Tracker
from edge.loop import CaptureWatch, Detected, InferenceWatch, OverlappedLoop, source_ended
from edge.protocol.packets import (
    STATUS_CAMERA_OK,
    STATUS_DETECTOR_OK,
    STATUS_LINK_OK,
    STATUS_RANGING_CALIBRATED,
)
from edge.results import FrameResult, LoopStats, RateLimitedLog, sort_nearest_first, target_to_json
from edge.timing import StageTimes
from edge.types import FLAG_METHODS_DISAGREE, Detections, Frame, RangeResult, Target

__all__ = ["FrameResult", "LoopStats", "Pipeline", "sort_nearest_first", "target_to_json"]

log = logging.getLogger(__name__)

RangersFor = Callable[[tuple[int, int]], dict[str, Ranger]]  # frame (h, w) -> rangers by class name


class _Geo(NamedTuple):
    """Where a ranged box is: in the camera and robot frames (m), and its range (m)."""

    xyz_cam_m: tuple[float, float, float]
    xyz_robot_m: tuple[float, float, float]
    range_m: float


def _finite(v: Optional[float]) -> bool:
    return v is not None and bool(np.isfinite(v))


def _period_ns(rate_hz: Optional[float]) -> int:
    """The period of a rate in ns; 0 (no schedule) for a missing or non-positive rate."""
    return int(1e9 / rate_hz) if rate_hz and rate_hz > 0 else 0


class Pipeline:
    """Runs capture -> detect -> range -> send on the stages it is given."""

    def __init__(
        self,
        source: FrameSource,
        detector: Detector,
        rangers_for: RangersFor,
        mount: MountPose,
        encoder: Encoder,
        link: Optional[Link],
        *,
        heartbeat_hz: float = 2.0,
        calibrated: bool = True,
        camera_timeout_s: float = 1.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_result: Optional[Callable[[FrameResult], None]] = None,
        prepare: Optional[Callable[[Frame], Frame]] = None,
        max_fps: Optional[float] = None,
        tracker: Optional[Tracker] = None,
        overlap: bool = False,
    ) -> None:
        """``rangers_for(frame (h, w))`` gives the rangers by class name; ``prepare`` is run on
        every frame first (stereo rectification); ``tracker`` None sends no track ids (0).
        ``source``, ``encoder`` and ``link`` None: a pipeline that only ranges
        (:meth:`range_detections`, ``edge measure``)."""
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
        self.tracker = tracker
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
        self._captures = CaptureWatch()  # the camera delivering while the loop is busy
        self._inference = InferenceWatch()  # the overlapped loop's inference threads
        self._frames_since_setup = 0  # frames sent since the stages were (re)placed
        self._prepared = False  # a frame was prepared since then (the overlapped loop prepares ahead)
        self._recent: deque[tuple[int, int]] = deque()  # (t_sent_ns, latency_ns) of the last second
        self._faultlog = RateLimitedLog()
        self._link_drops_reported = self.link_drops()
        self.last_result: Optional[FrameResult] = None
        # Per-frame sinks (the live preview, a recorder): sink(frame, result) on the loop's
        # thread after each frame is sent, with the frame as ranged (after ``prepare``, so the
        # boxes fit it); they must return quickly (hand the work to a thread).
        self.sinks: list[Callable[[Frame, FrameResult], None]] = []

    def replace_stages(self, source: FrameSource, detector: Detector, rangers_for: RangersFor,
                       mount: MountPose, encoder: Encoder, link: Link, *, heartbeat_hz: float, calibrated: bool,
                       prepare: Optional[Callable[[Frame], Frame]] = None, max_fps: Optional[float] = None,
                       tracker: Optional[Tracker] = None, overlap: Optional[bool] = None) -> None:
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
        self._prepared = False
        self._link_drops_reported = self.link_drops()

    # ----- clock and counters ---------------------------------------------------------------
    @property
    def t0_ns(self) -> int:
        """The loop's time origin: a packet's ``t_ms`` counts from it (a replay sets its recording's)."""
        return self._t0_ns

    @t0_ns.setter
    def t0_ns(self, value: int) -> None:
        self._t0_ns = int(value)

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
        delivering = self._captures.rose_within(self.source, now_ns, self.camera_timeout_ns)  # every call
        if delivering or self._last_frame_ns is not None and now_ns - self._last_frame_ns <= self.camera_timeout_ns:
            bits |= STATUS_CAMERA_OK
        busy = self._inference.busy  # the overlapped loop's running inference
        hung = busy is not None and now_ns - busy.start_ns > self.camera_timeout_ns
        if self._detector_ok and not hung:
            bits |= STATUS_DETECTOR_OK
        if self.link.is_connected and self.link_drops() == self._link_drops_reported:
            bits |= STATUS_LINK_OK  # connected and keeping up: nothing dropped since the last heartbeat
        if self.calibrated and not getattr(self._rangers_for, "views_refused", False):  # a swapped stereo rig
            bits |= STATUS_RANGING_CALIBRATED
        return bits

    def _window(self, now_ns: int) -> None:
        while self._recent and now_ns - self._recent[0][0] > 1_000_000_000:
            self._recent.popleft()

    def fps(self, now_ns: Optional[int] = None) -> float:
        """Frames sent per second over the last second, from the intervals between them."""
        now_ns = self._clock() if now_ns is None else now_ns
        self._window(now_ns)
        n, span_ns = len(self._recent), (self._recent[-1][0] - self._recent[0][0]) if self._recent else 0
        return (n - 1) * 1e9 / span_ns if span_ns > 0 else float(n)

    def latency_ms(self, now_ns: Optional[int] = None) -> float:
        now_ns = self._clock() if now_ns is None else now_ns
        self._window(now_ns)
        return float(np.median([lat for _, lat in self._recent])) / 1e6 if self._recent else float("nan")

    def link_drops(self) -> int:
        """Packets the link lost (queue full, stale, or lost in a failed or timed-out write)
        since it was opened; 0 without stats."""
        stats = self.link.stats if self.link is not None else None
        if stats is None:
            return 0
        return stats.dropped_full + stats.dropped_stale + stats.write_timeouts + stats.write_errors

    def dropped_frames(self) -> int:
        stats = self.source.stats
        return 0 if stats is None else stats.dropped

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
        # Keep the schedule's phase when a little late; later than half a period, the next one
        # is a period from now (not at once: two HEARTBEATs back to back say nothing).
        nxt = self._next_heartbeat_ns + self.heartbeat_period_ns
        self._next_heartbeat_ns = nxt if nxt - now_ns >= self.heartbeat_period_ns // 2 else now_ns + self.heartbeat_period_ns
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
                got = [RangeResult.fail("none", "no_ranging_configured")] * len(idx)
            else:
                got = self._range_class(ranger, name, dets.xyxy[idx], frame)
            for i, res in zip(idx, got):
                results[i] = res
        return sort_nearest_first(self._targets(dets, results))

    def _range_class(self, ranger: Ranger, name: str, boxes: np.ndarray, frame: Frame) -> list[RangeResult]:
        """The results of one class's boxes: in one batched call, else (no ``estimate_many``, or
        the batch failed) box by box, so that one bad box stays alone."""
        if ranger.estimate_many is not None:
            try:
                got = list(ranger.estimate_many(boxes, frame))
                if len(got) != len(boxes):
                    raise ValueError(f"{len(got)} results for {len(boxes)} boxes")
                return got
            except Exception as exc:
                self.stats.fault("ranging_batch_exception")
                self._faultlog.warn("ranging_batch", "batched ranging of %s failed on frame %d: %r", name, frame.seq, exc)
        return [self._estimate_one(ranger, name, box, frame) for box in boxes]

    def _estimate_one(self, ranger: Ranger, name: str, box: np.ndarray, frame: Frame) -> RangeResult:
        try:
            return ranger.estimate(box, frame)
        except Exception as exc:  # one bad box never kills the loop
            self.stats.fault("ranging_exception")
            self._faultlog.warn("ranging", "ranging %s failed on frame %d: %r", name, frame.seq, exc)
            return RangeResult.fail(ranger.method, "error")

    def _geometry(self, results: list[RangeResult]) -> dict[int, Optional[_Geo]]:
        """The camera- and robot-frame positions and the range of every ok result, by index, in
        one vectorised step; None where the position is not finite."""
        ok = [i for i, res in enumerate(results) if res.ok]
        if not ok:
            return {}
        xyz_cam = np.array([results[i].xyz_cam_m for i in ok], dtype=np.float64).reshape(len(ok), 3)
        finite = np.isfinite(xyz_cam).all(axis=1)
        xyz_robot = self.mount.cam_to_robot(xyz_cam)
        range_m = np.sqrt(np.einsum("ij,ij->i", xyz_cam, xyz_cam))
        return {i: _Geo(tuple(cam), tuple(rob), r) if fin else None
                for i, cam, rob, r, fin in zip(ok, xyz_cam.tolist(), xyz_robot.tolist(), range_m.tolist(), finite.tolist())}

    def _targets(self, dets: Detections, results: list[RangeResult]) -> list[Target]:
        """Targets of one frame; a non-finite position is sent as unknown (``non_finite``)."""
        n = len(dets)
        boxes = np.asarray(dets.xyxy, dtype=np.float64).reshape(n, 4).tolist()
        confs = np.asarray(dets.confidence, dtype=np.float64).tolist()
        cids = np.asarray(dets.class_id).astype(int).tolist()
        geo = self._geometry(results)
        out = []
        for i, res in enumerate(results):
            name, box = dets.class_name(i), tuple(boxes[i])
            if i not in geo:
                out.append(Target(name, cids[i], confs[i], box, method=res.method, status=res.status))
                continue
            g = geo[i]
            if g is None:
                out.append(Target(name, cids[i], confs[i], box, method=res.method, status="non_finite"))
                continue
            sigma = None if res.sigma_m is None or not np.isfinite(res.sigma_m) else float(res.sigma_m)
            frame_sigma = res.sigma_frame_m if sigma is not None and _finite(res.sigma_frame_m) else None
            out.append(Target(name, cids[i], confs[i], box, xyz_cam_m=g.xyz_cam_m, xyz_robot_m=g.xyz_robot_m,
                              range_m=g.range_m, sigma_m=sigma, method=res.method, status="ok", flags=res.flags,
                              sigma_frame_m=None if frame_sigma is None else min(float(frame_sigma), sigma)))
            if res.flags & FLAG_METHODS_DISAGREE:
                self.stats.methods_disagree += 1
        return out

    def process(self, frame: Frame) -> Optional[FrameResult]:
        """Detect, range and send one frame. Returns None when the frame was skipped."""
        got = self._detect_half(frame)
        return None if got is None else self._range_half(got)

    def _detect_half(self, frame: Frame) -> Optional[Detected]:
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
        return Detected(frame, dets, t_det - t_start, stage_ns)

    def _rectify(self, frame: Frame, t_start: int, stage_ns: dict[str, int]) -> Optional[Frame]:
        """Mark the frame as seen and run ``prepare`` (e.g. rectify a stereo pair with the cached
        maps); None when that fails (the frame is skipped)."""
        self._last_frame_ns = t_start
        if self.prepare is None:
            return frame
        try:
            frame = self.prepare(frame)
            self._prepared = True
        except CalibrationError as exc:
            if not self._prepared:
                raise  # the first frame does not fit the calibration: a set-up error (exit 2)
            self.stats.fault(getattr(exc, "fault", "frame_size"))
            self._faultlog.warn("frame_size", "frame %d skipped: %s", frame.seq, exc)
            return None
        except Exception as exc:
            self.stats.fault("prepare_exception")
            self._faultlog.warn("prepare", "preparing frame %d failed, frame skipped: %r", frame.seq, exc)
            return None
        stage_ns["prepare"] = self._clock() - t_start
        return frame

    def _detector_timing(self, stage_ns: dict[str, int]) -> None:
        """The detector's own split of its last detect() call, where it keeps one."""
        t = self.detector.last_timing
        if t is not None:
            stage_ns["preprocess"] = int(t.preprocess_ns)
            stage_ns["run"] = int(t.run_ns)
            stage_ns["postprocess"] = int(t.postprocess_ns)

    def _range_half(self, got: Detected) -> Optional[FrameResult]:
        """Range, track, encode and send one detected frame; None when it was skipped."""
        clock = self._clock
        frame = got.frame
        for k, v in got.stage_ns.items():
            self.times.add(k, v)
        t_rng0 = clock()
        targets = self._ranged_targets(got.dets, frame)
        if targets is None:
            return None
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
        self._count_sent(got, t_rng0, t_sent)
        result = FrameResult(seq, t_ms, frame.seq, frame.source, tuple(targets), frame.t_mono_ns, t_sent, pkt)
        self.last_result = result
        if self.on_result is not None:
            self.on_result(result)  # its errors end the loop (e.g. `edge run --json | head`: a closed pipe)
        for sink in self.sinks:
            try:
                sink(frame, result)
            except Exception as exc:  # a sink's fault never stops the loop: the MCU got its packet
                self.stats.fault("sink_exception")
                self._faultlog.warn("sink", "frame sink %r failed on frame %d: %r", sink, frame.seq, exc)
        return result

    def _ranged_targets(self, dets: Detections, frame: Frame) -> Optional[list[Target]]:
        """The frame's targets, ranged and tracked; None when the frame is skipped."""
        try:
            targets = self.range_detections(dets, frame)
        except CalibrationError as exc:
            if self._frames_since_setup == 0:
                # the first frame of these stages does not fit the calibration: a set-up error
                # (exit 2, at start and after a reload alike)
                raise
            # The camera came back in another mode (or a folder holds an odd image): skip it.
            self.stats.fault(getattr(exc, "fault", "frame_size"))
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
        return targets

    def _count_sent(self, got: Detected, t_rng0: int, t_sent: int) -> None:
        """Stage times and counters of a frame sent at ``t_sent`` (its ranging began at ``t_rng0``)."""
        # Work done on this frame: the detection half, then the ranging half (in the overlapped
        # loop the two halves run in different threads, so a wait between them is not counted).
        work_ns = got.work_ns + (t_sent - t_rng0)
        self.times.add("process", work_ns)
        run_ns = got.stage_ns.get("run")
        if run_ns is not None:
            # What the loop's own work adds to the detector's session.run on this very frame.
            self.times.add("overhead", work_ns - run_ns)
        latency_ns = t_sent - got.frame.t_mono_ns
        self.times.add("latency", latency_ns)
        self._recent.append((t_sent, latency_ns))
        self.stats.frames += 1
        self._frames_since_setup += 1
        self.stats.targets_sent += 1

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
        ranges and sends frames (see :class:`edge.loop.OverlappedLoop`); packets, seq and
        heartbeats stay on this thread."""
        if self.overlap:
            return OverlappedLoop(self, stop, max_frames, on_tick).run()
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
                if self.source.ended:
                    source_ended(self.source)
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

    def _detector_fault(self, frame: Frame, exc: BaseException) -> None:
        self._detector_ok = False
        self.stats.fault("detector_exception")
        self._faultlog.warn("detector", "detector failed on frame %d, frame skipped: %r", frame.seq, exc)
