"""Calibration of OpenCV's real stereo sample (13 pairs, 9x6 corners, square = 1 unit) against
the reference figures in ../shared/data/README.md."""

from __future__ import annotations

import numpy as np
import pytest

from edge.calibration.chessboard import detect_board
from edge.camera_model import CameraModel

# Reference: OpenCV 5.1, findChessboardCorners + cornerSubPix (data README).
REFERENCE = {"left": (536.07, 536.02, 342.37, 235.54), "right": (542.36, 541.62, 328.32, 246.95)}
REFERENCE_BASELINE = 3.345


@pytest.mark.parametrize("side", ["left", "right"])
def test_intrinsics_match_the_reference(real_stereo, side):
    res = real_stereo.left_intrinsics if side == "left" else real_stereo.right_intrinsics
    fx, fy, cx, cy = REFERENCE[side]
    assert len(res.views) == 13 and not res.rejected
    assert res.K[0, 0] == pytest.approx(fx, rel=0.01)
    assert res.K[1, 1] == pytest.approx(fy, rel=0.01)
    assert res.K[0, 2] == pytest.approx(cx, rel=0.01)
    assert res.K[1, 2] == pytest.approx(cy, rel=0.01)
    assert res.rms_px <= 0.5
    assert len(res.per_view_errors_px) == 13
    # The RMS over all corners is the root of the mean of the squared per-view RMS values.
    assert np.sqrt(np.mean(np.square(res.per_view_errors_px))) == pytest.approx(res.rms_px, rel=1e-3)


def test_stereo_matches_the_reference(real_stereo):
    assert len(real_stereo.pair_names) == 13
    assert real_stereo.baseline_m == pytest.approx(REFERENCE_BASELINE, rel=0.01)
    assert real_stereo.epipolar_error_px < 0.5
    assert real_stereo.rms_px <= 0.5
    assert real_stereo.rotation_deg < 2.0  # R close to identity
    assert abs(real_stereo.T[0]) > 10 * np.hypot(real_stereo.T[1], real_stereo.T[2])  # side by side


def test_rectified_images_put_corners_on_the_same_rows(real_stereo, sample_files, sample_board):
    """Independent of the point mapping: rectify the images themselves and find the board again."""
    import cv2

    (lx, ly), (rx, ry) = real_stereo.rectify_maps()
    left, right = sample_files
    diffs = []
    for lf, rf in list(zip(left, right))[:4]:
        lr = cv2.remap(cv2.imread(lf, cv2.IMREAD_GRAYSCALE), lx, ly, cv2.INTER_LINEAR)
        rr = cv2.remap(cv2.imread(rf, cv2.IMREAD_GRAYSCALE), rx, ry, cv2.INTER_LINEAR)
        vl, vr = detect_board(lr, sample_board), detect_board(rr, sample_board)
        if not (hasattr(vl, "corners_px") and hasattr(vr, "corners_px")):
            continue
        cl, cr = vl.corners_px, vr.corners_px
        if np.linalg.norm(cl[0] - cr[0]) > np.linalg.norm(cl[0] - cr[-1]):
            cr = cr[::-1]
        diffs.append(np.abs(cl[:, 1] - cr[:, 1]))
    assert len(diffs) >= 3
    assert float(np.mean(np.concatenate(diffs))) < 0.5


def test_yaml_dicts_load_as_camera_models(real_stereo):
    left = CameraModel.from_dict(real_stereo.to_dict())
    np.testing.assert_allclose(left.K, real_stereo.left.K)
    intr = real_stereo.left_intrinsics.to_dict()
    cam = CameraModel.from_dict(intr)
    np.testing.assert_allclose(cam.dist, real_stereo.left_intrinsics.dist)
    assert intr["image_size_wh"] == [640, 480]
    assert set(intr["per_view_errors_px"]) == {f"left{i:02d}.jpg" for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)}
    d = real_stereo.to_dict()
    assert np.array(d["P2"]).shape == (3, 4) and np.array(d["Q"]).shape == (4, 4)
    assert d["baseline_m"] == pytest.approx(np.linalg.norm(d["T"]), rel=1e-5)


def test_one_cameras_images_on_both_sides_are_refused_not_a_zero_baseline(sample_files, sample_board):
    from edge.calibration.stereo import calibrate_stereo
    from edge.errors import CalibrationError

    left, _ = sample_files
    with pytest.raises(CalibrationError, match="baseline comes out .*the same images on both sides"):
        calibrate_stereo(left[:5], left[:5], sample_board)


@pytest.mark.parametrize("alpha", [-0.1, 2.0])
def test_stereo_alpha_outside_0_1_is_refused_before_any_work(alpha, sample_board):
    from edge.calibration.stereo import calibrate_stereo
    from edge.errors import ConfigError

    with pytest.raises(ConfigError, match="--alpha: must be in 0..1"):
        calibrate_stereo(["/nonexistent.png"], ["/nonexistent.png"], sample_board, alpha=alpha)
