"""Calibration on chessboard photos rendered by the simulator through a known camera (with
strong distortion) and known poses: the recovered values are checked against that truth."""

from __future__ import annotations

import numpy as np
import pytest

from edge.calibration.chessboard import Board
from edge.calibration.ground import calibrate_ground
from edge.calibration.intrinsics import calibrate_intrinsics
from edge.camera_model import MountPose
from tests.edge.calibration.sim_boards import TRUE_CAMERA, calibration_poses, corner_rms_to_truth, floor_board_pose, render_views

BOARD = Board(9, 6, 0.025)


@pytest.fixture(scope="module")
def sim_views():
    poses = calibration_poses(TRUE_CAMERA, BOARD.pattern_size, BOARD.square_m, n=15)
    return render_views(TRUE_CAMERA, poses, BOARD.pattern_size, BOARD.square_m)


@pytest.fixture(scope="module")
def sim_result(sim_views):
    images, _ = sim_views
    return calibrate_intrinsics(images, BOARD)


@pytest.mark.parametrize("name, index", [("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))])
def test_intrinsics_recovered_within_half_a_percent(sim_result, name, index):
    assert len(sim_result.views) == 15
    assert sim_result.K[index] == pytest.approx(TRUE_CAMERA.K[index], rel=0.005), name


def test_distortion_recovered_where_it_matters(sim_result):
    """The recovered lens maps rays to the same pixels as the true one (to a fraction of a pixel)
    over the area the boards covered."""
    cam = sim_result.camera
    xs, ys = np.meshgrid(np.linspace(-0.45, 0.45, 9), np.linspace(-0.35, 0.35, 7))
    pts = np.column_stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    err = np.linalg.norm(cam.project(pts) - TRUE_CAMERA.project(pts), axis=1)
    assert float(np.max(err)) < 1.0
    assert sim_result.rms_px < 0.3


def test_detected_corners_match_the_rendered_truth(sim_result, sim_views):
    _, truth = sim_views
    for view, c in zip(sim_result.views, truth):
        assert corner_rms_to_truth(view.corners_px, c) < 0.2


def test_fisheye_model_runs_and_writes_its_model(sim_views):
    images, _ = sim_views
    res = calibrate_intrinsics(images[:10], BOARD, fisheye=True)
    d = res.to_dict()
    assert d["model"] == "fisheye" and len(d["dist_coeffs"]) == 4
    # A different lens model, so only loosely the same focal length.
    assert res.K[0, 0] == pytest.approx(TRUE_CAMERA.fx, rel=0.05)
    assert res.rms_px < 0.5


MOUNTS = [
    # mount, square (m), board centre ahead of the camera's foot (m)
    (MountPose(0.1, 0.0, 0.6, 2.0, 30.0, 0.0), 0.05, 0.8),
    (MountPose(0.0, 0.0, 1.0, -3.0, 40.0, 5.0), 0.07, 1.0),
    (MountPose(0.0, 0.0, 0.35, 0.0, 15.0, 0.0), 0.04, 0.9),
    (MountPose(0.0, 0.1, 0.8, 4.0, 55.0, -10.0), 0.05, 0.5),
]


@pytest.mark.parametrize("mount, square_m, ahead_m", MOUNTS)
def test_floor_pose_recovered(mount, square_m, ahead_m):
    board = Board(9, 6, square_m)
    R, t = floor_board_pose(mount, board.pattern_size, square_m, ahead_m, board_yaw_deg=10.0)
    img, _ = render_views(TRUE_CAMERA, [(R, t)], board.pattern_size, square_m)
    res = calibrate_ground(img[0], board, TRUE_CAMERA, x_m=mount.x_m, y_m=mount.y_m, yaw_deg=mount.yaw_deg)
    assert res.mount.z_m == pytest.approx(mount.z_m, abs=0.01)
    assert res.mount.pitch_deg == pytest.approx(mount.pitch_deg, abs=0.3)
    assert res.mount.roll_deg == pytest.approx(mount.roll_deg, abs=0.3)
    assert (res.mount.x_m, res.mount.y_m, res.mount.yaw_deg) == (mount.x_m, mount.y_m, mount.yaw_deg)
    # The board's x axis points along robot y turned by 10 deg, minus the camera's yaw; the
    # corner order may start at either end, so modulo 180 deg.
    expected = 90.0 + 10.0 - mount.yaw_deg
    assert (res.board_yaw_deg - expected + 90.0) % 180.0 - 90.0 == pytest.approx(0.0, abs=0.5)
    # The recovered mount puts the floor through the board: every corner at robot z = 0.
    corners_cam = (board.object_points().astype(float) @ R.T) + t
    assert np.abs(res.mount.cam_to_robot(corners_cam)[:, 2]).max() < 0.01


def test_fisheye_files_are_refused_at_run_time(sim_views):
    from edge.camera_model import CameraModel
    from edge.errors import CalibrationError

    images, _ = sim_views
    d = calibrate_intrinsics(images[:5], BOARD, fisheye=True).to_dict()
    with pytest.raises(CalibrationError, match="fisheye"):
        CameraModel.from_dict(d)
