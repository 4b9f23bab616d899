"""The PNG reports: sizes, and the geometry they draw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.calibration import report
from edge.calibration.chessboard import Board
from edge.calibration.ground import calibrate_ground
from edge.camera_model import CameraModel, MountPose
from tests.edge.calibration.sim_boards import floor_board_pose, render_views

ORANGE = np.array([0, 140, 255])
RED = np.array([40, 40, 220])
BLUE = np.array([200, 120, 30])


def _colour_mask(img, bgr, tol=40):
    return np.all(np.abs(img.astype(int) - bgr) < tol, axis=2)


@pytest.mark.parametrize("pitch_deg, ahead_m", [(12.0, 1.4), (25.0, 0.9)])
def test_ground_report_draws_the_horizon_where_a_pinhole_puts_it(pitch_deg, ahead_m, tmp_path):
    cam = CameraModel(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5), (640, 480))
    board = Board(9, 6, 0.05)
    mount = MountPose(0, 0, 0.6, 0.0, pitch_deg, 0.0)
    R, t = floor_board_pose(mount, board.pattern_size, board.square_m, ahead_m)
    imgs, _ = render_views(cam, [(R, t)], board.pattern_size, board.square_m)
    res = calibrate_ground(imgs[0], board, cam)
    out = report.ground_report(res, imgs[0], cam)
    assert out.shape == imgs[0].shape
    # The floor's horizon of a camera pitched down by p lies f·tan(p) above the principal point.
    expected_row = 239.5 - 500.0 * math.tan(math.radians(pitch_deg))
    rows = np.flatnonzero(_colour_mask(out[:, 500:600], ORANGE).any(axis=1))
    assert rows.size and abs(float(np.median(rows)) - expected_row) < 3.0
    p = report.write_png(tmp_path / "sub" / "g.png", out)
    assert p.is_file()


def test_row_curve_report_draws_samples_and_fit():
    rows = np.linspace(250, 470, 8)
    dist = 900.0 * np.exp(-0.025 * rows) + 1.0
    img = report.row_curve_report(rows, dist, lambda v: 900.0 * np.exp(-0.025 * np.asarray(v)) + 1.0, "t", (250, 470), (720, 460))
    assert img.shape == (460, 720, 3)
    assert _colour_mask(img, RED).sum() > 8 * 20  # eight filled dots, twice (curve and residuals)
    assert _colour_mask(img, BLUE).sum() > 300  # the fitted line


def test_intrinsics_report_marks_uncovered_regions(real_stereo):
    res = real_stereo.left_intrinsics
    img = report.intrinsics_report(res)
    assert img.shape[1] == 520 + 360 and img.shape[0] >= 390
    assert res.coverage.missing  # the OpenCV sample leaves the left of the image empty


def test_stereo_report_is_the_rectified_pair(real_stereo, sample_files):
    import cv2

    left, right = sample_files
    img = report.stereo_report(real_stereo, cv2.imread(left[0]), cv2.imread(right[0]))
    assert img.shape == (480, 1280, 3)
