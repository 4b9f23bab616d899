"""The overlapped loop (``pipeline.overlap``): the next frame is detected in a second thread while
the current one is ranged and sent. It must send exactly what the one-thread loop sends, in frame
order, really run the two halves at the same time, and stop, fail and hand over errors cleanly."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from edge.app import BinaryEncoder
from edge.camera_model import MountPose
from edge.errors import CalibrationError
from edge.pipeline import Pipeline
from edge.protocol.packets import TargetsPacket
from edge.types import Detections, Frame, RangeResult
from tests.fakes import NAMES, FakeClock, FixedRanger, ListSource, RecordingLink, ScriptedDetector, dets, frame, wait_for


class _Endless:
    """A source that always has a new frame, ``delay_s`` after the last read."""

    name, ended = "endless://", False
    synchronous, stats = False, None

    def __init__(self, delay_s: float = 0.002):
        self.delay_s = delay_s
        self.reads = 0

    def read(self, timeout_s):
        self.reads += 1
        if self.delay_s:
            threading.Event().wait(self.delay_s)
        return Frame(np.zeros((48, 64, 3), np.uint8), self.reads, self.reads, source="endless://")


def _script():
    """Frames with targets, an empty frame, a detector failure and a box whose ranger fails."""
    per_frame = []
    for i in range(12):
        if i == 4:
            per_frame.append(RuntimeError("inference failed"))
        elif i % 5 == 2:
            per_frame.append(Detections.empty(NAMES))
        else:
            per_frame.append(dets([[10, 10, 20, 20], [30, 5, 40, 25], [99, 1, 100, 2]], [2, 2, 2], conf=0.5 + i / 50))
    ranger = FixedRanger({10.0: (0.5, 0.1, 2.0), 30.0: (-0.2, 0.0, 1.2)})  # x1 = 99 raises: sent as unknown
    return per_frame, ranger


class SplitScriptedDetector(ScriptedDetector):
    """The three-step API (prepare_input, infer, decode) of YoloDetector, scripted: the script's
    exceptions are raised by infer, as session.run would."""

    staged = True

    def __init__(self, per_frame):
        super().__init__(per_frame)
        self.steps: list[str] = []

    def prepare_input(self, image):
        self.steps.append("prepare")
        return ("blob", image.shape), ("letterbox", image.shape)

    def infer(self, blob):
        assert blob[0] == "blob"
        self.steps.append("infer")
        return self.detect(None)

    def decode(self, raw, box):
        assert box[0] == "letterbox"
        self.steps.append("decode")
        return raw


def _run(overlap: bool, split: bool = False):
    clock = FakeClock()
    per_frame, ranger = _script()
    frames = [frame(i, clock.t_ns + (i + 1) * 33_000_000) for i in range(len(per_frame))]
    link = RecordingLink()
    detector = (SplitScriptedDetector if split else ScriptedDetector)(per_frame)
    p = Pipeline(ListSource(frames), detector, lambda shape: {"box": ranger}, MountPose(z_m=1.0),
                 BinaryEncoder(8), link, heartbeat_hz=0, clock_ns=clock, overlap=overlap)
    n = p.run(threading.Event())
    return n, p, link


@pytest.mark.parametrize("split", [False, True], ids=["detect", "prepare-infer-decode"])
def test_the_overlapped_loop_sends_exactly_what_the_one_thread_loop_sends(split):
    n_seq, p_seq, link_seq = _run(overlap=False)
    n_ovl, p_ovl, link_ovl = _run(overlap=True, split=split)
    if split:
        steps = p_ovl.detector.steps
        assert steps.count("prepare") == steps.count("infer") == 12 and steps.count("decode") == 11
    assert n_seq == n_ovl == 11  # one frame lost to the detector failure
    assert [s.data for s in link_ovl.packets] == [s.data for s in link_seq.packets]
    pkts = [p for p in link_ovl.decoded() if isinstance(p, TargetsPacket)]
    assert [p.seq for p in pkts] == list(range(11))
    # frame order kept: capture times rise by one frame period (33 ms), skipping frame 4
    t_ms = [p.t_ms for p in pkts]
    assert t_ms == [33 * (i + 1) for i in range(12) if i != 4]
    assert p_ovl.stats.faults == p_seq.stats.faults == {"detector_exception": 1, "ranging_exception": 9}


class _HandshakeDetector:
    """Detecting frame 1 sets ``second_started``; the ranger of frame 0 waits for it. Only a loop
    that detects frame 1 while frame 0 is being ranged gets through without the wait timing out."""

    names = NAMES
    staged, last_timing = False, None

    def __init__(self, n):
        self.n, self.calls = n, 0
        self.second_started = threading.Event()

    def detect(self, image):
        self.calls += 1
        if self.calls == 2:
            self.second_started.set()
        return dets([[10, 10, 20, 20]], [2])


class _WaitingRanger:
    method = "known_size"
    estimate_many = None

    def __init__(self, event, timeout_s):
        self.event, self.timeout_s = event, timeout_s
        self.saw_overlap: list[bool] = []

    def estimate(self, box, frame):
        if not self.saw_overlap:
            self.saw_overlap.append(self.event.wait(self.timeout_s))
        return RangeResult("known_size", "ok", (0.0, 0.0, 1.0), 0.01)


@pytest.mark.parametrize("overlap", [True, False])
def test_the_next_frame_is_detected_while_this_one_is_ranged(overlap):
    clock = FakeClock()
    det = _HandshakeDetector(4)
    ranger = _WaitingRanger(det.second_started, timeout_s=5.0 if overlap else 0.2)
    frames = [frame(i, clock.t_ns + i) for i in range(4)]
    p = Pipeline(ListSource(frames), det, lambda s: {"box": ranger}, MountPose(), BinaryEncoder(8), RecordingLink(),
                 heartbeat_hz=0, clock_ns=clock, overlap=overlap)
    assert p.run(threading.Event()) == 4
    assert ranger.saw_overlap == [overlap]  # the one-thread loop cannot overlap: its wait times out


class _CountingSource(ListSource):
    def __init__(self, frames):
        super().__init__(frames)
        self.reads = 0

    def read(self, timeout_s):
        self.reads += 1
        return super().read(timeout_s)


class _SlowRanger:
    """Ranging that waits until the test lets each frame through: shows how far detection runs ahead."""

    method = "known_size"
    estimate_many = None

    def __init__(self, source):
        self.source = source
        self.ahead: list[int] = []
        self.go = threading.Semaphore(0)
        self.ranged = 0

    def estimate(self, box, frame):
        assert self.go.acquire(timeout=5.0)
        self.ahead.append(self.source.reads - self.ranged)
        self.ranged += 1
        return RangeResult("known_size", "ok", (0.0, 0.0, 1.0), 0.01)


def test_detection_runs_at_most_one_frame_ahead_frames_are_not_queued_up():
    clock = FakeClock()
    frames = [frame(i, clock.t_ns + i) for i in range(6)]
    src = _CountingSource(frames)
    ranger = _SlowRanger(src)
    p = Pipeline(src, ScriptedDetector([dets([[10, 10, 20, 20]], [2])] * 6), lambda s: {"box": ranger}, MountPose(),
                 BinaryEncoder(8), RecordingLink(), heartbeat_hz=0, clock_ns=clock, overlap=True)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("n", p.run(threading.Event())))
    t.start()
    for _ in range(6):
        # let the detection thread get as far as it can before the next frame is ranged
        threading.Event().wait(0.05)
        ranger.go.release()
    t.join(10.0)
    assert result["n"] == 6
    # read (and detected) when frame k is ranged: frame k itself, the one in the slot, the one
    # the detection thread holds while it waits for the slot -- never more
    assert max(ranger.ahead) <= 3
    assert ranger.ahead[0] >= 2  # it did run ahead


def test_a_first_frame_that_does_not_fit_the_calibration_stops_the_overlapped_loop():
    def rangers_for(shape_hw):  # what RangerCache does with a frame of the wrong size
        raise CalibrationError(f"frame {shape_hw} does not fit the calibration (480, 640)")

    clock = FakeClock()
    frames = [frame(i, clock.t_ns + i) for i in range(5)]
    p = Pipeline(ListSource(frames), ScriptedDetector([dets([[10, 10, 20, 20]], [2])] * 5), rangers_for,
                 MountPose(), BinaryEncoder(8), RecordingLink(), heartbeat_hz=0, clock_ns=clock, overlap=True)
    with pytest.raises(CalibrationError):
        p.run(threading.Event())
    assert not any(t.name == "edge-detect" for t in threading.enumerate())


def test_a_source_error_in_the_detection_thread_is_raised_by_run():
    class Broken(ListSource):
        def read(self, timeout_s):
            raise OSError("the camera driver fell over")

    p = Pipeline(Broken([]), ScriptedDetector([]), lambda s: {}, MountPose(), BinaryEncoder(8), RecordingLink(),
                 heartbeat_hz=0, overlap=True)
    with pytest.raises(OSError, match="fell over"):
        p.run(threading.Event())
    assert not any(t.name == "edge-detect" for t in threading.enumerate())


def test_stop_and_max_frames_end_both_threads_and_restore_the_switch_interval():
    before = sys.getswitchinterval()

    link = RecordingLink()
    p = Pipeline(_Endless(delay_s=0.0), ScriptedDetector(then=Detections.empty(NAMES)), lambda s: {}, MountPose(), BinaryEncoder(8), link, heartbeat_hz=0, overlap=True)
    assert p.run(threading.Event(), max_frames=7) == 7
    assert len(link.packets) == 7
    assert sys.getswitchinterval() == before
    assert not any(t.name == "edge-detect" for t in threading.enumerate())

    stop = threading.Event()
    t = threading.Thread(target=p.run, args=(stop,))
    t.start()
    threading.Event().wait(0.1)
    stop.set()
    t.join(5.0)
    assert not t.is_alive()
    assert not any(th.name == "edge-detect" for th in threading.enumerate())
    assert p.stats.frames > 7


def test_inference_threads_leave_one_core_to_the_ranging_thread_unless_configured(monkeypatch):
    import edge.app as app
    from edge.config import parse_config

    def cfg(**sections):
        return parse_config({"source": {"url": "sim://greenhouse"}, **sections}, source="robot.yaml", base_dir=Path("."))

    monkeypatch.setattr(app, "usable_cores", lambda: 4)
    assert app.detector_threads(cfg(), loop=True) == 3
    assert app.detector_threads(cfg(), loop=False) is None  # edge measure / eval: onnxruntime's choice
    assert app.detector_threads(cfg(pipeline={"overlap": False}), loop=True) is None
    assert app.detector_threads(cfg(detector={"threads": 2}), loop=True) == 2
    monkeypatch.setattr(app, "usable_cores", lambda: 1)
    assert app.detector_threads(cfg(), loop=True) == 1


def test_heartbeats_go_on_during_a_hung_inference_and_say_the_detector_is_not_ok():
    from edge.protocol.packets import STATUS_DETECTOR_OK, HeartbeatPacket

    release = threading.Event()

    class Hanging:
        names = NAMES
        staged, last_timing = False, None

        def __init__(self):
            self.calls = 0

        def detect(self, image):
            self.calls += 1
            if self.calls == 3:
                assert release.wait(10.0)
            return Detections.empty(NAMES)

    link = RecordingLink()
    det = Hanging()
    p = Pipeline(_Endless(delay_s=0.01), det, lambda s: {}, MountPose(), BinaryEncoder(8), link, heartbeat_hz=50,
                 camera_timeout_s=0.2, overlap=True)
    stop = threading.Event()
    t = threading.Thread(target=p.run, args=(stop,))
    t.start()

    def heartbeats():
        return [pk for pk in link.decoded() if isinstance(pk, HeartbeatPacket)]

    try:
        assert wait_for(lambda: det.calls >= 3, timeout_s=5.0)
        n0 = len(heartbeats())
        # the loop thread keeps sending heartbeats; once the inference has run past the
        # timeout they clear the detector bit
        assert wait_for(lambda: any(not hb.status & STATUS_DETECTOR_OK for hb in heartbeats()[n0:]), timeout_s=5.0)
        release.set()
        n1 = len(heartbeats())
        assert wait_for(lambda: any(hb.status & STATUS_DETECTOR_OK for hb in heartbeats()[n1:]), timeout_s=5.0)
    finally:
        release.set()
        stop.set()
        t.join(5.0)
    assert heartbeats()[0].status & STATUS_DETECTOR_OK


class _GatedSplitDetector:
    """Three-step detector whose infer blocks on frame ``gate_at`` until ``release`` is set."""

    names = NAMES
    staged, last_timing = True, None

    def __init__(self, gate_at):
        self.gate_at = gate_at
        self.release = threading.Event()
        self.prepared = 0
        self.inferred = 0

    def prepare_input(self, image):
        self.prepared += 1
        return image, None

    def infer(self, blob):
        self.inferred += 1
        if self.inferred == self.gate_at:
            assert self.release.wait(10.0)
        return Detections.empty(NAMES)

    def decode(self, raw, box):
        return raw


def test_before_any_inference_is_timed_a_second_frame_is_not_taken_to_wait_in_the_queue():
    det = _GatedSplitDetector(gate_at=1)
    src = _Endless()
    p = Pipeline(src, det, lambda s: {}, MountPose(), BinaryEncoder(8), RecordingLink(), heartbeat_hz=10, overlap=True)
    stop = threading.Event()
    t = threading.Thread(target=p.run, args=(stop,))
    t.start()
    try:
        assert wait_for(lambda: det.inferred == 1, timeout_s=5.0)
        threading.Event().wait(0.2)  # the first inference hangs meanwhile
        assert src.reads == 1  # a frame taken now would only grow stale behind it
        det.release.set()
        assert wait_for(lambda: p.stats.frames >= 5, timeout_s=5.0)
    finally:
        det.release.set()
        stop.set()
        t.join(5.0)
    assert not t.is_alive()


def test_a_run_stopped_during_a_hung_inference_returns_and_the_next_run_waits_for_that_thread():
    det = _GatedSplitDetector(gate_at=4)
    src = _Endless()
    link = RecordingLink()
    p = Pipeline(src, det, lambda s: {}, MountPose(), BinaryEncoder(8), link, heartbeat_hz=20, overlap=True)
    stop = threading.Event()
    t = threading.Thread(target=p.run, args=(stop,))
    t.start()
    assert wait_for(lambda: det.inferred == 4, timeout_s=5.0)  # stuck in its 4th session.run
    stop.set()
    t.join(3.0)
    assert not t.is_alive()  # the stop did not wait for the hung inference
    prepared = det.prepared
    # A reload runs the loop again: it must not prepare into the buffers the stuck thread may
    # still read, so it waits for that thread (with heartbeats going on) ...
    stop2 = threading.Event()
    t2 = threading.Thread(target=p.run, args=(stop2,))
    t2.start()
    sent = len(link.packets)
    assert wait_for(lambda: len(link.packets) > sent + 2, timeout_s=5.0)  # heartbeats while it waits
    assert det.prepared == prepared
    # ... and goes on once it is back
    det.release.set()
    assert wait_for(lambda: det.prepared > prepared + 3, timeout_s=5.0)
    stop2.set()
    t2.join(5.0)
    assert not t2.is_alive()
    assert not any(th.name == "edge-detect" for th in threading.enumerate())


def test_a_tracker_failure_sends_the_targets_untracked():
    class BrokenTracker:
        def update(self, targets, t_ns):
            raise OverflowError("all track ids are alive")

        def reset(self):
            pass

    clock = FakeClock()
    frames = [frame(i, clock.t_ns + i) for i in range(3)]
    link = RecordingLink()
    p = Pipeline(ListSource(frames), ScriptedDetector([dets([[10, 10, 20, 20]], [2])] * 3),
                 lambda s: {"box": FixedRanger({10.0: (0.0, 0.0, 2.0)})}, MountPose(), BinaryEncoder(8), link,
                 heartbeat_hz=0, clock_ns=clock, tracker=BrokenTracker(), overlap=True)
    assert p.run(threading.Event()) == 3
    pkts = [pk for pk in link.decoded() if isinstance(pk, TargetsPacket)]
    assert [t.track_id for pk in pkts for t in pk.targets] == [0, 0, 0]
    assert [t.range_mm for pk in pkts for t in pk.targets] == [2000, 2000, 2000]
    assert p.stats.faults == {"tracking_exception": 3}


def test_after_a_reload_the_first_frame_not_fitting_the_calibration_is_again_a_setup_error():
    clock = FakeClock()
    good = [frame(i, clock.t_ns + i) for i in range(2)]
    p = Pipeline(ListSource(good), ScriptedDetector([dets([[10, 10, 20, 20]], [2])] * 2),
                 lambda s: {"box": FixedRanger({10.0: (0.0, 0.0, 2.0)})}, MountPose(), BinaryEncoder(8), RecordingLink(),
                 heartbeat_hz=0, clock_ns=clock, overlap=True)
    assert p.run(threading.Event()) == 2

    def misfit(shape_hw):
        raise CalibrationError(f"frame {shape_hw} does not fit the new calibration (480, 640)")

    p.replace_stages(ListSource([frame(5, clock.t_ns + 5)]), ScriptedDetector([dets([[10, 10, 20, 20]], [2])]), misfit,
                     MountPose(), BinaryEncoder(8), RecordingLink(), heartbeat_hz=0, calibrated=True)
    with pytest.raises(CalibrationError):
        p.run(threading.Event())


def test_the_entry_points_shorten_the_switch_interval_around_an_overlapped_loop_only():
    from edge.loop import OVERLAP_SWITCH_INTERVAL_S, overlap_switch_interval

    before = sys.getswitchinterval()
    with overlap_switch_interval(True):
        assert sys.getswitchinterval() == min(before, OVERLAP_SWITCH_INTERVAL_S) < 0.005
    assert sys.getswitchinterval() == before
    with overlap_switch_interval(False):
        assert sys.getswitchinterval() == before
