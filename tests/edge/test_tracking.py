"""Tracker: ids from hand-built box sequences (truth is the object each box was drawn for) and the
per-track 3D filter on sequences of known truth."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest

from edge.app import build_tracker
from edge.camera_model import MountPose
from edge.config import parse_config
from edge.errors import ConfigError
from edge.filter3d import measurement_covariance
from edge.metrics import box_iou_xyxy, greedy_match
from edge.pipeline import Pipeline
from edge.tracking import Tracker
from edge.types import FLAG_CLAMPED, FLAG_PREDICTED, RangeResult, Target
from tests.fakes import dets as fake_dets
from tests.fakes import frame as fake_frame

FRAME_NS = 33_333_333


def tgt(x: float, y: float, *, w: float = 40.0, h: float = 40.0, class_id: int = 0, **kw) -> Target:
    """A target whose box has its top-left corner at (x, y)."""
    return Target(f"c{class_id}", class_id, kw.pop("confidence", 0.9), (x, y, x + w, y + h), **kw)


def run(tracker: Tracker, frames: list[list[Target]]) -> list[list[int]]:
    """Feed the frames at 30 fps; return the ids handed out per frame, in input order."""
    out = []
    for k, frame in enumerate(frames):
        res = tracker.update(frame, (k + 1) * FRAME_NS)
        assert len(res) == len(frame)
        out.append([t.track_id for t in res])
    return out


# ----- IoU and greedy matching, against hand-computed values -------------------------------------
@pytest.mark.parametrize(
    "a, b, expected",
    [
        ((0, 0, 10, 10), (0, 0, 10, 10), 1.0),
        ((0, 0, 10, 10), (5, 0, 15, 10), 50 / 150),
        ((0, 0, 10, 10), (5, 5, 15, 15), 25 / 175),
        ((0, 0, 10, 10), (10, 0, 20, 10), 0.0),  # touching edges
        ((0, 0, 10, 10), (2, 2, 4, 4), 4 / 100),  # contained
        ((0, 0, 0, 10), (0, 0, 0, 10), 0.0),  # zero area
    ],
)
def test_iou_hand_computed(a, b, expected):
    got = box_iou_xyxy([a], [b])
    assert got.shape == (1, 1)
    assert got[0, 0] == pytest.approx(expected)
    assert box_iou_xyxy([b], [a])[0, 0] == pytest.approx(expected)


def test_iou_shape_of_empty_inputs():
    assert box_iou_xyxy([[0, 0, 1, 1]], [[0, 0, 1, 1], [0, 0, 2, 2], [5, 5, 6, 6]]).shape == (1, 3)
    assert box_iou_xyxy([], [[0, 0, 1, 1]]).shape == (0, 1)


@pytest.mark.parametrize(
    "iou, iou_min, expected",
    [
        # Greedy takes 0.9 first, which leaves row 1 with col 1 only.
        ([[0.9, 0.8], [0.85, 0.1]], 0.3, {(0, 0)}),
        ([[0.9, 0.8], [0.85, 0.4]], 0.3, {(0, 0), (1, 1)}),
        ([[0.2, 0.0], [0.0, 0.3]], 0.3, {(1, 1)}),  # the threshold is inclusive
        ([[0.5], [0.6], [0.7]], 0.3, {(2, 0)}),  # one column, used once
        ([[0.0, 0.0]], 0.3, set()),
    ],
)
def test_greedy_match_table(iou, iou_min, expected):
    assert set(greedy_match(np.array(iou, dtype=float), iou_min)) == expected


# ----- stable ids ----------------------------------------------------------------------------------
@pytest.mark.parametrize("step_px", [0.0, 1.0, 3.0, 6.0])
def test_moving_object_keeps_its_id(step_px):
    frames = [[tgt(100 + k * step_px, 80 + k * step_px / 2)] for k in range(30)]
    ids = run(Tracker(), frames)
    assert len({f[0] for f in ids}) == 1
    assert ids[0][0] != 0


def test_jump_beyond_iou_min_is_a_new_object():
    # 40 px box moved 30 px: IoU = 10*40 / (2*1600 - 400) = 1/7 < 0.3.
    ids = run(Tracker(iou_min=0.3), [[tgt(100, 100)], [tgt(130, 100)]])
    assert ids[0][0] != ids[1][0]
    # The same jump with a looser threshold is the same object.
    ids = run(Tracker(iou_min=0.1), [[tgt(100, 100)], [tgt(130, 100)]])
    assert ids[0][0] == ids[1][0]


def test_crossing_objects_of_different_classes_never_swap():
    # Class 0 moves right, class 1 moves left along the same row; they overlap completely midway.
    n = 21
    frames = [[tgt(100 + 10 * k, 200, class_id=0), tgt(305 - 10 * k, 200, class_id=1)] for k in range(n)]
    ids = run(Tracker(iou_min=0.3), frames)
    cls0 = {f[0] for f in ids}
    cls1 = {f[1] for f in ids}
    assert len(cls0) == 1 and len(cls1) == 1 and cls0 != cls1
    # Input order flipped each frame: still by class, not by position in the list.
    flipped = [f[::-1] if k % 2 else f for k, f in enumerate(frames)]
    ids = run(Tracker(iou_min=0.3), flipped)
    by_class = {0: set(), 1: set()}
    for k, f in enumerate(flipped):
        for t, tid in zip(f, ids[k]):
            by_class[t.class_id].add(tid)
    assert all(len(v) == 1 for v in by_class.values())
    assert by_class[0] != by_class[1]


@pytest.mark.parametrize("gap_px", [0.0, 4.0, 20.0])
def test_same_class_side_by_side_keep_ids(gap_px):
    # Two 40 px boxes side by side, both jittering by up to 2 px, listed in a changing order.
    jitter = [0, 2, -1, 1, -2, 0, 1, -1]
    frames, truth = [], []
    for k, j in enumerate(jitter * 3):
        left = tgt(100 + j, 100 - j)
        right = tgt(140 + gap_px - j, 100 + j)
        frame, names = ([left, right], ["L", "R"]) if k % 3 else ([right, left], ["R", "L"])
        frames.append(frame)
        truth.append(names)
    ids = run(Tracker(), frames)
    seen = {"L": set(), "R": set()}
    for names, frame_ids in zip(truth, ids):
        for name, tid in zip(names, frame_ids):
            seen[name].add(tid)
    assert len(seen["L"]) == 1 and len(seen["R"]) == 1 and seen["L"] != seen["R"]


@pytest.mark.parametrize("max_missed", [0, 1, 3])
@pytest.mark.parametrize("gap_frames", [1, 2, 3, 4, 5])
def test_missed_frames_keep_id_up_to_max_missed(max_missed, gap_frames):
    frames = [[tgt(100, 100)]] + [[] for _ in range(gap_frames)] + [[tgt(102, 101)]]
    ids = run(Tracker(max_missed=max_missed), frames)
    assert ids[1:-1] == [[] for _ in range(gap_frames)]  # nothing is sent while missing
    same = ids[0][0] == ids[-1][0]
    assert same == (gap_frames <= max_missed)
    assert ids[-1][0] != 0


def test_missed_track_is_not_reported_and_other_tracks_continue():
    tr = Tracker(max_missed=2)
    a0, b0 = tr.update([tgt(10, 10), tgt(200, 10)], 1)
    (b1,) = tr.update([tgt(201, 10)], 2)  # A missed this frame: nothing predicted for it
    assert b1.track_id == b0.track_id and b1.flags == 0
    a2, b2 = tr.update([tgt(11, 10), tgt(202, 10)], 3)
    assert (a2.track_id, b2.track_id) == (a0.track_id, b0.track_id)


def test_track_is_matched_once_and_a_duplicate_gets_a_new_id():
    tr = Tracker()
    (a,) = tr.update([tgt(100, 100)], 1)
    b, c = tr.update([tgt(100, 100), tgt(101, 100)], 2)
    assert b.track_id == a.track_id  # the identical box wins (higher IoU)
    assert c.track_id not in (0, a.track_id)


# ----- camera shake and cut boxes --------------------------------------------------------------------
def test_a_lone_small_box_shaken_off_its_last_box_keeps_its_id():
    # One 10 x 5 px label, shaken 12 px up and down: no overlap from frame to frame, no other
    # track to measure the shake by; it is the only candidate near its track, so it continues it.
    frames = [[tgt(300, 200 + (12 if j % 2 else 0), w=10, h=5)] for j in range(10)]
    ids = run(Tracker(), frames)
    assert all(f == ids[0] for f in ids)


def test_two_tracks_near_one_detection_are_not_lone_pairs():
    # Two like labels 14 px apart; next frame one detection between them, overlapping neither:
    # ambiguous, so it starts a new track instead of taking either one's id.
    tr = Tracker()
    a, b = tr.update([tgt(300, 200, w=10, h=5), tgt(314, 200, w=10, h=5)], FRAME_NS)
    (c,) = tr.update([tgt(307, 210, w=10, h=5)], 2 * FRAME_NS)
    assert c.track_id not in (a.track_id, b.track_id)


def test_a_shaken_stack_of_like_boxes_keeps_its_ids():
    # A column of four 20 x 12 px boxes stacked without gaps; camera shake moves the whole image
    # by 10 px up and down between frames: by box overlap alone each box would be handed its
    # neighbour's track (IoU with the neighbour 10/14 above the own one's 2/22).
    stack = [(300, 100 + 12 * k) for k in range(4)]
    frames = [[tgt(x, y + (10 if j % 2 else 0), w=20, h=12) for x, y in stack] for j in range(12)]
    ids = run(Tracker(), frames)
    assert all(f == ids[0] for f in ids)
    assert len(set(ids[0])) == 4


def test_a_box_cut_back_by_an_occluder_continues_its_track_as_one_target():
    tr = Tracker()
    (a,) = tr.update([tgt(100, 100, w=40, h=40)], FRAME_NS)
    (b,) = tr.update([tgt(101, 100, w=40, h=40)], 2 * FRAME_NS)
    cut = tr.update([tgt(121, 100, w=20, h=40, confidence=0.4)], 3 * FRAME_NS)  # left half hidden: IoU 0.5 -> 0.49
    cut2 = tr.update([tgt(131, 101, w=10, h=40, confidence=0.4)], 4 * FRAME_NS)  # IoU 0.25, all inside
    assert [t.track_id for t in cut] == [a.track_id] and [t.track_id for t in cut2] == [a.track_id]
    (back,) = tr.update([tgt(102, 100, w=40, h=40)], 5 * FRAME_NS)
    assert back.track_id == a.track_id == b.track_id


# ----- ids: never 0, wrapping, never a live one ----------------------------------------------------
def test_ids_count_up_from_one():
    ids = run(Tracker(), [[tgt(0, 0), tgt(100, 0), tgt(200, 0)]])
    assert ids == [[1, 2, 3]]


def test_ids_wrap_past_65535_to_1_never_0():
    tr = Tracker(max_missed=0, first_track_id=65534)
    ids = run(tr, [[tgt(0, 0), tgt(100, 0), tgt(200, 0), tgt(300, 0)]])
    assert ids == [[65534, 65535, 1, 2]]


def test_wrap_skips_ids_still_alive():
    # Keepers take ids 1, 2 and 5 and stay in view; ids 3 and 4 die. Fillers (each its own class,
    # never seen again) use up 6..65535; after the wrap the next new ids must be 3, 4, 6.
    tr = Tracker(max_missed=0)
    keepers = [tgt(0, 0), tgt(100, 0), tgt(200, 0)]
    first = tr.update([keepers[0], keepers[1], tgt(300, 0), tgt(400, 0), keepers[2]], 1)
    assert [t.track_id for t in first] == [1, 2, 3, 4, 5]
    t_ns, next_class, remaining = 1, 1000, 65535 - 5
    while remaining:
        batch = min(remaining, 16384)
        fillers = [tgt(500, 0, class_id=next_class + j) for j in range(batch)]
        next_class += batch
        t_ns += 1
        out = tr.update(keepers + fillers, t_ns)
        assert [t.track_id for t in out[:3]] == [1, 2, 5]
        assert 0 not in (t.track_id for t in out)
        remaining -= batch
    assert max(t.track_id for t in out) == 65535
    out = tr.update(keepers + [tgt(600, 0), tgt(700, 0), tgt(800, 0)], t_ns + 1)
    assert [t.track_id for t in out] == [1, 2, 5, 3, 4, 6]


def test_ids_of_live_tracks_are_unique():
    tr = Tracker(max_missed=5)
    for k in range(40):
        # Objects appear and vanish on a pattern; at most a few alive at a time.
        frame = [tgt(60 * j, 0) for j in range(8) if (k + j) % 3]
        out = tr.update(frame, k + 1)
        got = [t.track_id for t in out]
        assert len(set(got)) == len(got)
        assert set(got) <= tr.live_track_ids


# ----- inputs, order, empty frames, reset ----------------------------------------------------------
@pytest.mark.parametrize("filter_on", [True, False])
def test_inputs_not_mutated_and_other_fields_untouched(filter_on):
    # The camera at the robot's origin, level: robot (3, -0.1, 0.2) is camera (0.1, -0.2, 3). A new
    # track's filter starts at its first measurement, so the filtered values are the measured ones.
    frame = [
        tgt(10, 10, class_id=2, confidence=0.7, xyz_cam_m=(0.1, -0.2, 3.0), xyz_robot_m=(3.0, -0.1, 0.2),
            range_m=math.sqrt(0.01 + 0.04 + 9.0), sigma_m=0.05, method="known_size", flags=FLAG_CLAMPED),
        tgt(300, 10, class_id=0, status="no_ranging_configured", track_id=77),
    ]
    before = copy.deepcopy(frame)
    out = Tracker(filter=filter_on).update(frame, 5)
    assert frame == before
    assert all(o is not f for o, f in zip(out, frame))
    for o, f in zip(out, frame):
        assert o.track_id not in (0, f.track_id)
        for field in ("class_name", "class_id", "confidence", "box_xyxy", "xyz_cam_m", "xyz_robot_m",
                      "range_m", "sigma_m", "method", "status", "flags"):
            want = getattr(f, field)
            if field in ("xyz_cam_m", "xyz_robot_m", "range_m", "sigma_m") and want is not None:
                want = pytest.approx(want, abs=1e-9)
            assert getattr(o, field) == want, field


def test_order_kept_as_given():
    # The caller's order is nearest first; the tracker keeps it whatever the ids are.
    tr = Tracker()
    a, b, c = tgt(0, 0, range_m=5.0), tgt(100, 0, range_m=1.0), tgt(200, 0, range_m=3.0)
    tr.update([a, b, c], 1)
    frame = [b, c, a]
    out = tr.update(frame, 2)
    assert [t.range_m for t in out] == [1.0, 3.0, 5.0]
    assert [t.box_xyxy for t in out] == [t.box_xyxy for t in frame]
    assert [t.track_id for t in out] == [2, 3, 1]


def test_empty_frames():
    tr = Tracker(max_missed=1)
    assert tr.update([], 1) == []
    (a,) = tr.update([tgt(50, 50)], 2)
    assert tr.update([], 3) == []
    assert tr.live_track_ids == {a.track_id}
    assert tr.update([], 4) == []
    assert tr.live_track_ids == frozenset()


def test_reset_forgets_tracks_but_not_the_counter():
    tr = Tracker()
    (a,) = tr.update([tgt(50, 50)], 1)
    tr.reset()
    assert tr.live_track_ids == frozenset()
    (b,) = tr.update([tgt(50, 50)], 2)
    assert b.track_id not in (0, a.track_id)


def test_time_going_back_starts_a_new_timeline():
    tr = Tracker()
    (a,) = tr.update([tgt(50, 50)], 10 * FRAME_NS)
    (b,) = tr.update([tgt(50, 50)], 11 * FRAME_NS)
    assert b.track_id == a.track_id
    (c,) = tr.update([tgt(50, 50)], 2 * FRAME_NS)  # e.g. a file source started over
    assert c.track_id != a.track_id


def test_all_ids_alive_is_an_error():
    tr = Tracker()
    with pytest.raises(OverflowError, match="65535"):
        tr.update([tgt(0, 0, class_id=j) for j in range(65536)], 1)


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"iou_min": 0.0}, "iou_min"),
        ({"iou_min": 1.5}, "iou_min"),
        ({"iou_min": float("nan")}, "iou_min"),
        ({"iou_min": "0.3"}, "iou_min"),
        ({"max_missed": -1}, "max_missed"),
        ({"max_missed": 1.5}, "max_missed"),
        ({"max_missed": True}, "max_missed"),
        ({"first_track_id": 0}, "first_track_id"),
        ({"first_track_id": 65536}, "first_track_id"),
        ({"velocity_prior": "odometry"}, "velocity_prior"),
    ],
)
def test_bad_arguments_name_the_key(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        Tracker(**kwargs)


# ----- the 3D filter in the tracker: sequences with known truth --------------------------------------
# The camera at the robot's origin, level (the default mount): robot (x, y, z) is camera (-y, -z, x).
# Boxes are the projections of a 0.5 m object through a 600 px pinhole centred at (320, 240).
F_PX, CX, CY, SIZE_M = 600.0, 320.0, 240.0, 0.5


def at(p_robot, *, sigma_m: float = 0.1, class_id: int = 0, confidence: float = 0.9, box=None,
       xyz_robot=None) -> Target:
    """The target of an object at ``p_robot`` (its box from there) measured at ``xyz_robot``
    (default: where it is) with range sigma ``sigma_m``."""
    x, y, z = p_robot
    u, v, half = CX + F_PX * -y / x, CY + F_PX * -z / x, F_PX * SIZE_M / x / 2
    box = box if box is not None else (u - half, v - half, u + half, v + half)
    m = np.asarray(p_robot if xyz_robot is None else xyz_robot, dtype=float)
    cam = (-m[1], -m[2], m[0])
    return Target(f"c{class_id}", class_id, confidence, box, xyz_cam_m=cam, xyz_robot_m=tuple(m),
                  range_m=float(np.linalg.norm(m)), sigma_m=sigma_m, method="known_size")


def noisy(rng, p_robot, sigma_m: float, bearing_rad: float, **kw) -> Target:
    """A measurement of ``p_robot`` with the noise the tracker assumes: sigma_m along the line of
    sight, range * tan(bearing) across it."""
    R = measurement_covariance(p_robot, np.zeros(3), sigma_m, bearing_rad)
    return at(p_robot, sigma_m=sigma_m, xyz_robot=rng.multivariate_normal(p_robot, R), **kw)


def test_filtered_ranges_beat_raw_ones_on_a_constant_velocity_target():
    # An object approaching at 1 m/s from 8 m, 60 frames at 30 fps, range sigma 0.15 m.
    raw, filt, covered = [], [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        tr = Tracker(accel_sigma_mps2=0.5)
        ids = set()
        for k in range(60):
            truth = np.array([8.0 - k / 30, 0.5, 0.2])
            measured = noisy(rng, truth, 0.15, math.radians(0.3))
            (out,) = tr.update([measured], (k + 1) * FRAME_NS)
            ids.add(out.track_id)
            r_true = float(np.linalg.norm(truth))
            raw.append(measured.range_m - r_true)
            filt.append(out.range_m - r_true)
            covered.append(abs(out.range_m - r_true) <= out.sigma_m)
        assert len(ids) == 1
    raw_rms, filt_rms = math.sqrt(np.mean(np.square(raw))), math.sqrt(np.mean(np.square(filt)))
    assert raw_rms == pytest.approx(0.15, rel=0.1)
    assert filt_rms < 0.5 * raw_rms
    assert 0.60 <= np.mean(covered) <= 0.76


def test_send_raw_sends_what_was_measured():
    rng = np.random.default_rng(1)
    tr = Tracker(send="raw")
    for k in range(10):
        t = noisy(rng, np.array([5.0, 0.0, 0.0]), 0.2, math.radians(0.3))
        (out,) = tr.update([t], (k + 1) * FRAME_NS)
        assert (out.xyz_robot_m, out.range_m, out.sigma_m) == (t.xyz_robot_m, t.range_m, t.sigma_m)
        assert out.track_id == 1


def test_half_occluded_box_keeps_the_track_and_does_not_move_it():
    # A still object at 6 m; on frame 20 an occluder cuts its box in half, so known_size ranges
    # it at 12 m. Same track, sent range still about 6 m, not pulled towards 12.
    rng = np.random.default_rng(5)
    truth = np.array([6.0, 0.3, 0.0])
    tr = Tracker(accel_sigma_mps2=0.5)
    for k in range(20):
        (out,) = tr.update([noisy(rng, truth, 0.1, math.radians(0.3))], (k + 1) * FRAME_NS)
    before = out
    x1, y1, x2, y2 = at(truth).box_xyxy
    cut = at(truth, box=(x1, y1, (x1 + x2) / 2, y2), xyz_robot=truth * 2.0, sigma_m=0.2)
    (got,) = tr.update([cut], 21 * FRAME_NS)
    assert got.track_id == before.track_id
    assert tr.gated_total == 1
    assert abs(got.range_m - before.range_m) < 0.02
    assert abs(got.range_m - float(np.linalg.norm(truth))) < 0.1
    assert got.flags == 0 and got.status == "ok"
    # The next good frame is fused again.
    (nxt,) = tr.update([noisy(rng, truth, 0.1, math.radians(0.3))], 22 * FRAME_NS)
    assert nxt.track_id == before.track_id and tr.gated_total == 1


def test_repeatedly_gated_track_restarts_its_filter():
    # The object really jumped (a mismatch the filter cannot explain): after more than max_missed
    # gated frames the filter starts again from the measurement.
    tr = Tracker(max_missed=2)
    truth = np.array([6.0, 0.0, 0.0])
    for k in range(10):
        tr.update([at(truth)], (k + 1) * FRAME_NS)
    far = truth * 1.5
    outs = [tr.update([at(truth, xyz_robot=far)], (11 + j) * FRAME_NS)[0] for j in range(3)]
    assert [o.track_id for o in outs] == [1, 1, 1]
    assert outs[0].range_m == pytest.approx(6.0, abs=0.01) and outs[1].range_m == pytest.approx(6.0, abs=0.01)
    assert outs[2].range_m == pytest.approx(9.0, abs=1e-6)


def test_a_half_hidden_box_does_not_restart_the_filter_until_three_times_max_missed():
    # A converged track at 6 m; an occluder then cuts its box for a while: the ranger gives far
    # too long ranges with a sigma to match (20 m) and the cut moves the box centre aside,
    # outside the gate. Such measurements are far less sure than the track's (0.1 m): the filter
    # keeps predicting the object where it is, for up to 3 x max_missed gated frames; then, the
    # object still not back, it starts over from the measurement.
    tr = Tracker(max_missed=2)
    truth = np.array([6.0, 0.0, 0.0])
    for k in range(10):
        tr.update([at(truth)], (k + 1) * FRAME_NS)
    cut = np.array([10.0, 3.0, 0.0])
    outs = [tr.update([at(truth, xyz_robot=cut, sigma_m=20.0)], (11 + j) * FRAME_NS)[0] for j in range(7)]
    assert [o.track_id for o in outs] == [1] * 7
    assert tr.gated_total == 7
    for o in outs[:6]:
        assert o.range_m == pytest.approx(6.0, abs=0.05) and o.sigma_m < 0.2
    assert outs[6].range_m == pytest.approx(float(np.linalg.norm(cut)), abs=1e-6)
    # Back in full view before that, the object is fused again by the same filter.
    tr = Tracker(max_missed=2)
    for k in range(10):
        tr.update([at(truth)], (k + 1) * FRAME_NS)
    for j in range(5):
        tr.update([at(truth, xyz_robot=cut, sigma_m=20.0)], (11 + j) * FRAME_NS)
    (back,) = tr.update([at(truth)], 16 * FRAME_NS)
    assert tr.gated_total == 5 and back.track_id == 1
    assert back.range_m == pytest.approx(6.0, abs=0.02) and back.sigma_m < 0.1


def test_coasting_sends_predictions_flagged_then_the_track_dies():
    # An object at 1 m/s along x is seen for 30 frames, then missed: it is sent predicted for
    # max_missed frames (moving on at its velocity), then the track ends (keep_lost_frames is max_missed).
    tr = Tracker(max_missed=3, keep_lost_frames=3, accel_sigma_mps2=0.2)
    v = np.array([-1.0, 0.0, 0.0])
    p = lambda k: np.array([6.0, 0.2, 0.1]) + v * k / 30  # noqa: E731
    for k in range(30):
        (last,) = tr.update([at(p(k), sigma_m=0.05)], (k + 1) * FRAME_NS)
    for j in range(1, 4):
        (c,) = tr.update([], (30 + j) * FRAME_NS)
        assert c.track_id == last.track_id
        assert c.flags & FLAG_PREDICTED and c.status == "predicted"
        assert c.xyz_robot_m == pytest.approx(tuple(p(29 + j)), abs=0.01)
        assert c.range_m == pytest.approx(float(np.linalg.norm(p(29 + j))), abs=0.01)
        assert c.sigma_m > 0
    assert tr.update([], 34 * FRAME_NS) == []
    assert tr.live_track_ids == frozenset()
    (new,) = tr.update([at(p(34), sigma_m=0.05)], 35 * FRAME_NS)
    assert new.track_id != last.track_id and not new.flags & FLAG_PREDICTED


@pytest.mark.parametrize("gap, keep, same_id", [(15, 30, True), (29, 30, True), (15, 10, False), (31, 30, False)])
def test_a_lost_track_takes_its_id_back_where_its_prediction_finds_it(gap, keep, same_id):
    # An object at 1 m/s along x (the robot driving at it) is seen for 30 frames, hidden for
    # ``gap`` frames, then seen again where it has moved meanwhile. After max_missed coasted
    # frames nothing is sent for it; within keep_lost_frames it gets its id back.
    tr = Tracker(max_missed=3, keep_lost_frames=keep, accel_sigma_mps2=0.2)
    v = np.array([-1.0, 0.0, 0.0])
    p = lambda k: np.array([6.0, 0.2, 0.1]) + v * k / 30  # noqa: E731
    for k in range(30):
        (first,) = tr.update([at(p(k), sigma_m=0.05)], (k + 1) * FRAME_NS)
    sent = [tr.update([], (k + 1) * FRAME_NS) for k in range(30, 30 + gap)]
    assert [len(s) for s in sent] == [1, 1, 1] + [0] * (gap - 3)
    (back,) = tr.update([at(p(30 + gap), sigma_m=0.05)], (31 + gap) * FRAME_NS)
    assert (back.track_id == first.track_id) == same_id
    assert not back.flags & FLAG_PREDICTED
    if same_id:  # the filter carried the object's motion over the gap
        assert back.range_m == pytest.approx(float(np.linalg.norm(p(30 + gap))), abs=0.06)


def test_a_lost_track_is_not_given_a_new_object_elsewhere_nor_one_an_active_track_takes():
    # A (lost) and B (seen throughout, 1.5 m beside it) at rest; a new object C appears 2 m
    # beyond A's place: A's prediction does not gate it, so C gets a new id; B keeps its own.
    tr = Tracker(max_missed=2, keep_lost_frames=30, accel_sigma_mps2=0.2)
    pa, pb, pc = np.array([5.0, 0.0, 0.0]), np.array([5.0, 1.5, 0.0]), np.array([7.0, 0.0, 0.0])
    for k in range(20):
        a, b = tr.update([at(pa, sigma_m=0.05), at(pb, sigma_m=0.05)], (k + 1) * FRAME_NS)
    for k in range(20, 30):
        (b2,) = [t for t in tr.update([at(pb, sigma_m=0.05)], (k + 1) * FRAME_NS) if not t.flags & FLAG_PREDICTED]
        assert b2.track_id == b.track_id
    assert a.track_id in tr.live_track_ids  # lost, kept
    out = tr.update([at(pb, sigma_m=0.05), at(pc, sigma_m=0.05)], 31 * FRAME_NS)
    ids = {round(t.xyz_robot_m[0]): t.track_id for t in out if t.xyz_robot_m[1] < 1.0}
    assert ids[7] not in (a.track_id, b.track_id)
    assert [t.track_id for t in out if t.xyz_robot_m[1] > 1.0] == [b.track_id]
    (a_back, _b, _c) = sorted(tr.update([at(pa, sigma_m=0.05), at(pb, sigma_m=0.05), at(pc, sigma_m=0.05)],
                                        32 * FRAME_NS), key=lambda t: (t.xyz_robot_m[0], t.xyz_robot_m[1]))
    assert a_back.track_id == a.track_id


def test_a_track_seen_on_too_few_frames_to_know_its_velocity_is_not_coasted():
    # Seen on five frames, the filter's velocity rests on a few noisy differences: a miss sends
    # nothing, but the track lives on and continues with its id. Seen on six, it is coasted.
    tr = Tracker(max_missed=3)
    truth = np.array([5.0, 0.0, 0.0])
    for k in range(5):
        (a,) = tr.update([at(truth)], (k + 1) * FRAME_NS)
    assert tr.update([], 6 * FRAME_NS) == []
    assert tr.live_track_ids == {a.track_id}
    (b,) = tr.update([at(truth)], 7 * FRAME_NS)
    assert b.track_id == a.track_id and not b.flags & FLAG_PREDICTED
    (c,) = tr.update([], 8 * FRAME_NS)
    assert c.track_id == a.track_id and c.flags & FLAG_PREDICTED


def test_track_without_position_is_not_coasted_and_stays_unknown():
    tr = Tracker(max_missed=2)
    (a,) = tr.update([tgt(100, 100, status="above_horizon")], FRAME_NS)
    assert tr.update([], 2 * FRAME_NS) == []
    (b,) = tr.update([tgt(101, 100, status="above_horizon")], 3 * FRAME_NS)
    assert b.track_id == a.track_id and b.range_m is None and b.xyz_robot_m is None and b.status == "above_horizon"


def test_two_crossing_objects_keep_their_ids():
    # Two objects of one class 6 m ahead cross each other laterally at 1.5 m/s each; their
    # boxes coincide midway. The predicted 3D positions keep them apart.
    rng = np.random.default_rng(2)
    tr = Tracker(accel_sigma_mps2=0.5)
    seen = {"L": set(), "R": set()}
    for k in range(60):
        y = 1.5 - 1.5 * k / 30  # from 1.5 m left to 1.5 m right
        objs = {"L": np.array([6.0, y, 0.0]), "R": np.array([6.0, -y, 0.0])}
        names = ["L", "R"] if k % 2 else ["R", "L"]
        out = tr.update([noisy(rng, objs[n], 0.1, math.radians(0.3)) for n in names], (k + 1) * FRAME_NS)
        assert len(out) == 2
        for o in out:  # match the outputs back to the truth by their lateral position
            name = min(objs, key=lambda n: abs(objs[n][1] - o.xyz_robot_m[1]))
            if abs(objs["L"][1] - objs["R"][1]) > 0.3:
                seen[name].add(o.track_id)
    assert len(seen["L"]) == 1 and len(seen["R"]) == 1 and seen["L"] != seen["R"]


def test_crossing_by_box_only_would_swap_so_the_3d_position_decides():
    # The same crossing without the filter (ids by IoU of the last box): the ids swap, which is
    # what the 3D association above prevents.
    tr = Tracker(filter=False)
    first = {}
    swapped = False
    for k in range(60):
        y = 1.5 - 1.5 * k / 30
        objs = {"L": np.array([6.0, y, 0.0]), "R": np.array([6.0, -y, 0.0])}
        out = tr.update([at(objs["L"]), at(objs["R"])], (k + 1) * FRAME_NS)
        for name, o in zip(("L", "R"), sorted(out, key=lambda t: -t.box_xyxy[0])):
            first.setdefault(name, o.track_id)
            swapped |= o.track_id != first[name]
    assert swapped


def test_small_box_shaken_off_its_last_box_keeps_its_id_by_3d_position():
    # A label 4 m ahead, 8 px wide: camera shake moves its box by 10 px (more than its size) from
    # frame to frame, so consecutive boxes do not overlap at all; its 3D position, measured with
    # the noise the tracker assumes, stays put. By box alone every frame would be a new object.
    rng = np.random.default_rng(7)
    truth = np.array([4.0, 0.5, 0.2])
    cx, cy = at(truth).box_xyxy[0] + at(truth).box_xyxy[2], at(truth).box_xyxy[1] + at(truth).box_xyxy[3]
    cx, cy = cx / 2, cy / 2
    tr = Tracker()
    ids, boxes = [], []
    for k in range(40):
        shake = 10.0 if k % 2 else -10.0
        box = (cx - 4, cy - 3 + shake, cx + 4, cy + 3 + shake)
        boxes.append(box)
        (out,) = tr.update([noisy(rng, truth, 0.1, math.radians(0.3), box=box)], (k + 1) * FRAME_NS)
        ids.append(out.track_id)
    assert box_iou_xyxy(np.array([boxes[0]]), np.array([boxes[1]]))[0, 0] == 0.0  # no overlap left
    assert len(set(ids)) == 1
    # Without a 3D position only the box is left: alone in view, it is its track's only candidate
    # within the shake radius and keeps the id; with a second label shaken alike, the shake is
    # measured from the two and both keep theirs.
    tr = Tracker(filter=False)
    ids = [tr.update([tgt(b[0], b[1], w=8, h=6)], (k + 1) * FRAME_NS)[0].track_id for k, b in enumerate(boxes)]
    assert len(set(ids)) == 1
    tr = Tracker(filter=False)
    outs = [tr.update([tgt(b[0], b[1], w=8, h=6), tgt(b[0] + 12, b[1] + 20, w=8, h=6)], (k + 1) * FRAME_NS)
            for k, b in enumerate(boxes)]
    assert {tuple(sorted(t.track_id for t in out)) for out in outs} == {(1, 2)}


def test_a_duplicate_track_is_not_coasted_beside_the_track_that_continues_its_object():
    # A detector sends one object twice on the first frame (two tracks), then once per frame,
    # missing it on frame 10. The second track's object is the first one's: it ends at once
    # instead of being sent as a predicted second target, which would also hand the object back
    # and forth between the two ids whenever the other one misses a frame.
    rng = np.random.default_rng(3)
    truth = np.array([5.0, -0.4, 0.1])
    tr = Tracker(max_missed=3)
    first = tr.update([noisy(rng, truth, 0.1, math.radians(0.3)), noisy(rng, truth, 0.1, math.radians(0.3))],
                      FRAME_NS)
    assert len({o.track_id for o in first}) == 2
    sent = []
    for k in range(2, 15):
        dets = [] if k == 10 else [noisy(rng, truth, 0.1, math.radians(0.3))]
        sent.append(tr.update(dets, k * FRAME_NS))
    assert all(len(out) == 1 for out in sent)  # one object, one target (coasted on frame 10)
    assert len({out[0].track_id for out in sent}) == 1
    assert sent[8][0].flags & FLAG_PREDICTED
    assert len(tr.live_track_ids) == 1


@pytest.mark.parametrize("double_frames", [1, 3, 5])
def test_a_double_box_lasting_several_frames_leaves_one_track(double_frames):
    # The detector boxes one object twice for the first frames (two tracks, seen side by side),
    # then once per frame, missing it on frame 10. The two tracks' filters fuse the same object
    # and agree, so they were never seen apart: the one left without a detection is the other's
    # duplicate and ends; one target per frame under one id from the first single frame on.
    rng = np.random.default_rng(3)
    truth = np.array([5.0, -0.4, 0.1])
    tr = Tracker(max_missed=3)
    sent = []
    for k in range(1, 21):
        n = 2 if k <= double_frames else (0 if k == 10 else 1)
        sent.append(tr.update([noisy(rng, truth, 0.1, math.radians(0.3)) for _ in range(n)], k * FRAME_NS))
    single = sent[double_frames:]
    assert all(len(out) == 1 for out in single)
    assert len({out[0].track_id for out in single}) == 1
    assert single[9 - double_frames][0].flags & FLAG_PREDICTED  # frame 10, coasted
    assert len(tr.live_track_ids) == 1


def test_an_object_hidden_behind_a_tracked_neighbour_keeps_its_track():
    # Two tomatoes on nearly one line of sight, 0.1 m apart in depth: the far one's box half
    # behind the near one's. Both are tracked for 12 frames; then the far one is hidden for two
    # frames while the near one is seen. The near one's detection lies within the far track's
    # gate along the line of sight (its range sigma is 0.1 m), but the two tracks were seen side
    # by side, so the near one is no duplicate of the far one: the far track coasts and gets its
    # object back with its own id.
    rng = np.random.default_rng(5)
    near, far = np.array([1.5, 0.0, 0.0]), np.array([1.6, -0.03, 0.0])
    tr = Tracker(max_missed=3)
    ids = {"near": [], "far": []}
    for k in range(18):
        dets = [noisy(rng, near, 0.1, math.radians(0.3))]
        if not 12 <= k < 14:
            dets.append(noisy(rng, far, 0.1, math.radians(0.3)))
        out = tr.update(dets, (k + 1) * FRAME_NS)
        for o in out:
            key = "near" if abs(o.box_xyxy[0] - dets[0].box_xyxy[0]) < 1e-6 else "far"
            ids[key].append(o.track_id)
        if 12 <= k < 14:
            assert len(out) == 2 and sum(bool(o.flags & FLAG_PREDICTED) for o in out) == 1
    assert len(set(ids["near"])) == 1 and len(set(ids["far"])) == 1
    assert set(ids["near"]) != set(ids["far"])


def test_low_confidence_continues_a_track_but_never_starts_one():
    tr = Tracker(high_confidence=0.5, low_confidence=0.1)
    assert tr.update([tgt(100, 100, confidence=0.3)], FRAME_NS) == []  # weak: no new track, dropped
    (a,) = tr.update([tgt(100, 100, confidence=0.8)], 2 * FRAME_NS)
    (b,) = tr.update([tgt(102, 100, confidence=0.3)], 3 * FRAME_NS)  # weak, continues it
    assert b.track_id == a.track_id and b.confidence == pytest.approx(0.3)
    # A weak box elsewhere continues nothing and is dropped; below low_confidence nothing is used.
    out = tr.update([tgt(103, 100, confidence=0.05), tgt(400, 300, confidence=0.3)], 4 * FRAME_NS)
    assert out == []
    assert tr.live_track_ids == {a.track_id}


def test_strong_detections_are_associated_before_weak_ones():
    # A weak box overlaps the track more than the strong one does; the strong one still wins it
    # (first stage), and the weak one, with no track left, is dropped.
    tr = Tracker(high_confidence=0.5, low_confidence=0.1, iou_min=0.3)
    (a,) = tr.update([tgt(100, 100, confidence=0.9)], FRAME_NS)
    out = tr.update([tgt(100, 100, confidence=0.3), tgt(108, 100, confidence=0.9)], 2 * FRAME_NS)
    assert len(out) == 1 and out[0].track_id == a.track_id and out[0].confidence == pytest.approx(0.9)


def test_predict_to_send_predicts_to_the_tracker_clock():
    now = {"ns": 0}
    tr = Tracker(predict_to_send=True, accel_sigma_mps2=0.1, clock_ns=lambda: now["ns"])
    v = np.array([-2.0, 0.0, 0.0])
    for k in range(60):
        t_ns = (k + 1) * FRAME_NS
        now["ns"] = t_ns + 100_000_000  # sent 100 ms after capture
        (out,) = tr.update([at(np.array([8.0, 0.0, 0.0]) + v * t_ns / 1e9, sigma_m=0.02)], t_ns)
    assert out.xyz_robot_m[0] == pytest.approx(8.0 - 2.0 * now["ns"] / 1e9, abs=0.01)


def test_tracker_output_is_nearest_first():
    tr = Tracker()
    out = tr.update([at(np.array([9.0, 0.0, 0.0])), tgt(400, 400), at(np.array([3.0, 1.0, 0.0]))], FRAME_NS)
    assert [o.range_m for o in out][:2] == pytest.approx([math.sqrt(10.0), 9.0]) and out[2].range_m is None


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("low_confidence", 0.6, "low_confidence"),
        ("send", "smooth", "send"),
        ("accel_sigma_mps2", 0.0, "accel_sigma_mps2"),
        ("gate_chi2", -1.0, "gate_chi2"),
        ("bearing_sigma_deg", 50.0, "bearing_sigma_deg"),
        ("predict_to_send", "yes", "predict_to_send"),
        ("high_confidence", 1.5, "high_confidence"),
        ("keep_lost_frames", -1, "keep_lost_frames"),
        ("keep_lost_frames", 2, "keep_lost_frames"),  # below max_missed (3)
        ("keep_lost_frames", 1.5, "keep_lost_frames"),
    ],
)
def test_bad_tracking_config_names_the_key(tmp_path, key, value, match):
    with pytest.raises(ConfigError, match=match):
        parse_config({"pipeline": {"tracking": {key: value}}}, base_dir=tmp_path, check_files=False)


def test_build_tracker_takes_the_config_and_the_mount(tmp_path):
    cfg = parse_config({"camera": {"mount": {"x_m": 0.3, "z_m": 1.2}},
                        "pipeline": {"tracking": {"send": "raw", "gate_chi2": 7.8, "high_confidence": 0.4}}},
                       base_dir=tmp_path, check_files=False)
    tr = build_tracker(cfg)
    assert (tr.send, tr.gate_chi2, tr.high_confidence) == ("raw", 7.8, 0.4)
    assert tr.mount.t_robot_m == pytest.approx([0.3, 0.0, 1.2])
    off = parse_config({"pipeline": {"tracking": {"enabled": False}}}, base_dir=tmp_path, check_files=False)
    assert build_tracker(off) is None


@pytest.mark.parametrize("split", [True, False])
def test_persistent_error_is_not_averaged_away(split):
    # Each object's range is off by its own constant (its size against the class's: N(0, 0.2^2)
    # per object) plus per-frame noise N(0, 0.05^2); sigma_m = sqrt(0.2^2 + 0.05^2). With the
    # split given (sigma_frame_m = 0.05) the sent sigma keeps the 0.2 and covers 60-76 % of the
    # errors; without it the filter averages as if all were new each frame, and is overconfident.
    sigma_p, sigma_f = 0.2, 0.05
    covered = []
    for seed in range(300):
        rng = np.random.default_rng(seed)
        bias = rng.normal(0.0, sigma_p)
        tr = Tracker(accel_sigma_mps2=0.3)
        truth = np.array([5.0, 0.5, 0.0])
        u = truth / np.linalg.norm(truth)
        for k in range(30):
            m = truth + u * (bias + rng.normal(0.0, sigma_f))
            t = dataclasses.replace(at(truth, xyz_robot=m, sigma_m=math.hypot(sigma_p, sigma_f)),
                                    sigma_frame_m=sigma_f if split else None)
            (out,) = tr.update([t], (k + 1) * FRAME_NS)
        covered.append(abs(out.range_m - float(np.linalg.norm(truth))) <= out.sigma_m)
    if split:
        assert 0.60 <= np.mean(covered) <= 0.76
    else:
        assert np.mean(covered) < 0.45


class _SplitRanger:
    """A ranger whose sigma is split into a per-frame and a persistent part."""

    method = "known_size"
    estimate_many = None

    def __init__(self, sigma_frame_m):
        self.sigma_frame_m = sigma_frame_m

    def estimate(self, box, frame):
        return RangeResult("known_size", "ok", (0.0, 0.0, 2.0), 0.1, sigma_frame_m=self.sigma_frame_m)


@pytest.mark.parametrize("given, sent", [(0.04, 0.04), (0.5, 0.1), (None, None), (float("nan"), None)])
def test_the_pipeline_passes_the_per_frame_sigma_to_the_tracker(given, sent):
    # At most the whole sigma; unknown (None) where not finite.
    p = Pipeline(None, None, lambda shape: {"box": _SplitRanger(given)}, MountPose(), None, None)
    (t,) = p.range_detections(fake_dets([[10, 10, 20, 20]], [2]), fake_frame(0, 1))
    assert t.sigma_m == pytest.approx(0.1)
    assert t.sigma_frame_m == (None if sent is None else pytest.approx(sent))


def test_a_coasted_track_at_the_camera_is_sent_without_a_position():
    # A prediction at the camera's optical centre has no line of sight, hence no range: it goes
    # out unknown, never as a made-up number.
    tr = Tracker(max_missed=2)
    for k in range(6):  # seen often enough to be coasted
        (last,) = tr.update([at(np.array([2.0, 0.0, 0.0]))], (k + 1) * FRAME_NS)
    (trk,) = tr._tracks.values()
    trk.kf.x[:] = 0.0  # the filter now believes the object is at the camera, standing still
    (c,) = tr.update([], 7 * FRAME_NS)
    assert c.track_id == last.track_id and c.status == "predicted"
    assert c.range_m is None and c.xyz_robot_m is None and c.sigma_m is None


def _static_scene_frames(rng, k: int, objects, v_robot: float, sigma_m: float = 0.15):
    """Measurements at frame ``k`` of objects standing still while the robot drives forward at
    ``v_robot`` (each object's robot-frame x falls by v_robot per second)."""
    return [noisy(rng, np.array([x0 - v_robot * k / 30, y, z]), sigma_m, math.radians(0.3))
            for x0, y, z in objects]


@pytest.mark.parametrize("prior, new_class", [("tracks", 0), ("zero", 0), ("tracks", 1)])
def test_a_new_track_starts_at_the_velocity_its_class_shares(prior, new_class):
    # Two crates tracked for 20 frames while the robot drives at 1 m/s; a third object appears,
    # a crate or something of another class.
    rng = np.random.default_rng(3)
    tr = Tracker(accel_sigma_mps2=0.5, velocity_prior=prior)
    shelf = [(6.0, 1.0, 0.5), (7.0, -1.0, 0.8)]
    for k in range(20):
        tr.update(_static_scene_frames(rng, k, shelf, 1.0), (k + 1) * FRAME_NS)
    k = 20
    new = at(np.array([5.0, 0.3, 0.2]), class_id=new_class)
    tr.update(_static_scene_frames(rng, k, shelf, 1.0) + [new], (k + 1) * FRAME_NS)
    newest = max(tr._tracks.values(), key=lambda t: t.track_id)
    v, P = newest.kf.x[3:], newest.kf.P[3:, 3:]
    if prior == "zero" or new_class != 0:
        assert np.allclose(v, 0.0) and np.allclose(np.diag(P), tr.speed_sigma_mps ** 2)
        return
    olds = [t.kf.predicted((k + 1) * FRAME_NS)[0][3:] for t in tr._tracks.values() if t is not newest]
    assert np.allclose(v, np.median(olds, axis=0))
    assert v[0] == pytest.approx(-1.0, abs=0.25)            # the robot's speed, seen from the robot
    assert 0.3 ** 2 <= P[0, 0] < 1.0                          # its spread plus the floor, far below 2 m/s


def test_a_shared_velocity_prior_ranges_a_new_static_object_better_in_its_first_frames():
    # The error of a new object's filtered range over its first 8 frames, in 40 noisy runs.
    errs = {"tracks": [], "zero": []}
    for prior in errs:
        for seed in range(40):
            rng = np.random.default_rng(seed)
            tr = Tracker(accel_sigma_mps2=0.5, velocity_prior=prior)
            shelf = [(6.0, 1.0, 0.5), (7.0, -1.0, 0.8), (8.0, 0.0, 1.2)]
            for k in range(15):
                tr.update(_static_scene_frames(rng, k, shelf, 1.0), (k + 1) * FRAME_NS)
            for k in range(15, 23):
                truth = np.array([5.5 - (k - 15) / 30, 0.3, 0.2])
                out = tr.update(_static_scene_frames(rng, k, shelf, 1.0)
                                + [noisy(rng, truth, 0.15, math.radians(0.3))], (k + 1) * FRAME_NS)
                got = max(out, key=lambda t: t.track_id)  # the newest track
                errs[prior].append(got.range_m - float(np.linalg.norm(truth)))
    rms = {p: math.sqrt(np.mean(np.square(e))) for p, e in errs.items()}
    assert rms["tracks"] < 0.85 * rms["zero"]


def test_an_object_moving_on_its_own_keeps_its_track_against_the_shared_prior():
    # A crate on a forklift crosses at 1.5 m/s while the robot drives at 1 m/s past static ones.
    rng = np.random.default_rng(5)
    tr = Tracker(accel_sigma_mps2=0.5)
    shelf = [(6.0, 1.0, 0.5), (7.0, -1.0, 0.8)]
    for k in range(15):
        tr.update(_static_scene_frames(rng, k, shelf, 1.0), (k + 1) * FRAME_NS)
    ids, est = set(), None
    for k in range(15, 45):
        t = (k - 15) / 30
        person = np.array([4.0 - 1.0 * t, -1.0 + 1.5 * t, 0.0])
        out = tr.update(_static_scene_frames(rng, k, shelf, 1.0)
                        + [noisy(rng, person, 0.1, math.radians(0.3))], (k + 1) * FRAME_NS)
        est = min(out, key=lambda t: abs(t.range_m - float(np.linalg.norm(person))))
        ids.add(est.track_id)
    assert len(ids) == 1
    walker = tr._tracks[est.track_id]
    assert walker.kf.x[3:5] == pytest.approx([-1.0, 1.5], abs=0.3)
    assert abs(est.range_m - float(np.linalg.norm(person))) < 0.15


def _track_of(tr: Tracker, out, near) -> "object":
    est = min(out, key=lambda t: abs(t.range_m - float(np.linalg.norm(near))))
    return tr._tracks[est.track_id]


def test_the_shared_velocity_is_the_median_of_seasoned_tracks_and_its_variance_their_spread():
    # Three crates standing still and one carried past at 2 m/s across, all tracked for 20
    # frames, and three more carried ones seen for 3 frames only (too young to share). A fourth
    # crate comes into view: its prior is the median of the four seasoned tracks, which the one
    # carried crate does not move (a mean would: 0.5 m/s across), and the young ones do not count
    # (with them the carried ones would be the majority).
    rng = np.random.default_rng(7)
    tr = Tracker(accel_sigma_mps2=0.5)
    static = [(6.0, 1.0, 0.5), (7.0, -1.0, 0.8), (8.0, 0.0, 1.2)]
    def carried(k, y0, x0=5.0):
        return np.array([x0 - k / 30, y0 + 2.0 * k / 30, 0.3])
    for k in range(20):
        meas = _static_scene_frames(rng, k, static, 1.0) + [noisy(rng, carried(k, -2.0), 0.1, math.radians(0.3))]
        if k >= 17:
            meas += [noisy(rng, carried(k - 17, y0, 4.0), 0.1, math.radians(0.3)) for y0 in (-1.5, 0.0, 1.5)]
        tr.update(meas, (k + 1) * FRAME_NS)
    t_ns = 21 * FRAME_NS
    seasoned = [t for t in tr._tracks.values() if t.kf is not None and t.kf.n_fused >= 5]
    assert len(seasoned) == 4
    newcomer = dataclasses.replace(next(iter(tr._tracks.values())), track_id=0, kf=None)
    v, var = tr._shared_velocity(t_ns, newcomer)
    assert v == pytest.approx([-1.0, 0.0, 0.0], abs=0.25)
    vs = np.array([t.kf.predicted(t_ns)[0][3:] for t in seasoned])
    own = np.array([np.diag(t.kf.predicted(t_ns)[1])[3:] for t in seasoned])
    spread = 1.4826 * np.median(np.abs(vs - np.median(vs, 0)), 0)
    assert var == pytest.approx(spread ** 2 + np.median(own, 0) + 0.3 ** 2, rel=1e-9)


def test_a_lost_track_shares_no_velocity():
    rng = np.random.default_rng(8)
    tr = Tracker(accel_sigma_mps2=0.5, max_missed=2, keep_lost_frames=10)
    static = [(6.0, 1.0, 0.5), (7.0, -1.0, 0.8)]
    for k in range(20):
        tr.update(_static_scene_frames(rng, k, static, 1.0), (k + 1) * FRAME_NS)
    newcomer = dataclasses.replace(next(iter(tr._tracks.values())), track_id=0, kf=None)
    assert tr._shared_velocity(21 * FRAME_NS, newcomer)[0] is not None
    for k in range(20, 24):  # both unseen for 4 frames: lost, kept to be found again
        tr.update([], (k + 1) * FRAME_NS)
    assert len(tr._tracks) == 2
    assert tr._shared_velocity(25 * FRAME_NS, newcomer) == (None, None)


def test_a_crate_rushing_past_keeps_its_track_and_its_filter_restarts_broad():
    # A crate on a forklift crosses at 5 m/s while the robot drives at 1 m/s past static crates:
    # the shared prior is far off for it; when its measurements stay gated its filter restarts
    # with the broad prior, which follows it, instead of the shared one again.
    ids, gated = set(), 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        tr = Tracker(accel_sigma_mps2=0.5)
        static = [(6.0, 1.0, 0.5), (7.0, -1.0, 0.8)]
        for k in range(15):
            tr.update(_static_scene_frames(rng, k, static, 1.0), (k + 1) * FRAME_NS)
        before = tr.gated_total
        seed_ids = set()
        for k in range(15, 45):
            t = (k - 15) / 30
            crate = np.array([4.0 - 1.0 * t, -2.5 + 5.0 * t, 0.0])
            out = tr.update(_static_scene_frames(rng, k, static, 1.0)
                            + [noisy(rng, crate, 0.1, math.radians(0.3))], (k + 1) * FRAME_NS)
            seed_ids.add(_track_of(tr, out, crate).track_id)
        ids |= {(seed, i) for i in seed_ids}
        gated += tr.gated_total - before
        assert len(seed_ids) == 1
    assert gated <= 10 * 6
