"""The one-shot focal length of "Distance Estimation System by using Mono Camera for Warehouse
Mobile Robot", for users without a chessboard: photograph an object of
known width W at a known distance R (measured along the optical axis, to the object's front
face) and f = R·w_px/W. It ignores lens distortion and assumes the principal point is at the
image centre, so it is a stop-gap: calibrate with a chessboard when you can.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np

from edge.calibration.chessboard import ImageLike
from edge.errors import CalibrationError, ConfigError
from edge.types import Detections

log = logging.getLogger(__name__)

WARNING = (
    "one-shot focal length: ignores lens distortion and assumes the principal point is at the image "
    "centre; expect a few % of range error away from the centre. Calibrate with a chessboard "
    "(`edge calibrate intrinsics`) when you can."
)

Detector = Callable[[np.ndarray], Detections]


def _load_bgr(image: ImageLike) -> np.ndarray:
    if isinstance(image, np.ndarray):
        return image
    import cv2

    img = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if img is None:
        raise CalibrationError(f"{image}: cannot read the image file")
    return img


def parse_box(text: str) -> tuple[float, float, float, float]:
    """``"x1,y1,x2,y2"`` to a box; x2 > x1 and y2 > y1."""
    try:
        vals = tuple(float(v) for v in str(text).split(","))
    except ValueError as exc:
        raise ConfigError(f"--box: expected x1,y1,x2,y2 in pixels, got {text!r}") from exc
    if len(vals) != 4:
        raise ConfigError(f"--box: expected 4 numbers x1,y1,x2,y2, got {len(vals)} in {text!r}")
    if not (vals[2] > vals[0] and vals[3] > vals[1]):
        raise ConfigError(f"--box: needs x2 > x1 and y2 > y1, got {text!r}")
    return vals  # type: ignore[return-value]


@dataclass(frozen=True)
class FocalResult:
    image_size_wh: tuple[int, int]
    box_xyxy: tuple[float, float, float, float]
    box_source: str
    distance_m: float
    width_m: float
    height_m: Optional[float]
    fx_px: float
    fy_px: float
    warnings: tuple[str, ...]

    @property
    def camera_matrix(self) -> np.ndarray:
        w, h = self.image_size_wh
        return np.array([[self.fx_px, 0.0, (w - 1) / 2.0], [0.0, self.fy_px, (h - 1) / 2.0], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return {
            "image_size_wh": [int(v) for v in self.image_size_wh],
            "camera_matrix": [[float(v) for v in row] for row in self.camera_matrix],
            "dist_coeffs": [0.0, 0.0, 0.0, 0.0, 0.0],
            "source": "one_shot_focal",
            "one_shot": {
                "box_xyxy": [round(float(v), 2) for v in self.box_xyxy],
                "box_source": self.box_source,
                "distance_m": float(self.distance_m),
                "width_m": float(self.width_m),
                "height_m": None if self.height_m is None else float(self.height_m),
            },
            "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        w, h = self.image_size_wh
        lines = [
            f"one-shot focal length from a {self.box_xyxy[2] - self.box_xyxy[0]:.1f} px wide box ({self.box_source}) "
            f"at {self.distance_m} m: fx {self.fx_px:.2f} px, fy {self.fy_px:.2f} px, "
            f"principal point at the centre ({(w - 1) / 2:.1f}, {(h - 1) / 2:.1f})",
        ]
        lines += [f"  warning: {x}" for x in self.warnings]
        return "\n".join(lines)


def box_from_detector(
    image: np.ndarray, detector: Detector, class_name: Optional[str] = None
) -> tuple[tuple[float, float, float, float], str]:
    """The most confident detection (of ``class_name`` when given) and a description of it."""
    dets = detector(image)
    keep = np.ones(len(dets.xyxy), bool)
    if class_name is not None:
        ids = [i for i, n in enumerate(dets.names) if n == class_name]
        keep &= np.isin(dets.class_id, ids)
    if not np.any(keep):
        what = f"no {class_name!r} detection" if class_name else "no detection"
        raise CalibrationError(f"focal: {what} in the image; give the object's box with --box x1,y1,x2,y2")
    idx = np.flatnonzero(keep)
    best = int(idx[np.argmax(dets.confidence[idx])])
    cid = int(dets.class_id[best])
    name = dets.names[cid] if 0 <= cid < len(dets.names) else str(cid)
    box = tuple(float(v) for v in dets.xyxy[best])
    return box, f"detector: {name} {float(dets.confidence[best]):.2f}"  # type: ignore[return-value]


def one_shot_focal(
    image: ImageLike,
    distance_m: float,
    width_m: float,
    box_xyxy: Optional[Sequence[float]] = None,
    detector: Optional[Detector] = None,
    height_m: Optional[float] = None,
    class_name: Optional[str] = None,
) -> FocalResult:
    """f = R·w_px/W from one photo (the known-size pinhole relation). Without ``box_xyxy`` the box is the most
    confident detection of ``detector`` (a callable image -> Detections). With ``height_m``,
    fy comes from the box height the same way; otherwise fy = fx (square pixels)."""
    if not (distance_m > 0 and np.isfinite(distance_m)):
        raise ConfigError(f"--distance-m: must be a positive distance, got {distance_m}")
    if not (width_m > 0 and np.isfinite(width_m)):
        raise ConfigError(f"--width-m: must be a positive width, got {width_m}")
    if height_m is not None and not (height_m > 0 and np.isfinite(height_m)):
        raise ConfigError(f"--height-m: must be a positive height, got {height_m}")
    img = _load_bgr(image)
    h, w = img.shape[:2]
    if box_xyxy is not None:
        box = tuple(float(v) for v in box_xyxy)
        if len(box) != 4 or not (box[2] > box[0] and box[3] > box[1]):
            raise ConfigError(f"--box: needs x1,y1,x2,y2 with x2 > x1 and y2 > y1, got {box_xyxy}")
        src = "given"
    elif detector is not None:
        box, src = box_from_detector(img, detector, class_name)
    else:
        raise ConfigError("focal: give the object's box with --box x1,y1,x2,y2 (or a detector to find it)")
    warnings = [WARNING]
    margin = 2.0
    if box[0] <= margin or box[1] <= margin or box[2] >= w - 1 - margin or box[3] >= h - 1 - margin:
        warnings.append("the box touches the image border: the object may be cut off, so its width is wrong")
    cxo, cyo = (box[0] + box[2]) / 2 - (w - 1) / 2, (box[1] + box[3]) / 2 - (h - 1) / 2
    if np.hypot(cxo / w, cyo / h) > 0.15:
        warnings.append("the object is far from the image centre: distortion biases a one-shot focal; centre it")
    w_px = box[2] - box[0]
    fx = distance_m * w_px / width_m
    fy = distance_m * (box[3] - box[1]) / height_m if height_m is not None else fx
    if w_px < 40:
        warnings.append(f"the object is only {w_px:.0f} px wide: a 1 px edge error is {100 / w_px:.1f} % of f; move closer")
    return FocalResult((w, h), box, src, float(distance_m), float(width_m), height_m, float(fx), float(fy), tuple(warnings))  # type: ignore[arg-type]
