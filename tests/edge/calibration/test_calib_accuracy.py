"""Intrinsic calibration on simulated photos of a 9x6 board through a known 800x600 camera
with tangential distortion (blur and noise per view): every intrinsic within 0.2 % of the truth,
and an RMS no worse than the plain OpenCV pipelines on the same images."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from edge.calibration.chessboard import Board, corner_spacing_px, detect_board
from edge.calibration.intrinsics import calibrate_from_views, calibrate_intrinsics
from sim.chessboard import CAMERA_800X600, calibration_renders
from tests.edge.calibration.sim_boards import corner_rms_to_truth

BOARD = Board(9, 6, 0.025)
TRUTH = CAMERA_800X600


@pytest.fixture(scope="module")
def renders():
    return calibration_renders(TRUTH, n=12, seed=600)


@pytest.fixture(scope="module")
def result(renders):
    return calibrate_intrinsics(renders[0], BOARD)


def _plain_rms(images, sb: bool) -> float:
    corners = []
    for g in images:
        if sb:
            ok, c = cv2.findChessboardCornersSB(g, BOARD.pattern_size, flags=cv2.CALIB_CB_ACCURACY)
        else:
            ok, c = cv2.findChessboardCorners(g, BOARD.pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            c = cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001))
        assert ok
        corners.append(c.astype(np.float32))
    rms, *_ = cv2.calibrateCamera([BOARD.object_points()] * len(corners), corners, TRUTH.image_size_wh, None, None)
    return float(rms)


@pytest.mark.parametrize("name, index", [("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))])
def test_every_intrinsic_within_0_2_percent(result, name, index):
    assert len(result.views) == 12 and not result.rejected
    assert result.K[index] == pytest.approx(TRUTH.K[index], rel=0.002), name


def test_rms_no_worse_than_plain_opencv(result, renders):
    images, _ = renders
    best_plain = min(_plain_rms(images, sb=False), _plain_rms(images, sb=True))
    assert result.rms_px <= best_plain * 1.001


def test_corners_match_the_rendered_truth(result, renders):
    _, truth = renders
    for view, c in zip(result.views, truth):
        assert corner_rms_to_truth(view.corners_px, c) < 0.15


def test_corner_spacing_is_the_local_square_size():
    # A 3x2 grid: each corner's nearest neighbour along a row or a column, worked out by hand.
    b = Board(3, 2, 1.0)
    pts = np.array([[0, 0], [10, 0], [20, 0], [0, 4], [10, 12], [20, 30]], np.float64)
    np.testing.assert_allclose(
        corner_spacing_px(pts, b), [4.0, 10.0, 10.0, 4.0, 12.0, np.hypot(10, 18)]
    )


def test_views_carry_other_estimates_of_the_same_corners(renders):
    images, truth = renders
    v = detect_board(images[0], BOARD, sb_alternative=True)
    hows = [how for how, _ in v.alternatives]
    assert len(hows) == 3 and any("SB" in h for h in hows)
    for _, c in v.alternatives:
        # Same order as corners_px, each a small fraction of a square away, and close to the truth.
        assert c.shape == v.corners_px.shape
        assert float(np.max(np.linalg.norm(c - v.corners_px, axis=1))) < 0.5
        assert corner_rms_to_truth(c, truth[0]) < 0.2
    assert detect_board(images[0], BOARD).alternatives == ()


def test_residual_vectors_show_a_bad_view(result):
    """Shift one corner of one view by 3 px: that view's residuals (in the result, its YAML
    and summary) point at it."""
    views = list(result.views)
    bent = views[4].corners_px.copy()
    bent[20] += (3.0, -2.0)
    views[4] = replace(views[4], corners_px=bent, alternatives=())
    res = calibrate_from_views(views, BOARD)
    for r, e in zip(res.residuals_px, res.per_view_errors_px):
        assert float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) == pytest.approx(e, rel=1e-6)
    d = res.to_dict()["per_view_residuals_px"][views[4].name]
    assert d["worst_corner"] == 20 and d["max"] > 2.0
    assert d["worst_dx_dy"][0] > 0 > d["worst_dx_dy"][1]
    assert int(np.argmax(res.per_view_errors_px)) == 4
    assert f"view {views[4].name}: RMS" in res.summary().splitlines()[4]
