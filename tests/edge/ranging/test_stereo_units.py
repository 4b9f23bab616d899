"""Unit tests of the stereo pieces on synthetic pairs whose disparity is known by construction:
random-dot planes shifted by a known amount, the near-cluster statistic on hand-made values,
the reasons for failing, sphere geometry from a box, the rectifier and the config builder."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError
from edge.ranging.disparity import BandMatcher, MatchParams, near_cluster, round_up16
from edge.ranging.outline import ObjectShape
from edge.ranging.rectify import Rectifier
from edge.ranging.stereo import StereoRanger, build_stereo_ranger
from edge.types import Frame

W, H = 320, 240
F = 300.0
CAM = CameraModel(np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]]), np.zeros(5), (W, H))


def _texture(seed: int, shape_hw=(H, W + 200)) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    t = (rng.random(shape_hw) * 255).astype(np.uint8)
    return cv2.GaussianBlur(t, (3, 3), 0.8)


def _pair(bg_disp: int, fg_disp: int, fg_box):
    """Left/right grey images: a random-dot background at disparity bg_disp and (unless
    ``fg_box`` is None) a random-dot rectangle (x0, y0, x1, y1 in the left image) at fg_disp in
    front of it (integer shifts, so the truth is exact)."""
    bg, fg = _texture(1), _texture(2)
    left = bg[:, 100:100 + W].copy()
    right = bg[:, 100 + bg_disp:100 + bg_disp + W].copy()
    if fg_box is None:
        return left, right
    x0, y0, x1, y1 = fg_box
    patch = fg[y0:y1, 100 + x0:100 + x1]
    left[y0:y1, x0:x1] = patch
    cut = max(fg_disp - x0, 0)
    right[y0:y1, x0 - fg_disp + cut:x1 - fg_disp] = patch[:, cut:]
    return left, right


@pytest.mark.parametrize("lr_check", ["cross", "sgbm", "off"])
@pytest.mark.parametrize("d_true, d_lo", [(23, 16), (23, 0), (40, 32), (9, 0)])
def test_shifted_window_recovers_the_disparity(lr_check, d_true, d_lo):
    left, right = _pair(d_true, d_true, None)
    m = BandMatcher(MatchParams(block_size=5))
    d = m.match_band(left, right, (80, 140), (150, 230), d_lo, 32, lr_check=lr_check, context_px=6)
    assert d.shape == (60, 80)
    ok = np.isfinite(d)
    assert ok.mean() > 0.9
    assert np.median(np.abs(d[ok] - d_true)) < 0.1


def test_match_outside_the_right_image_is_unknown():
    left, right = _pair(30, 30, None)
    d = BandMatcher().match_band(left, right, (50, 90), (5, 60), 16, 32, context_px=6)
    assert np.all(np.isnan(d[:, :25 - 2]))  # x - 30 - 2 < 0: the match window leaves the right image


@pytest.mark.parametrize(
    "values, expect_median",
    [
        (np.r_[np.full(300, 10.0), np.full(500, 20.0)], 20.0),  # object (nearer) and background
        (np.r_[np.full(700, 10.0), np.full(300, 20.0)], 20.0),  # a near object of 30 % still wins
        (np.r_[np.full(900, 10.0), np.full(100, 20.0)], 10.0),  # 10 %: too small a share, not the object
        (np.linspace(12.0, 16.0, 400), 14.0),  # one slanted surface: one cluster
        (np.r_[np.full(400, 10.0), np.full(300, 20.0), np.full(300, 30.0)], 30.0),
    ],
)
def test_near_cluster_picks_the_nearest_big_cluster(values, expect_median):
    cl = near_cluster(values, bin_px=0.5, min_fraction=0.2)
    assert cl is not None and cl.median_px == pytest.approx(expect_median, abs=0.05)


def test_near_cluster_ignores_nan_and_needs_values():
    assert near_cluster(np.full(10, np.nan)) is None
    cl = near_cluster(np.r_[np.full(50, 7.0), np.nan, np.nan])
    assert cl.count == 50 and cl.fraction == 1.0


@pytest.mark.parametrize("n, expect", [(1, 16), (16, 16), (17, 32), (100.5, 112)])
def test_round_up16(n, expect):
    assert round_up16(n) == expect


def _frame(left, right):
    import cv2

    return Frame(cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), 0, 0, right=cv2.cvtColor(right, cv2.COLOR_GRAY2BGR))


@pytest.mark.parametrize("box", [(150, 70, 210, 130), (140, 60, 230, 150)])
def test_object_in_front_gives_its_own_depth(box):
    fg = (160, 80, 200, 120)
    left, right = _pair(12, 40, fg)
    b = 0.1
    res = StereoRanger(CAM, b, max_disparity_px=64).estimate(np.array(box, float) - 0.5, _frame(left, right))
    assert res.ok
    z_true = F * b / 40
    assert res.xyz_cam_m[2] == pytest.approx(z_true, rel=0.01)
    u, v = (box[0] + box[2] - 1) / 2, (box[1] + box[3] - 1) / 2
    assert res.xyz_cam_m[0] == pytest.approx(res.xyz_cam_m[2] * (u - CAM.cx) / F, rel=1e-6)
    assert res.xyz_cam_m[1] == pytest.approx(res.xyz_cam_m[2] * (v - CAM.cy) / F, rel=1e-6)
    assert res.sigma_m == pytest.approx(z_true**2 * 0.2 / (F * b), rel=0.5)  # about the floor sigma_d (0.2 px)


def test_prior_window_gives_the_same_depth():
    left, right = _pair(12, 40, (160, 80, 200, 120))

    class Prior:
        method = "known_size"

        def estimate(self, box, frame):
            from edge.types import RangeResult

            return RangeResult("known_size", "ok", (0.0, 0.0, 0.8), 0.05)

    r = StereoRanger(CAM, 0.1, max_disparity_px=64, prior=Prior())
    res = r.estimate(np.array([160, 80, 200, 120], float) - 0.5, _frame(left, right))
    assert res.ok and res.xyz_cam_m[2] == pytest.approx(F * 0.1 / 40, rel=0.01)


@pytest.mark.parametrize(
    "box, frame_kind, status",
    [
        ((150, 70, 210, 130), "mono", "no_stereo_pair"),
        ((400, 70, 500, 130), "pair", "degenerate"),  # wholly outside the image
        ((2, 70, 28, 130), "pair", "box_at_border"),  # its match lies left of the right image
        ((160, 80, 200, 120), "flat", "no_valid_disparity"),  # no texture anywhere
    ],
)
def test_failure_reasons(box, frame_kind, status):
    left, right = _pair(30, 30, (160, 80, 200, 120))
    if frame_kind == "flat":
        left, right = np.full_like(left, 128), np.full_like(right, 128)
    fr = _frame(left, right)
    if frame_kind == "mono":
        fr = Frame(fr.image, 0, 0)
    res = StereoRanger(CAM, 0.1, max_disparity_px=64).estimate(np.array(box, float), fr)
    assert not res.ok and res.status == status


def _sphere_box(C: np.ndarray, r: float) -> np.ndarray:
    """Tight box of a sphere's silhouette from a dense sampling of its tangent cone (here, not
    the ranger's plane equations)."""
    d = np.linalg.norm(C)
    n = C / d
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ang = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    centre = C * (1 - r * r / (d * d))
    rho = r * math.sqrt(d * d - r * r) / d
    pts = centre + rho * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    uv = CAM.project(pts)
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


@pytest.mark.parametrize("C", [(0.0, 0.0, 0.5), (0.2, -0.1, 0.6), (-0.15, 0.1, 0.5)])
def test_sphere_direction_and_ratio_from_the_box(C):
    C = np.array(C)
    r = 0.04
    geo = StereoRanger(CAM, 0.06, shape=ObjectShape("sphere", 0.08))._sphere_direction(_sphere_box(C, r))
    assert geo is not None
    c, k = geo
    assert np.degrees(np.arccos(min(1.0, c @ C / np.linalg.norm(C)))) < 0.01
    assert k == pytest.approx(np.linalg.norm(C) / r, rel=1e-3)


# ----- rectifier ------------------------------------------------------------------------------------
def _rig():
    import cv2

    K1 = np.array([[320.0, 0, 161.0], [0, 321.0, 118.0], [0, 0, 1]])
    K2 = np.array([[318.0, 0, 158.0], [0, 319.0, 122.0], [0, 0, 1]])
    d1 = np.array([-0.12, 0.03, 0.0005, -0.0003, 0.0])
    d2 = np.array([-0.1, 0.02, -0.0004, 0.0002, 0.0])
    R, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))
    T = np.array([[-0.08], [0.002], [0.001]])
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, d1, K2, d2, (W, H), R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    left, right = CameraModel(K1, d1, (W, H)), CameraModel(K2, d2, (W, H))
    return left, right, R, T, R1, R2, P1, P2


def _dots(camera: CameraModel, pts_cam: np.ndarray) -> np.ndarray:
    img = np.zeros((H, W), np.float32)
    uv = camera.project(pts_cam)
    yy, xx = np.mgrid[0:H, 0:W]
    for u, v in uv:
        img += 250 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5**2))
    return np.clip(img, 0, 255).astype(np.uint8)


def _blob_centres(img: np.ndarray) -> np.ndarray:
    import cv2

    n, lab, stats, cents = cv2.connectedComponentsWithStats((img > 60).astype(np.uint8))
    out = []
    for i in range(1, n):
        m = (lab == i).astype(np.float64) * img
        yy, xx = np.nonzero(lab == i)
        wgt = m[yy, xx]
        out.append((np.sum(xx * wgt) / wgt.sum(), np.sum(yy * wgt) / wgt.sum()))
    return np.array(sorted(out))


def test_rectifier_aligns_rows_and_gives_f_b_over_z(tmp_path):
    import yaml

    left, right, R, T, R1, R2, P1, P2 = _rig()
    doc = {"left": left.to_dict(), "right": right.to_dict(), "R1": R1.tolist(), "R2": R2.tolist(),
           "P1": P1.tolist(), "P2": P2.tolist(), "T": T.ravel().tolist()}
    path = tmp_path / "stereo.yaml"
    path.write_text(yaml.safe_dump(doc))
    rect = Rectifier.from_calibration_yaml(path)
    assert rect.baseline_m == pytest.approx(np.linalg.norm(T), rel=1e-6)
    assert not rect.camera_left.has_distortion
    # dots at known depths, drawn through the raw (distorted, rotated) cameras
    pts = np.array([[x, y, z] for x, y, z in [(-0.3, -0.2, 1.5), (0.25, 0.1, 1.2), (0.0, 0.25, 2.0), (-0.1, 0.0, 0.9)]])
    raw_l = _dots(left, pts)
    pts_r = (R @ pts.T).T + T.ravel()
    raw_r = _dots(right, pts_r)
    rl, rr = rect.rectify(raw_l, raw_r)
    cl, cr = _blob_centres(rl), _blob_centres(rr)
    assert len(cl) == len(cr) == len(pts)
    # the points in the rectified left camera frame (rotation R1), their expected disparity
    pr = (R1 @ pts.T).T
    fb = rect.camera_left.fx * rect.baseline_m
    expect = sorted(zip(rect.camera_left.project(pr)[:, 0], fb / pr[:, 2]))
    for (ul, vl), (ur, vr), (u_exp, d_exp) in zip(cl, cr, expect):
        assert abs(vl - vr) < 0.2
        assert ul == pytest.approx(u_exp, abs=0.2)
        assert ul - ur - rect.disparity_offset_px == pytest.approx(d_exp, abs=0.2)


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"left": {}, "right": {}}, "missing R1, R2, P1, P2"),
        ("just text", "expected a mapping"),
    ],
)
def test_rectifier_rejects_bad_files(tmp_path, doc, match):
    import yaml

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match=match):
        Rectifier.from_calibration_yaml(path)


def test_rectifier_rejects_a_wrong_size_image():
    left, right, R, T, R1, R2, P1, P2 = _rig()
    rect = Rectifier(left, right, R1, R2, P1, P2)
    with pytest.raises(CalibrationError, match="160x120"):
        rect.rectify(np.zeros((120, 160), np.uint8), np.zeros((120, 160), np.uint8))


# ----- builder --------------------------------------------------------------------------------------
def test_build_stereo_ranger_reads_the_config():
    cfg = SimpleNamespace(max_disparity_px=64, block_size=7, mode="sgbm", baseline_m=0.12)
    entry = SimpleNamespace(method="stereo", shape="sphere", width_m=0.07, height_m=None)
    r = build_stereo_ranger(entry, CAM, None, cfg)
    assert (r.max_disparity_px, r.params.block_size, r.params.mode, r.baseline_m) == (64, 7, "sgbm", 0.12)
    assert r.shape.shape == "sphere" and r.shape.width_m == 0.07


@pytest.mark.parametrize(
    "cfg, match",
    [
        (None, "needs camera.stereo"),
        (SimpleNamespace(max_disparity_px=64, block_size=5, mode="sgbm", baseline_m=None), "needs the baseline"),
    ],
)
def test_build_stereo_ranger_errors(cfg, match):
    with pytest.raises(ConfigError, match=match):
        build_stereo_ranger(SimpleNamespace(method="stereo"), CAM, None, cfg)


def test_distorted_camera_is_refused():
    with pytest.raises(CalibrationError, match="rectified"):
        StereoRanger(CameraModel(CAM.K, np.array([-0.1, 0, 0, 0, 0]), (W, H)), 0.1)
