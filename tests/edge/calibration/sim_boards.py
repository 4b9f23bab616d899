"""Chessboard photos rendered by the simulator through a known camera and pose: the truth the
calibration tests recover."""

from __future__ import annotations

import math

import numpy as np

from edge.camera_model import CameraModel, MountPose
from sim import render_chessboard

# A wide-ish 640x480 camera with strong barrel distortion, principal point off centre.
TRUE_CAMERA = CameraModel(
    np.array([[520.0, 0.0, 322.6], [0.0, 517.0, 236.8], [0.0, 0.0, 1.0]]),
    np.array([-0.28, 0.09, 0.0012, -0.0009, -0.012]),
    (640, 480),
)


def rodrigues(rvec) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (written out, not OpenCV's)."""
    r = np.asarray(rvec, dtype=np.float64)
    a = float(np.linalg.norm(r))
    if a < 1e-15:
        return np.eye(3)
    k = r / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def calibration_poses(camera: CameraModel, cols_rows: tuple[int, int], square_m: float, n: int = 15, tilt_rad: float = 0.6, seed: int = 3):
    """``n`` board poses (R, t) tilted about an axis that turns round the views, with the board
    centred on points spread over the image and fully inside it."""
    rng = np.random.default_rng(seed)
    cols, rows = cols_rows
    ys, xs = np.mgrid[0:rows, 0:cols]
    obj = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]) * square_m
    centre = np.array([(cols - 1) / 2 * square_m, (rows - 1) / 2 * square_m, 0.0])
    w, h = camera.image_size_wh
    grid = [(u, v) for v in (0.3, 0.5, 0.7) for u in (0.3, 0.5, 0.7)]
    targets = (grid + [(0.35, 0.4), (0.65, 0.6), (0.5, 0.35), (0.4, 0.6), (0.6, 0.4), (0.5, 0.5)])[:n]
    span = (cols + 1) * square_m  # the board with its margin
    z_lo = 1.6 * span * camera.fx / w
    poses = []
    for k, (fu, fv) in enumerate(targets):
        z_range = (z_lo, 1.6 * z_lo)
        for _ in range(500):
            phi = 2 * math.pi * k / n + 0.3
            rvec = [tilt_rad * math.cos(phi) + rng.uniform(-0.1, 0.1), tilt_rad * math.sin(phi) + rng.uniform(-0.1, 0.1), rng.uniform(-0.3, 0.3)]
            R = rodrigues(rvec)
            z = rng.uniform(*z_range)
            ray = np.array([(fu * w - camera.cx) / camera.fx, (fv * h - camera.cy) / camera.fy, 1.0])
            t = ray * z - R @ centre
            uv = camera.project(obj @ R.T + t)
            m = 0.06 * w
            if np.all((uv[:, 0] > m) & (uv[:, 0] < w - m) & (uv[:, 1] > m) & (uv[:, 1] < h - m)):
                break
            z_range = (z_range[0] * 1.01, z_range[1] * 1.01)
        poses.append((R, t))
    return poses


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
