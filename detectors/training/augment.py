"""Numpy/OpenCV augmentation for detector training: letterbox, mosaic, random affine, HSV, flips.

Boxes are ``xyxy`` float32 (N,4) pixels with ``class_id`` (N,); every function returns new arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

PAD_VALUE = 114


@dataclass(frozen=True)
class AugmentConfig:
    scale: float = 0.5          # random scale in [1-scale, 1+scale]
    translate: float = 0.1      # fraction of the output size
    hsv_h: float = 0.015
    hsv_s: float = 0.7
    hsv_v: float = 0.4
    fliplr: float = 0.5
    min_side_px: float = 2.0    # drop boxes smaller than this after augmentation
    min_area_kept: float = 0.2  # drop boxes that lost more than 80 % of their area to cropping


def resize_longest(image: np.ndarray, xyxy: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Resize so the longest side is ``size`` (keeps aspect); boxes scaled along."""
    h, w = image.shape[:2]
    r = size / max(h, w)
    if r == 1.0:
        return image.copy(), xyxy.astype(np.float32, copy=True)
    interp = cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR
    nw, nh = max(1, round(w * r)), max(1, round(h * r))
    out = cv2.resize(image, (nw, nh), interpolation=interp)
    # the exact scale of each axis (the rounded size over the old one), edges map to edges
    return out, (xyxy * np.array([nw / w, nh / h] * 2)).astype(np.float32)


def letterbox(image: np.ndarray, size_hw: tuple[int, int]) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Scale to fit ``size_hw`` keeping aspect, pad evenly with 114; returns (image, ratio, pad_xy)."""
    h, w = image.shape[:2]
    th, tw = size_hw
    r = min(th / h, tw / w)
    nw, nh = round(w * r), round(h * r)
    img = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR) if (nw, nh) != (w, h) else image
    px, py = (tw - nw) / 2, (th - nh) / 2
    top, left = round(py - 0.1), round(px - 0.1)
    out = cv2.copyMakeBorder(img, top, th - nh - top, left, tw - nw - left, cv2.BORDER_CONSTANT,
                             value=(PAD_VALUE,) * 3)
    return out, r, (float(left), float(top))


def mosaic4(images: Sequence[np.ndarray], boxes: Sequence[np.ndarray], classes: Sequence[np.ndarray],
            size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four images around a random centre on a ``2*size`` canvas (each at most ``size`` long)."""
    s = size
    canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, np.uint8)
    xc, yc = (int(v) for v in rng.uniform(0.5 * s, 1.5 * s, 2))
    out_b, out_c = [], []
    for k, (img, b, c) in enumerate(zip(images, boxes, classes)):
        h, w = img.shape[:2]
        if k == 0:    # top-left
            x1a, y1a, x2a, y2a = max(xc - w, 0), max(yc - h, 0), xc, yc
            x1b, y1b = w - (x2a - x1a), h - (y2a - y1a)
        elif k == 1:  # top-right
            x1a, y1a, x2a, y2a = xc, max(yc - h, 0), min(xc + w, 2 * s), yc
            x1b, y1b = 0, h - (y2a - y1a)
        elif k == 2:  # bottom-left
            x1a, y1a, x2a, y2a = max(xc - w, 0), yc, xc, min(yc + h, 2 * s)
            x1b, y1b = w - (x2a - x1a), 0
        else:         # bottom-right
            x1a, y1a, x2a, y2a = xc, yc, min(xc + w, 2 * s), min(yc + h, 2 * s)
            x1b, y1b = 0, 0
        cw, ch = x2a - x1a, y2a - y1a
        canvas[y1a:y2a, x1a:x2a] = img[y1b:y1b + ch, x1b:x1b + cw]
        shifted = b + np.array([x1a - x1b, y1a - y1b] * 2, np.float32)
        out_b.append(shifted)
        out_c.append(c)
    xyxy = np.concatenate(out_b).reshape(-1, 4)
    cls = np.concatenate(out_c)
    return canvas, xyxy, cls


def random_affine(image: np.ndarray, xyxy: np.ndarray, cls: np.ndarray, out_size: int,
                  cfg: AugmentConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale about the image centre, translate, and crop to ``out_size`` square."""
    h, w = image.shape[:2]
    scale = rng.uniform(1 - cfg.scale, 1 + cfg.scale)
    tx = (0.5 + rng.uniform(-cfg.translate, cfg.translate)) * out_size
    ty = (0.5 + rng.uniform(-cfg.translate, cfg.translate)) * out_size
    m = np.array([[scale, 0, tx - scale * w / 2], [0, scale, ty - scale * h / 2]], np.float64)
    out = cv2.warpAffine(image, m, (out_size, out_size), flags=cv2.INTER_LINEAR,
                         borderValue=(PAD_VALUE,) * 3)
    if len(xyxy) == 0:
        return out, xyxy.reshape(0, 4).astype(np.float32), cls.copy()
    # warpAffine maps pixel indices (centres); boxes are in pixel edges (index + 0.5), so an edge
    # e goes to scale * e + t + 0.5 * (1 - scale)
    shift = 0.5 * (1.0 - scale)
    b = xyxy.astype(np.float64) * scale + np.array([m[0, 2] + shift, m[1, 2] + shift] * 2)
    return (out, *filter_boxes(b, xyxy.astype(np.float64) * scale, cls, out_size, out_size, cfg))


def filter_boxes(b: np.ndarray, before: np.ndarray, cls: np.ndarray, w: int, h: int,
                 cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clip to the image and drop boxes that became too small or lost most of their area."""
    clipped = b.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, w)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, h)
    bw, bh = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    area0 = (before[:, 2] - before[:, 0]) * (before[:, 3] - before[:, 1])
    keep = (bw > cfg.min_side_px) & (bh > cfg.min_side_px) & (bw * bh > cfg.min_area_kept * area0)
    return clipped[keep].astype(np.float32), cls[keep].copy()


def augment_hsv(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Random hue/saturation/value gains through lookup tables (BGR in, BGR out)."""
    gains = rng.uniform(-1, 1, 3) * (cfg.hsv_h, cfg.hsv_s, cfg.hsv_v) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(image, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_h = ((x * gains[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * gains[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * gains[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def fliplr(image: np.ndarray, xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = image.shape[1]
    out = np.ascontiguousarray(image[:, ::-1])
    b = xyxy.copy()
    b[:, 0], b[:, 2] = w - xyxy[:, 2], w - xyxy[:, 0]
    return out, b
