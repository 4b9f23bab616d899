"""ChArUco calibration on boards rendered through a known distorted camera (an inverse-mapped
textured plane, tests/edge/calibration/charuco_render.py): full and partial views, the
rejections, stereo on shared corner ids, and the command line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from edge.calibration.charuco import CharucoBoard, detect_charuco
from edge.calibration.chessboard import BoardView, RejectedView, matched_corners
from edge.calibration.intrinsics import calibrate_intrinsics
from edge.camera_model import CameraModel
from edge.errors import ConfigError
from tests.edge.calibration.charuco_render import render_charuco, true_corners_px
from tests.edge.calibration.sim_boards import TRUE_CAMERA, calibration_poses, rodrigues

BOARD = CharucoBoard(10, 7, 0.03, 0.022, "DICT_4X4_50")
N_FULL = 8
# where the board's centre is put (fractions of the image): on an edge or a corner, so part of
# the board falls outside the image
PARTIAL_CENTRES = [(0.02, 0.5), (0.97, 0.25), (0.5, 0.97), (0.06, 0.06), (0.92, 0.92)]


def _poses():
    w, h = TRUE_CAMERA.image_size_wh
    inner = calibration_poses(TRUE_CAMERA, (BOARD.cols, BOARD.rows), BOARD.square_m, n=N_FULL)
    # calibration_poses puts the first inner corner at the origin; ChArUco's origin is the
    # board's outer corner, one square before it on both axes
    first = np.array([BOARD.square_m, BOARD.square_m, 0.0])
    full = [(R, t - R @ first) for R, t in inner]
    centre = np.array([BOARD.size_m[0] / 2, BOARD.size_m[1] / 2, 0.0])
    partial = []
    for (R, t), (fu, fv) in zip(full[::2] + full[1::2], PARTIAL_CENTRES):
        c = R @ centre + t
        target = np.array([(fu * w - TRUE_CAMERA.cx) / TRUE_CAMERA.fx, (fv * h - TRUE_CAMERA.cy) / TRUE_CAMERA.fy, 1.0]) * c[2]
        partial.append((R, t + target - c))
    return full + partial


@pytest.fixture(scope="module")
def charuco_views():
    poses = _poses()
    names = [f"full{i}" for i in range(N_FULL)] + [f"part{i}" for i in range(len(PARTIAL_CENTRES))]
    images = [render_charuco(TRUE_CAMERA, BOARD, p) for p in poses]
    return names, poses, images


@pytest.fixture(scope="module")
def charuco_result(charuco_views):
    names, _, images = charuco_views
    return calibrate_intrinsics(images, BOARD, names=names)


@pytest.mark.parametrize("name, index", [("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))])
def test_intrinsics_recovered_within_half_a_percent(charuco_result, name, index):
    assert charuco_result.K[index] == pytest.approx(TRUE_CAMERA.K[index], rel=0.005), name
    assert charuco_result.rms_px < 0.3


def test_partial_views_are_used(charuco_result, charuco_views):
    names, _, _ = charuco_views
    assert not charuco_result.rejected
    assert [v.name for v in charuco_result.views] == names
    for v in charuco_result.views:
        n = len(v.ids)
        if v.name.startswith("part"):
            assert BOARD.min_corners <= n < BOARD.n_corners * 0.7, (v.name, n)
        assert np.all(np.diff(v.ids) > 0) and v.ids.max() < BOARD.n_corners
    d = charuco_result.to_dict()
    assert d["source"] == "charuco" and d["board"]["squares_x_y"] == [10, 7]
    assert set(d["per_view_errors_px"]) == set(names)


def test_detected_corners_match_the_rendered_truth_by_id(charuco_result, charuco_views):
    _, poses, _ = charuco_views
    sq = []
    for v, pose in zip(charuco_result.views, poses):
        truth = true_corners_px(TRUE_CAMERA, BOARD, pose)[v.ids]
        sq.append(np.sum((v.corners_px - truth) ** 2, axis=1))
    assert float(np.sqrt(np.mean(np.concatenate(sq)))) < 0.2


@pytest.mark.parametrize("squares, legacy", [((10, 7), False), ((5, 4), False), ((6, 6), True), ((7, 5), True)])
def test_object_points_are_opencvs_corner_positions(squares, legacy):
    b = CharucoBoard(*squares, 0.04, 0.03, "DICT_5X5_100", legacy_pattern=legacy)
    np.testing.assert_allclose(b.object_points(), b.cv_board().getChessboardCorners(), atol=1e-7)


def test_printed_board_image_is_detected_whole():
    img = BOARD.image(px_per_square=60, margin_px=30)
    assert img.shape == (7 * 60 + 60, 10 * 60 + 60)
    view = detect_charuco(img, BOARD)
    assert isinstance(view, BoardView) and len(view.ids) == BOARD.n_corners


def _rejection(kind: str) -> np.ndarray:
    w, h = TRUE_CAMERA.image_size_wh
    if kind == "blank":
        return np.full((h, w), 120, np.uint8)
    R, t = _poses()[0]
    if kind == "corner_only":  # a sliver of the board, at the top-left corner of the image
        c = R @ np.array([BOARD.size_m[0] - 1.3 * BOARD.square_m, BOARD.size_m[1] - 1.3 * BOARD.square_m, 0.0]) + t
        target = np.array([(10 - TRUE_CAMERA.cx) / TRUE_CAMERA.fx, (10 - TRUE_CAMERA.cy) / TRUE_CAMERA.fy, 1.0]) * c[2]
        return render_charuco(TRUE_CAMERA, BOARD, (R, t + target - c))
    other = CharucoBoard(10, 7, 0.03, 0.022, "DICT_6X6_250")
    return render_charuco(TRUE_CAMERA, other, (R, t))


@pytest.mark.parametrize(
    "kind, reason",
    [("blank", "board not found"), ("corner_only", "too few corners"), ("other_dictionary", "no DICT_4X4_50 markers")],
)
def test_views_rejected_with_their_reason(kind, reason):
    res = detect_charuco(_rejection(kind), BOARD, name=kind)
    assert isinstance(res, RejectedView) and res.name == kind
    assert reason in res.reason


# ----- stereo ------------------------------------------------------------------------------------

R_LR = rodrigues([0.004, -0.03, 0.008])  # x_right = R_LR·x_left + T_LR
T_LR = np.array([-0.065, 0.0015, 0.002])
STEREO_VIEWS = [0, 2, 3, 5, 6, 8, 9, 11]  # full views and partial ones


def test_stereo_uses_the_corners_both_cameras_see(charuco_views, charuco_result):
    from edge.calibration.stereo import calibrate_stereo

    names, poses, images = charuco_views
    right = [render_charuco(TRUE_CAMERA, BOARD, (R_LR @ poses[i][0], R_LR @ poses[i][1] + T_LR)) for i in STEREO_VIEWS]
    left = [images[i] for i in STEREO_VIEWS]
    lnames = [names[i] for i in STEREO_VIEWS]
    res = calibrate_stereo(left, right, BOARD, left_camera=charuco_result.camera, right_camera=charuco_result.camera,
                           left_names=lnames, right_names=[f"r_{n}" for n in lnames])
    assert res.baseline_m == pytest.approx(float(np.linalg.norm(T_LR)), rel=0.005)
    np.testing.assert_allclose(res.T, T_LR, atol=0.002)
    assert res.epipolar_error_px < 0.25
    assert res.to_dict()["source"] == "charuco_stereo"
    assert any(n.startswith("part") for n, _ in res.pair_names)


def test_matched_corners_keeps_the_shared_ids():
    a = BoardView("a", np.arange(10, dtype=np.float32).reshape(5, 2), (640, 480), 100.0, np.array([1, 3, 4, 7, 9]))
    b = BoardView("b", 10 + np.arange(8, dtype=np.float32).reshape(4, 2), (640, 480), 100.0, np.array([0, 3, 7, 9]))
    obj, pa, pb = matched_corners(BOARD, a, b)
    np.testing.assert_array_equal(obj, BOARD.object_points()[[3, 7, 9]])
    np.testing.assert_array_equal(pa, a.corners_px[[1, 3, 4]])
    np.testing.assert_array_equal(pb, b.corners_px[[1, 2, 3]])


# ----- the board and the command line ---------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(squares_x=2, squares_y=5), "at least 3x3"),
        (dict(marker_m=0.03), "smaller than the square"),
        (dict(dictionary="DICT_9X9_1"), "unknown ArUco dictionary"),
        (dict(squares_x=12, squares_y=10), "needs 60 markers"),
    ],
)
def test_bad_boards_are_refused(kwargs, match):
    args = dict(squares_x=10, squares_y=7, square_m=0.03, marker_m=0.022, dictionary="DICT_4X4_50") | kwargs
    with pytest.raises(ConfigError, match=match):
        CharucoBoard(**args)


def test_intrinsics_command_with_a_charuco_board(charuco_views, tmp_path, capsys):
    from edge.cli import main

    names, _, images = charuco_views
    for n, img in zip(names, images):
        cv2.imwrite(str(tmp_path / f"{n}.png"), img)
    out, rep = tmp_path / "cam.yaml", tmp_path / "report.png"
    rc = main(["calibrate", "intrinsics", "--images", str(tmp_path / "*.png"), "--charuco", "10x7", "--square", "0.03",
               "--marker", "0.022", "--dict", "4x4_50", "--out", str(out), "--report", str(rep)])
    text = capsys.readouterr().out
    assert rc == 0 and "13 views (0 rejected)" in text
    cam = CameraModel.from_yaml(out)
    assert cam.fx == pytest.approx(TRUE_CAMERA.fx, rel=0.005)
    d = yaml.safe_load(out.read_text())
    assert d["board"]["dictionary"] == "DICT_4X4_50" and d["board"]["marker_m"] == pytest.approx(0.022)
    assert cv2.imread(str(rep)) is not None


@pytest.mark.parametrize(
    "extra, reason",
    [
        (["--charuco", "10x7"], "--marker"),
        (["--charuco", "10x7", "--marker", "0.02", "--board", "9x6"], "give one"),
        (["--marker", "0.02"], "only for a ChArUco board"),
        (["--charuco", "10by7", "--marker", "0.02"], "SQUARES_XxSQUARES_Y"),
        (["--charuco", "10x7", "--marker", "0.02", "--dict", "nope"], "unknown ArUco dictionary"),
    ],
)
def test_charuco_command_line_errors_exit_2(extra, reason, tmp_path, capsys):
    from edge.cli import main

    rc = main(["calibrate", "intrinsics", "--images", str(tmp_path / "*.png"), "--square", "0.03", "--out", str(tmp_path / "x.yaml")] + extra)
    assert rc == 2 and reason in capsys.readouterr().err
