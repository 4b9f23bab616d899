"""Object outlines and the tight pixel box of their projection through the (distorted) lens.

Shapes (``ObjectShape``):

- ``sphere`` of diameter d: its silhouette is the tangent cone from the optical centre, a circle
  of tangent points for a centre C and radius r (half-angle asin(r/|C|) about the ray to C).
- ``plate``: a flat W x H rectangle centred on its reference point.
- ``cuboid``: its front face (a W x H plate, the reference point at its centre) plus a depth D
  behind it; the outline is the 12 edges.

Plate and cuboid orientation (``facing``):

- ``robot`` (the default): the face is vertical and faces the robot's forward axis (outward
  normal = robot -x, width along robot y, height along robot z), taken from the mount. With a
  level mount this is a face parallel to the image plane, seed 000's fronto-parallel model; with a
  tilted camera it is what labels on shelves and boxes on the floor actually do (they stand
  upright) where "facing the camera" would tilt them back by the pitch and bias the height.
- ``camera``: the face is perpendicular to the ray to its centre, its width axis horizontal in
  the camera frame.

The box of a projected outline is the box of its projected boundary curves: each curve is sampled
densely, projected with ``CameraModel.project`` (so the lens model is applied exactly), and the
extreme sample on each side is refined by a parabola through it and its two neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel, MountPose

SHAPES = ("sphere", "plate", "cuboid")
FACINGS = ("robot", "camera")

_SPHERE_SAMPLES = 96
_EDGE_SAMPLES = 24
_MIN_Z_M = 1e-6


@dataclass(frozen=True)
class ObjectShape:
    """What a class of objects looks like: ``shape`` (sphere | plate | cuboid), its real
    ``width_m`` / ``height_m`` (a sphere's diameter is either, or both if equal), a cuboid's
    ``depth_m``, and the plate/cuboid orientation ``facing`` (robot | camera)."""

    shape: str = "plate"
    width_m: Optional[float] = None
    height_m: Optional[float] = None
    depth_m: Optional[float] = None
    facing: str = "robot"

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape: expected one of {SHAPES}, got {self.shape!r}")
        if self.facing not in FACINGS:
            raise ValueError(f"facing: expected one of {FACINGS}, got {self.facing!r}")
        for name in ("width_m", "height_m", "depth_m"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number of metres, got {v!r}")
        if self.shape == "sphere" and self.width_m and self.height_m and abs(self.width_m - self.height_m) > 1e-9:
            raise ValueError(
                f"a sphere has one diameter: width_m {self.width_m} and height_m {self.height_m} differ"
            )

    @property
    def size_wh_m(self) -> tuple[Optional[float], Optional[float]]:
        """(width, height) in metres, ``None`` where unknown; a sphere's diameter fills both."""
        if self.shape == "sphere":
            d = self.width_m or self.height_m
            return d, d
        return self.width_m, self.height_m

    @property
    def has_size(self) -> bool:
        w, h = self.size_wh_m
        return w is not None or h is not None

    @property
    def fully_known(self) -> bool:
        """Width, height (and depth for a cuboid) all known: the whole outline can be drawn."""
        w, h = self.size_wh_m
        if w is None or h is None:
            return False
        return self.shape != "cuboid" or self.depth_m is not None

    @property
    def centre_height_m(self) -> Optional[float]:
        """Height of the reference point above the floor for an object resting on it (sphere:
        its radius; plate and cuboid standing upright: half the height), ``None`` if unknown."""
        h = self.size_wh_m[1]
        return None if h is None else h / 2.0


def face_axes_robot(mount: Optional[MountPose]) -> np.ndarray:
    """(3, 3) rows e_w, e_h, e_n in the camera frame for a face looking at the robot: width to
    the robot's right, height down, outward normal towards the robot (robot -x)."""
    if mount is None:
        return np.eye(3) * np.array([[1.0], [1.0], [-1.0]])
    R = mount.R_robot_cam  # camera -> robot; its rows are robot axes in camera coordinates
    e_w = -R[1]  # robot -y (right)
    e_h = -R[2]  # robot -z (down)
    e_n = -R[0]  # robot -x (back towards the robot)
    return np.stack([e_w, e_h, e_n])


def _face_axes_camera(centres: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rows e_w, e_h, e_n per centre for a face perpendicular to the ray to it."""
    a = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    e_w = np.cross(np.array([0.0, 1.0, 0.0]), a)
    n = np.linalg.norm(e_w, axis=1, keepdims=True)
    e_w = np.where(n > 1e-9, e_w / np.maximum(n, 1e-300), np.array([1.0, 0.0, 0.0]))
    e_h = np.cross(a, e_w)
    return np.stack([e_w, e_h, -a], axis=1)


def sphere_silhouette(centres: np.ndarray, radius_m: np.ndarray, samples: int = _SPHERE_SAMPLES) -> np.ndarray:
    """Tangent points (M, 1, samples, 3) of the cone from the optical centre around spheres of
    the given centres (M, 3) and radii (M,); NaN where the optical centre is inside a sphere."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (len(c),))
    dist = np.linalg.norm(c, axis=1)
    a = c / dist[:, None]
    helper = np.where(np.abs(a[:, :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(a, e1)
    with np.errstate(invalid="ignore"):
        sin_t = r / dist
        cos_t = np.sqrt(1.0 - sin_t**2)
        tangent_len = np.sqrt(dist**2 - r**2)
    phi = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    ring = np.cos(phi)[None, :, None] * e1[:, None, :] + np.sin(phi)[None, :, None] * e2[:, None, :]
    dirs = cos_t[:, None, None] * a[:, None, :] + sin_t[:, None, None] * ring
    return (tangent_len[:, None, None] * dirs)[:, None, :, :]


def _segments(starts: np.ndarray, ends: np.ndarray, samples: int) -> np.ndarray:
    """Points along segments: starts, ends (M, C, 3) -> (M, C, samples, 3), ends included."""
    t = np.linspace(0.0, 1.0, samples)[None, None, :, None]
    return starts[:, :, None, :] * (1.0 - t) + ends[:, :, None, :] * t


def plate_edges(centres: np.ndarray, axes: np.ndarray, width_m: np.ndarray, height_m: np.ndarray,
                samples: int = _EDGE_SAMPLES) -> np.ndarray:
    """The 4 edges (M, 4, samples, 3) of W x H rectangles; ``axes`` (3, 3) or (M, 3, 3) rows
    e_w, e_h, e_n."""
    return _box_edges(centres, axes, width_m, height_m, None, samples)


def cuboid_edges(centres: np.ndarray, axes: np.ndarray, width_m: np.ndarray, height_m: np.ndarray,
                 depth_m: float, samples: int = _EDGE_SAMPLES) -> np.ndarray:
    """The 12 edges (M, 12, samples, 3) of cuboids whose front face is centred on ``centres``
    and which extend ``depth_m`` behind it (against the face's outward normal e_n)."""
    return _box_edges(centres, axes, width_m, height_m, depth_m, samples)


def _box_edges(centres, axes, width_m, height_m, depth_m, samples) -> np.ndarray:
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    m = len(c)
    ax = np.broadcast_to(np.asarray(axes, dtype=np.float64), (m, 3, 3))
    hw = np.broadcast_to(np.asarray(width_m, dtype=np.float64), (m,))[:, None] / 2.0
    hh = np.broadcast_to(np.asarray(height_m, dtype=np.float64), (m,))[:, None] / 2.0
    e_w, e_h, e_n = ax[:, 0], ax[:, 1], ax[:, 2]
    # corners clockwise in the image from the top-left: (-w,-h) (+w,-h) (+w,+h) (-w,+h)
    sw = np.array([-1.0, 1.0, 1.0, -1.0])
    sh = np.array([-1.0, -1.0, 1.0, 1.0])
    front = c[:, None, :] + (sw[None, :, None] * hw[:, :, None]) * e_w[:, None, :] \
        + (sh[None, :, None] * hh[:, :, None]) * e_h[:, None, :]
    nxt = np.roll(front, -1, axis=1)
    if depth_m is None:
        return _segments(front, nxt, samples)
    back = front - float(depth_m) * e_n[:, None, :]
    starts = np.concatenate([front, back, front], axis=1)
    ends = np.concatenate([nxt, np.roll(back, -1, axis=1), back], axis=1)
    return _segments(starts, ends, samples)


def box_of_curves(camera: CameraModel, points: np.ndarray, closed: bool) -> np.ndarray:
    """Tight pixel boxes (M, 4) xyxy of the projections of M sets of curves (M, C, S, 3);
    ``closed`` curves wrap around. NaN for a set with a point behind (or at) the camera."""
    pts = np.asarray(points, dtype=np.float64)
    m, c, s, _ = pts.shape
    flat = pts.reshape(m, c * s, 3)
    ok = flat[..., 2] > _MIN_Z_M  # also False for NaN
    bad = ~np.all(ok, axis=1)
    if np.any(bad):
        flat = np.where(ok[..., None], flat, np.array([0.0, 0.0, 1.0]))
    uv = camera.project(flat.reshape(-1, 3)).reshape(m, c * s, 2)
    # the four sides as maxima of -u (x1), -v (y1), u (x2), v (y2): (m, 4, c*s)
    vals = np.concatenate([-uv, uv], axis=2).transpose(0, 2, 1)
    idx = np.argmax(vals, axis=2)  # (m, 4)
    si = idx % s
    if closed:
        im, ip = idx - si + (si - 1) % s, idx - si + (si + 1) % s
        interior = np.ones(si.shape, dtype=bool)
    else:
        interior = (si > 0) & (si < s - 1)
        im, ip = np.where(interior, idx - 1, idx), np.where(interior, idx + 1, idx)
    rows = np.arange(m)[:, None]
    sides = np.arange(4)[None, :]
    y0, y1, y2 = vals[rows, sides, im], vals[rows, sides, idx], vals[rows, sides, ip]
    curv = y0 - 2.0 * y1 + y2
    use = interior & (curv < 0)
    delta = np.clip(0.5 * (y0 - y2) / np.where(use, curv, -1.0), -1.0, 1.0) * use
    box = (y1 - 0.25 * (y0 - y2) * delta) * np.array([-1.0, -1.0, 1.0, 1.0])
    box[bad] = np.nan
    return box


class OutlineModel:
    """Boxes of an object class's projected outline for candidate reference points.

    ``boxes(centres, width_m, height_m)`` takes (M, 3) reference points in the camera frame and
    per-candidate sizes (so an unknown dimension can be fitted) and returns (M, 4) xyxy boxes."""

    def __init__(self, camera: CameraModel, shape: ObjectShape, mount: Optional[MountPose] = None) -> None:
        self.camera = camera
        self.shape = shape
        self._robot_axes = face_axes_robot(mount)

    def points(self, centres: np.ndarray, width_m: np.ndarray, height_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """The outline's curves (M, C, S, 3) and whether they are closed."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        if self.shape.shape == "sphere":
            return sphere_silhouette(c, np.asarray(width_m, dtype=np.float64) / 2.0), True
        axes = self._robot_axes if self.shape.facing == "robot" else _face_axes_camera(c)
        if self.shape.shape == "cuboid":
            return cuboid_edges(c, axes, width_m, height_m, float(self.shape.depth_m or 0.0)), False
        return plate_edges(c, axes, width_m, height_m), False

    def boxes(self, centres: np.ndarray, width_m: np.ndarray, height_m: np.ndarray) -> np.ndarray:
        pts, closed = self.points(centres, width_m, height_m)
        return box_of_curves(self.camera, pts, closed)
