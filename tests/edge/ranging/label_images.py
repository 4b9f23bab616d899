"""Hand-made label images for the pnp tests: a printed code region (a solid rectangle, EAN-like
bars or a QR-like symbol) of known size on a larger sticker, at a known pose in front of the
camera, rendered here by casting every (sub-sampled) pixel's ray onto the plate through the
camera model (its distortion included), and the tight box of the code region's projected
outline (the detection box a perfect detector gives)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.camera_model import CameraModel
from edge.types import Frame

INK, PAPER, BACKGROUND = 25.0, 225.0, 110.0
_SUB = 4  # sub-samples per pixel side


@dataclass(frozen=True)
class LabelScene:
    frame: Frame
    box_xyxy: np.ndarray
    centre_cam_m: np.ndarray
    normal_cam: np.ndarray  # outward, toward the camera


def plate_axes(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Rows e_w (width, to the right), e_h (height, down), e_n (into the plate): a plate facing
    the camera rolled by ``roll_deg`` in its own plane (about the optical axis, clockwise on
    screen), turned by ``yaw_deg`` about the camera's y axis, then by ``pitch_deg`` about x."""
    a, p, q = math.radians(yaw_deg), math.radians(pitch_deg), math.radians(roll_deg)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(q), -math.sin(q), 0], [math.sin(q), math.cos(q), 0], [0, 0, 1]])
    R = Rx @ Ry @ Rz
    return R.T  # rows: R·(1,0,0), R·(0,1,0), R·(0,0,1)


def qr_modules(text: str = "edgerange shelf 07-3") -> np.ndarray:
    """A real QR code's modules (True: dark), OpenCV's encoder, without its quiet zone."""
    import cv2

    img = cv2.QRCodeEncoder.create().encode(text)
    dark = img == 0
    rows, cols = np.nonzero(dark.any(axis=1))[0], np.nonzero(dark.any(axis=0))[0]
    return dark[rows.min():rows.max() + 1, cols.min():cols.max() + 1]


def _pattern(kind: str, a: np.ndarray, b: np.ndarray, w: float, h: float, sticker: float,
             background: float = BACKGROUND) -> np.ndarray:
    """Grey level at plate coordinates (a right, b down, metres from the code's centre)."""
    u, v = a / w + 0.5, b / h + 0.5  # 0..1 across the code region
    in_code = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    in_sticker = (np.abs(a) <= w / 2 + sticker * w) & (np.abs(b) <= h / 2 + sticker * h)
    out = np.where(in_sticker, PAPER, background)
    if kind == "qr_code":  # a real, decodable symbol
        mods = qr_modules()
        n = mods.shape[0]
        ink = in_code & mods[np.clip((v * n).astype(int), 0, n - 1), np.clip((u * n).astype(int), 0, n - 1)]
    elif kind == "solid":
        ink = in_code
    elif kind == "bars":
        mods = "101" + "0001101" * 3 + "0110001" * 3 + "01010" + "1110010" * 6 + "101"  # 95 modules
        bits = np.array([c == "1" for c in mods])
        col = np.clip((u * len(mods)).astype(int), 0, len(mods) - 1)
        ink = in_code & bits[col]
    elif kind == "qr":
        n = 21
        rng = np.random.default_rng(5)
        mods = rng.random((n, n)) < 0.5
        for r0, c0 in ((0, 0), (0, n - 7), (n - 7, 0)):
            f = np.zeros((7, 7), bool)
            f[0, :] = f[-1, :] = f[:, 0] = f[:, -1] = True
            f[2:5, 2:5] = True
            mods[max(r0 - 1, 0):min(r0 + 8, n), max(c0 - 1, 0):min(c0 + 8, n)] = False
            mods[r0:r0 + 7, c0:c0 + 7] = f
        mods[n - 1, n - 1] = True  # the corner module (a real QR's varies; here its corner is inked)
        r = np.clip((v * n).astype(int), 0, n - 1)
        c = np.clip((u * n).astype(int), 0, n - 1)
        ink = in_code & mods[r, c]
    else:
        raise ValueError(kind)
    return np.where(ink, INK, out)


def code_outline(centre: np.ndarray, axes: np.ndarray, w: float, h: float, n: int = 400) -> np.ndarray:
    t = np.linspace(-0.5, 0.5, n)[:, None]
    e_w, e_h = axes[0], axes[1]
    edges = [centre + t * w * e_w - h / 2 * e_h, centre + t * w * e_w + h / 2 * e_h,
             centre - w / 2 * e_w + t * h * e_h, centre + w / 2 * e_w + t * h * e_h]
    return np.concatenate(edges)


def render_label(camera: CameraModel, centre_cam_m, yaw_deg: float, width_m: float, height_m: float,
                 kind: str = "solid", pitch_deg: float = 0.0, sticker: float = 0.3, noise: float = 1.5,
                 seed: int = 0, roll_deg: float = 0.0, background: float = BACKGROUND) -> LabelScene:
    """``background``: the grey level around the sticker, over the whole image."""
    centre = np.asarray(centre_cam_m, np.float64)
    axes = plate_axes(yaw_deg, pitch_deg, roll_deg)
    outline = code_outline(centre, axes, width_m, height_m)
    uv = camera.project(outline)
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    sticker_uv = camera.project(code_outline(centre, axes, width_m * (1 + 2 * sticker), height_m * (1 + 2 * sticker)))
    wid, hgt = camera.image_size_wh
    x0, y0 = max(0, int(sticker_uv[:, 0].min()) - 4), max(0, int(sticker_uv[:, 1].min()) - 4)
    x1, y1 = min(wid, int(sticker_uv[:, 0].max()) + 5), min(hgt, int(sticker_uv[:, 1].max()) + 5)
    img = np.full((hgt, wid), float(background))
    offs = (np.arange(_SUB) + 0.5) / _SUB - 0.5
    ys, xs = np.mgrid[y0:y1, x0:x1]
    px = (xs[..., None, None] + offs[None, None, None, :]).repeat(_SUB, axis=2)
    py = (ys[..., None, None] + offs[None, None, :, None]).repeat(_SUB, axis=3)
    pts = np.column_stack([px.ravel(), py.ravel()])
    xy = camera.undistort_normalized(pts)
    rays = np.column_stack([xy, np.ones(len(xy))])
    e_n = axes[2]
    s = (e_n @ centre) / (rays @ e_n)
    hit = rays * s[:, None] - centre
    vals = _pattern(kind, hit @ axes[0], hit @ axes[1], width_m, height_m, sticker, background)
    vals = np.where(np.isfinite(vals), vals, background)
    img[y0:y1, x0:x1] = vals.reshape(y1 - y0, x1 - x0, -1).mean(axis=2)
    if noise > 0:
        img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    bgr = np.clip(np.round(img), 0, 255).astype(np.uint8)[..., None].repeat(3, axis=2)
    return LabelScene(Frame(bgr, 0, 0), box, centre, -axes[2])
