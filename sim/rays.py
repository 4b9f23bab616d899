"""Pixel rays and projection through a distorted camera, and small 3-vector helpers.

Every pixel's ray comes from ``CameraModel.pixel_to_ray`` (so the lens distortion is exact) and
is cached per camera; :func:`project_outline` projects outline points so that a box of them,
clipped to the image, is right even for points behind the camera or where the distortion
polynomial folds back.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from functools import lru_cache

import numpy as np

from edge.camera_model import CameraModel

_RAY_CACHE: "OrderedDict[tuple, np.ndarray]" = OrderedDict()
_RAY_CACHE_MAX = 24
_RAY_LOCK = threading.Lock()


def _camera_key(camera: CameraModel) -> tuple:
    return (camera.K.tobytes(), camera.dist.tobytes(), camera.image_size_wh)


def camera_rays(camera: CameraModel) -> np.ndarray:
    """Unit rays (H, W, 3) float32 of every pixel centre from ``camera.pixel_to_ray``, cached
    per camera (read-only array)."""
    key = _camera_key(camera)
    with _RAY_LOCK:
        rays = _RAY_CACHE.get(key)
        if rays is not None:
            _RAY_CACHE.move_to_end(key)
            return rays
    w, h = camera.image_size_wh
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = camera.pixel_to_ray(np.column_stack([u.ravel(), v.ravel()])).astype(np.float32)
    rays = rays.reshape(h, w, 3)
    rays.flags.writeable = False
    with _RAY_LOCK:
        _RAY_CACHE[key] = rays
        while len(_RAY_CACHE) > _RAY_CACHE_MAX:
            _RAY_CACHE.popitem(last=False)
    return rays


@lru_cache(maxsize=64)
def _valid_radius_cached(dist_bytes: bytes) -> float:
    d = np.frombuffer(dist_bytes, dtype=np.float64)
    k = np.zeros(8)
    k[: min(8, d.size)] = d[:8]
    r = np.linspace(0.0, 4.0, 4001)
    r2 = r * r
    num = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
    den = 1 + k[5] * r2 + k[6] * r2**2 + k[7] * r2**3
    rd = r * num / den
    bad = np.nonzero((np.diff(rd) <= 0) | (den[1:] <= 0))[0]
    return float(r[bad[0]]) if bad.size else 4.0


def valid_radius(camera: CameraModel) -> float:
    """The normalized radius up to which the radial distortion is monotonic (beyond it the
    polynomial folds back, so points there are treated as far outside the image)."""
    return _valid_radius_cached(camera.dist.tobytes())


def project_outline(camera: CameraModel, pts_cam: np.ndarray) -> np.ndarray:
    """Project camera-frame points (N, 3) to distorted pixels like ``camera.project``, except that
    points behind the camera or beyond :func:`valid_radius` are put on the valid radius in their
    direction (outside the image), so a box of the result clipped to the image is right."""
    p = np.asarray(pts_cam, dtype=np.float64).reshape(-1, 3)
    rv = valid_radius(camera)
    z = p[:, 2]
    safe_z = np.where(z > 1e-9, z, 1.0)
    xy = p[:, :2] / safe_z[:, None]
    r = np.linalg.norm(xy, axis=1)
    bad = (z <= 1e-9) | (r > rv)
    if np.any(bad):
        dirs = p[bad, :2]
        n = np.linalg.norm(dirs, axis=1, keepdims=True)
        dirs = np.where(n > 1e-12, dirs / np.maximum(n, 1e-12), np.array([[1.0, 0.0]]))
        xy[bad] = dirs * rv
    return camera.distort_normalized(xy)


# ---- small vector helpers (single 3-vectors, float64) ----------------------------------------
def normalize(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of 3-vectors (np.cross is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def perp_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = normalize(n)
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = normalize(cross3(n, a))
    return u, cross3(n, u)
