"""Calibration of OpenCV's real stereo sample (13 pairs, 9x6 corners, square = 1 unit) against
the reference figures in ../shared/data/README.md."""

from __future__ import annotations

from types import SimpleNamespace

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


@pytest.mark.parametrize(
    "T, swapped",
    [
        ((-3.33, 0.04, 0.01), False),  # the sample's rig: right camera to the right
        ((3.33, -0.03, 0.01), True),  # the same rig with --left and --right swapped
        ((0.4, -3.3, 0.0), False),  # a vertical rig leaning a little: |T_y| > |T_x|, not flagged
        ((0.4, 3.3, 0.0), False),
    ],
)
def test_swapped_left_right_is_refused_on_a_horizontal_rig_only(T, swapped):
    from edge.calibration.stereo import _check_left_right
    from edge.errors import CalibrationError

    if swapped:
        with pytest.raises(CalibrationError, match="the left and right images look swapped: T_x is \\+3.33"):
            _check_left_right(np.array(T))
    else:
        _check_left_right(np.array(T))


@pytest.mark.parametrize(
    "rms, epipolar, refused",
    [(0.2, 0.1, False), (2.0, 3.0, False), (5.0, 5.0, False), (5.5, 0.3, True), (0.3, 6.0, True), (0.3, float("nan"), True)],
)
def test_stereo_fit_over_the_limits_is_refused(rms, epipolar, refused):
    """Moderate values pass here (and are warned about); over 5 px RMS or 5 px mean epipolar error, refused."""
    from edge.calibration.stereo import MAX_EPIPOLAR_PX, MAX_RMS_PX, _check_fit
    from edge.errors import CalibrationError

    assert MAX_RMS_PX == MAX_EPIPOLAR_PX == 5.0
    pairs = [(SimpleNamespace(name="left01.jpg"), SimpleNamespace(name="right01.jpg"))]
    if refused:
        with pytest.raises(CalibrationError, match="fit no one rig. Most likely the pairs are mismatched"):
            _check_fit(rms, epipolar, pairs)
    else:
        _check_fit(rms, epipolar, pairs)


@pytest.mark.parametrize(
    "names, mixed",
    [
        (["left01.jpg", "left02.jpg"], False),
        (["img1.png", "img2.png"], False),
        (["LEFT_1.png", "Right_1.png"], True),
        (["cam/left01.jpg", "right01.jpg", "x.jpg"], True),
    ],
)
def test_mixed_left_right_names_are_warned_about(names, mixed):
    from edge.calibration.intrinsics import mixed_cameras_warning

    w = mixed_cameras_warning([n.rsplit("/", 1)[-1] for n in names])
    assert (w is not None) == mixed
    if mixed:
        assert w.startswith("the images mix left* and right* files") and "one calibration needs one camera's images" in w



def test_squares_counted_instead_of_inner_corners_are_named_with_the_board_to_give(sample_files):
    # the shared board has 10 x 7 squares, 9 x 6 inner corners: --board 10x7 finds it nowhere,
    # and the error says what --board counts and what to give
    from edge.calibration.chessboard import Board
    from edge.calibration.intrinsics import calibrate_intrinsics
    from edge.errors import CalibrationError

    with pytest.raises(CalibrationError) as exc:
        calibrate_intrinsics(sample_files[0][:4], Board(10, 7, 0.025))
    assert "--board counts the inner corners" in str(exc.value) and "is --board 9x6" in str(exc.value)
    with pytest.raises(CalibrationError) as exc:  # too few images of the right board: no such hint
        calibrate_intrinsics(sample_files[0][:2], Board(9, 6, 0.025))
    assert "inner corners, where" not in str(exc.value)
