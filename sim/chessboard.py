"""Calibration targets: a flat chessboard rendered through a distorted camera, with its true
inner corners."""

from __future__ import annotations

import cv2
import numpy as np

from edge.camera_model import CameraModel
from sim.rays import camera_rays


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
