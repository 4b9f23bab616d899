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
    # geometry of a camera not square to the scene (0: off): rotation in degrees, shear in
    # degrees, perspective as the homography's bottom-row terms (per pixel of the output)
    degrees: float = 0.0
    shear: float = 0.0
    perspective: float = 0.0
    # what real cameras do to a picture (:func:`camera_effects`): each effect is applied with
    # this probability (0: off)
    camera_p: float = 0.0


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
    if cfg.degrees or cfg.shear or cfg.perspective:
        return _random_homography(image, xyxy, cls, out_size, cfg, rng, scale, tx, ty)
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


def _random_homography(image: np.ndarray, xyxy: np.ndarray, cls: np.ndarray, out_size: int,
                       cfg: AugmentConfig, rng: np.random.Generator, scale: float, tx: float,
                       ty: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`random_affine` with rotation, shear and perspective: the image centre goes to the
    origin, then perspective, rotation + scale, shear, and the translation to ``(tx, ty)``. A box
    becomes the axis-aligned box of its four corners mapped (in pixel edges)."""
    h, w = image.shape[:2]
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]], np.float64)
    p = np.eye(3)
    p[2, 0], p[2, 1] = rng.uniform(-cfg.perspective, cfg.perspective, 2)
    a = np.deg2rad(rng.uniform(-cfg.degrees, cfg.degrees))
    r = np.array([[np.cos(a) * scale, -np.sin(a) * scale, 0], [np.sin(a) * scale, np.cos(a) * scale, 0],
                  [0, 0, 1]])
    sh = np.eye(3)
    sh[0, 1], sh[1, 0] = np.tan(np.deg2rad(rng.uniform(-cfg.shear, cfg.shear, 2)))
    t = np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]], np.float64)
    m = t @ sh @ r @ p @ c  # maps pixel-edge coordinates of the input to those of the output
    # warpPerspective works on pixel centres (index): conjugate by the half-pixel shift
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    m_idx = np.linalg.inv(half) @ m @ half
    out = cv2.warpPerspective(image, m_idx, (out_size, out_size), flags=cv2.INTER_LINEAR,
                              borderValue=(PAD_VALUE,) * 3)
    if len(xyxy) == 0:
        return out, xyxy.reshape(0, 4).astype(np.float32), cls.copy()
    x1, y1, x2, y2 = (xyxy[:, k].astype(np.float64) for k in range(4))
    corners = np.stack([np.stack([x1, y1]), np.stack([x2, y1]), np.stack([x2, y2]), np.stack([x1, y2])])  # 4,2,N
    pts = np.concatenate([corners, np.ones((4, 1, len(x1)))], 1)  # 4,3,N
    mapped = np.einsum("ij,kjn->kin", m, pts)
    wz = mapped[:, 2]
    ok = (wz > 1e-6).all(0)  # a corner behind the virtual camera: drop the box
    xy = mapped[:, :2] / np.where(wz > 1e-6, wz, 1.0)[:, None]
    b = np.stack([xy[:, 0].min(0), xy[:, 1].min(0), xy[:, 0].max(0), xy[:, 1].max(0)], 1)
    before = xyxy.astype(np.float64) * scale
    b, before, kept_cls = b[ok], before[ok], np.asarray(cls)[ok]
    return (out, *filter_boxes(b, before, kept_cls, out_size, out_size, cfg))


def camera_effects(image: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """What real cameras and light do to a picture, each effect with probability ``p``: white
    balance (per-channel gains 0.75-1.25), exposure and gamma (dim light down to a quarter of the
    brightness), defocus or motion blur, sensor noise (read noise plus shot noise that grows with
    brightness), and JPEG compression at quality 25-90. BGR uint8 in and out."""
    if p <= 0:
        return image
    img = image.astype(np.float32)
    if rng.random() < p:  # white balance / colour cast
        img *= rng.uniform(0.75, 1.25, 3).astype(np.float32)
    if rng.random() < p:  # exposure and gamma; low light most of the time
        gain = rng.uniform(0.25, 1.3)
        gamma = rng.uniform(0.7, 1.5)
        img = 255.0 * np.power(np.clip(img * gain / 255.0, 0, 1), gamma)
    if rng.random() < p:
        if rng.random() < 0.5:  # defocus
            k = int(rng.integers(1, 3)) * 2 + 1
            img = cv2.GaussianBlur(img, (k, k), 0)
        else:  # motion blur along a random direction
            k = int(rng.integers(3, 10))
            kernel = np.zeros((k, k), np.float32)
            kernel[k // 2, :] = 1.0 / k
            rot = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), float(rng.uniform(0, 180)), 1.0)
            kernel = cv2.warpAffine(kernel, rot, (k, k))
            img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))
    if rng.random() < p:  # read noise + shot noise
        sigma = rng.uniform(2, 10) + rng.uniform(0, 0.06) * img
        img = img + rng.standard_normal(img.shape).astype(np.float32) * sigma
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < p:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 91))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def filter_boxes(b: np.ndarray, before: np.ndarray, cls: np.ndarray, w: int, h: int,
                 cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clip to the image and drop boxes that became too small or lost most of their area.
    An ignore box (negative class) is kept while any of it is left: it marks where the loss must
    stay quiet, and a region cropped to a corner of it is still that region."""
    clipped = b.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, w)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, h)
    bw, bh = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    area0 = (before[:, 2] - before[:, 0]) * (before[:, 3] - before[:, 1])
    kept_enough = (bw * bh > cfg.min_area_kept * area0) | (np.asarray(cls) < 0)
    keep = (bw > cfg.min_side_px) & (bh > cfg.min_side_px) & kept_enough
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


@dataclass(frozen=True, eq=False)
class Crop:
    """One object's face cut from a training image: its pixels (a view into the image) and the
    ignore regions it carries along (``ignore_rel``: (K, 4) boxes as fractions of the crop,
    ``ignore_cls``: their negative ids ``-1 - class``): every other box of the image that reaches
    into it, and the whole-image ignore box of each class its source does not annotate (a
    carton photo's shipping label, there but unlabelled, must stay unlabelled where it goes)."""

    pixels: np.ndarray
    ignore_rel: np.ndarray
    ignore_cls: np.ndarray


def object_crops(image: np.ndarray, xyxy: np.ndarray, cls: np.ndarray, class_id: int,
                 min_side_px: float = 16.0) -> list[Crop]:
    """The face of each labelled ``class_id`` box of one image that is at least
    ``min_side_px`` on both sides and clear of the image border by 2 px (a carton cut by the
    frame is not a whole carton face), with the ignore regions it carries (:class:`Crop`)."""
    h, w = image.shape[:2]
    boxes = np.asarray(xyxy, np.float64).reshape(-1, 4)
    classes = np.asarray(cls)
    out = []
    for i, ((x1, y1, x2, y2), c) in enumerate(zip(boxes, classes)):
        if c != class_id or x2 - x1 < min_side_px or y2 - y1 < min_side_px:
            continue
        if x1 < 2 or y1 < 2 or x2 > w - 2 or y2 > h - 2:
            continue
        ix1, iy1, ix2, iy2 = int(round(x1)), int(round(y1)), int(round(x2)), int(round(y2))
        cw, ch = float(ix2 - ix1), float(iy2 - iy1)
        rel, rel_cls = [], []
        for j, (b, cj) in enumerate(zip(boxes, classes)):
            if j == i or cj == class_id:
                continue
            ox1, oy1 = max(b[0], ix1), max(b[1], iy1)
            ox2, oy2 = min(b[2], ix2), min(b[3], iy2)
            if ox2 <= ox1 or oy2 <= oy1:
                continue
            rel.append(((ox1 - ix1) / cw, (oy1 - iy1) / ch, (ox2 - ix1) / cw, (oy2 - iy1) / ch))
            rel_cls.append(cj if cj < 0 else -1 - cj)
        out.append(Crop(image[iy1:iy2, ix1:ix2], np.asarray(rel, np.float64).reshape(-1, 4),
                        np.asarray(rel_cls, np.int64)))
    return out


def paste_wall(image: np.ndarray, xyxy: np.ndarray, cls: np.ndarray, crops: Sequence[Crop],
               class_id: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paste a stack of real object faces onto ``image``: 1-4 rows of 1-7 crops drawn from
    ``crops``, side by side with gaps of 0-3 px, rows one on top of the other, each row of one
    height (18 px up to 40 % of the image, log-uniform) with each crop at its own aspect, under
    one light (gain 0.45-1.3, a colour cast) with small changes from crop to crop. This is a
    warehouse stack's look the photos' few capture runs do not vary: many similar cartons edge to
    edge, which a detector must split at their seams instead of merging.

    Each pasted face is a ``class_id`` box where at least 40 % of it is inside the image, an
    ignore box where less is; the ignore regions its crop carries go along, scaled with it. An
    earlier box more than 60 % covered by the paste is dropped (its object is hidden), one 15-60 %
    covered becomes an ignore box of its class (its tight box is unknown); ignore boxes stay. Pixel edges in and out, like every box here."""
    if not crops:
        return image, xyxy, cls
    s_h, s_w = image.shape[:2]
    out = image.copy()
    covered = np.zeros((s_h, s_w), bool)
    row_h = float(np.exp(rng.uniform(np.log(18.0), np.log(max(18.0, 0.4 * min(s_h, s_w))))))
    n_rows, n_cols = int(rng.integers(1, 5)), int(rng.integers(1, 8))
    x0 = rng.uniform(-0.2 * s_w, 0.9 * s_w)
    y = rng.uniform(-0.2 * s_h, 0.9 * s_h)
    light = rng.uniform(0.45, 1.3) * rng.uniform(0.85, 1.15, 3)
    new_b, new_c, carried_b, carried_c = [], [], [], []
    for _ in range(n_rows):
        hh = row_h * rng.uniform(0.85, 1.15)
        x = x0 + rng.uniform(-0.3, 0.3) * row_h
        for _ in range(n_cols):
            piece = crops[int(rng.integers(len(crops)))]
            crop = piece.pixels
            ww = hh * crop.shape[1] / crop.shape[0] * rng.uniform(0.85, 1.15)
            full = np.array([x, y, x + ww, y + hh])
            x += ww + float(rng.integers(0, 4))
            ix1, iy1 = int(round(max(full[0], 0))), int(round(max(full[1], 0)))
            ix2, iy2 = int(round(min(full[2], s_w))), int(round(min(full[3], s_h)))
            pw, ph = int(round(full[2])) - int(round(full[0])), int(round(full[3])) - int(round(full[1]))
            if ix2 - ix1 < 2 or iy2 - iy1 < 2 or pw < 2 or ph < 2:
                continue
            face = cv2.resize(crop, (pw, ph), interpolation=cv2.INTER_AREA if ph < crop.shape[0] else cv2.INTER_LINEAR)
            gain = (light * rng.uniform(0.9, 1.1)).astype(np.float32)
            face = np.clip(face.astype(np.float32) * gain, 0, 255).astype(np.uint8)
            ox, oy = int(round(full[0])), int(round(full[1]))
            out[iy1:iy2, ix1:ix2] = face[iy1 - oy:iy2 - oy, ix1 - ox:ix2 - ox]
            covered[iy1:iy2, ix1:ix2] = True
            seen = np.array([ix1, iy1, ix2, iy2], np.float32)
            inside = (ix2 - ix1) * (iy2 - iy1) / float(pw * ph)
            new_b.append(seen)
            new_c.append(class_id if inside >= 0.4 else -1 - class_id)
            for rel, rc in zip(piece.ignore_rel, piece.ignore_cls):
                ig = np.array([ox + rel[0] * pw, oy + rel[1] * ph, ox + rel[2] * pw, oy + rel[3] * ph])
                ig[[0, 2]] = ig[[0, 2]].clip(ix1, ix2)
                ig[[1, 3]] = ig[[1, 3]].clip(iy1, iy2)
                if ig[2] > ig[0] and ig[3] > ig[1]:
                    carried_b.append(ig.astype(np.float32))
                    carried_c.append(int(rc))
        y += hh + float(rng.integers(0, 4))
    if not new_b:
        return image, xyxy, cls
    keep_b, keep_c = [], []
    for b, c in zip(np.asarray(xyxy, np.float32).reshape(-1, 4), np.asarray(cls)):
        x1, y1 = int(np.clip(np.floor(b[0]), 0, s_w)), int(np.clip(np.floor(b[1]), 0, s_h))
        x2, y2 = int(np.clip(np.ceil(b[2]), 0, s_w)), int(np.clip(np.ceil(b[3]), 0, s_h))
        frac = float(covered[y1:y2, x1:x2].mean()) if x2 > x1 and y2 > y1 else 0.0
        if c < 0 or frac <= 0.15:
            keep_b.append(b)
            keep_c.append(c)
        elif frac <= 0.6:
            keep_b.append(b)
            keep_c.append(-1 - c)
    all_b = np.array(keep_b + new_b + carried_b, np.float32).reshape(-1, 4)
    all_c = np.array(keep_c + new_c + carried_c, np.int64)
    return out, all_b, all_c
