"""Camera intrinsics, lens distortion and the mount pose.

``CameraModel`` maps between pixels and rays through OpenCV's distortion model
(k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]); ``MountPose`` maps between the OpenCV
camera frame (x right, y down, z forward) and the REP-103 robot frame (x forward, y left, z up),
whose origin is on the floor.

Pixel convention: integer coordinates are pixel centres, as in OpenCV.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from edge.errors import CalibrationError
from edge.lazy import cv2 as _cv2

# Camera axes expressed in the robot frame for a level, forward-looking camera:
# camera z (forward) -> robot +x, camera x (right) -> robot -y, camera y (down) -> robot -z.
_R_ROBOT_FROM_LEVEL_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_UNDISTORT_CRITERIA = None  # set lazily (needs cv2)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Pinhole intrinsics ``K`` (3x3), distortion ``dist`` (OpenCV order) for images of
    ``image_size_wh`` pixels, and the calibration's RMS reprojection error when known."""

    K: np.ndarray
    dist: np.ndarray
    image_size_wh: tuple[int, int]
    rms_px: Optional[float] = None

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.array(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5, 8, 12, 14):
            raise CalibrationError(
                f"dist_coeffs: expected 4, 5, 8, 12 or 14 values (k1 k2 p1 p2 [k3 ...]), got {dist.size}"
            )
        if dist.size == 0:
            dist = np.zeros(5)
        if not (K[0, 0] > 0 and K[1, 1] > 0) or K[2, 2] != 1.0:
            raise CalibrationError(f"camera_matrix: fx, fy must be > 0 and K[2][2] = 1, got {K.tolist()}")
        w, h = (int(v) for v in self.image_size_wh)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"image_size_wh: must be positive, got {self.image_size_wh}")
        K.flags.writeable = False
        dist.flags.writeable = False
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size_wh", (w, h))

    # ----- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict, where: str = "calibration") -> "CameraModel":
        model = data.get("model", "pinhole") if isinstance(data, dict) else "pinhole"
        if model != "pinhole":
            raise CalibrationError(
                f"{where}: model: {model!r} is not supported at run time (only the pinhole model with "
                "OpenCV distortion); calibrate without --fisheye"
            )
        try:
            size = data["image_size_wh"]
            K = np.array(data["camera_matrix"], dtype=np.float64)
            dist = np.array(data.get("dist_coeffs", []) or [], dtype=np.float64)
        except KeyError as exc:
            raise CalibrationError(f"{where}: missing key {exc.args[0]!r} (needs image_size_wh, camera_matrix, dist_coeffs)") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: camera_matrix/dist_coeffs must be numbers: {exc}") from exc
        if K.shape != (3, 3):
            raise CalibrationError(f"{where}: camera_matrix: expected a 3x3 nested list, got shape {K.shape}")
        if not (isinstance(size, (list, tuple)) and len(size) == 2):
            raise CalibrationError(f"{where}: image_size_wh: expected [width, height], got {size!r}")
        rms = data.get("rms_px")
        try:
            return cls(K, dist, (int(size[0]), int(size[1])), None if rms is None else float(rms))
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: {exc}") from exc

    @classmethod
    def from_yaml(cls, path: str | Path) -> "CameraModel":
        data = read_calibration_yaml(path, "calibration file", "edge calibrate intrinsics")
        if not isinstance(data, dict):
            raise CalibrationError(f"{path}: expected a mapping with image_size_wh, camera_matrix, dist_coeffs")
        return cls.from_dict(data, where=str(path))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, dist: Sequence[float] = (),
                 across_px: Optional[float] = None) -> "CameraModel":
        """An ideal camera with square pixels and the principal point at the image centre, whose
        field of view ``hfov_deg`` spans ``across_px`` pixels (default: the width)."""
        fx = ((width if across_px is None else across_px) / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[fx, 0, (width - 1) / 2.0], [0, fx, (height - 1) / 2.0], [0, 0, 1]])
        return cls(K, np.array(dist, dtype=np.float64), (width, height))

    def to_dict(self) -> dict:
        d = {
            "image_size_wh": list(self.image_size_wh),
            "camera_matrix": [[float(v) for v in row] for row in self.K],
            "dist_coeffs": [float(v) for v in self.dist],
        }
        if self.rms_px is not None:
            d["rms_px"] = float(self.rms_px)
        return d

    # ----- properties ---------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def scaled_to(self, width: int, height: int) -> "CameraModel":
        """The same camera at another resolution of the same aspect (pixel-centre convention:
        a source pixel x maps to (x + 0.5)·s - 0.5)."""
        w0, h0 = self.image_size_wh
        if (width, height) == (w0, h0):
            return self
        sx, sy = width / w0, height / h0
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise CalibrationError(
                f"calibration is for {w0}x{h0} but the source runs at {width}x{height}: "
                "not the same aspect ratio, so it cannot be scaled; calibrate at this resolution"
            )
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraModel(K, self.dist.copy(), (width, height), self.rms_px)

    # ----- geometry -----------------------------------------------------------------------
    def project(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3), z > 0, to distorted pixels (N, 2)."""
        cv2 = _cv2()
        pts = np.asarray(xyz_cam, dtype=np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalized coordinates (N, 2) to distorted pixels (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return self.project(np.column_stack([xy, np.ones(len(xy))]))

    def undistort_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to ideal normalized coordinates (N, 2) (x/z, y/z), solved
        iteratively to 1e-12 so that strong distortion adds no error. Pixels the distortion
        model cannot map back (beyond the radius where it folds over) come back as NaN."""
        cv2 = _cv2()
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if uv.size == 0:
            return uv.copy()
        if not self.has_distortion:
            return np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
        src = uv.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            xy = cv2.undistortPointsIter(src, self.K, self.dist, None, None, crit)
        else:  # OpenCV 5: undistortPoints takes the criteria itself
            xy = cv2.undistortPoints(src, self.K, self.dist, R=None, P=None, criteria=crit)
        xy = xy.reshape(-1, 2)
        # A few Newton steps on the forward model polish what the fixed-point iteration left.
        for _ in range(3):
            err = self.distort_normalized(xy) - uv
            if np.max(np.abs(err)) < 1e-9:
                break
            eps = 1e-7
            jx = (self.distort_normalized(xy + [eps, 0]) - self.distort_normalized(xy - [eps, 0])) / (2 * eps)
            jy = (self.distort_normalized(xy + [0, eps]) - self.distort_normalized(xy - [0, eps])) / (2 * eps)
            J = np.stack([jx, jy], axis=2)  # (N, 2, 2): d(uv)/d(xy)
            xy = xy - np.linalg.solve(J, err[..., None])[..., 0]
        # Where the lens model cannot be inverted (outside the region where it is monotonic) say
        # unknown rather than return a wrong ray.
        bad = np.max(np.abs(self.distort_normalized(xy) - uv), axis=1) > 1e-6
        if np.any(bad):
            xy[bad] = np.nan
        return xy

    def pixel_to_ray(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to unit rays (N, 3) in the camera frame."""
        xy = self.undistort_normalized(uv)
        rays = np.column_stack([xy, np.ones(len(xy))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def in_image(self, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        w, h = self.image_size_wh
        return (
            (uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= w - 0.5 - margin_px)
            & (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= h - 0.5 - margin_px)
        )


def read_calibration_yaml(path: str | Path, what: str, command: str):
    """The parsed YAML of a calibration-like file; CalibrationError naming the file when it is
    missing (with the ``command`` that makes one) or not valid YAML."""
    from edge.config_yaml import parse_yaml, read_text  # the config's reader: bounded, dates stay strings
    from edge.errors import ConfigError

    p = Path(path)
    try:
        found = p.is_file()
    except (OSError, ValueError):
        found = False
    if not found:
        raise CalibrationError(f"{p}: {what} not found (make one with `{command}`)")
    try:
        return parse_yaml(read_text(p, str(p), what=what), str(p))
    except ConfigError as exc:
        msg = str(exc).replace("YAML syntax error", "not valid YAML", 1)
        if "not UTF-8 text" in msg:  # an image or other binary file given for the YAML
            msg += f" (a {what} is the YAML file `{command}` writes)"
        raise CalibrationError(msg) from None


def rot_x(a: float) -> np.ndarray:
    """Rotation by ``a`` radians about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation by ``a`` radians about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` radians about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def ypr_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_z(yaw) @ R_y(pitch) @ R_x(roll), angles in degrees: the attitude of a body in REP-103
    axes (x forward, y left, z up) as yaw, then pitch, then roll."""
    return rot_z(math.radians(yaw_deg)) @ rot_y(math.radians(pitch_deg)) @ rot_x(math.radians(roll_deg))


@dataclass(frozen=True)
class MountPose:
    """Where the camera sits on the robot: position of its optical centre in the robot frame
    (origin on the floor, REP-103) and its attitude as roll, pitch, yaw about the robot's x, y, z
    axes (applied yaw·pitch·roll). ``pitch_deg > 0`` tilts the camera down, ``yaw_deg > 0`` turns
    it left, ``roll_deg > 0`` turns the image clockwise as seen from behind the camera."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    @property
    def R_robot_cam(self) -> np.ndarray:
        """Rotation taking camera-frame vectors into the robot frame."""
        return ypr_rotation(self.yaw_deg, self.pitch_deg, self.roll_deg) @ _R_ROBOT_FROM_LEVEL_CAM

    @property
    def t_robot_m(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.z_m], dtype=np.float64)

    def cam_to_robot(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Points (N, 3) or (3,) from the camera frame to the robot frame."""
        p = np.asarray(xyz_cam, dtype=np.float64)
        return p @ self.R_robot_cam.T + self.t_robot_m

    def robot_to_cam(self, xyz_robot: np.ndarray) -> np.ndarray:
        p = np.asarray(xyz_robot, dtype=np.float64)
        return (p - self.t_robot_m) @ self.R_robot_cam

    def floor_in_cam(self) -> tuple[np.ndarray, float]:
        """The floor plane (robot z = 0) in the camera frame as (unit normal n, offset d) with
        n·p = d for every floor point p. n points up (away from the floor), so d = -z_m."""
        n = self.R_robot_cam.T @ np.array([0.0, 0.0, 1.0])
        # floor point in camera frame: robot_to_cam([0,0,0]); n·p0 = d
        p0 = self.robot_to_cam(np.zeros(3))
        return n, float(n @ p0)
