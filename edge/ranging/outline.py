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
  level mount this is a face parallel to the image plane, the fronto-parallel model of the
  mono-camera warehouse paper (docs/ranging.md, reference 1); with a
  tilted camera it is what labels on shelves and boxes on the floor actually do (they stand
  upright) where "facing the camera" would tilt them back by the pitch and bias the height.
- ``camera``: the face is perpendicular to the ray to its centre, its width axis horizontal in
  the camera frame.

The box of a projected outline is the box of its projected boundary curves: each curve is sampled
densely (tables of the samples are made once per model), projected through the lens
(``base.Lens``: OpenCV's distortion model in numpy, exact to rounding), and the extreme sample on
each side is refined by a parabola through it and its two neighbours. What that leaves is the
parabola's error near a smooth maximum, O(h⁴) in the sample spacing h: below 1e-7 px for boxes
of a few to a few hundred pixels (tested against outlines sampled 200x more densely). All
candidate outlines of a fit, and of all boxes of a frame, go through numpy in one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.ranging.base import Lens

SHAPES = ("sphere", "plate", "cuboid")
FACINGS = ("robot", "camera")

_SPHERE_SAMPLES = 48
_EDGE_SAMPLES = 12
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


def face_axes_camera(centres: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rows e_w, e_h, e_n per centre (M, 3) for a face perpendicular to the ray to it:
    e_n = -a (a the unit ray), e_w = y_cam x a normalised (horizontal), e_h = a x e_w."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    a = c / np.sqrt(np.einsum("ij,ij->i", c, c))[:, None]
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    n = np.hypot(ax, az)
    ok = n > 1e-9
    n = np.where(ok, n, 1.0)
    e_w = np.where(ok[:, None], np.column_stack([az / n, np.zeros_like(n), -ax / n]), np.array([1.0, 0.0, 0.0]))
    e_h = np.cross(a, e_w)
    return np.stack([e_w, e_h, -a], axis=1)


def turned_axes(axes: np.ndarray, yaw_rad, m: int) -> np.ndarray:
    """(M, 3, 3) face axes ``axes`` ((3, 3) or (M, 3, 3)) turned by ``yaw_rad`` (M,) about their
    height axis e_h: e_w' = cos·e_w + sin·e_n, e_n' = cos·e_n - sin·e_w."""
    ax = np.broadcast_to(np.asarray(axes, dtype=np.float64), (m, 3, 3))
    c = np.cos(np.asarray(yaw_rad, dtype=np.float64)).reshape(m, 1)
    s = np.sin(np.asarray(yaw_rad, dtype=np.float64)).reshape(m, 1)
    e_w, e_h, e_n = ax[:, 0], ax[:, 1], ax[:, 2]
    return np.stack([c * e_w + s * e_n, e_h, c * e_n - s * e_w], axis=1)


class SphereRings:
    """The silhouettes of spheres of centres C (M, 3) and radii r (M,) seen from the optical
    centre: the circles of tangent points of the tangent cones, in the planes normal to the lines
    of sight a = C/D at distance L²/D (D = |C|, L = sqrt(D² - r²)), of radius r·L/D. One closed
    curve per sphere, parametrised by the angle phi about a: P(phi) = c0 + cos(phi)·e1 +
    sin(phi)·e2, with e1 ∝ a x x_cam and e2 ∝ a x e1 (scaled to the radius; degenerate only for a
    centre on the camera's x axis, at z = 0, which cannot be projected anyway). NaN where the
    optical centre is inside a sphere."""

    closed = True

    def __init__(self, centres: np.ndarray, radius_m) -> None:
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (len(c),))
        d2 = np.einsum("ij,ij->i", c, c)
        d = np.sqrt(d2)
        ax, ay, az = (c / d[:, None]).T
        with np.errstate(invalid="ignore"):
            L2 = d2 - r * r
            along = L2 / d  # distance of the circle's plane
            rho = r * np.sqrt(L2) / d  # the circle's radius
        n = np.hypot(ay, az)
        k = rho / n
        self.c0 = along[:, None] * np.column_stack([ax, ay, az])  # (M, 3)
        self.e1 = k[:, None] * np.column_stack([np.zeros_like(n), az, -ay])
        self.e2 = k[:, None] * np.column_stack([-(ay * ay + az * az), ax * ay, ax * az])

    def point(self, curve: np.ndarray, phi: np.ndarray):
        """Coordinate arrays X, Y, Z of the points at angles ``phi`` (..., M, K) on the rings
        (``curve`` is unused: one curve per sphere)."""
        cos_p, sin_p = np.cos(phi), np.sin(phi)
        return tuple(self.c0[:, i, None] + cos_p * self.e1[:, i, None] + sin_p * self.e2[:, i, None] for i in range(3))

    def samples(self, cos_sin: np.ndarray):
        """X, Y, Z (M, 1, S) at the ring angles whose (cos, sin) are the rows of ``cos_sin``."""
        cos_p, sin_p = cos_sin
        return tuple((self.c0[:, i, None] + cos_p * self.e1[:, i, None] + sin_p * self.e2[:, i, None])[:, None, :]
                     for i in range(3))


# corners clockwise in the image from the top-left: (-w,-h) (+w,-h) (+w,+h) (-w,+h)
_CORNER_SW = np.array([-1.0, 1.0, 1.0, -1.0])
_CORNER_SH = np.array([-1.0, -1.0, 1.0, 1.0])
_RING = (np.arange(4), np.roll(np.arange(4), -1))
# plate: the front ring; cuboid: front ring, back ring (corners 4..7), and the 4 edges joining them
_PLATE_EDGES = _RING
_CUBOID_EDGES = (np.r_[_RING[0], _RING[0] + 4, np.arange(4)], np.r_[_RING[1], _RING[1] + 4, np.arange(4) + 4])


def box_corners(centres: np.ndarray, axes: np.ndarray, width_m, height_m, depth_m: Optional[float]) -> np.ndarray:
    """Corners (M, 4, 3) of W x H faces centred on ``centres`` (M, 3), ``axes`` (3, 3) or
    (M, 3, 3) rows e_w, e_h, e_n; with ``depth_m`` also the 4 corners ``depth_m`` behind them
    (against e_n): (M, 8, 3)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    m = len(c)
    ax = np.asarray(axes, dtype=np.float64).reshape(-1, 3, 3)
    hw = np.broadcast_to(np.asarray(width_m, dtype=np.float64), (m,))[:, None, None] / 2.0
    hh = np.broadcast_to(np.asarray(height_m, dtype=np.float64), (m,))[:, None, None] / 2.0
    e_w, e_h = ax[:, None, 0], ax[:, None, 1]
    front = c[:, None, :] + (hw * _CORNER_SW[None, :, None]) * e_w + (hh * _CORNER_SH[None, :, None]) * e_h
    if depth_m is None:
        return front
    return np.concatenate([front, front - float(depth_m) * ax[:, None, 2]], axis=1)


class EdgeSets:
    """Straight edges between corners (M, C, 3): edge e of set m runs from corner start[e] to
    corner end[e], P(t) = A + t·(B - A) for t in [0, 1]. Open curves."""

    closed = False

    def __init__(self, corners: np.ndarray, edges: tuple[np.ndarray, np.ndarray]) -> None:
        self.a = corners[:, edges[0]]  # (M, E, 3)
        self.d = corners[:, edges[1]] - self.a

    def point(self, curve: np.ndarray, t: np.ndarray):
        """X, Y, Z of the points at fractions ``t`` (S, M, K) along edges ``curve`` (S, M)."""
        rows = np.arange(self.a.shape[0])[None, :]
        a, d = self.a[rows, curve], self.d[rows, curve]  # (S, M, 3)
        return tuple(a[..., i, None] + t * d[..., i, None] for i in range(3))

    def samples(self, t: np.ndarray):
        """X, Y, Z (M, E, S) at the fractions ``t`` (S,), ends included."""
        return tuple(self.a[..., i, None] + self.d[..., i, None] * t for i in range(3))


_SIDE_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])
_TRIPLE = np.array([-1.0, 0.0, 1.0])


def _side_values(lens: Lens, X, Y, Z) -> np.ndarray:
    """The four sides' values -u (x1), -v (y1), u (x2), v (y2) of projected points with a
    leading axis of 4 sides (each side its own points): (4, ...)."""
    u, v = lens.project(X, Y, Z)
    return np.stack([-u[0], -v[1], u[2], v[3]])


def _vertex(y0, y1, y2):
    """Offset in [-1, 1] of the maximum over [-1, 1] of the parabola through (-1, y0), (0, y1),
    (1, y2): its vertex, clipped; where it has no maximum (not concave) the best sample's."""
    curv = y0 - 2.0 * y1 + y2
    has_max = curv < 0
    best_sample = np.where(y0 > np.maximum(y1, y2), -1.0, np.where(y2 > y1, 1.0, 0.0))
    return np.where(has_max, np.clip(0.5 * (y0 - y2) / np.where(has_max, curv, -1.0), -1.0, 1.0), best_sample)


def _parabola(y0, y1, y2, off):
    return y1 + 0.5 * (y2 - y0) * off + 0.5 * (y0 - 2.0 * y1 + y2) * off * off


def box_of_curves(lens: Lens, curves, table: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Tight pixel boxes (M, 4) xyxy of the projections of M sets of curves (``SphereRings`` or
    ``EdgeSets``), NaN for a set with a point behind (or at) the camera.

    1. Every curve is sampled at the parameters ``t`` (S,) (``table``: what ``curves.samples``
       takes for them) and projected; on each curve the extreme sample of each side and the
       parabola through it and its neighbours (the three nearest samples at an open curve's end)
       give a first estimate of the curve's extreme, whose best over the curves is kept.
    2. The kept curve is evaluated at that estimate and 1/8 of a sample spacing either side, and
       the vertex of the parabola through these three (clipped to an open curve's ends, so a
       corner gives the corner itself) is the side's value. Near a smooth maximum the parabola is
       exact to third order in its spacing, so this is exact to ~1e-9 px, and smooth in the
       curves' parameters (which the fits' finite differences need)."""
    X, Y, Z = curves.samples(table)
    m, c, s = X.shape
    bad = ~(Z > _MIN_Z_M).reshape(m, -1).all(axis=1)  # also for NaN
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = lens.project(X, Y, Z)
        vals = np.stack([-u, -v, u, v])  # (4, M, C, S)
        j = np.argmax(vals, axis=3)  # (4, M, C)
        if curves.closed:
            idx = (j[..., None] + _TRIPLE.astype(int)) % s
        else:
            idx = np.clip(j, 1, s - 2)[..., None] + _TRIPLE.astype(int)
        y0, y1, y2 = np.moveaxis(np.take_along_axis(vals, idx, axis=3), 3, 0)
        off = _vertex(y0, y1, y2)
        h = t[1] - t[0]
        t_hat = t[idx[..., 1]] + off * h
        if not curves.closed:
            t_hat = np.clip(t_hat, 0.0, 1.0)
            off = (t_hat - t[idx[..., 1]]) / h
        best = np.argmax(_parabola(y0, y1, y2, off), axis=2)  # (4, M): the curve of each side
        t_hat = np.take_along_axis(t_hat, best[..., None], axis=2)[..., 0]
        eps = h / 8.0
        if not curves.closed:
            t_hat = np.clip(t_hat, eps, 1.0 - eps)
        T = t_hat[..., None] + eps * _TRIPLE  # (4, M, 3)
        y0, y1, y2 = np.moveaxis(_side_values(lens, *curves.point(best, T)), 2, 0)
        off = _vertex(y0, y1, y2)
        if not curves.closed:
            off = np.clip(off, -t_hat / eps, (1.0 - t_hat) / eps)
        box = (_parabola(y0, y1, y2, off) * _SIDE_SIGN[:, None]).T
    box[bad] = np.nan
    return box


class OutlineModel:
    """Boxes of an object class's projected outline for candidate reference points.

    ``boxes(centres, width_m, height_m)`` takes (M, 3) reference points in the camera frame and
    per-candidate sizes (so an unknown dimension can be fitted) and returns (M, 4) xyxy boxes.
    The sample tables (ring angles, edge fractions) and the face axes of a robot-facing plate
    are made once here."""

    def __init__(self, camera: CameraModel, shape: ObjectShape, mount: Optional[MountPose] = None,
                 lens: Optional[Lens] = None) -> None:
        self.camera = camera
        self.shape = shape
        self.lens = lens if lens is not None else Lens(camera)
        self._robot_axes = face_axes_robot(mount)
        self._phi = np.linspace(0.0, 2.0 * np.pi, _SPHERE_SAMPLES, endpoint=False)
        self._cos_sin = np.stack([np.cos(self._phi), np.sin(self._phi)])
        self._t = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
        self._depth = float(shape.depth_m or 0.0) if shape.shape == "cuboid" else None
        self._edges = _CUBOID_EDGES if shape.shape == "cuboid" else _PLATE_EDGES

    def face_axes(self, centres: np.ndarray) -> np.ndarray:
        """(M, 3, 3) rows e_w, e_h, e_n of the plate or cuboid face for reference points (M, 3)."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        if self.shape.facing == "robot":
            return np.broadcast_to(self._robot_axes, (len(c), 3, 3))
        return face_axes_camera(c)

    def curves(self, centres: np.ndarray, width_m, height_m, yaw_rad=None):
        """The outline's curves: ``SphereRings`` or ``EdgeSets`` for M candidates; ``yaw_rad``
        (M,) turns each plate or cuboid face about its height axis (from e_w towards e_n)."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        if self.shape.shape == "sphere":
            return SphereRings(c, np.asarray(width_m, dtype=np.float64) / 2.0)
        axes = self._robot_axes if self.shape.facing == "robot" else face_axes_camera(c)
        if yaw_rad is not None:
            axes = turned_axes(axes, yaw_rad, len(c))
        return EdgeSets(box_corners(c, axes, width_m, height_m, self._depth), self._edges)

    def boxes(self, centres: np.ndarray, width_m, height_m, yaw_rad=None) -> np.ndarray:
        if self.shape.shape == "sphere":
            return box_of_curves(self.lens, self.curves(centres, width_m, height_m), self._cos_sin, self._phi)
        return box_of_curves(self.lens, self.curves(centres, width_m, height_m, yaw_rad), self._t, self._t)
