"""Rectification of a raw stereo pair with maps computed once from ``edge calibrate stereo``'s YAML.

The YAML (``edge.calibration.stereo.StereoResult.to_dict``) holds ``left``/``right``
(image_size_wh, camera_matrix, dist_coeffs), ``R1 R2 P1 P2`` from ``cv2.stereoRectify`` and ``T``.
The rectified left camera is P1's 3x3 part with no distortion; the baseline is
-P2[0,3]/P2[0,0] (= |T| for a horizontal pair); ``disparity_offset_px`` = P1's cx - P2's cx
(0 with CALIB_ZERO_DISPARITY) is what a disparity carries besides f·B/Z.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from edge.camera_model import CameraModel, read_calibration_yaml
from edge.errors import CalibrationError
from edge.lazy import cv2 as _cv2

log = logging.getLogger(__name__)


class Rectifier:
    """Cached ``cv2.remap`` maps (fixed-point, CV_16SC2) for both views of one stereo rig."""

    def __init__(self, left: CameraModel, right: CameraModel, R1, R2, P1, P2) -> None:
        cv2 = _cv2()
        if left.image_size_wh != right.image_size_wh:
            raise CalibrationError(f"stereo calibration: left is {left.image_size_wh} but right is {right.image_size_wh}")
        R1, R2, P1, P2 = (np.asarray(a, dtype=np.float64) for a in (R1, R2, P1, P2))
        for name, a, shape in (("R1", R1, (3, 3)), ("R2", R2, (3, 3)), ("P1", P1, (3, 4)), ("P2", P2, (3, 4))):
            if a.shape != shape:
                raise CalibrationError(f"stereo calibration: {name} must be {shape[0]}x{shape[1]}, got {a.shape}")
        if not P2[0, 0] > 0 or P2[0, 3] == 0 or abs(P2[1, 3]) > 1e-9 * abs(P2[0, 3]):
            raise CalibrationError(
                "stereo calibration: P2 must describe a horizontal pair (P2[0][3] = -f·B, P2[1][3] = 0); "
                "vertical rigs are not supported"
            )
        self.image_size_wh = left.image_size_wh
        size = left.image_size_wh
        self._maps_left = cv2.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_16SC2)
        self._maps_right = cv2.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_16SC2)
        K = P1[:, :3].copy()
        self.camera_left = CameraModel(K, np.zeros(5), size)
        self.baseline_m = float(abs(P2[0, 3] / P2[0, 0]))
        self.disparity_offset_px = float(P1[0, 2] - P2[0, 2])

    @classmethod
    def from_calibration_yaml(cls, path: str | Path) -> "Rectifier":
        data = read_calibration_yaml(path, "stereo calibration", "edge calibrate stereo")
        return cls.from_dict(data, where=str(path))

    @classmethod
    def from_dict(cls, data, where: str = "stereo calibration") -> "Rectifier":
        if not isinstance(data, dict):
            raise CalibrationError(f"{where}: expected a mapping (the output of `edge calibrate stereo`)")
        missing = [k for k in ("left", "right", "R1", "R2", "P1", "P2") if k not in data]
        if missing:
            raise CalibrationError(
                f"{where}: missing {', '.join(missing)}; is this a stereo calibration from `edge calibrate stereo`?"
            )
        left = CameraModel.from_dict(data["left"], where=f"{where}: left")
        right = CameraModel.from_dict(data["right"], where=f"{where}: right")
        try:
            return cls(left, right, data["R1"], data["R2"], data["P1"], data["P2"])
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: R1/R2/P1/P2 must be numeric matrices: {exc}") from exc
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: {exc}") from exc

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both raw images remapped into the rectified pair (new arrays; inputs untouched)."""
        cv2 = _cv2()
        w, h = self.image_size_wh
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != w or img.shape[0] != h:
                raise CalibrationError(
                    f"stereo: the {name} image is {img.shape[1]}x{img.shape[0]} but the calibration is for {w}x{h}"
                )
        lr = cv2.remap(left, self._maps_left[0], self._maps_left[1], cv2.INTER_LINEAR)
        rr = cv2.remap(right, self._maps_right[0], self._maps_right[1], cv2.INTER_LINEAR)
        return lr, rr

