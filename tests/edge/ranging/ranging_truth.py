"""Independent truth for the ranging tests: cameras, and perfect boxes built here from dense
outlines of the objects (own constructions, not edge.ranging.outline), projected with
CameraModel.project."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel, MountPose

W, H = 640, 480
F_PX = 500.0
CX, CY = (W - 1) / 2.0, (H - 1) / 2.0
K = np.array([[F_PX, 0.0, CX], [0.0, F_PX, CY], [0.0, 0.0, 1.0]])
# Strong barrel distortion (k1 = -0.3); k2 keeps the lens model monotonic over the whole image.
DIST_STRONG = np.array([-0.3, 0.1, 0.0008, -0.0005, 0.0])


def pinhole() -> CameraModel:
    return CameraModel(K, np.zeros(5), (W, H))


def distorted() -> CameraModel:
    return CameraModel(K, DIST_STRONG, (W, H))


def box_of(camera: CameraModel, points_cam: np.ndarray) -> np.ndarray:
    uv = camera.project(np.asarray(points_cam, dtype=np.float64).reshape(-1, 3))
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def sphere_outline(centre_cam: np.ndarray, radius_m: float, n: int = 20000) -> np.ndarray:
    """The silhouette circle of a sphere seen from the origin: it lies in the plane normal to the
    line of sight at distance (D² - r²)/D, with radius r·sqrt(D² - r²)/D."""
    c = np.asarray(centre_cam, dtype=np.float64)
    D = float(np.linalg.norm(c))
    axis = c / D
    _, _, vt = np.linalg.svd(axis[None, :])
    u1, u2 = vt[1], vt[2]  # orthonormal basis of the plane normal to the axis
    centre = axis * (D**2 - radius_m**2) / D
    rho = radius_m * np.sqrt(D**2 - radius_m**2) / D
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return centre + rho * (np.cos(phi)[:, None] * u1 + np.sin(phi)[:, None] * u2)


def _dense_polyline(corners: np.ndarray, pairs, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.concatenate([corners[i] * (1 - t) + corners[j] * t for i, j in pairs])


def upright_box_points_robot(centre_robot: np.ndarray, width_m: float, height_m: float,
                             depth_m: float = 0.0, n: int = 4000) -> np.ndarray:
    """Edges of an upright plate (depth 0) or cuboid facing the robot (front face normal to robot
    x, centred on ``centre_robot``, the cuboid extending +x behind it), in the robot frame."""
    cx, cy, cz = centre_robot
    corners = []
    for dx in ((0.0,) if depth_m == 0 else (0.0, depth_m)):
        for sy, sz in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            corners.append([cx + dx, cy + sy * width_m / 2, cz + sz * height_m / 2])
    corners = np.array(corners)
    ring = [(0, 1), (1, 2), (2, 3), (3, 0)]
    pairs = list(ring)
    if depth_m:
        pairs += [(i + 4, j + 4) for i, j in ring] + [(i, i + 4) for i in range(4)]
    return _dense_polyline(corners, pairs, n)


def facing_camera_plate_points(centre_cam: np.ndarray, width_m: float, height_m: float, n: int = 4000) -> np.ndarray:
    """Edges of a plate perpendicular to the line of sight, width horizontal in the camera frame."""
    c = np.asarray(centre_cam, dtype=np.float64)
    a = c / np.linalg.norm(c)
    ew = np.array([a[2], 0.0, -a[0]]) / np.hypot(a[0], a[2])  # y_cam x a, normalised
    eh = np.cross(a, ew)
    corners = np.array([c + sw * width_m / 2 * ew + sh * height_m / 2 * eh
                        for sw, sh in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return _dense_polyline(corners, [(0, 1), (1, 2), (2, 3), (3, 0)], n)


def inside(box: np.ndarray, margin_px: float = 3.0) -> bool:
    return bool(box[0] > -0.5 + margin_px and box[1] > -0.5 + margin_px
                and box[2] < W - 0.5 - margin_px and box[3] < H - 0.5 - margin_px)


@dataclass(frozen=True)
class Entry:
    """A per-class ranging config entry with the attributes build_ranger reads."""

    method: object = "known_size"
    width_m: Optional[float] = None
    height_m: Optional[float] = None
    shape: str = "plate"
    depth_m: Optional[float] = None
    row_curve: object = None
    curve_file: object = None
    sigma_px: float = 1.0


TILTED_MOUNT = MountPose(x_m=0.2, y_m=0.05, z_m=1.1, roll_deg=2.0, pitch_deg=18.0, yaw_deg=4.0)
