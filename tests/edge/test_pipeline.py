"""The loop on fakes passed in through the constructor: one TARGETS per frame, heartbeats on
schedule, faults skipped and counted, geometry carried into the robot frame."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from edge.app import BinaryEncoder
from edge.camera_model import MountPose
from edge.pipeline import Pipeline, sort_nearest_first
from edge.protocol.packets import HeartbeatPacket, TargetsPacket
from edge.types import Detections, Target
from tests.fakes import NAMES, FakeClock, FixedRanger, ListSource, RecordingLink, ScriptedDetector, dets, frame


def make(frames_dets, rangers, clock, mount=MountPose(z_m=1.0), heartbeat_hz=2.0):
    frames = [frame(i, clock.t_ns + (i + 1) * 33_000_000) for i in range(len(frames_dets))]
    link = RecordingLink()
    p = Pipeline(ListSource(frames, clock), ScriptedDetector(frames_dets), lambda shape: rangers, mount,
                 BinaryEncoder(8), link, heartbeat_hz=heartbeat_hz, clock_ns=clock)
    return p, link


def test_one_targets_packet_per_frame_also_when_empty_and_seq_shared_with_heartbeats():
    clock = FakeClock()
    ranger = FixedRanger({10.0: (0.0, 0.0, 2.0)})
    per_frame = [dets([[10, 10, 20, 20]], [2]), Detections.empty(NAMES), dets([[10, 10, 20, 20]], [2])] * 10
    p, link = make(per_frame, {"box": ranger}, clock)
    n = p.run(threading.Event())
    assert n == 30
    pkts = link.decoded()
    targets = [q for q in pkts if isinstance(q, TargetsPacket)]
    beats = [q for q in pkts if isinstance(q, HeartbeatPacket)]
    assert len(targets) == 30
    assert [len(t.targets) for t in targets[:3]] == [1, 0, 1]
    # 30 frames of 33 ms, heartbeat at 2 Hz starting at t0: about 1 s of loop -> 2 or 3 beats.
    assert 2 <= len(beats) <= 3
    assert [q.seq for q in pkts] == list(range(len(pkts)))  # +1 for every packet of either type


def test_targets_carry_robot_frame_geometry_and_capture_time():
    clock = FakeClock()
    t0 = clock.t_ns
    mount = MountPose(x_m=0.1, z_m=0.5, pitch_deg=0)
    ranger = FixedRanger({10.0: (0.3, 0.2, 2.0), 30.0: (0.0, 0.0, 1.0)})
    p, link = make([dets([[10, 10, 20, 20], [30, 10, 40, 20]], [2, 2])], {"box": ranger}, clock, mount)
    p.run(threading.Event())
    res = p.last_result
    # Nearest first: the target at z = 1 m comes before the one at 2.03 m.
    assert [t.box_xyxy[0] for t in res.targets] == [30.0, 10.0]
    far = res.targets[1]
    # Camera (0.3 right, 0.2 down, 2.0 forward) on a level mount at (0.1, 0, 0.5):
    # robot x = 0.1 + 2.0, y = -0.3, z = 0.5 - 0.2.
    np.testing.assert_allclose(far.xyz_robot_m, (2.1, -0.3, 0.3), atol=1e-12)
    assert far.range_m == pytest.approx(np.sqrt(0.3**2 + 0.2**2 + 2.0**2))
    pkt = [q for q in link.decoded() if isinstance(q, TargetsPacket)][0]
    assert pkt.t_ms == (t0 + 33_000_000 - p._t0_ns) // 1_000_000
    assert (pkt.targets[1].x_mm, pkt.targets[1].y_mm, pkt.targets[1].z_mm) == (2100, -300, 300)
    assert pkt.targets[0].range_mm == 1000


def test_a_detector_exception_skips_the_frame_and_the_loop_goes_on():
    clock = FakeClock()
    per_frame = [dets([[10, 10, 20, 20]], [2]), RuntimeError("cuda?"), dets([[10, 10, 20, 20]], [2])]
    p, link = make(per_frame, {"box": FixedRanger({10.0: (0, 0, 2.0)})}, clock)
    assert p.run(threading.Event()) == 2
    assert p.stats.faults == {"detector_exception": 1}
    assert len([q for q in link.decoded() if isinstance(q, TargetsPacket)]) == 2


def test_a_ranger_exception_sends_that_target_as_unknown():
    clock = FakeClock()
    p, link = make([dets([[10, 10, 20, 20], [99, 10, 120, 20]], [2, 2])], {"box": FixedRanger({10.0: (0, 0, 2.0)})}, clock)
    p.run(threading.Event())
    t = p.last_result.targets
    assert t[0].range_m == pytest.approx(2.0) and t[1].range_m is None and t[1].status == "error"
    wire = [q for q in link.decoded() if isinstance(q, TargetsPacket)][0].targets
    assert wire[1].range_mm is None and (wire[1].x_mm, wire[1].y_mm, wire[1].z_mm) == (0, 0, 0)
    assert p.stats.faults == {"ranging_exception": 1}


def test_classes_without_ranging_are_sent_with_unknown_range():
    clock = FakeClock()
    p, link = make([dets([[10, 10, 20, 20]], [0])], {}, clock)
    p.run(threading.Event())
    (t,) = p.last_result.targets
    assert t.class_name == "tomato" and t.range_m is None and t.status == "no_ranging_configured"


def test_heartbeats_keep_flowing_without_frames_and_clear_the_camera_bit():
    clock = FakeClock()
    p, link = make([dets([[10, 10, 20, 20]], [2])], {"box": FixedRanger({10.0: (0, 0, 2.0)})}, clock)
    p.run(threading.Event(), max_frames=1)
    link.packets.clear()
    for _ in range(10):  # 10 x 500 ms with no frame at all
        clock.advance_ms(500)
        p.maybe_heartbeat()
    beats = [q for q in link.decoded() if isinstance(q, HeartbeatPacket)]
    assert len(beats) == 10
    assert beats[0].status & 0x1  # the frame was 500 ms ago: camera still ok
    assert not beats[-1].status & 0x1  # seconds without frames: camera bit cleared
    assert all(b.status & 0x4 for b in beats)


def test_a_heartbeat_after_a_stall_is_not_followed_by_another_at_once():
    # 2 Hz: after a frame that took 1.3 s the late heartbeat goes, and the next is 500 ms later,
    # not on the first call after it (the schedule's old phase lies in the past)
    clock = FakeClock()
    p, link = make([], {}, clock)
    steps = [(0, True), (1300, True), (19, False), (481, True),
             (520, True), (470, False), (15, True),  # late by 20 ms: the phase is kept
             (780, True), (20, False), (480, True)]  # late by 285 ms, over half a period: a period on
    for ms, sent in steps:
        clock.advance_ms(ms)
        assert p.maybe_heartbeat() is sent, (ms, sent)


class _Capturing:
    """A camera whose capture thread counts frames (``stats.captured``) that the loop has not read."""

    synchronous = False

    def __init__(self) -> None:
        self.captured = 0

    @property
    def stats(self):
        from drivers.source import SourceStats

        return SourceStats(captured=self.captured)


def test_the_camera_bit_holds_while_the_camera_delivers_and_the_loop_is_slow():
    clock = FakeClock()
    p, link = make([], {}, clock, heartbeat_hz=1.0)
    cam = _Capturing()
    p.source = cam
    p._last_frame_ns = clock()  # a frame processed now; the next takes 3 s to range
    for _ in range(3):
        clock.advance_ms(1000)
        cam.captured += 30  # 30 fps, all dropped as stale while the loop is busy
        assert p.maybe_heartbeat()
    clock.advance_ms(1000)  # the camera stops: no new capture
    assert p.maybe_heartbeat()
    clock.advance_ms(1000)
    assert p.maybe_heartbeat()
    beats = [q for q in link.decoded() if isinstance(q, HeartbeatPacket)]
    # beat 1: the frame processed 1 s ago; 2 and 3: the captures since the beat before; 4: the
    # last capture came 1-2 s ago, not within the second
    assert [bool(b.status & 0x1) for b in beats] == [True, True, True, False, False]
    cam.captured = 2  # reopened: its count starts again; no frame since is no frame yet
    clock.advance_ms(1000)
    assert p.maybe_heartbeat()
    assert not [q for q in link.decoded() if isinstance(q, HeartbeatPacket)][-1].status & 0x1


def test_fps_is_the_rate_of_the_last_seconds_frames():
    # 15 fps for 2 s: a 1 s window holds 16 frames, both ends included, and the rate is 15
    clock = FakeClock()
    p, _ = make([], {}, clock)
    for _ in range(30):
        clock.advance_ms(1000 / 15)
        p._recent.append((clock(), 5_000_000))
    assert p.fps(clock()) == pytest.approx(15.0)
    clock.advance_ms(990)
    assert p.fps(clock()) == 1.0  # one frame left in the window: no interval to tell by
    clock.advance_ms(20)
    assert p.fps(clock()) == 0.0


def test_sort_nearest_first_puts_unknown_last():
    mk = lambda r: Target("box", 2, 0.5, (0, 0, 1, 1), range_m=r)
    out = sort_nearest_first([mk(None), mk(3.0), mk(1.0), mk(None), mk(2.0)])
    assert [t.range_m for t in out] == [1.0, 2.0, 3.0, None, None]


class BatchRanger(FixedRanger):
    """Has estimate_many; counts calls; raises for the whole batch when asked to."""

    def __init__(self, xyz_by_x1, fail_batch=False):
        super().__init__(xyz_by_x1)
        self.batches = []
        self.fail_batch = fail_batch

    def estimate_many(self, boxes, frame):
        self.batches.append(len(boxes))
        if self.fail_batch:
            raise RuntimeError("batch boom")
        return [self.estimate(b, frame) for b in boxes]


def test_boxes_of_a_class_are_ranged_in_one_batch():
    clock = FakeClock()
    ranger = BatchRanger({10.0: (0, 0, 2.0), 30.0: (0, 0, 1.0), 50.0: (0, 0, 3.0)})
    p, _ = make([dets([[10, 10, 20, 20], [30, 10, 40, 20], [50, 10, 60, 20]], [2, 2, 2])], {"box": ranger}, clock)
    p.run(threading.Event())
    assert ranger.batches == [3]
    assert [t.range_m for t in p.last_result.targets] == pytest.approx([1.0, 2.0, 3.0])


def test_a_failing_batch_is_retried_box_by_box():
    clock = FakeClock()
    ranger = BatchRanger({10.0: (0, 0, 2.0)}, fail_batch=True)
    p, _ = make([dets([[10, 10, 20, 20], [99, 10, 120, 20]], [2, 2])], {"box": ranger}, clock)
    p.run(threading.Event())
    t = p.last_result.targets
    assert t[0].range_m == pytest.approx(2.0) and t[1].status == "error"


class SizeCheckingRangers:
    """rangers_for that, like RangerCache, refuses frame sizes the calibration cannot fit."""

    def __init__(self, ranger, ok_shape=(48, 64)):
        self.ranger, self.ok_shape = ranger, ok_shape

    def __call__(self, shape_hw):
        from edge.errors import CalibrationError

        if shape_hw != self.ok_shape:
            raise CalibrationError(f"calibration is for {self.ok_shape} but the frame is {shape_hw}")
        return {"box": self.ranger}


def test_a_frame_size_change_after_start_skips_those_frames():
    clock = FakeClock()
    shapes = [(48, 64), (36, 64), (48, 64)]
    frames = [frame(i, clock.t_ns + (i + 1) * 33_000_000, hw + (3,)) for i, hw in enumerate(shapes)]
    p = Pipeline(ListSource(frames, clock), ScriptedDetector([dets([[10, 10, 20, 20]], [2])] * 3),
                 SizeCheckingRangers(FixedRanger({10.0: (0, 0, 2.0)})), MountPose(z_m=1.0), BinaryEncoder(8),
                 RecordingLink(), heartbeat_hz=0, clock_ns=clock)
    assert p.run(threading.Event()) == 2
    assert p.stats.faults == {"frame_size": 1}


def test_a_first_frame_that_does_not_fit_the_calibration_is_a_setup_error():
    from edge.errors import CalibrationError

    clock = FakeClock()
    frames = [frame(0, clock.t_ns + 1, (36, 64, 3))]
    p = Pipeline(ListSource(frames, clock), ScriptedDetector([dets([[10, 10, 20, 20]], [2])]),
                 SizeCheckingRangers(FixedRanger({10.0: (0, 0, 2.0)})), MountPose(z_m=1.0), BinaryEncoder(8),
                 RecordingLink(), heartbeat_hz=0, clock_ns=clock)
    with pytest.raises(CalibrationError):
        p.run(threading.Event())


def test_a_frame_stamped_before_the_start_has_time_zero_not_a_wrapped_one():
    clock = FakeClock()
    early = frame(0, clock.t_ns - 5_000_000)  # grabbed 5 ms before the pipeline existed
    p = Pipeline(ListSource([early]), ScriptedDetector([Detections.empty(NAMES)]), lambda s: {}, MountPose(),
                 BinaryEncoder(8), RecordingLink(), heartbeat_hz=0, clock_ns=clock)
    p.run(threading.Event())
    assert p.last_result.t_ms == 0


def test_max_fps_paces_the_loop():
    import time

    class Instant:
        ended = False

        def __init__(self):
            self.n = 0

        def read(self, timeout_s):
            self.n += 1
            return frame(self.n, time.monotonic_ns())

    src = Instant()
    p = Pipeline(src, ScriptedDetector([Detections.empty(NAMES)] * 10), lambda s: {}, MountPose(), BinaryEncoder(8),
                 RecordingLink(), heartbeat_hz=0, max_fps=20.0)
    t0 = time.monotonic()
    assert p.run(threading.Event(), max_frames=5) == 5
    assert time.monotonic() - t0 >= 4 * 0.05 * 0.9  # four 50 ms rests between five frames
    assert src.n == 5  # it rested instead of reading and throwing frames away


def test_the_tracker_gives_a_moving_target_one_id_on_the_wire():
    from edge.tracking import Tracker

    clock = FakeClock()
    per_frame = [dets([[10 + k, 10, 20 + k, 20]], [2]) for k in range(4)]
    ranger = FixedRanger({10.0 + k: (0, 0, 2.0) for k in range(4)})
    frames = [frame(i, clock.t_ns + (i + 1) * 33_000_000) for i in range(4)]
    link = RecordingLink()
    p = Pipeline(ListSource(frames, clock), ScriptedDetector(per_frame), lambda s: {"box": ranger}, MountPose(z_m=1.0),
                 BinaryEncoder(8), link, heartbeat_hz=0, clock_ns=clock, tracker=Tracker())
    p.run(threading.Event())
    ids = [q.targets[0].track_id for q in link.decoded() if isinstance(q, TargetsPacket)]
    assert len(ids) == 4 and len(set(ids)) == 1 and ids[0] != 0


@pytest.mark.parametrize("overlap", [False, True])
def test_a_capture_driver_that_ends_ends_the_loop(overlap):
    from drivers.source import ThreadedSource

    class ThreeFrames(ThreadedSource):
        synchronous = True

        def _open_device(self):
            self.left = 3

        def _grab(self):
            self.left -= 1
            return (np.zeros((48, 64, 3), np.uint8), {}) if self.left >= 0 else None

        def _close_device(self):
            pass

    src = ThreeFrames("three://")
    p = Pipeline(src, ScriptedDetector([Detections.empty(NAMES)] * 3), lambda s: {}, MountPose(), BinaryEncoder(8),
                 RecordingLink(), heartbeat_hz=0, overlap=overlap)
    result = {}
    with src:
        t = threading.Thread(target=lambda: result.setdefault("n", p.run(threading.Event())), daemon=True)
        t.start()
        t.join(10.0)
        assert result.get("n") == 3 and src.ended  # run returned on its own once the stream ended


def test_fused_methods_that_disagree_send_a_flagged_range_and_are_counted():
    from edge.ranging import FusedRanger
    from edge.types import FLAG_METHODS_DISAGREE

    clock = FakeClock()
    # two members 2 m apart with 1 cm sigmas: far beyond their sigmas, the first (equal sigma) kept
    fused = FusedRanger([FixedRanger({10.0: (0.0, 0.0, 2.0)}), FixedRanger({10.0: (0.0, 0.0, 4.0)})])
    p, link = make([dets([[10, 10, 20, 20]], [2])] * 3, {"box": fused}, clock)
    p.run(threading.Event())
    t = p.last_result.targets[0]
    assert (t.status, t.range_m, t.flags) == ("ok", pytest.approx(2.0), FLAG_METHODS_DISAGREE)
    assert t.sigma_m == pytest.approx(np.hypot(0.01, 1.0))
    sent = [q for q in link.decoded() if isinstance(q, TargetsPacket)]
    assert [q.targets[0].flags for q in sent] == [FLAG_METHODS_DISAGREE] * 3
    assert p.stats.methods_disagree == 3
