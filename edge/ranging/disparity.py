"""Disparity matching in a band of a rectified pair, and the robust statistics taken on it.

Pure helpers for ``edge.ranging.stereo``: ``BandMatcher`` runs OpenCV's semi-global matcher on
a crop of both images that covers only what one box needs, with the disparity search window
shifted to ``[d_lo, d_lo + n)`` by cropping the right image ``d_lo`` columns further left (SGBM
then searches ``[0, n)`` on the crops); ``near_cluster`` finds the dominant near cluster of a
set of disparities (the object in front of its background).

Disparities are float32 pixels with NaN where unknown (SGBM's 1/16-px fixed point divided out).
Images are rectified: a left pixel (x, y) matches the right pixel (x - d, y).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from edge.lazy import cv2 as _cv2

log = logging.getLogger(__name__)

SGBM_MODES = ("sgbm", "sgbm_3way", "hh", "hh4")
LR_CHECKS = ("cross", "sgbm", "off")


def round_up16(n: float) -> int:
    """The smallest multiple of 16 (SGBM's unit for numDisparities) that is >= n, at least 16."""
    return max(16, int(math.ceil(n / 16.0)) * 16)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 single-channel view of a BGR (HxWx3), BGRA or grey image (a copy only when converted)."""
    cv2 = _cv2()
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    raise ValueError(f"stereo: expected a grey or BGR image, got shape {image.shape}")


def crop_padded(image: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """``image[y0:y1, x0:x1]`` where the window may reach outside the image: the outside is
    filled with the nearest edge pixels (those pixels are invalidated after matching)."""
    h, w = image.shape[:2]
    if y0 >= 0 and x0 >= 0 and y1 <= h and x1 <= w:
        return image[y0:y1, x0:x1]
    cv2 = _cv2()
    cy0, cy1 = max(y0, 0), min(y1, h)
    cx0, cx1 = max(x0, 0), min(x1, w)
    if cy1 <= cy0 or cx1 <= cx0:
        return np.zeros((y1 - y0, x1 - x0) + image.shape[2:], image.dtype)
    inner = image[cy0:cy1, cx0:cx1]
    return cv2.copyMakeBorder(inner, cy0 - y0, y1 - cy1, cx0 - x0, x1 - cx1, cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class MatchParams:
    """SGBM settings. ``p1``/``p2`` are the smoothness penalties per block pixel (OpenCV's usual
    8·bs² and 32·bs²); ``speckle_window_px`` and ``speckle_range_px`` drive SGBM's speckle filter
    (blobs of fewer pixels whose disparity varies by less than the range are removed)."""

    block_size: int = 5
    mode: str = "sgbm_3way"
    uniqueness_ratio: int = 10
    speckle_window_px: int = 60
    speckle_range_px: int = 2
    p1: int = 8
    p2: int = 32
    pre_filter_cap: int = 31
    colour: bool = False

    def __post_init__(self) -> None:
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"stereo: block_size must be odd and >= 1, got {self.block_size}")
        if self.mode not in SGBM_MODES:
            raise ValueError(f"stereo: mode {self.mode!r}: choose from {SGBM_MODES}")


class BandMatcher:
    """SGBM on crops; keeps one OpenCV matcher per (disparity count, block size, LR setting).
    Not thread-safe (OpenCV matchers keep buffers): one per thread."""

    def __init__(self, params: MatchParams = MatchParams()) -> None:
        self.params = params
        self._matchers: dict[tuple[int, int, bool, int], object] = {}

    def _matcher(self, n_disp: int, block_size: int, sgbm_lr: bool, channels: int = 1):
        key = (n_disp, block_size, sgbm_lr, channels)
        m = self._matchers.get(key)
        if m is None:
            cv2 = _cv2()
            p = self.params
            mode = {
                "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
                "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
                "hh": cv2.STEREO_SGBM_MODE_HH,
                "hh4": cv2.STEREO_SGBM_MODE_HH4,
            }[p.mode]
            area = block_size * block_size * channels
            m = cv2.StereoSGBM_create(
                minDisparity=0, numDisparities=n_disp, blockSize=block_size,
                P1=p.p1 * area, P2=p.p2 * area, disp12MaxDiff=1 if sgbm_lr else -1,
                preFilterCap=p.pre_filter_cap, uniquenessRatio=p.uniqueness_ratio,
                speckleWindowSize=p.speckle_window_px, speckleRange=p.speckle_range_px, mode=mode,
            )
            self._matchers[key] = m
        return m

    def _prepare(self, crop: np.ndarray) -> np.ndarray:
        """The crop as the matcher takes it: BGR when ``params.colour`` (and the image is BGR), else grey."""
        if self.params.colour and crop.ndim == 3 and crop.shape[2] == 3:
            return np.ascontiguousarray(crop)
        return to_gray(crop)

    def compute(self, left: np.ndarray, right: np.ndarray, n_disp: int, block_size: Optional[int] = None,
                sgbm_lr: bool = False) -> np.ndarray:
        """SGBM disparity (float32 px, NaN invalid) of two equal-size grey crops, search [0, n_disp)."""
        bs = self.params.block_size if block_size is None else block_size
        cn = 1 if left.ndim == 2 else left.shape[2]
        raw = self._matcher(n_disp, bs, sgbm_lr, cn).compute(left, right)
        d = raw.astype(np.float32) * (1.0 / 16.0)
        d[raw < 0] = np.nan
        return d

    def match_band(
        self,
        left: np.ndarray,
        right: np.ndarray,
        rows: tuple[int, int],
        cols: tuple[int, int],
        d_lo: int,
        n_disp: int,
        lr_check: str = "cross",
        lr_tolerance_px: float = 1.0,
        block_size: Optional[int] = None,
        context_px: int = 0,
    ) -> np.ndarray:
        """Left-view disparities (float32, NaN invalid) of the region ``rows`` x ``cols`` (half-open
        pixel ranges of the left image), searched over ``[d_lo, d_lo + n_disp)``.

        The crops add ``context_px`` rows above and below and the ``n_disp`` columns SGBM leaves
        unmatched at the left (and, for the ``cross`` check, at the right of the flipped pass).
        ``lr_check``: ``cross`` matches again with the right view as reference (both crops
        mirrored) and keeps pixels whose two disparities agree within ``lr_tolerance_px``;
        ``sgbm`` uses SGBM's own check on its cost volume (disp12MaxDiff = 1); ``off`` none.
        Pixels whose match window falls outside the right image are NaN. ``left``/``right``
        are the whole rectified images (grey or BGR; only the crops are converted)."""
        if lr_check not in LR_CHECKS:
            raise ValueError(f"stereo: lr_check {lr_check!r}: choose from {LR_CHECKS}")
        if n_disp % 16 or n_disp <= 0:
            raise ValueError(f"stereo: n_disp must be a positive multiple of 16, got {n_disp}")
        bs = self.params.block_size if block_size is None else block_size
        (y0, y1), (x0, x1) = rows, cols
        cy0, cy1 = y0 - context_px, y1 + context_px
        pad_right = n_disp if lr_check == "cross" else 0
        cx0, cx1 = x0 - n_disp - bs // 2 - 1, x1 + pad_right + bs // 2 + 1
        prep = self._prepare
        lc = prep(crop_padded(left, cy0, cy1, cx0, cx1))
        rc = prep(crop_padded(right, cy0, cy1, cx0 - d_lo, cx1 - d_lo))
        d = self.compute(lc, rc, n_disp, bs, sgbm_lr=(lr_check == "sgbm"))
        if lr_check == "cross":
            dr = self.compute(np.ascontiguousarray(rc[:, ::-1]), np.ascontiguousarray(lc[:, ::-1]), n_disp, bs)[:, ::-1]
            d = _cross_check(d, dr, lr_tolerance_px)
        sub = d[context_px:context_px + (y1 - y0), x0 - cx0:x1 - cx0] + np.float32(d_lo)
        # a match whose window reaches past the right image's left or right edge is unknown
        xs = np.arange(x0, x1, dtype=np.float32)[None, :] - sub
        w_right = right.shape[1]
        with np.errstate(invalid="ignore"):
            outside = (xs - bs // 2 < 0) | (xs + bs // 2 > w_right - 1)
        sub[outside] = np.nan
        if y0 < 0 or y1 > left.shape[0]:
            rows_out = (np.arange(y0, y1) < 0) | (np.arange(y0, y1) >= left.shape[0])
            sub[rows_out, :] = np.nan
        return sub


    def match_coarse(
        self,
        left: np.ndarray,
        right: np.ndarray,
        rows: tuple[int, int],
        cols: tuple[int, int],
        max_disparity_px: int,
        scale: int,
        context_px: int = 0,
        block_size: int = 3,
    ) -> np.ndarray:
        """A cheap first look: both crops downscaled by ``scale`` (area average), SGBM over the
        whole range ``[0, max_disparity_px)`` (in full-resolution pixels) with SGBM's own LR
        check. Returns disparities in full-resolution pixels on the coarse grid: element (i, j)
        covers left rows ``rows[0] + i·scale ...`` and columns ``cols[0] + j·scale ...``."""
        cv2 = _cv2()
        s = int(scale)
        if s < 1:
            raise ValueError(f"stereo: scale must be >= 1, got {scale}")
        (y0, y1), (x0, x1) = rows, cols
        n_c = round_up16(max_disparity_px / s)
        ctx = -(-context_px // s) * s
        lead = (n_c + block_size // 2 + 1) * s
        h_c = -(-(y1 - y0 + 2 * ctx) // s)
        w_c = -(-(x1 - x0 + lead + (block_size // 2 + 1) * s) // s)
        cy0, cx0 = y0 - ctx, x0 - lead
        lc = to_gray(crop_padded(left, cy0, cy0 + h_c * s, cx0, cx0 + w_c * s))
        rc = to_gray(crop_padded(right, cy0, cy0 + h_c * s, cx0, cx0 + w_c * s))
        if s > 1:
            lc = cv2.resize(lc, (w_c, h_c), interpolation=cv2.INTER_AREA)
            rc = cv2.resize(rc, (w_c, h_c), interpolation=cv2.INTER_AREA)
        d = self.compute(lc, rc, n_c, block_size, sgbm_lr=True) * np.float32(s)
        i0, j0 = ctx // s, lead // s
        return d[i0:i0 + -(-(y1 - y0) // s), j0:j0 + -(-(x1 - x0) // s)]


def _cross_check(d_left: np.ndarray, d_right: np.ndarray, tol_px: float) -> np.ndarray:
    """Keep left disparities whose right-view disparity at x - d agrees within ``tol_px``
    (both in the same crop coordinates: left x matches right x - d)."""
    h, w = d_left.shape
    xs = np.arange(w, dtype=np.float32)[None, :]
    with np.errstate(invalid="ignore"):
        xr = np.rint(xs - d_left)
        inside = np.isfinite(xr) & (xr >= 0) & (xr <= w - 1)
    xr_i = np.where(inside, xr, 0).astype(np.intp)
    back = np.take_along_axis(d_right, xr_i, axis=1)
    with np.errstate(invalid="ignore"):
        ok = inside & (np.abs(back - d_left) <= tol_px)
    return np.where(ok, d_left, np.float32(np.nan)).astype(np.float32)


@dataclass(frozen=True)
class Cluster:
    """A cluster of disparities: its range ``[lo_px, hi_px]`` (histogram bin edges), the median
    and 1.4826·MAD of its members, how many there are and their share of all valid values."""

    lo_px: float
    hi_px: float
    median_px: float
    spread_px: float
    count: int
    fraction: float


def near_cluster(
    values_px: np.ndarray,
    bin_px: float = 0.5,
    min_fraction: float = 0.2,
    valley_ratio: float = 0.5,
    min_count: int = 1,
) -> Optional[Cluster]:
    """The dominant near cluster of ``values_px`` (finite disparities): the histogram (bins of
    ``bin_px``, smoothed by [1 2 1]) is split at valleys that fall below ``valley_ratio`` of the
    lower of the two peaks beside them; of the clusters holding at least ``min_fraction`` of the
    values, the one with the largest disparity (nearest) wins. ``None`` when nothing qualifies."""
    v = np.asarray(values_px, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size < max(1, min_count):
        return None
    lo, hi = float(v.min()), float(v.max())
    n_bins = max(1, int(math.ceil((hi - lo) / bin_px + 1e-9)) + 1)
    edges = lo - bin_px / 2 + bin_px * np.arange(n_bins + 1)
    counts = np.bincount(np.clip(((v - edges[0]) / bin_px).astype(np.intp), 0, n_bins - 1), minlength=n_bins)
    smooth = np.convolve(np.pad(counts.astype(np.float64), 1), [0.25, 0.5, 0.25], mode="valid")
    bounds = _split_at_valleys(smooth, valley_ratio)
    for b0, b1 in reversed(bounds):  # nearest (largest disparity) first; the first that qualifies wins
        lo_px, hi_px = float(edges[b0]), float(edges[b1 + 1])
        n_in = int(counts[b0:b1 + 1].sum())
        if n_in < max(1, min_count) or n_in < min_fraction * v.size:
            continue
        members = v[(v >= lo_px) & (v < hi_px)]
        med = float(np.median(members))
        mad = float(np.median(np.abs(members - med))) * 1.4826
        return Cluster(lo_px, hi_px, med, mad, int(members.size), float(members.size / v.size))
    return None


def _split_at_valleys(h: np.ndarray, valley_ratio: float) -> list[tuple[int, int]]:
    """Bin ranges [b0, b1] (inclusive) of the histogram ``h`` between significant valleys."""
    n = h.size
    if n <= 2:
        return [(0, n - 1)]
    # local maxima (plateaus count once), in order
    peaks = [i for i in range(n) if h[i] > 0 and (i == 0 or h[i] >= h[i - 1]) and (i == n - 1 or h[i] > h[i + 1])]
    if len(peaks) <= 1:
        return [(0, n - 1)]
    cuts: list[int] = []
    left_peak = peaks[0]
    for p in peaks[1:]:
        seg = h[left_peak:p + 1]
        vi = left_peak + int(np.argmin(seg))
        if h[vi] < valley_ratio * min(h[left_peak], h[p]):
            cuts.append(vi)
            left_peak = p
        elif h[p] > h[left_peak]:
            left_peak = p
    out, start = [], 0
    for c in cuts:
        out.append((start, c))
        start = c + 1
    out.append((start, n - 1))
    return out
