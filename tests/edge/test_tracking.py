"""Tracker: ids from hand-built box sequences (truth is the object each box was drawn for)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from edge.errors import ConfigError
from edge.metrics import box_iou_xyxy, greedy_match
from edge.tracking import Tracker
from edge.types import FLAG_CLAMPED, Target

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
def test_inputs_not_mutated_and_other_fields_untouched():
    frame = [
        tgt(10, 10, class_id=2, confidence=0.7, xyz_cam_m=(0.1, 0.2, 3.0), xyz_robot_m=(3.0, -0.1, 0.2),
            range_m=math.sqrt(0.01 + 0.04 + 9.0), sigma_m=0.05, method="known_size", flags=FLAG_CLAMPED),
        tgt(300, 10, class_id=0, status="no_ranging_configured", track_id=77),
    ]
    before = copy.deepcopy(frame)
    out = Tracker().update(frame, 5)
    assert frame == before
    assert all(o is not f for o, f in zip(out, frame))
    for o, f in zip(out, frame):
        assert o.track_id not in (0, f.track_id)
        for field in ("class_name", "class_id", "confidence", "box_xyxy", "xyz_cam_m", "xyz_robot_m",
                      "range_m", "sigma_m", "method", "status", "flags"):
            assert getattr(o, field) == getattr(f, field), field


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
    ],
)
def test_bad_arguments_name_the_key(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        Tracker(**kwargs)
