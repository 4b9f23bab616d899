"""PNG reports a person can look at, drawn with OpenCV only (no plotting library needed on the
robot): corner coverage and per-view errors, the rectified stereo pair with horizontal lines, the
floor board with its axes and the horizon, the one-shot focal box, the fitted row curve.

Every ``*_report`` function returns a BGR uint8 image; :func:`write_png` saves it.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np

from edge.errors import CalibrationError
from edge.lazy import cv2 as _cv2

log = logging.getLogger(__name__)

_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)
_GREY = (150, 150, 150)
_BLUE = (200, 120, 30)
_RED = (40, 40, 220)
_GREEN = (60, 170, 60)
_ORANGE = (0, 140, 255)


def write_png(path: Union[str, Path], image: np.ndarray) -> Path:
    """Save a report (PNG, maximum compression); the folder is created when missing."""
    cv2 = _cv2()
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise CalibrationError(f"{p}: cannot write the report image")
    return p


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.45, color=_BLACK, thick: int = 1) -> None:
    _cv2().putText(img, s, (int(org[0]), int(org[1])), _FONT, scale, color, thick, 16)


def _text_box(img: np.ndarray, lines: Sequence[str], org: tuple[int, int] = (8, 8), scale: float = 0.45) -> None:
    """Lines of text on a translucent dark band (so they read on any image)."""
    cv2 = _cv2()
    if not lines:
        return
    sizes = [cv2.getTextSize(s, _FONT, scale, 1)[0] for s in lines]
    lh = max(s[1] for s in sizes) + 8
    w = max(s[0] for s in sizes) + 12
    x0, y0 = org
    x1, y1 = min(img.shape[1] - 1, x0 + w), min(img.shape[0] - 1, y0 + lh * len(lines) + 6)
    roi = img[y0:y1, x0:x1]
    roi[:] = (roi.astype(np.float32) * 0.35).astype(np.uint8)
    for i, s in enumerate(lines):
        _text(img, s, (x0 + 6, y0 + lh * (i + 1)), scale, _WHITE)


def _to_bgr(image: np.ndarray) -> np.ndarray:
    cv2 = _cv2()
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image.copy()


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    start = math.ceil(lo / step) * step
    return [start + i * step for i in range(int((hi - start) / step + 1e-9) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 100 or float(v).is_integer() else f"{v:.3g}"


class _Axes:
    """A plot area inside a canvas with data-to-pixel mapping, axes, ticks and labels."""

    def __init__(self, canvas, rect, xlim, ylim, xlabel="", ylabel="", title=""):
        self.c = canvas
        self.x0, self.y0, self.x1, self.y1 = rect
        self.xlim = xlim
        self.ylim = ylim
        cv2 = _cv2()
        cv2.rectangle(canvas, (self.x0, self.y0), (self.x1, self.y1), _BLACK, 1)
        for t in _nice_ticks(*xlim):
            x = self.px(t, ylim[0])[0]
            cv2.line(canvas, (x, self.y0), (x, self.y1), (225, 225, 225), 1)
            cv2.line(canvas, (x, self.y1), (x, self.y1 + 4), _BLACK, 1)
            _text(canvas, _fmt(t), (x - 10, self.y1 + 18), 0.4)
        for t in _nice_ticks(*ylim):
            y = self.px(xlim[0], t)[1]
            cv2.line(canvas, (self.x0, y), (self.x1, y), (225, 225, 225), 1)
            cv2.line(canvas, (self.x0 - 4, y), (self.x0, y), _BLACK, 1)
            _text(canvas, _fmt(t), (self.x0 - 44, y + 4), 0.4)
        cv2.rectangle(canvas, (self.x0, self.y0), (self.x1, self.y1), _BLACK, 1)
        if xlabel:
            _text(canvas, xlabel, ((self.x0 + self.x1) // 2 - 4 * len(xlabel), self.y1 + 38), 0.45)
        if ylabel:
            _text(canvas, ylabel, (max(2, self.x0 - 44), self.y0 - 8), 0.45)
        if title:
            _text(canvas, title, (self.x0, self.y0 - 26), 0.5, _BLACK, 1)

    def px(self, x: float, y: float) -> tuple[int, int]:
        (a, b), (c, d) = self.xlim, self.ylim
        u = self.x0 + (x - a) / (b - a) * (self.x1 - self.x0)
        v = self.y1 - (y - c) / (d - c) * (self.y1 - self.y0)
        return int(round(u)), int(round(v))

    def polyline(self, xs, ys, color, thick=2) -> None:
        pts = np.array([self.px(x, y) for x, y in zip(xs, ys) if math.isfinite(y)], np.int32)
        if len(pts) > 1:
            _cv2().polylines(self.c, [pts.reshape(-1, 1, 2)], False, color, thick, 16)

    def points(self, xs, ys, color, r=3) -> None:
        for x, y in zip(xs, ys):
            _cv2().circle(self.c, self.px(x, y), r, color, -1, 16)


def _limits(values: Sequence[float], pad: float = 0.05, zero: bool = False) -> tuple[float, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
    if zero:
        lo = min(lo, 0.0)
    if hi - lo < 1e-12:
        hi = lo + 1.0
    span = hi - lo
    return (lo if zero and lo == 0.0 else lo - pad * span, hi + pad * span)


# ----- intrinsics ---------------------------------------------------------------------------


def intrinsics_report(result, background: Optional[np.ndarray] = None) -> np.ndarray:
    """Corner coverage over the image (every view's corners, empty 3x3 regions in red) with each
    corner's residual vector (magnified), beside a bar chart of the per-view reprojection errors."""
    cv2 = _cv2()
    w, h = result.image_size_wh
    scale = min(1.0, 520.0 / w)
    cw, ch = int(round(w * scale)), int(round(h * scale))
    if background is not None:
        left = cv2.resize(_to_bgr(background), (cw, ch), interpolation=cv2.INTER_AREA)
        left = (left.astype(np.float32) * 0.45 + 140).astype(np.uint8)
    else:
        left = np.full((ch, cw, 3), 235, np.uint8)
    region_names = result.coverage.missing
    names3 = [
        ["top-left corner", "top edge", "top-right corner"],
        ["left edge", "centre", "right edge"],
        ["bottom-left corner", "bottom edge", "bottom-right corner"],
    ]
    overlay = left.copy()
    for r in range(3):
        for q in range(3):
            if names3[r][q] in region_names:
                cv2.rectangle(overlay, (q * cw // 3, r * ch // 3), ((q + 1) * cw // 3, (r + 1) * ch // 3), _RED, -1)
    left = cv2.addWeighted(overlay, 0.35, left, 0.65, 0)
    for i in range(1, 3):
        cv2.line(left, (i * cw // 3, 0), (i * cw // 3, ch), _GREY, 1)
        cv2.line(left, (0, i * ch // 3), (cw, i * ch // 3), _GREY, 1)
    rng = np.random.default_rng(7)
    residuals = list(getattr(result, "residuals_px", ()) or ())
    # Residual vectors (detected minus reprojected corner), magnified so the largest is 20 px
    # long; a bad view stands out as long or aligned arrows, drawn red like its bar.
    rmax = max((float(np.max(np.linalg.norm(r, axis=1))) for r in residuals if len(r)), default=0.0)
    gain = 20.0 / rmax if rmax > 0 else 0.0
    med = float(np.median(result.per_view_errors_px)) if result.per_view_errors_px else 0.0
    for k, v in enumerate(result.views):
        color = tuple(int(c) for c in rng.integers(40, 220, 3))
        pts = v.corners_px * scale
        for p in pts:
            cv2.circle(left, (int(round(p[0])), int(round(p[1]))), 2, color, -1, 16)
        hull = cv2.convexHull(np.round(pts).astype(np.int32).reshape(-1, 1, 2))
        cv2.polylines(left, [hull], True, color, 1, 16)
        if k < len(residuals) and gain > 0:
            bad = result.per_view_errors_px[k] > max(3 * med, 1.0)
            for p, r in zip(pts, residuals[k]):
                tip = p + np.asarray(r) * gain
                cv2.arrowedLine(left, (int(round(p[0])), int(round(p[1]))), (int(round(tip[0])), int(round(tip[1]))),
                                _RED if bad else _BLACK, 1, 16, tipLength=0.25)
    lines = [
        f"{result.model}: fx {result.K[0, 0]:.1f} fy {result.K[1, 1]:.1f} cx {result.K[0, 2]:.1f} cy {result.K[1, 2]:.1f}",
        f"RMS {result.rms_px:.3f} px, {len(result.views)} views, {len(result.rejected)} rejected, "
        f"coverage {result.coverage.fraction:.0%}",
    ]
    if gain > 0:
        lines.append(f"arrows: residuals x{gain:.0f} (largest {rmax:.2f} px)")
    if region_names:
        lines.append("no corners in red regions: put the board there")
    _text_box(left, lines, (4, 4), 0.42)

    pw = 360
    panel = np.full((max(ch, 300), pw, 3), 255, np.uint8)
    errs = list(result.per_view_errors_px)
    names = [v.name for v in result.views]
    n = max(1, len(errs))
    top, bottom = 40, panel.shape[0] - 40
    x0, x1 = 110, pw - 20
    emax = max(max(errs, default=1.0) * 1.15, 1e-3)
    bar_h = max(2, int((bottom - top) / n * 0.7))
    _text(panel, "per-view reprojection error (px)", (10, 22), 0.45)
    for i, (nm, e) in enumerate(zip(names, errs)):
        y = top + int((i + 0.5) * (bottom - top) / n)
        xe = x0 + int(e / emax * (x1 - x0))
        col = _RED if e > max(3 * float(np.median(errs)), 1.0) else _BLUE
        cv2.rectangle(panel, (x0, y - bar_h // 2), (xe, y + bar_h // 2), col, -1)
        _text(panel, nm[-14:], (6, y + 4), 0.35)
        if bar_h >= 8:
            _text(panel, f"{e:.2f}", (xe + 3, y + 4), 0.33)
    xr = x0 + int(result.rms_px / emax * (x1 - x0))
    cv2.line(panel, (xr, top - 6), (xr, bottom + 4), _ORANGE, 1)
    _text(panel, f"RMS {result.rms_px:.2f}", (max(x0, xr - 30), bottom + 20), 0.4, _ORANGE)
    out = np.full((max(ch, panel.shape[0]), cw + pw, 3), 255, np.uint8)
    out[:ch, :cw] = left
    out[: panel.shape[0], cw:] = panel
    return out


# ----- stereo -------------------------------------------------------------------------------


def stereo_report(result, left_image: np.ndarray, right_image: np.ndarray, line_step_px: int = 24) -> np.ndarray:
    """The rectified pair side by side with horizontal lines: matching features must lie on the
    same line."""
    cv2 = _cv2()
    (lx, ly), (rx, ry) = result.rectify_maps()
    lr = cv2.remap(_to_bgr(left_image), lx, ly, cv2.INTER_LINEAR)
    rr = cv2.remap(_to_bgr(right_image), rx, ry, cv2.INTER_LINEAR)
    pair = np.hstack([lr, rr])
    for y in range(line_step_px // 2, pair.shape[0], line_step_px):
        cv2.line(pair, (0, y), (pair.shape[1] - 1, y), (0, 200, 0), 1)
    cv2.line(pair, (lr.shape[1], 0), (lr.shape[1], pair.shape[0]), _WHITE, 1)
    _text_box(
        pair,
        [
            f"rectified pair: baseline {result.baseline_m:.4g}, rotation {result.rotation_deg:.2f} deg",
            f"stereo RMS {result.rms_px:.3f} px, epipolar error {result.epipolar_error_px:.3f} px "
            f"(max {result.epipolar_error_max_px:.2f})",
        ],
        (4, 4),
        0.45,
    )
    if pair.shape[1] > 1280:
        s = 1280 / pair.shape[1]
        pair = cv2.resize(pair, (1280, int(pair.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return pair


# ----- ground -------------------------------------------------------------------------------


def ground_report(result, image: np.ndarray, camera) -> np.ndarray:
    """The floor board with its corners and axes, and the horizon of the floor plane."""
    cv2 = _cv2()
    img = _to_bgr(image)
    cam = camera.scaled_to(img.shape[1], img.shape[0])
    cv2.drawChessboardCorners(img, result.board.pattern_size, result.view.corners_px.reshape(-1, 1, 2).astype(np.float32), True)
    L = 3 * result.board.square_m
    axes = np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, -L]], np.float64)
    uv, _ = cv2.projectPoints(axes, result.rvec, result.tvec, cam.K, cam.dist)
    uv = uv.reshape(-1, 2)
    o = tuple(int(round(v)) for v in uv[0])
    for p, col in zip(uv[1:], (_RED, _GREEN, _BLUE)):
        cv2.arrowedLine(img, o, tuple(int(round(v)) for v in p), col, 2, 16, tipLength=0.15)
    # Horizon: floor directions at infinity, kept to the field of view the lens model is valid
    # for (beyond it a distortion polynomial folds back into the image).
    m = result.mount
    level = type(m)(0.0, 0.0, m.z_m, m.roll_deg, m.pitch_deg, 0.0)
    w, h = cam.image_size_wh
    edge_xy = cam.undistort_normalized(np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [w / 2, 0], [0, h / 2], [w - 1, h / 2], [w / 2, h - 1]], float))
    lim = np.nanmax(np.abs(edge_xy), axis=0) * 1.02 if np.isfinite(edge_xy).any() else np.zeros(2)
    dirs = []
    for az in np.radians(np.linspace(-85, 85, 341)):
        d_cam = level.R_robot_cam.T @ np.array([math.cos(az), math.sin(az), 0.0])
        if d_cam[2] > 1e-6:
            xy = d_cam[:2] / d_cam[2]
            if abs(xy[0]) <= lim[0] and abs(xy[1]) <= lim[1]:
                dirs.append([xy[0], xy[1], 1.0])
    horizon = "orange: the floor's horizon"
    pts = np.zeros((0, 2), np.int32)
    if dirs:
        hz = cam.project(np.array(dirs))
        ok = np.isfinite(hz).all(axis=1) & cam.in_image(hz)
        pts = np.round(hz[ok]).astype(np.int32)
    if len(pts) > 1:
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, _ORANGE, 2, 16)
    else:
        horizon = "the floor's horizon is " + ("above" if m.pitch_deg > 0 else "below") + " the image"
    _text_box(
        img,
        [
            f"height {m.z_m:.3f}  pitch {m.pitch_deg:+.2f} deg  roll {m.roll_deg:+.2f} deg",
            f"board yaw {result.board_yaw_deg:+.1f} deg, distance {result.board_distance_m:.3f}, RMS {result.rms_px:.2f} px",
            horizon,
        ],
        (4, 4),
        0.45,
    )
    return img


# ----- focal --------------------------------------------------------------------------------


def focal_report(result, image: np.ndarray) -> np.ndarray:
    cv2 = _cv2()
    img = _to_bgr(image)
    x1, y1, x2, y2 = (int(round(v)) for v in result.box_xyxy)
    cv2.rectangle(img, (x1, y1), (x2, y2), _GREEN, 2)
    w, h = result.image_size_wh
    c = (int(round((w - 1) / 2)), int(round((h - 1) / 2)))
    cv2.drawMarker(img, c, _ORANGE, cv2.MARKER_CROSS, 20, 1)
    _text_box(
        img,
        [
            f"box {x2 - x1} px wide at {result.distance_m} m, W = {result.width_m} m ({result.box_source})",
            f"f = R*w/W = {result.fx_px:.1f} px (no distortion, centre principal point)",
        ],
        (4, 4),
        0.45,
    )
    return img


# ----- row curve ----------------------------------------------------------------------------


def row_curve_report(
    rows_px: Sequence[float],
    distances_m: Sequence[float],
    predict: Callable[[np.ndarray], np.ndarray],
    title: str = "",
    valid_rows: Optional[tuple[float, float]] = None,
    size_wh: tuple[int, int] = (720, 460),
) -> np.ndarray:
    """Samples (distance against contact row) and the fitted curve, with residuals below."""
    rows = np.asarray(rows_px, dtype=np.float64)
    dist = np.asarray(distances_m, dtype=np.float64)
    w, h = size_wh
    canvas = np.full((h, w, 3), 255, np.uint8)
    lo, hi = float(rows.min()), float(rows.max())
    grid = np.linspace(lo, hi, 200)
    fit = np.asarray(predict(grid), dtype=np.float64)
    res = dist - np.asarray(predict(rows), dtype=np.float64)
    xlim = _limits(rows)
    _text(canvas, title, (70, 22), 0.5)
    _text(canvas, "red: samples, blue: fit, green: valid rows", (70, 44), 0.42, _GREY)
    top = _Axes(canvas, (70, 72, w - 20, int(h * 0.62)), xlim, _limits(list(dist) + list(fit)), "", "distance (m)")
    if valid_rows is not None:
        a, b = top.px(valid_rows[0], top.ylim[0])[0], top.px(valid_rows[1], top.ylim[0])[0]
        _cv2().line(canvas, (a, top.y1 - 3), (b, top.y1 - 3), _GREEN, 3)
    top.polyline(grid, fit, _BLUE, 2)
    top.points(rows, dist, _RED, 4)
    rlim = float(max(np.max(np.abs(res)) * 1.2, 1e-6))
    bot = _Axes(canvas, (70, int(h * 0.62) + 40, w - 20, h - 50), xlim, (-rlim, rlim), "contact row v (px)", "residual (m)")
    bot.polyline([xlim[0], xlim[1]], [0.0, 0.0], _GREY, 1)
    bot.points(rows, res, _RED, 3)
    return canvas
