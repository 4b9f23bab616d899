"""Sigma means what it says: for each method, the error sources are simulated with the configured
spreads on a known geometry (a level or tilted pinhole camera, truth computed here), and the share
of the errors within 1 and 2 reported sigmas must be that of a normal distribution: 60-76 % and
90-98 % (68.3 % and 95.4 % expected; with 3000 draws the sampling spread is about 1 %).

Also: a yaw-free cuboid (W x H x D of a car at any yaw) is ranged by its yaw-invariant height, and
its width only checked against the span a turned box can have."""

from __future__ import annotations

import math

import numpy as np
import pytest
import ranging_truth as rt

from edge.camera_model import MountPose
from edge.ranging import GroundPlaneRanger, KnownSizeRanger, ObjectShape
from edge.ranging.fusion import fuse_results
from edge.types import RangeResult

N = 3000


def _coverage(err: np.ndarray, sigma: np.ndarray) -> tuple[float, float]:
    z = np.abs(err) / sigma
    return float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0))


def _assert_honest(err, sigma, what: str) -> None:
    c1, c2 = _coverage(np.asarray(err), np.asarray(sigma))
    assert 0.60 <= c1 <= 0.76 and 0.90 <= c2 <= 0.98, f"{what}: {c1:.3f} within 1 sigma, {c2:.3f} within 2"


# ----- known_size -----------------------------------------------------------------------------
def _plate_boxes(centres: np.ndarray, w: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Boxes of upright plates parallel to a level pinhole camera's image (exact: a plane parallel
    to the image projects to a scaled copy)."""
    x, y, z = centres.T
    return np.column_stack([rt.CX + rt.F_PX * (x - w / 2) / z, rt.CY + rt.F_PX * (y - h / 2) / z,
                            rt.CX + rt.F_PX * (x + w / 2) / z, rt.CY + rt.F_PX * (y + h / 2) / z])


@pytest.mark.parametrize("sigma_px, size_sigma_rel", [(1.0, 0.05), (1.0, 0.0), (0.5, 0.10)])
def test_known_size_sigma_covers_pixel_noise_and_size_spread(sigma_px, size_sigma_rel):
    rng = np.random.default_rng(3)
    w_m, h_m = 0.4, 0.3
    z = rng.uniform(2.0, 8.0, N)
    centres = np.column_stack([rng.uniform(-0.25, 0.25, N) * z, rng.uniform(-0.2, 0.2, N) * z, z])
    scale = 1.0 + size_sigma_rel * rng.standard_normal(N)  # this object's real size against the class's
    boxes = _plate_boxes(centres, w_m * scale, h_m * scale) + rng.normal(0.0, sigma_px, (N, 4))
    ranger = KnownSizeRanger(rt.pinhole(), ObjectShape("plate", w_m, h_m), MountPose(z_m=1.0), sigma_px=sigma_px,
                             size_sigma_rel=size_sigma_rel)
    got = ranger.estimate_many(boxes)
    assert all(r.ok for r in got)
    err = np.array([r.range_m for r in got]) - np.linalg.norm(centres, axis=1)
    _assert_honest(err, [r.sigma_m for r in got], f"known_size sigma_px {sigma_px}, size {size_sigma_rel}")


CAR = (1.8, 1.5, 4.2)  # W, H, D


def _cuboid_box(front_centre: np.ndarray, yaw_rad: float, w: float, h: float, d: float) -> np.ndarray:
    """Tight box of a level pinhole camera's view of an upright cuboid whose front face (W x H,
    centre ``front_centre``, camera frame) is turned by ``yaw_rad`` about the vertical axis
    through that centre, D deep behind it (a convex body: its box is its 8 corners' box)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # face axes in the camera frame: width along x, height along y (down), depth along +z, turned about y
    e_w, e_d = np.array([c, 0.0, -s]), np.array([s, 0.0, c])
    corners = np.array([front_centre + a * w / 2 * e_w + b * h / 2 * np.array([0.0, 1.0, 0.0]) + k * d * e_d
                        for a in (-1, 1) for b in (-1, 1) for k in (0, 1)])
    u = rt.CX + rt.F_PX * corners[:, 0] / corners[:, 2]
    v = rt.CY + rt.F_PX * corners[:, 1] / corners[:, 2]
    return np.array([u.min(), v.min(), u.max(), v.max()])


def test_a_full_cuboid_ranges_like_its_height_at_any_yaw():
    mount = MountPose(z_m=1.0)
    full = KnownSizeRanger(rt.pinhole(), ObjectShape("cuboid", *CAR), mount, size_sigma_rel=0.0)
    height_only = KnownSizeRanger(rt.pinhole(), ObjectShape("cuboid", None, CAR[1], CAR[2]), mount, size_sigma_rel=0.0)
    rng = np.random.default_rng(5)
    err_full, err_h, err_width_scale = [], [], []
    for _ in range(60):
        z = rng.uniform(8.0, 30.0)
        centre = np.array([rng.uniform(-0.3, 0.3) * z, 0.3, z])
        box = _cuboid_box(centre, rng.uniform(-0.6, 0.6), *CAR)
        a, b = full.estimate(box), height_only.estimate(box)
        truth = np.linalg.norm(centre)
        err_full.append(abs(a.range_m - truth) / truth)
        err_h.append(abs(b.range_m - truth) / truth)
        err_width_scale.append(abs(rt.F_PX * CAR[0] / (box[2] - box[0]) - centre[2]) / centre[2])
        # a turned box's width is inside its yaw span: not taken for a contradiction
        assert a.sigma_m == pytest.approx(b.sigma_m, rel=1e-6)
    assert np.median(err_full) <= 1.5 * np.median(err_h) + 1e-9
    assert np.median(err_width_scale) > 4 * np.median(err_full)  # what taking the width as W would cost


def test_a_cuboid_box_wider_than_any_yaw_allows_widens_the_sigma():
    mount = MountPose(z_m=1.0)
    ranger = KnownSizeRanger(rt.pinhole(), ObjectShape("cuboid", *CAR), mount, size_sigma_rel=0.05)
    centre = np.array([0.0, 0.3, 15.0])
    box = _cuboid_box(centre, 0.0, *CAR)
    ok = ranger.estimate(box)
    # merged with its neighbours: 3.5x as wide as the face, 6.3 m at 15 m, where a turned car can span
    # at most hypot(W, D) = 4.57 m (x 1.1 for the size spread): 0.42 rad against 0.34
    wide = box.copy()
    wide[2] += 2.5 * (box[2] - box[0])
    merged = ranger.estimate(wide)
    assert merged.ok and merged.sigma_m > 3 * ok.sigma_m
    # the mismatch belongs to this box, not to the car (the next frame's box may match): it is
    # per-frame error, and all that stays with the object is its size spread
    persistent = math.sqrt(merged.sigma_m ** 2 - merged.sigma_frame_m ** 2)
    assert merged.sigma_frame_m > 3 * ok.sigma_frame_m
    assert persistent == pytest.approx(0.05 * merged.range_m, rel=1e-6)


def test_a_cuboid_ranged_by_its_width_carries_the_yaw_spread():
    # the height cut by the image's bottom: only the width gives the scale. Its yaw spread is
    # uniform over [min(W, D), hypot(W, D)] = [1.8, 4.569]: mean 3.185 against the assumed 1.8,
    # std 2.769/sqrt(12); relative to W: hypot(0.769, 0.444) = 0.888 of the range
    mount = MountPose(z_m=1.0)
    ranger = KnownSizeRanger(rt.pinhole(), ObjectShape("cuboid", *CAR), mount, size_sigma_rel=0.0)
    centre = np.array([0.0, 1.0, 6.0])
    box = _cuboid_box(centre, 0.0, *CAR)
    box[3] = 479.6  # the bottom edge on the image border
    res = ranger.estimate(box)
    lo, hi = min(CAR[0], CAR[2]), math.hypot(CAR[0], CAR[2])
    rel = math.hypot((lo + hi) / 2 - CAR[0], (hi - lo) / math.sqrt(12)) / CAR[0]
    assert res.ok and res.sigma_m >= rel * res.range_m and res.sigma_m < 1.01 * math.hypot(rel * res.range_m, 0.1)
    # the car's yaw stays with it from frame to frame: persistent, not per-frame
    assert math.sqrt(res.sigma_m ** 2 - res.sigma_frame_m ** 2) == pytest.approx(rel * res.range_m, rel=1e-6)


# ----- ground_plane ---------------------------------------------------------------------------
NOMINAL = MountPose(z_m=1.0, pitch_deg=12.0)


def _floor_samples(rng, sigma_px, pitch_deg, roll_deg, height_m):
    """Boxes of floor points seen by a camera whose real pose is the nominal one moved by the
    spreads (each draw its own), with pixel noise on the box edges; and the true ranges."""
    boxes, truth = [], []
    for _ in range(N):
        true = MountPose(z_m=NOMINAL.z_m + height_m * rng.standard_normal(),
                         pitch_deg=NOMINAL.pitch_deg + pitch_deg * rng.standard_normal(),
                         roll_deg=roll_deg * rng.standard_normal())
        p = true.robot_to_cam(np.array([rng.uniform(2.0, 6.0), rng.uniform(-1.2, 1.2), 0.0]))
        u, v = rt.CX + rt.F_PX * p[0] / p[2], rt.CY + rt.F_PX * p[1] / p[2]
        boxes.append(np.array([u - 15, v - 30, u + 15, v]) + rng.normal(0.0, sigma_px, 4) * np.array([1, 0, 1, 1]))
        truth.append(np.linalg.norm(p))
    return np.array(boxes), np.array(truth)


@pytest.mark.parametrize("sigma_px, pitch_deg, roll_deg, height_m", [
    (1.0, 1.0, 1.0, 0.03),   # the defaults
    (1.0, 0.0, 0.0, 0.0),    # pixel noise alone
    (0.5, 0.3, 2.0, 0.0),    # roll dominated
    (0.5, 0.0, 0.0, 0.08),   # height dominated
])
def test_ground_plane_sigma_covers_pixel_noise_and_the_mount_spread(sigma_px, pitch_deg, roll_deg, height_m):
    rng = np.random.default_rng(9)
    boxes, truth = _floor_samples(rng, sigma_px, pitch_deg, roll_deg, height_m)
    ranger = GroundPlaneRanger(rt.pinhole(), NOMINAL, sigma_px=sigma_px, pitch_sigma_deg=pitch_deg,
                               roll_sigma_deg=roll_deg, height_sigma_m=height_m)
    got = ranger.estimate_many(boxes)
    assert all(r.ok for r in got)
    err = np.array([r.range_m for r in got]) - truth
    _assert_honest(err, [r.sigma_m for r in got], f"ground_plane {sigma_px} px, {pitch_deg} deg, {roll_deg} deg, {height_m} m")


# ----- stereo ---------------------------------------------------------------------------------
def test_stereo_sigma_covers_disparity_noise_and_the_calibration_spread():
    """Z = f·B/d with the disparity measured with noise sigma_d and f·B known to a relative
    calibration_sigma_rel: the ranger's sigma formula (edge.ranging.stereo) against a simulation of
    both. The disparity measurement itself is checked against real pairs in
    benchmarks/sigma_coverage.py (Middlebury)."""
    from edge.ranging.stereo import StereoRanger

    rng = np.random.default_rng(2)
    cal, fb_nominal = 0.01, rt.F_PX * 0.06
    ranger = StereoRanger(rt.pinhole(), 0.06, calibration_sigma_rel=cal)
    z_true = rng.uniform(0.3, 3.0, N)
    sigma_d = rng.uniform(0.1, 0.5, N)
    fb_true = fb_nominal * (1.0 + cal * rng.standard_normal(N))  # the real rig's f·B
    d_meas = fb_true / z_true + sigma_d * rng.standard_normal(N)
    z_meas = fb_nominal / d_meas
    sigma = np.hypot(z_meas**2 * sigma_d / ranger.fb_px_m, z_meas * ranger.calibration_sigma_rel)
    _assert_honest(z_meas - z_true, sigma, "stereo Z = f·B/d")


# ----- fusion ---------------------------------------------------------------------------------
def test_fusion_is_honest_and_no_worse_than_the_best_method_with_an_outlying_method():
    """Two methods with honest sigmas, one of which is sometimes wrong (a shelf box that
    ground_plane ranges as if on the floor): the fused error is no worse than the better method's
    on average and its sigma still covers it."""
    rng = np.random.default_rng(4)
    truth = rng.uniform(2.0, 10.0, N)
    s_a, s_b = 0.03 * truth, 0.08 * truth
    a = truth + s_a * rng.standard_normal(N)
    b = truth + s_b * rng.standard_normal(N)
    shelf = rng.random(N) < 0.15
    b[shelf] += 0.5 * truth[shelf]  # on a shelf: ranged far too far
    fused = [fuse_results([RangeResult("known_size", "ok", (0.0, 0.0, float(x)), float(sx)),
                           RangeResult("ground_plane", "ok", (0.0, 0.0, float(y)), float(sy))])
             for x, sx, y, sy in zip(a, s_a, b, s_b)]
    assert all(f.ok for f in fused)
    err_f = np.array([f.range_m for f in fused]) - truth
    assert np.sqrt(np.mean(err_f**2)) <= np.sqrt(np.mean((a - truth) ** 2))
    assert np.mean(np.abs(err_f)) <= np.mean(np.abs(a - truth))
    c1, c2 = _coverage(err_f, np.array([f.sigma_m for f in fused]))
    assert c1 >= 0.60 and c2 >= 0.90


# ----- row_curve ------------------------------------------------------------------------------
def test_row_curve_sigma_terms_by_hand():
    """d = 3 - 0.005·v (slope 5 mm/px), a level camera 1 m up, a box on the centre column with its
    bottom at v = cy + 100: the ray (0, 0.2, 1) has forward share 1/|r| of its length, so sigma of
    the range = sigma_d·|r|; sigma_d from the residual, the row error (pixel noise and the pitch's
    row shift fy·(1 + 0.2²)·sigma_pitch) through the slope, and the height term d·sigma_h/h."""
    from edge.ranging import RowCurve, RowCurveRanger

    curve = RowCurve("poly3", (3.0, -0.005, 0.0, 0.0), (100.0, 470.0), 0.01)
    mount = MountPose(z_m=1.0)
    v = rt.CY + 100.0
    box = np.array([rt.CX - 20, v - 40, rt.CX + 20, v])
    norm = math.sqrt(1 + 0.2**2)
    d = 3.0 - 0.005 * v
    sp = math.radians(0.5)
    row_px = math.hypot(1.5, rt.F_PX * (1 + 0.2**2) * sp)
    want = math.sqrt(0.01**2 + (0.005 * row_px) ** 2 + (d * 0.02 / 1.0) ** 2) * norm
    got = RowCurveRanger(rt.pinhole(), mount, curve, sigma_px=1.5, pitch_sigma_deg=0.5, height_sigma_m=0.02).estimate(box)
    assert got.ok and got.range_m == pytest.approx(d * norm, rel=1e-9)
    assert got.sigma_m == pytest.approx(want, rel=1e-6)
    quiet = RowCurveRanger(rt.pinhole(), mount, curve, sigma_px=1.5).estimate(box)
    assert quiet.sigma_m == pytest.approx(math.hypot(0.01, 0.005 * 1.5) * norm, rel=1e-6)


def test_row_curve_sigma_covers_the_pitch_and_height_spread():
    """A curve fitted (exp2) to the floor distances d = h·fy/(v - cy) of a level camera 1 m up on
    rows 330-470 (2 mm RMS), the camera's real pitch and height drawn at the spreads, pixel noise
    on the bottom edge: coverage of the reported sigma."""
    from edge.ranging import RowCurveRanger, fit_row_curve

    h = 1.0
    rows = np.linspace(330.0, 470.0, 60)
    curve = fit_row_curve(rows, h * rt.F_PX / (rows - rt.CY), "exp2")
    rng = np.random.default_rng(6)
    sp_deg, sh = 1.0, 0.02
    ranger = RowCurveRanger(rt.pinhole(), MountPose(z_m=h), curve, sigma_px=1.0, pitch_sigma_deg=sp_deg, height_sigma_m=sh)
    boxes, truth = [], []
    while len(boxes) < N:
        true = MountPose(z_m=h + sh * rng.standard_normal(), pitch_deg=sp_deg * rng.standard_normal())
        p = true.robot_to_cam(np.array([rng.uniform(2.2, 4.5), 0.0, 0.0]))
        v = rt.CY + rt.F_PX * p[1] / p[2] + rng.standard_normal()
        if 332.0 <= v <= 468.0:
            boxes.append([rt.CX - 10, v - 20, rt.CX + 10, v])
            truth.append(np.linalg.norm(p))
    got = ranger.estimate_many(np.array(boxes))
    assert all(r.ok for r in got)
    _assert_honest(np.array([r.range_m for r in got]) - np.array(truth), [r.sigma_m for r in got], "row_curve")
