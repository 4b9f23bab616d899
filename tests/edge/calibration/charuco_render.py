"""ChArUco boards rendered through a distorted camera, for the calibration tests.

The board's printed image (OpenCV's ``generateImage``) is the texture of a plane; every output
pixel is traced backwards: its undistorted ray (``sim.camera_rays``, exact per pixel
centre, spread to ``supersample``² sub-pixel positions through the ray field's local Jacobian)
meets the board plane, and the texture is read there with bilinear sampling. The samples are
averaged per pixel (a box filter) and blurred by a small Gaussian lens PSF, as
``sim.render_chessboard`` does. A homography warp would ignore the lens distortion the
calibration has to recover; this does not.
"""

from __future__ import annotations

import cv2
import numpy as np

from sim import camera_rays
from edge.camera_model import CameraModel

_FIELDS: dict[tuple, np.ndarray] = {}


def subpixel_normalized(camera: CameraModel, supersample: int) -> np.ndarray:
    """Ideal normalized coordinates (x/z, y/z) of ``supersample``² sub-pixel positions per pixel,
    as an (H·s, W·s, 2) float64 field (cached per camera, read-only)."""
    key = (camera.K.tobytes(), camera.dist.tobytes(), camera.image_size_wh, supersample)
    field = _FIELDS.get(key)
    if field is not None:
        return field
    rays = camera_rays(camera).astype(np.float64)
    xy = rays[..., :2] / rays[..., 2:3]  # (H, W, 2) at pixel centres
    d_du = np.gradient(xy, axis=1)
    d_dv = np.gradient(xy, axis=0)
    h, w = xy.shape[:2]
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    field = np.empty((h, s, w, s, 2))
    for a, dv in enumerate(offs):
        for b, du in enumerate(offs):
            field[:, a, :, b] = xy + d_du * du + d_dv * dv
    field = field.reshape(h * s, w * s, 2)
    field.flags.writeable = False
    _FIELDS[key] = field
    return field


def board_texture(board, px_per_square: int, paper_margin_squares: float = 0.5) -> tuple[np.ndarray, int]:
    """The printed board (grey uint8) on white paper, and the paper margin in texture pixels."""
    cv_board = board.cv_board() if hasattr(board, "cv_board") else board
    sx, sy = cv_board.getChessboardSize()
    img = cv_board.generateImage((sx * px_per_square, sy * px_per_square), marginSize=0, borderBits=1)
    m = int(round(paper_margin_squares * px_per_square))
    return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255), m


def render_charuco(
    camera: CameraModel,
    board,
    pose_cam: tuple[np.ndarray, np.ndarray],
    supersample: int = 3,
    px_per_square: int = 100,
    background: int = 110,
    blur_sigma_px: float = 0.8,
    dark: int = 25,
    light: int = 235,
) -> np.ndarray:
    """A grey uint8 image of ``board`` (an ``edge.calibration.charuco.CharucoBoard``) at
    ``pose_cam = (R, t)`` (p_cam = R·p_board + t, OpenCV's ChArUco board coordinates)."""
    R = np.asarray(pose_cam[0], dtype=np.float64).reshape(3, 3)
    t = np.asarray(pose_cam[1], dtype=np.float64).reshape(3)
    xy = subpixel_normalized(camera, supersample)
    n = R[:, 2]
    den = xy[..., 0] * n[0] + xy[..., 1] * n[1] + n[2]  # ray (x, y, 1) against the plane normal
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ t) / den
    valid = np.isfinite(s) & (s > 0)
    s = np.where(valid, s, 0.0)
    tex, margin = board_texture(board, px_per_square)
    scale = px_per_square / float(board.square_m)
    maps = []
    for axis in (R[:, 0], R[:, 1]):
        # board coordinate along ``axis`` of the hit point s·(x, y, 1) - t; texture pixel i covers
        # [i, i + 1) in texture units, so its centre is at i + 0.5
        coord = s * (xy[..., 0] * axis[0] + xy[..., 1] * axis[1] + axis[2]) - axis @ t
        maps.append(np.where(valid, coord * scale + margin - 0.5, -1e6).astype(np.float32))
    map_x, map_y = maps
    shade = (tex.astype(np.float32) / 255.0) * (light - dark) + dark
    big = cv2.remap(shade, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    w, h = camera.image_size_wh
    img = big.reshape(h, supersample, w, supersample).mean(axis=(1, 3))
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def true_corners_px(camera: CameraModel, board, pose_cam) -> np.ndarray:
    """Pixels (N, 2) of every inner corner, by id, from OpenCV's own board corner positions."""
    R, t = (np.asarray(a, dtype=np.float64) for a in pose_cam)
    obj = np.asarray(board.cv_board().getChessboardCorners(), dtype=np.float64)
    return camera.project(obj @ R.reshape(3, 3).T + t.reshape(3))
