"""Chessboard photos rendered by the simulator through a known camera and pose: the truth the
calibration tests recover."""

from __future__ import annotations

import math

import numpy as np

from edge.camera_model import CameraModel, MountPose
from sim import render_chessboard
from sim.chessboard import calibration_poses, rodrigues  # noqa: F401 (the tests import them from here)

# A wide-ish 640x480 camera with strong barrel distortion, principal point off centre.
TRUE_CAMERA = CameraModel(
    np.array([[520.0, 0.0, 322.6], [0.0, 517.0, 236.8], [0.0, 0.0, 1.0]]),
    np.array([-0.28, 0.09, 0.0012, -0.0009, -0.012]),
    (640, 480),
)


def render_views(camera: CameraModel, poses, cols_rows, square_m):
    """Images and true corner pixels of each pose."""
    images, corners = [], []
    for R, t in poses:
        img, c = render_chessboard(camera, (R, t), cols_rows, square_m, supersample=3)
        images.append(img)
        corners.append(c)
    return images, corners


def floor_board_pose(mount: MountPose, cols_rows, square_m, ahead_m: float, board_yaw_deg: float = 10.0):
    """The pose (R, t) in the camera frame of a board lying face up on the floor, centred
    ``ahead_m`` in front of the camera's foot, its x axis turned ``board_yaw_deg`` from the robot's
    y axis."""
    cols, rows = cols_rows
    a = math.radians(board_yaw_deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    # board x -> robot y (left), board y -> robot x (forward), board z -> down into the floor
    R_robot_board = Rz @ np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    centre = np.array([(cols - 1) / 2 * square_m, (rows - 1) / 2 * square_m, 0.0])
    heading = np.array([math.cos(math.radians(mount.yaw_deg)), math.sin(math.radians(mount.yaw_deg)), 0.0])
    t_robot = np.array([mount.x_m, mount.y_m, 0.0]) + ahead_m * heading - R_robot_board @ centre
    R_cam_board = mount.R_robot_cam.T @ R_robot_board
    t_cam = mount.robot_to_cam(t_robot)
    return R_cam_board, t_cam


def corner_rms_to_truth(detected: np.ndarray, truth: np.ndarray) -> float:
    """RMS distance (px) of a view's detected corners from the rendered truth, in whichever of
    the two directions the detector listed them (it may start from the opposite corner)."""
    d = np.asarray(detected, dtype=np.float64)
    if np.linalg.norm(d[0] - truth[0]) > np.linalg.norm(d[-1] - truth[0]):
        d = d[::-1]
    return float(np.sqrt(np.mean(np.sum((d - truth) ** 2, axis=1))))
