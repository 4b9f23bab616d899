"""Scale from motion (edge.motion_scale): a still object's size error measured from how far its
track moves against its class's common motion, on hand-made measurements of known scale."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.filter3d import measurement_covariance
from edge.motion_scale import MIN_TRAVEL_M, MotionScale, _Anchor
from edge.tracking import Tracker
from edge.types import Target

FRAME_NS = 33_333_333  # 30 fps


def _target(p_robot: np.ndarray, m_robot: np.ndarray, sigma_m: float, sigma_frame_m: float) -> Target:
    """A 7 cm object at ``p_robot`` (a level camera at the robot's origin, f = 500 px: its box)
    measured at ``m_robot``."""
    x, y, z = p_robot
    u, v, half = 320.0 + 500.0 * -y / x, 240.0 + 500.0 * -z / x, 500.0 * 0.07 / x / 2
    return Target("tomato", 0, 0.9, (u - half, v - half, u + half, v + half),
                  xyz_cam_m=(-m_robot[1], -m_robot[2], m_robot[0]), xyz_robot_m=tuple(float(c) for c in m_robot), range_m=float(np.linalg.norm(m_robot)),
                  sigma_m=sigma_m, method="known_size", sigma_frame_m=sigma_frame_m)


def _anchor(p, common):
    return _Anchor(np.asarray(p, float), np.eye(2) * 1e-6, np.asarray(common, float))


def test_the_scale_is_the_tracks_displacement_over_the_common_one():
    # the class moved 1 m back (the robot 1 m forward); the track 1.1 m: its ranges are 10 % long
    a = _anchor((5.0, 1.0, 0.0), (0.0, 0.0, 0.0))
    k, sk = MotionScale.scale(np.array([3.9, 1.0, 0.0]), np.eye(2) * 1e-6, np.array([-1.0, 0.0, 0.0]), a, 0.1)
    assert k == pytest.approx(1.1 * (1 - 0.02 ** 2 / 0.1 ** 2 * 0.1 / 1.1), rel=2e-3)  # the prior pulls 1/26 of the way
    assert sk == pytest.approx(1.0 / math.sqrt(1 / (0.02 * 1.1) ** 2 + 1 / 0.1 ** 2), rel=1e-2)
    # the robot has barely moved: nothing is measured
    assert MotionScale.scale(np.array([4.98, 1.0, 0.0]), np.eye(2) * 1e-6,
                             np.array([-0.9 * MIN_TRAVEL_M, 0.0, 0.0]), a, 0.1) is None
    # positions known to a metre: the prior stands
    k, sk = MotionScale.scale(np.array([3.9, 1.0, 0.0]), np.eye(2), np.array([-1.0, 0.0, 0.0]), a, 0.1)
    assert k == pytest.approx(1.0, abs=0.01) and sk == pytest.approx(0.1, rel=0.01)
    # a track moving against the class is no still object of it
    assert MotionScale.scale(np.array([6.0, 1.0, 0.0]), np.eye(2) * 1e-6, np.array([-1.0, 0.0, 0.0]), a, 0.1) is None


SCALES = (0.9, 1.1, 1.0, 0.95, 1.05, 1.0)
OBJECTS = [(2.0 + 0.25 * i, 0.5 if i % 2 else -0.5, 0.1 * i) for i in range(len(SCALES))]


def _frames(rng, n: int, v_mps: float):
    """Per frame: (truth positions, targets) of still objects while the robot drives at v_mps;
    object i's ranges are SCALES[i] times too long (its size against its class's), known to
    12 % (persistent) and 1 % per frame."""
    out = []
    for k in range(n):
        truth, targets = [], []
        for (x0, y, z), s in zip(OBJECTS, SCALES):
            p = np.array([x0 - v_mps * k * FRAME_NS * 1e-9, y, z])
            r = float(np.linalg.norm(p))
            m = rng.multivariate_normal(s * p, measurement_covariance(s * p, np.zeros(3), 0.01 * r, math.radians(0.3)))
            truth.append(p)
            targets.append(_target(p, m, math.hypot(0.01 * r, 0.12 * r), 0.01 * r))
        out.append((truth, targets))
    return out


@pytest.mark.parametrize("v_mps", [0.3, 0.0])
def test_a_robot_passing_still_objects_learns_each_ones_size_error(v_mps):
    # Six objects whose ranges are 0.9-1.1 times too long, 90 frames at 30 fps: with the robot
    # driving 0.9 m the sent ranges lose most of that error, within their sigma; standing still,
    # nothing is learnt and the tracker sends what it sends without the option.
    sent = {}
    for on in (False, True):
        tr = Tracker(accel_sigma_mps2=0.5, scale_from_motion=on)
        rng = np.random.default_rng(7)
        for k, (truth, targets) in enumerate(_frames(rng, 90, v_mps)):
            out = tr.update(targets, (k + 1) * FRAME_NS)
        assert sorted(t.track_id for t in out) == list(range(1, len(SCALES) + 1))  # one track each
        sent[on] = sorted(out, key=lambda t: t.track_id)  # ids in the order the objects came
    rel_off, rel_on = [], []
    for p, s, off, on in zip(truth, SCALES, sent[False], sent[True]):
        r = float(np.linalg.norm(p))
        rel_off.append((off.range_m - r) / r)
        rel_on.append((on.range_m - r) / r)
        assert rel_off[-1] == pytest.approx(s - 1, abs=0.01)  # the filter keeps the size error
        if v_mps > 0:
            # 2-3 cm per frame at each end of 0.85 m of travel: the scale to about 3 %
            assert abs(on.range_m - r) <= 2.0 * on.sigma_m, (s, rel_on[-1], on.sigma_m / r)
            assert on.sigma_m < 0.4 * off.sigma_m  # and it says what it learnt
        else:
            assert on == off
    if v_mps > 0:
        rms = lambda e: math.sqrt(np.mean(np.square(e)))  # noqa: E731
        assert rms(rel_on) < 0.4 * rms(rel_off), (rel_on, rel_off)
