"""Calibration targets: a flat chessboard rendered through a distorted camera, with its true
inner corners."""

from __future__ import annotations

import math

import cv2
import numpy as np

from edge.camera_model import CameraModel
from sim.rays import camera_rays


#: An 800x600 camera with barrel distortion, tangential terms and its principal point off centre:
#: the truth of the calibration accuracy benchmark (``benchmarks/calibration_accuracy.py``) and
#: its test.
CAMERA_800X600 = CameraModel(
    np.array([[640.0, 0.0, 408.3], [0.0, 636.5, 296.1], [0.0, 0.0, 1.0]]),
    np.array([-0.24, 0.07, 0.0011, -0.0008, -0.008]),
    (800, 600),
)


def render_chessboard(camera: CameraModel, board_pose_cam, inner_corners: tuple[int, int] = (9, 6),
                      square_m: float = 0.025, background=110, supersample: int = 4,
                      margin_squares: float = 1.0, blur_sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat chessboard seen through the distorted ``camera``: (BGR uint8 image, true inner
    corner pixels (N, 2) float64).

    ``board_pose_cam = (R, t)`` maps board coordinates to the camera frame (p_cam = R p + t); the
    inner corner (i, j) sits at board (i·square_m, j·square_m, 0), i along the first of
    ``inner_corners``; ``corners_px`` lists them row by row (index j·nx + i). The board has
    (nx+1) x (ny+1) squares and a white margin of ``margin_squares``; ``background`` is a grey
    level or a BGR image of the camera's size. Each pixel is antialiased by ``supersample``²
    samples, placed through the local Jacobian of the exact pixel-to-board mapping, then blurred
    by a Gaussian lens PSF of ``blur_sigma`` px (a symmetric PSF moves no corner; without it,
    perfectly sharp 1-px edges make cornerSubPix lock to pixels by up to ~0.15 px).
    """
    R = np.asarray(board_pose_cam[0], dtype=np.float64).reshape(3, 3)
    t = np.asarray(board_pose_cam[1], dtype=np.float64).reshape(3)
    nx, ny = (int(v) for v in inner_corners)
    w, h = camera.image_size_wh
    rays = camera_rays(camera).astype(np.float64)
    n = R[:, 2]
    den = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ t) / den
    P = rays * s[..., None] - t
    bx = P @ R[:, 0] / square_m  # board coordinates in squares; inner corners at integers
    by = P @ R[:, 1] / square_m
    valid = np.isfinite(s) & (s > 0)
    bx = np.where(valid, bx, 1e6)
    by = np.where(valid, by, 1e6)
    # Jacobian of board coords w.r.t. pixel (central differences)
    gx_u, gx_v = np.gradient(bx, axis=1), np.gradient(bx, axis=0)
    gy_u, gy_v = np.gradient(by, axis=1), np.gradient(by, axis=0)
    ss = max(1, int(supersample))
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    acc = np.zeros((h, w), np.float64)
    cover = np.zeros((h, w), np.float64)
    lo_x, hi_x = -1 - margin_squares, nx + margin_squares
    lo_y, hi_y = -1 - margin_squares, ny + margin_squares
    for du in offs:
        for dv in offs:
            X = bx + gx_u * du + gx_v * dv
            Y = by + gy_u * du + gy_v * dv
            on = (X >= lo_x) & (X <= hi_x) & (Y >= lo_y) & (Y <= hi_y) & valid
            sq = (X >= -1) & (X <= nx) & (Y >= -1) & (Y <= ny)
            black = sq & ((np.floor(X) + np.floor(Y)) % 2 == 1)
            acc += np.where(on, np.where(black, 25.0, 235.0), 0.0)
            cover += on
    cover /= ss * ss
    acc /= ss * ss
    if isinstance(background, np.ndarray):
        bg = np.asarray(background, dtype=np.float64)
        if bg.shape[:2] != (h, w):
            raise ValueError(f"render_chessboard: background must be {h}x{w}, got {bg.shape[:2]}")
        bg = bg if bg.ndim == 3 else bg[..., None].repeat(3, axis=2)
    else:
        bg = np.full((h, w, 3), float(background))
    img = acc[..., None] + (1 - cover)[..., None] * bg
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma))
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    ij = np.array([[i, j] for j in range(ny) for i in range(nx)], dtype=np.float64) * square_m
    obj = np.column_stack([ij, np.zeros(len(ij))]) @ R.T + t
    return img, camera.project(obj)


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
    targets = grid + [(0.35, 0.4), (0.65, 0.6), (0.5, 0.35), (0.4, 0.6), (0.6, 0.4), (0.5, 0.5)]
    extra = np.random.default_rng(seed + 7919)  # more than 15 views: centres drawn at random
    targets = (targets + [tuple(extra.uniform(0.3, 0.7, 2)) for _ in range(max(0, n - len(targets)))])[:n]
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


def calibration_renders(camera: CameraModel, n: int = 20, seed: int = 0, inner_corners: tuple[int, int] = (9, 6),
                        square_m: float = 0.025, tilt_rad: float = 0.7, blur_sigma_px: tuple[float, float] = (0.8, 2.2),
                        noise_sigma: tuple[float, float] = (1.0, 7.0)) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``n`` photos of a chessboard as a user takes them to calibrate a camera: the board tilted up to
    about ``tilt_rad`` and spread over the image (:func:`calibration_poses`), each view with its
    own lens blur (Gaussian PSF, sigma drawn from ``blur_sigma_px``) and sensor noise (Gaussian,
    sigma in grey levels drawn from ``noise_sigma``). Returns (grayscale uint8 images, true inner
    corner pixels (N, 2) of each); a seed gives the same set every time."""
    rng = np.random.default_rng(seed)
    images, corners = [], []
    for R, t in calibration_poses(camera, inner_corners, square_m, n=n, tilt_rad=tilt_rad, seed=seed):
        img, c = render_chessboard(camera, (R, t), inner_corners, square_m, supersample=3,
                                   blur_sigma=float(rng.uniform(*blur_sigma_px)))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)
        gray += rng.normal(0.0, float(rng.uniform(*noise_sigma)), gray.shape)
        images.append(np.clip(np.round(gray), 0, 255).astype(np.uint8))
        corners.append(c)
    return images, corners
