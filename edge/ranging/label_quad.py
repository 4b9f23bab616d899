"""Finding a printed code's quad inside its detection box, for ``pnp`` (edge/ranging/pnp.py,
whose docstring and docs/ranging.md describe the steps): the candidate quads (the ink blob's
convex hull reduced to four vertices, then a QR symbol's own quad from OpenCV's
``QRCodeDetector``) and the sub-pixel edge points along each of their sides."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from edge.lazy import cv2 as _cv2

MIN_BOX_PX = 16.0  # a box side below this is too small to find corners in (a pixel is 6 % of it)
MIN_CONTRAST = 25.0  # paper minus ink (8-bit grey levels) below which the box is blank
QR_DETECT_PX = 320  # the QR detector searches a crop shrunk to at most this many pixels a side
_MIN_EDGE_POINTS = 5
_PROFILE_STEP_PX = 0.25
_EDGE_DEPTH_REL = 0.12  # a dark feature is ink when at least this share of the contrast deep

# Fallback reasons this stage gives (``PnPOutcome.fallback``).
OUTSIDE, TOO_SMALL, BLANK, NO_QUAD = "outside", "too_small", "blank", "no_quad"


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = _cv2().cvtColor(img, _cv2().COLOR_BGR2GRAY)
    return img.astype(np.float32)


def find_label_quad(gray: np.ndarray, box: np.ndarray, qr: bool = True):
    """The candidate quads of the printed code inside ``box``, or a fallback reason (str) when
    the box holds none. Candidates come lazily, each as ``(sides, seed)``: ``sides`` the edge
    points (distorted pixels) of the quad's four sides, a list of four ((N_i, 2) points, outward
    unit normal, profiles per pixel) triples, top side first, clockwise, or the reason (str) the
    candidate has none; ``seed`` None for the ink blob's quad (first), the corners (4, 2,
    distorted pixels) of a QR symbol's own quad (next, when ``qr``: a square label)."""
    cv2 = _cv2()
    x1, y1, x2, y2 = (float(v) for v in box)
    bw, bh = x2 - x1, y2 - y1
    if min(bw, bh) < MIN_BOX_PX:
        return TOO_SMALL
    hgt, wid = gray.shape
    margin = max(3.0, 0.15 * max(bw, bh))
    cx0, cy0 = max(0, int(math.floor(x1 - margin))), max(0, int(math.floor(y1 - margin)))
    cx1, cy1 = min(wid, int(math.ceil(x2 + margin)) + 1), min(hgt, int(math.ceil(y2 + margin)) + 1)
    if cx1 - cx0 < 2 or cy1 - cy0 < 2:
        return OUTSIDE  # the box and its margin lie outside the image
    crop = gray[cy0:cy1, cx0:cx1]
    # pixels whose centres lie inside the box
    ys, xs = np.mgrid[cy0:cy1, cx0:cx1]
    inside = (xs >= x1) & (xs <= x2) & (ys >= y1) & (ys <= y2)
    if inside.sum() < 16:
        return TOO_SMALL
    vals = crop.ravel()  # the paper around the code region is in the margin
    thr, _ = cv2.threshold(np.clip(vals, 0, 255).astype(np.uint8).reshape(1, -1), 0, 255,
                           cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    ink_v, paper_v = vals[vals <= thr], vals[vals > thr]
    if ink_v.size < 4 or paper_v.size < 4:
        return BLANK
    ink, paper = float(np.median(ink_v)), float(np.median(paper_v))
    if paper - ink < MIN_CONTRAST:
        return BLANK
    mask = ((crop <= thr) & inside).astype(np.uint8)
    if mask.sum() < 0.05 * inside.sum():
        return BLANK

    def sides(quad):
        return quad if isinstance(quad, str) else _sides_of(quad, crop, (cx0, cy0), box, thr, paper - ink)

    def candidates():  # lazily: the QR detector runs only where the blob's quad gives no pose
        yield sides(_blob_quad(crop, mask, inside, bw, bh)), None
        if qr:
            quad = _qr_quad(crop)
            yield sides(quad), None if isinstance(quad, str) else quad + (cx0, cy0)

    return candidates()


def _blob_quad(crop: np.ndarray, mask: np.ndarray, inside: np.ndarray, bw: float, bh: float):
    """The ink inside the box closed into one blob, its convex hull reduced to four vertices
    (4, 2, crop pixels, clockwise from the top-left), or NO_QUAD."""
    cv2 = _cv2()
    k = max(3, int(round(0.12 * min(bw, bh))) | 1)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    mask &= inside.astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return NO_QUAD
    blob = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    pts = np.column_stack(np.nonzero(labels == blob)[::-1]).astype(np.float32)
    if len(pts) < 16:
        return NO_QUAD
    hull = cv2.convexHull(pts)
    peri = cv2.arcLength(hull, True)
    quad = None
    for eps in (0.01, 0.02, 0.03, 0.05, 0.07, 0.1):
        approx = cv2.approxPolyDP(hull, eps * peri, True).reshape(-1, 2)
        if len(approx) == 4:
            quad = approx.astype(np.float64)
            break
        if len(approx) < 4:
            break
    if quad is None or not cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2)):
        return NO_QUAD
    return _clockwise_from_top_left(quad)


def _qr_quad(crop: np.ndarray):
    """The four corners of a QR code in the crop (OpenCV's ``QRCodeDetector``: its three finder
    patterns and the fourth corner), clockwise from the top-left, or NO_QUAD: a seed where the
    ink blob gives no quad (a code turned in the image with print or a background in the box's
    corners, a warped or blurred symbol). A crop over ``QR_DETECT_PX`` is searched shrunk to it
    (the detector's time grows with the pixels; the sides' refinement, 5 % of the box either
    way, takes the shrunk corners back to the full image's edges)."""
    cv2 = _cv2()
    scale = min(1.0, QR_DETECT_PX / max(crop.shape))
    u8 = np.clip(crop, 0, 255).astype(np.uint8)
    if scale < 1.0:
        u8 = cv2.resize(u8, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    try:
        ok, pts = cv2.QRCodeDetector().detect(u8)
    except cv2.error:
        return NO_QUAD
    if not ok or pts is None or np.asarray(pts).size != 8:
        return NO_QUAD
    quad = (np.asarray(pts, np.float64).reshape(4, 2) + 0.5) / scale - 0.5
    if not (np.isfinite(quad).all() and cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2))):
        return NO_QUAD
    return _clockwise_from_top_left(quad)


def _sides_of(quad: np.ndarray, crop: np.ndarray, origin: tuple[int, int], box: np.ndarray, thr: float,
              contrast: float):
    """Edge points (image pixels) of the four sides of a quad (crop pixels), as
    :func:`find_label_quad` gives them, or NO_QUAD."""
    x1, y1, x2, y2 = (float(v) for v in box)
    bw, bh = x2 - x1, y2 - y1
    radius = 2.5 + 0.05 * max(bw, bh)
    sides = []
    for a, b in zip(quad, np.roll(quad, -1, axis=0)):
        got = _side_edge_points(crop, a, b, radius, thr, contrast)
        if len(got) < _MIN_EDGE_POINTS:
            return NO_QUAD
        got = got + origin
        # the code region lies inside its box: points outside it are another edge
        tol = 0.5 + 0.01 * max(bw, bh)
        inb = (got[:, 0] >= x1 - tol) & (got[:, 0] <= x2 + tol) & (got[:, 1] >= y1 - tol) & (got[:, 1] <= y2 + tol)
        if inb.sum() < _MIN_EDGE_POINTS:
            return NO_QUAD
        normal = np.array([b[1] - a[1], a[0] - b[0]])
        # profiles closer than 1 px apart see the same pixels: not independent
        per_px = max(1.0, _n_profiles(float(np.hypot(*normal))) / (0.76 * float(np.hypot(*normal))))
        sides.append((got[inb], normal / np.hypot(*normal), per_px))
    return sides


def _clockwise_from_top_left(quad: np.ndarray) -> np.ndarray:
    """Quad vertices (4, 2) in image order (y down): clockwise on screen, starting at the left
    end of the side whose midpoint is highest."""
    c = quad.mean(axis=0)
    ang = np.arctan2(quad[:, 1] - c[1], quad[:, 0] - c[0])
    q = quad[np.argsort(ang)]  # ascending angle with y down: clockwise on screen
    mid_y = (q[:, 1] + np.roll(q[:, 1], -1)) / 2.0
    return np.roll(q, -int(np.argmin(mid_y)), axis=0)


def _n_profiles(length_px: float) -> int:
    """Profiles across a side of this length: 1.5 per pixel over its middle 76 %, 12 to 160."""
    return int(np.clip(length_px * 0.76 * 1.5, 12, 160))


def _side_edge_points(crop: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float, thr: float,
                      contrast: float) -> np.ndarray:
    """Sub-pixel edge points (N, 2, crop pixels) along side a->b of a clockwise quad: on each
    profile across the side, from the paper outside inward, the half-depth crossing of the
    first dark feature at least ``_EDGE_DEPTH_REL`` of the contrast deep."""
    cv2 = _cv2()
    d = b - a
    length = float(np.hypot(*d))
    if length < 4:
        return np.zeros((0, 2))
    d /= length
    normal = np.array([d[1], -d[0]])  # outward for clockwise order, y down
    n_s = _n_profiles(length)
    s = np.linspace(0.12, 0.88, n_s) * length
    t = np.arange(radius, -radius - 1e-9, -_PROFILE_STEP_PX)  # outside -> inside
    base = a[None, :] + s[:, None] * d[None, :]
    pts = base[:, None, :] + t[None, :, None] * normal[None, None, :]
    prof = cv2.remap(crop, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    out = []
    for i in range(n_s):
        t_edge = _profile_edge(prof[i], t, thr, contrast)
        if t_edge is not None:
            out.append(base[i] + t_edge * normal)
    return np.array(out).reshape(-1, 2)


def _profile_edge(p: np.ndarray, t: np.ndarray, thr: float, contrast: float) -> Optional[float]:
    """Where the outermost ink edge crosses one profile ``p`` sampled at offsets ``t`` (from
    outside, decreasing), or None. The first dark feature at least ``_EDGE_DEPTH_REL`` of the
    contrast deep is the edge's: a wide one (nearly ink-dark) by its half-depth crossing, a thin
    one (a bar or module narrower than the blur, which never gets ink-dark) by its area: blur
    keeps a bar's darkness integral (width times contrast) and centroid, so its outer edge is
    the centroid plus half that width."""
    paper_at = np.nonzero(p > thr)[0]
    if paper_at.size == 0 or t[paper_at[0]] < 0:
        return None  # no paper outside this side here
    p, t = p[paper_at[0]:], t[paper_at[0]:]  # from the paper on (a dark background may lie beyond it)
    need = _EDGE_DEPTH_REL * contrast
    top = np.maximum.accumulate(p)
    dark = np.nonzero(top - p >= need)[0]
    if dark.size == 0:
        return None
    j = int(dark[0])
    m = j
    while m + 1 < len(p) and p[m + 1] <= p[m]:
        m += 1
    k0 = int(np.argmax(p[:j + 1]))
    # the paper level: the median before the edge's blur (a maximum would be biased up by noise
    # and put the crossing outside the edge)
    paper = float(np.median(p[:max(1, k0 - int(round(1.0 / _PROFILE_STEP_PX)) + 1)]))
    depth = paper - float(p[m])
    if depth >= 0.75 * contrast:
        level = (paper + p[m]) / 2.0
        k = k0
        while k < m and p[k + 1] > level:
            k += 1
        if k >= m:
            return None
        frac = (p[k] - level) / (p[k] - p[k + 1]) if p[k] != p[k + 1] else 0.0
        return float(t[k] - frac * _PROFILE_STEP_PX)
    e = m
    while e + 1 < len(p) and p[e + 1] >= p[e] and paper - p[e + 1] > 0.1 * depth:
        e += 1
    w = np.clip(paper - p[k0:e + 1], 0.0, None)
    if e + 1 >= len(p) or w.sum() <= 0:
        return None  # the feature runs on beyond the profile: not a thin one
    width = float(w.sum()) * _PROFILE_STEP_PX / contrast
    centre = float(w @ t[k0:e + 1] / w.sum())
    return centre + width / 2.0
