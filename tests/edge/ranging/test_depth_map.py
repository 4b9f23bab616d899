"""depth_map ranger: SpatialLocationCalculator semantics on synthetic depth maps built here, each
expectation computed by hand (explicit pixel slices, numpy on the values), plus a range check on
the simulator's stereo depth (Z = f·B/d from its ground-truth disparity)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError
from edge.ranging.depth_map import DepthMapRanger, build_depth_map_ranger
from edge.types import Frame

W, H = 320, 240


def pinhole() -> CameraModel:
    K = np.array([[300.0, 0, 159.5], [0, 310.0, 119.5], [0, 0, 1]])
    return CameraModel(K, np.zeros(5), (W, H))


def frame_of(depth_m: np.ndarray) -> Frame:
    return Frame(image=np.zeros((H, W, 3), np.uint8), t_mono_ns=0, seq=0, depth_m=depth_m.astype(np.float32))


def device_median(v: np.ndarray) -> float:
    s = np.sort(v)
    return float(s[len(s) // 2])


def device_mode(v_mm: np.ndarray) -> float:
    vals, counts = np.unique(v_mm, return_counts=True)  # vals ascending: first max = smallest
    return float(vals[np.argmax(counts)])


# A box whose edges lie half a pixel outside pixel centres 100..199 x 50..149 covers exactly those
# pixels at scale 1; scaled by 0.5 about its centre (149.5, 99.5) it spans 124.5..174.5 x
# 74.5..124.5, i.e. pixels 125..174 x 75..124 after the device's +0.5 shift and truncation.
BOX = np.array([99.5, 49.5, 199.5, 149.5])
ROI_FULL = (slice(50, 150), slice(100, 200))
ROI_HALF = (slice(75, 125), slice(125, 175))


@pytest.mark.parametrize("algorithm", ["median", "mean", "min", "max", "mode", "AVERAGE"])
@pytest.mark.parametrize("z_m", [0.35, 1.234, 7.5])
def test_plane_gives_its_depth_and_pinhole_xy(algorithm, z_m):
    cam = pinhole()
    r = DepthMapRanger(cam, algorithm=algorithm).estimate(BOX, frame_of(np.full((H, W), z_m)))
    assert r.ok
    u, v = 149.5, 99.5
    expected = (z_m * (u - 159.5) / 300.0, z_m * (v - 119.5) / 310.0, z_m)
    np.testing.assert_allclose(r.xyz_cam_m, expected, atol=1e-9)
    # no spread: sigma is the 1 % floor, carried along the ray to the range
    assert r.sigma_m == pytest.approx(0.01 * z_m * r.range_m / z_m, rel=1e-9)


def object_in_front(frac_rows: int) -> np.ndarray:
    """Background 3 m; an object at 0.8 m covering ROI_HALF's first ``frac_rows`` rows, and a
    second, farther part (1.1 m) over the full box's left columns outside the half ROI."""
    d = np.full((H, W), 3.0)
    d[75:75 + frac_rows, 125:175] = 0.8
    d[50:150, 100:125] = 1.1
    return d


@pytest.mark.parametrize("algorithm", ["median", "mean", "min", "max", "mode"])
@pytest.mark.parametrize("scale, roi", [(0.5, ROI_HALF), (1.0, ROI_FULL)])
@pytest.mark.parametrize("frac_rows", [20, 31, 40])
def test_object_before_background_every_algorithm(algorithm, scale, roi, frac_rows):
    d = object_in_front(frac_rows)
    d[80, 130] = np.nan  # unknown depths are never counted
    d[120, 170] = np.nan
    step = 1
    r = DepthMapRanger(pinhole(), algorithm=algorithm, scale_factor=scale, step_px=step).estimate(BOX, frame_of(d))
    vals = d[roi].ravel()
    vals_mm = np.rint(vals[np.isfinite(vals)] * 1000)
    expected_mm = {"median": device_median(vals_mm), "mean": vals_mm.mean(), "min": vals_mm.min(),
                   "max": vals_mm.max(), "mode": device_mode(vals_mm)}[algorithm]
    assert r.ok
    assert r.xyz_cam_m[2] == pytest.approx(expected_mm / 1000.0, abs=1e-12)


def test_median_of_an_even_count_is_the_upper_middle_like_the_device():
    d = np.full((H, W), np.nan)
    d[75:77, 125:127] = [[1.0, 2.0], [3.0, 4.0]]  # 4 valid depths in the half ROI
    r = DepthMapRanger(pinhole(), step_px=1).estimate(BOX, frame_of(d))
    assert r.xyz_cam_m[2] == 3.0  # sorted[4 // 2], not the 2.5 of np.median


def test_auto_step_reads_every_second_pixel_for_median_and_mode_only():
    d = np.full((H, W), 2.0)
    d[75::2, 125::2] = 1.0  # the pixels the AUTO step of 2 reads, starting at the ROI corner (125, 75)
    cam = pinhole()
    for algorithm in ("median", "mode"):
        assert DepthMapRanger(cam, algorithm=algorithm).estimate(BOX, frame_of(d)).xyz_cam_m[2] == 1.0
    half = d[ROI_HALF]
    assert DepthMapRanger(cam, algorithm="mean").estimate(BOX, frame_of(d)).xyz_cam_m[2] == pytest.approx(half.mean())
    assert DepthMapRanger(cam, algorithm="max").estimate(BOX, frame_of(d)).xyz_cam_m[2] == 2.0
    # an explicit step of 1 reads them all: 625 of 2500 pixels at 1 m, so the median is 2 m
    assert DepthMapRanger(cam, algorithm="median", step_px=1).estimate(BOX, frame_of(d)).xyz_cam_m[2] == 2.0


@pytest.mark.parametrize("value_m, counted", [
    (0.100, False), (0.1004, False), (0.1006, True), (0.101, True),  # lower 100 mm: excluded, rounded to mm
    (9.999, True), (9.9994, True), (9.9996, False), (10.0, False), (12.0, False),  # upper 10000 mm
])
def test_thresholds_are_exclusive(value_m, counted):
    d = np.full((H, W), np.nan)
    d[ROI_HALF] = value_m
    r = DepthMapRanger(pinhole(), algorithm="mean").estimate(BOX, frame_of(d))
    if counted:
        assert r.ok and r.xyz_cam_m[2] == pytest.approx(round(value_m * 1000) / 1000.0, abs=1e-12)
    else:
        assert not r.ok and r.status == "no_valid_depth" and r.xyz_cam_m is None


def test_custom_thresholds_cut_the_background_out():
    d = object_in_front(10)  # 500 px at 0.8 m, 2000 px at 3 m in the half ROI
    cam = pinhole()
    assert DepthMapRanger(cam, step_px=1).estimate(BOX, frame_of(d)).xyz_cam_m[2] == 3.0
    r = DepthMapRanger(cam, step_px=1, upper_mm=2000).estimate(BOX, frame_of(d))
    assert r.xyz_cam_m[2] == 0.8


@pytest.mark.parametrize("fill", [np.nan, 0.0, np.inf, -1.0])
def test_no_valid_depth(fill):
    d = np.full((H, W), 1.0)
    d[ROI_HALF] = fill
    r = DepthMapRanger(pinhole()).estimate(BOX, frame_of(d))
    assert r.status == "no_valid_depth" and not r.ok


def test_mode_bins_integer_millimetres_and_ties_go_to_the_nearer_depth():
    d = np.full((H, W), np.nan)
    # 3 pixels at 1.0002-1.0004 m (all 1000 mm), 3 at 1.500 m, 2 at 0.9 m
    vals = [1.0002, 1.0003, 1.0004, 1.5, 1.5, 1.5, 0.9, 0.9]
    d[75, 125:133] = vals
    r = DepthMapRanger(pinhole(), algorithm="mode", step_px=1).estimate(BOX, frame_of(d))
    assert r.xyz_cam_m[2] == 1.0  # tie of 3 against 3: the smaller depth


def test_sigma_from_the_spread_plus_the_floor():
    rng = np.random.default_rng(5)
    d = (2.0 + rng.normal(0.0, 0.02, (H, W))).astype(np.float32)
    r = DepthMapRanger(pinhole(), step_px=1, sigma_floor_rel=0.005).estimate(BOX, frame_of(d))
    v = np.rint(d[ROI_HALF].astype(np.float64).ravel() * 1000) / 1000
    mad = np.median(np.abs(v - np.median(v)))
    z = device_median(v)
    sigma_z = math.hypot(1.4826 * mad / math.sqrt(v.size), 0.005 * z)
    ray = math.sqrt(1 + ((149.5 - 159.5) / 300.0) ** 2 + ((99.5 - 119.5) / 310.0) ** 2)
    assert r.sigma_m == pytest.approx(sigma_z * ray, rel=1e-9)
    # MIN and MAX are single extreme samples: the spread does not shrink with n
    rmin = DepthMapRanger(pinhole(), step_px=1, sigma_floor_rel=0.0, algorithm="min").estimate(BOX, frame_of(d))
    assert rmin.sigma_m == pytest.approx(1.4826 * mad * ray, rel=1e-9)


@pytest.mark.parametrize("box, rows, cols", [
    # cut by the left and top borders: the device clamps to 0
    ((-40.0, -30.0, 20.0, 30.0), slice(0, 15), slice(0, 5)),
    # cut by the right and bottom borders: clamped to w, h
    ((300.0, 220.0, 360.0, 280.0), slice(235, 240), slice(315, 320)),
    # a box smaller than a pixel after scaling still reads the pixel it truncates to, or nothing
    ((10.2, 10.2, 10.8, 10.8), slice(10, 11), slice(10, 11)),
    ((10.0, 10.0, 10.2, 10.2), slice(10, 10), slice(10, 10)),
])
def test_roi_at_the_border_and_tiny_boxes(box, rows, cols):
    d = np.arange(H * W, dtype=np.float64).reshape(H, W) * 1e-3 + 0.2  # unique mm per pixel
    r = DepthMapRanger(pinhole(), algorithm="max", upper_mm=100000).estimate(np.array(box), frame_of(d))
    patch = d[rows, cols]
    if patch.size == 0:
        assert r.status == "no_valid_depth"
    else:
        assert r.xyz_cam_m[2] == pytest.approx(np.rint(patch.max() * 1000) / 1000, abs=1e-12)
        rmin = DepthMapRanger(pinhole(), algorithm="min", upper_mm=100000).estimate(np.array(box), frame_of(d))
        assert rmin.xyz_cam_m[2] == pytest.approx(np.rint(patch.min() * 1000) / 1000, abs=1e-12)


def test_xy_through_the_lens_distortion():
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    cam = CameraModel(K, np.array([-0.3, 0.08, 0.0, 0.0, 0.0]), (W, H))
    p = np.array([0.25, -0.12, 1.5])
    uv = cam.project(p[None])[0]  # OpenCV's projectPoints: the independent forward model
    box = np.array([uv[0] - 10, uv[1] - 8, uv[0] + 10, uv[1] + 8])
    r = DepthMapRanger(cam).estimate(box, frame_of(np.full((H, W), p[2])))
    np.testing.assert_allclose(r.xyz_cam_m, p, atol=1e-6)
    assert r.range_m == pytest.approx(np.linalg.norm(p), rel=1e-6)


def test_no_depth_in_the_frame_and_bad_inputs():
    cam = pinhole()
    rg = DepthMapRanger(cam)
    assert rg.estimate(BOX, None).status == "no_depth"
    assert rg.estimate(BOX, Frame(image=np.zeros((H, W, 3), np.uint8), t_mono_ns=0, seq=0)).status == "no_depth"
    assert rg.estimate(np.array([5.0, 5.0, 5.0, 9.0]), frame_of(np.ones((H, W)))).status == "degenerate"
    bad = Frame(image=np.zeros((H, W, 3), np.uint8), t_mono_ns=0, seq=0, depth_m=np.ones((H // 2, W // 2), np.float32))
    with pytest.raises(CalibrationError, match="aligned"):
        rg.estimate(BOX, bad)
    other = Frame(image=np.zeros((H // 2, W // 2, 3), np.uint8), t_mono_ns=0, seq=0,
                  depth_m=np.ones((H // 2, W // 2), np.float32))
    with pytest.raises(CalibrationError, match="scaled_to"):
        rg.estimate(BOX, other)


def test_caller_arrays_are_not_changed():
    d = object_in_front(20).astype(np.float32)
    d[80, 130] = np.nan
    before = d.copy()
    box = BOX.copy()
    DepthMapRanger(pinhole()).estimate(box, frame_of(d))
    np.testing.assert_array_equal(d, before)
    np.testing.assert_array_equal(box, BOX)


@pytest.mark.parametrize("kwargs, match", [
    ({"scale_factor": 0.0}, "scale_factor"),
    ({"scale_factor": 1.5}, "scale_factor"),
    ({"lower_mm": -1}, "lower_mm"),
    ({"lower_mm": 100.5}, "whole"),
    ({"lower_mm": 500, "upper_mm": 500}, "greater"),
    ({"algorithm": "average2"}, "algorithm"),
    ({"step_px": 0}, "step_px"),
    ({"sigma_floor_rel": -0.1}, "sigma_floor_rel"),
    ({"min_valid_px": 0}, "min_valid_px"),
])
def test_bad_settings_are_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        DepthMapRanger(pinhole(), **kwargs)


def test_min_valid_px():
    d = np.full((H, W), np.nan)
    d[75, 125:130] = 1.0  # 5 valid depths
    cam = pinhole()
    assert DepthMapRanger(cam, step_px=1, min_valid_px=5).estimate(BOX, frame_of(d)).ok
    assert DepthMapRanger(cam, step_px=1, min_valid_px=6).estimate(BOX, frame_of(d)).status == "no_valid_depth"


@pytest.mark.parametrize("entry", [
    SimpleNamespace(method=("depth_map",), depth_map=SimpleNamespace(scale_factor=0.3, lower_mm=200, upper_mm=5000,
                                                                     algorithm="MODE", step_px=None)),
    SimpleNamespace(method=("depth_map",), depth_map={"scale_factor": 0.3, "lower_mm": 200, "upper_mm": 5000, "algorithm": "mode"}),
    SimpleNamespace(method=("depth_map",), scale_factor=0.3, lower_mm=200, upper_mm=5000, algorithm="mode"),
    {"method": "depth_map", "scale_factor": 0.3, "lower_mm": 200, "upper_mm": 5000, "algorithm": "mode"},
])
def test_build_from_config_entry(entry):
    r = build_depth_map_ranger(entry, pinhole())
    assert (r.scale_factor, r.lower_mm, r.upper_mm, r.algorithm, r.step_px) == (0.3, 200, 5000, "mode", None)


def test_build_defaults():
    r = build_depth_map_ranger(SimpleNamespace(method=("depth_map",)), pinhole())
    assert (r.scale_factor, r.lower_mm, r.upper_mm, r.algorithm) == (0.5, 100, 10000, "median")


def test_simulated_tomatoes_range_to_their_front_surface():
    """Depth from the simulator's ground-truth disparity (Z = f·B/d): the median depth of the
    inner half of an unhidden tomato's box lies on its front cap, between the centre's depth
    minus the radius and the centre's depth."""
    import sim

    cam = CameraModel.from_fov(W, H, 70)
    baseline_m = 0.06
    checked = 0
    for seed in (1, 2):
        scene = sim.make_scene("greenhouse", seed, cam, sim.default_mount("greenhouse"))
        left, _, disp, truths = scene.render_stereo(baseline_m, 0.0, noise=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(disp > 0, cam.fx * baseline_m / disp, np.nan).astype(np.float32)
        frame = Frame(image=left, t_mono_ns=0, seq=0, depth_m=depth)
        ranger = DepthMapRanger(cam)
        for t in truths:
            if t.class_name != "tomato" or t.box_xyxy is None or t.visible_fraction < 0.99:
                continue
            x1, y1, x2, y2 = t.box_xyxy
            if x1 < 1 or y1 < 1 or x2 > W - 2 or y2 > H - 2 or x2 - x1 < 8:
                continue
            r = ranger.estimate(np.array(t.box_xyxy), frame)
            zc = t.centre_cam_m[2]
            radius = t.size_m[0] / 2
            assert r.ok, t
            assert zc - radius - 2e-3 <= r.xyz_cam_m[2] <= zc, (r, t)
            # X, Y: the ray through the box centre at the measured depth points at the centre
            np.testing.assert_allclose(np.array(r.xyz_cam_m[:2]) / r.xyz_cam_m[2],
                                       np.array(t.centre_cam_m[:2]) / zc, atol=0.01)
            checked += 1
    assert checked >= 5
