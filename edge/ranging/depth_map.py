"""``depth_map``: range a box from an aligned depth image (``Frame.depth_m``, an OAK's stereo
depth aligned to its RGB camera) with depthai's SpatialLocationCalculator semantics.

What the device does (depthai v3, ``SpatialUtils.cpp`` of depthai-core, which the host and the
device both run), and what this module does the same way:

- **ROI**: the box scaled about its centre by ``scale_factor`` (the detection network's
  ``bBoxScaleFactor``). Its corners are clamped to the image (top-left to 0..w-1 / 0..h-1,
  bottom-right to 0..w / 0..h) and truncated to integers; columns ``xstart <= x < xend`` and rows
  ``ystart <= y < yend`` are read, every ``step_px``-th one starting at the corner (AUTO: 2 for
  MEDIAN and MODE, 1 for the others).
  The device uses the corner pixel convention (pixel i spans [i, i+1)); our boxes use the
  pixel-centre one (pixel i spans [i-0.5, i+0.5], see ``edge.camera_model``), so the box is
  shifted by +0.5 px before truncating: a pixel is read iff ``floor(x1s + 0.5) <= i <
  floor(x2s + 0.5)`` (x1s, x2s the scaled box edges), the same pixels the device reads.
- **Valid depths**: integer millimetres strictly between the thresholds, ``lower_mm < d <
  upper_mm`` (both limits excluded; 0 = unknown is excluded by any lower >= 0). Our ``depth_m`` is
  float metres with NaN for unknown; it is rounded to integer mm first (exact for an OAK, whose
  depth is integer mm; at most 0.5 mm for other sources).
- **Statistic** over the valid depths: MEDIAN = the element at index n//2 of the sorted values
  (``nth_element``: the upper middle for even n, no averaging), MEAN (AVERAGE) = sum / n, MIN, MAX,
  MODE = the most frequent integer-mm value (a 1-mm histogram), ties going to the smallest depth.
- **X, Y** from the ROI centre (the box centre) and Z: the device computes X = (u-cx)·Z/fx,
  Y = (v-cy)·Z/fy with the frame's pinhole K (y down, like ours). Here the centre pixel's ray
  through the full lens model is scaled to z = Z (``CameraModel.undistort_normalized``), which is
  the same for a distortion-free camera and correct for one with distortion.
- No valid depth: status ``no_valid_depth`` (the device reports Z = 0).

Uncertainty (ours; the device reports none): the robust spread of the valid depths,
s = 1.4826·MAD (the standard deviation for Gaussian noise), gives the statistic's error
s/sqrt(n) for MEDIAN, MEAN and MODE and s for MIN and MAX (one extreme sample does not average);
neighbouring stereo depths are correlated and share calibration error, so a floor proportional to
depth, ``sigma_floor_rel``·Z (1 % by default, about what OAK-D stereo achieves within a few
metres), is added in quadrature: sigma_Z = sqrt((s/sqrt(n))² + (sigma_floor_rel·Z)²). The range's
sigma is sigma_Z scaled by range/Z (the centre ray is fixed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError
from edge.ranging.base import check_frame, parse_box
from edge.types import Frame, RangeResult

#: Algorithm names (lower case, as in config); ``average`` is accepted for ``mean`` (depthai v2's
#: name and the C++ enum's).
ALGORITHMS = ("median", "mean", "min", "max", "mode")
_ALIASES = {"average": "mean"}
MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class RoiDepth:
    """The depth statistic of one ROI: ``z_m`` (None when no depth was valid), the number of
    valid and of read pixels, the robust spread ``spread_m`` (1.4826·MAD) and the pixel ROI
    ``roi_xyxy`` (xstart, ystart, xend, yend: half-open integer bounds)."""

    z_m: Optional[float]
    n_valid: int
    n_read: int
    spread_m: float
    roi_xyxy: tuple[int, int, int, int]


def normalize_algorithm(name: str) -> str:
    """``median``, ``mean``, ``min``, ``max`` or ``mode`` from a config value (any case;
    ``average`` means ``mean``); ConfigError otherwise."""
    key = str(name).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in ALGORITHMS:
        raise ConfigError(f"depth_map: algorithm {name!r} is not one of {', '.join(ALGORITHMS)} (or average)")
    return key


def auto_step_px(algorithm: str) -> int:
    """depthai's AUTO step: every second pixel for MEDIAN and MODE, every pixel otherwise."""
    return 2 if algorithm in ("median", "mode") else 1


def scaled_roi(box_xyxy: np.ndarray, scale_factor: float, image_size_wh: tuple[int, int]) -> tuple[int, int, int, int]:
    """The pixel ROI (xstart, ystart, xend, yend), half-open, that the device reads for a box
    (pixel-centre convention) scaled about its centre by ``scale_factor``."""
    w, h = image_size_wh
    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    cx, cy = (x1 + x2) / 2.0, (y1 + y2) / 2.0
    hw, hh = (x2 - x1) / 2.0 * scale_factor, (y2 - y1) / 2.0 * scale_factor
    # to the device's corner convention, then its clampRectCorners
    tlx = min(max(0.0, cx - hw + 0.5), float(w - 1))
    tly = min(max(0.0, cy - hh + 0.5), float(h - 1))
    brx = min(max(0.0, cx + hw + 0.5), float(w))
    bry = min(max(0.0, cy + hh + 0.5), float(h))
    return int(tlx), int(tly), int(brx), int(bry)


def depth_statistic_mm(valid_mm: np.ndarray, algorithm: str) -> float:
    """The device's statistic of valid integer-mm depths (a non-empty 1-D array)."""
    v = np.asarray(valid_mm)
    if v.size == 0:
        raise ValueError("depth_statistic_mm: no valid depths")
    if algorithm == "median":
        k = v.size // 2
        return float(np.partition(v, k)[k])
    if algorithm == "mean":
        return float(np.mean(v, dtype=np.float64))
    if algorithm == "min":
        return float(v.min())
    if algorithm == "max":
        return float(v.max())
    if algorithm == "mode":
        lo = int(v.min())
        counts = np.bincount((v - lo).astype(np.int64))
        return float(lo + int(np.argmax(counts)))  # argmax: the first (smallest) of equal counts
    raise ValueError(f"depth_statistic_mm: unknown algorithm {algorithm!r}")


def roi_depth(depth_m: np.ndarray, box_xyxy: np.ndarray, *, scale_factor: float = 0.5, lower_mm: int = 100,
              upper_mm: int = 10000, algorithm: str = "median", step_px: Optional[int] = None) -> RoiDepth:
    """SpatialLocationCalculator's depth of one box in a float32 metres depth map (NaN unknown)."""
    algorithm = normalize_algorithm(algorithm)
    step = auto_step_px(algorithm) if step_px is None else int(step_px)
    d = np.asarray(depth_m)
    h, w = d.shape[:2]
    xs, ys, xe, ye = scaled_roi(box_xyxy, scale_factor, (w, h))
    patch = d[ys:ye:step, xs:xe:step].astype(np.float64)
    n_read = int(patch.size)
    with np.errstate(invalid="ignore"):
        mm = np.where(np.isfinite(patch), np.rint(patch * 1000.0), 0.0)
    valid = mm[(mm > lower_mm) & (mm < upper_mm)]
    if valid.size == 0:
        return RoiDepth(None, 0, n_read, math.nan, (xs, ys, xe, ye))
    z_mm = depth_statistic_mm(valid, algorithm)
    mad_mm = float(np.median(np.abs(valid - np.median(valid))))
    return RoiDepth(z_mm / 1000.0, int(valid.size), n_read, MAD_TO_SIGMA * mad_mm / 1000.0, (xs, ys, xe, ye))


class DepthMapRanger:
    """Ranges boxes on ``Frame.depth_m`` (see the module docstring for the exact semantics).

    ``camera`` is the model of the image the depth is aligned to, at the frame's resolution;
    ``lower_mm``/``upper_mm`` are the exclusive depth thresholds in millimetres (the device's
    units); ``step_px`` None is depthai's AUTO; ``min_valid_px`` valid depths are needed (1, like
    the device)."""

    method = "depth_map"
    estimate_many = None  # one box at a time

    def __init__(self, camera: CameraModel, *, scale_factor: float = 0.5, lower_mm: int = 100, upper_mm: int = 10000,
                 algorithm: str = "median", step_px: Optional[int] = None, sigma_floor_rel: float = 0.01,
                 min_valid_px: int = 1) -> None:
        self.algorithm = normalize_algorithm(algorithm)
        if not (isinstance(scale_factor, (int, float)) and 0 < scale_factor <= 1):
            raise ConfigError(f"depth_map: scale_factor must be in (0, 1], got {scale_factor!r}")
        lo, hi = _as_mm(lower_mm, "lower_mm"), _as_mm(upper_mm, "upper_mm")
        if hi <= lo:
            raise ConfigError(f"depth_map: upper_mm ({hi}) must be greater than lower_mm ({lo})")
        if step_px is not None and not (isinstance(step_px, int) and not isinstance(step_px, bool) and step_px >= 1):
            raise ConfigError(f"depth_map: step_px must be an integer >= 1 or null (AUTO), got {step_px!r}")
        if not (isinstance(sigma_floor_rel, (int, float)) and sigma_floor_rel >= 0):
            raise ConfigError(f"depth_map: sigma_floor_rel must be >= 0, got {sigma_floor_rel!r}")
        if not (isinstance(min_valid_px, int) and min_valid_px >= 1):
            raise ConfigError(f"depth_map: min_valid_px must be an integer >= 1, got {min_valid_px!r}")
        self.camera = camera
        self.scale_factor = float(scale_factor)
        self.lower_mm, self.upper_mm = lo, hi
        self.step_px = step_px
        self.sigma_floor_rel = float(sigma_floor_rel)
        self.min_valid_px = int(min_valid_px)

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame]) -> RangeResult:
        if frame is None or frame.depth_m is None:
            return RangeResult.fail(self.method, "no_depth")
        check_frame(self.camera, frame)
        depth = frame.depth_m
        if tuple(depth.shape[:2]) != frame.shape_hw or depth.ndim != 2:
            raise CalibrationError(
                f"depth_map: depth_m is {tuple(depth.shape)} but the image is {frame.shape_hw}; "
                "the depth must be aligned to the image (one value per pixel)"
            )
        box = parse_box(box_xyxy)
        if box is None:
            return RangeResult.fail(self.method, "degenerate")
        roi = roi_depth(depth, box, scale_factor=self.scale_factor, lower_mm=self.lower_mm,
                        upper_mm=self.upper_mm, algorithm=self.algorithm, step_px=self.step_px)
        if roi.z_m is None or roi.n_valid < self.min_valid_px:
            return RangeResult.fail(self.method, "no_valid_depth")
        xy = self.camera.undistort_normalized(np.array([[(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0]]))[0]
        if not np.all(np.isfinite(xy)):
            return RangeResult.fail(self.method, "degenerate")
        z = roi.z_m
        spread = roi.spread_m if self.algorithm in ("min", "max") else roi.spread_m / math.sqrt(roi.n_valid)
        sigma_z = math.hypot(spread, self.sigma_floor_rel * z)
        ray_len = math.sqrt(1.0 + float(xy[0]) ** 2 + float(xy[1]) ** 2)
        xyz = (float(xy[0]) * z, float(xy[1]) * z, z)
        return RangeResult(self.method, "ok", xyz, sigma_z * ray_len)


def _as_mm(v: Any, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) or v < 0:
        raise ConfigError(f"depth_map: {name} must be a number of millimetres >= 0, got {v!r}")
    if float(v) != int(v):
        raise ConfigError(f"depth_map: {name} must be whole millimetres (the device compares integers), got {v!r}")
    return int(v)


#: Keys a config entry may set for ``depth_map`` (in a ``depth_map:`` sub-section or on the entry).
CONFIG_KEYS = ("scale_factor", "lower_mm", "upper_mm", "algorithm", "step_px", "sigma_floor_rel", "min_valid_px")


def build_depth_map_ranger(entry, camera: CameraModel) -> DepthMapRanger:
    """The ranger for a per-class config entry: settings from ``entry.depth_map`` (an object or a
    mapping) when present, else from the entry's own attributes of the same names
    (:data:`CONFIG_KEYS`); absent or None values keep the defaults."""
    section = getattr(entry, "depth_map", None)
    if isinstance(entry, dict):
        section = entry.get("depth_map", entry)
    src = entry if section is None else section

    def get(key: str):
        return src.get(key) if isinstance(src, dict) else getattr(src, key, None)

    kwargs = {k: get(k) for k in CONFIG_KEYS if get(k) is not None}
    return DepthMapRanger(camera, **kwargs)
