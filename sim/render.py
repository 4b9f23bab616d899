"""The ray caster: :class:`SimScene` renders a built scene (mono, depth, rectified stereo).

Every pixel's ray (:func:`sim.rays.camera_rays`) is intersected with the scene's primitives in
the camera frame: the floor plane, then each primitive only inside the pixel rectangle its
projected outline covers (a depth pass); colour is shaded only where a primitive is the nearest
surface. Blur, vignette, sensor noise and JPEG artefacts are applied last, and optional.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.types import TruthObject
from sim.primitives import Cuboid, Light, Plate, Sphere
from sim.rays import camera_rays, normalize, project_outline
from sim.textures import floor_texture, noise_field, vignette_map
from sim.truth import view_truths


def _plate_pattern(n_per_edge: int) -> np.ndarray:
    """Points along the edges of the unit square [-1, 1]² (plate outlines, scaled per plate)."""
    s = np.linspace(-1, 1, n_per_edge)
    one = np.ones_like(s)
    return np.column_stack([np.concatenate([s, one, -s, -one]), np.concatenate([-one, s, one, -s])])


def _cube_pattern(n_per_edge: int) -> np.ndarray:
    """Points along the twelve edges of the unit cube [-1, 1]³ (cuboid outlines)."""
    s = np.linspace(-1, 1, n_per_edge)
    out = []
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for sa in (-1, 1):
            for sb in (-1, 1):
                e = np.zeros((n_per_edge, 3))
                e[:, axis] = s
                e[:, others[0]] = sa
                e[:, others[1]] = sb
                out.append(e)
    return np.concatenate(out)


_FLOOR, _SKY = -2, -1  # pixel owners other than primitives (index the tail of the owner table)
_PLATE_PATTERN = _plate_pattern(4)
_PLATE_PATTERN_FINE = _plate_pattern(24)
_CUBE_PATTERN = _cube_pattern(5)


@dataclass
class _View:
    """Everything a render needs for one camera: its rays, its origin in the render frame."""

    camera: CameraModel
    origin: np.ndarray


def _z_of(ray_dist: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Depth along the optical axis (float32, NaN where nothing is hit) from the distance along
    each pixel's unit ray."""
    z = ray_dist * rays[..., 2]
    return np.where(np.isfinite(z) & (z > 0), z, np.nan).astype(np.float32)


class SimScene:
    """A simulated scene seen by ``camera`` mounted at ``mount`` on a robot that drives forward
    (robot +x) at ``speed_mps``; build it with :func:`make_scene`."""

    def __init__(self, kind: str, seed: int, camera: CameraModel, mount: MountPose, *,
                 speed_mps: float, prims: list, objects: list, light_world: np.ndarray,
                 ambient: float, diffuse: float, light_colour: np.ndarray,
                 floor_kind: str, sky_bgr: tuple, blur_sigma: float, noise_sigma: float,
                 jpeg_quality: int, vignette: float, exposure: float, rail_x: float = 10.0) -> None:
        self.kind = kind
        self.seed = seed
        self.camera = camera
        self.mount = mount
        self.speed_mps = speed_mps
        self._prims = prims
        self._objects = objects
        self._light_world = normalize(light_world)
        self._ambient = ambient
        self._diffuse = diffuse
        self._light_colour = np.asarray(light_colour, np.float32)
        self._floor_kind = floor_kind
        self._sky = np.asarray(sky_bgr, np.float32)
        self.blur_sigma = blur_sigma
        self.noise_sigma = noise_sigma
        self.jpeg_quality = jpeg_quality
        self.vignette = vignette
        self.exposure = exposure
        self._rail_x = rail_x  # greenhouse heating pipes: world x of the first pipe
        #: ``pose_at(t_s) -> (R_cw, t_cw)``, the world-to-camera transform at time t_s of a camera
        #: on a path (:mod:`sim.sequences`); None: the straight drive at ``speed_mps``.
        self.pose_at: Optional[Callable[[float], tuple[np.ndarray, np.ndarray]]] = None

    @property
    def n_objects(self) -> int:
        """How many objects with ground truth the scene holds (in view or not)."""
        return len(self._objects)

    # ----- frames -------------------------------------------------------------------------------
    def _world_to_cam(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self.pose_at is not None:
            return self.pose_at(t_s)
        R_rc = self.mount.R_robot_cam
        R_cw = R_rc.T
        t_cw = -R_cw @ (self.mount.t_robot_m + np.array([self.speed_mps * t_s, 0.0, 0.0]))
        return R_cw, t_cw

    def render(self, t_s: float = 0.0, noise: bool = True) -> tuple[np.ndarray, tuple[TruthObject, ...]]:
        """The BGR uint8 image at time ``t_s`` and the ground truth of the objects in view."""
        img, _, truths = self._render_mono(t_s, noise)
        return img, truths

    def truths_at(self, t_s: float = 0.0) -> tuple[TruthObject, ...]:
        """The ground truth :meth:`render` gives at ``t_s``, without finishing the image (no blur,
        noise or JPEG: what truth needs is the raster)."""
        view = _View(self.camera, np.zeros(3))
        _, _, ids, own, near = self._raster(view, t_s)
        return self._truths(view, t_s, ids, own, near)

    def render_depth(self, t_s: float = 0.0, noise: bool = True) -> tuple[np.ndarray, np.ndarray, tuple[TruthObject, ...]]:
        """Like :meth:`render`, plus the depth image: Z along the optical axis in metres (float32
        HxW, NaN where the ray meets nothing), from the same depth pass, so it is aligned pixel for
        pixel to the rendered (distorted) image, as an RGB-aligned depth camera delivers it."""
        img, ray_dist, truths = self._render_mono(t_s, noise)
        return img, _z_of(ray_dist, camera_rays(self.camera)), truths

    def _render_mono(self, t_s: float, noise: bool):
        view = _View(self.camera, np.zeros(3))
        colour, ray_dist, ids, own, near = self._raster(view, t_s)
        img = self._finish(colour, noise, np.random.default_rng([self.seed, int(round(t_s * 1e3)), 0]))
        return img, ray_dist, self._truths(view, t_s, ids, own, near)

    def render_stereo(self, baseline_m: float, t_s: float = 0.0, noise: bool = True):
        """A rectified stereo pair: both views through the undistorted pinhole camera with this
        camera's K (what rectification produces), the right one displaced by +baseline along
        camera x. Returns (left, right, disparity_left_px float32 with NaN where no surface,
        truths of the left view)."""
        left, right, _, disp, truths = self.render_stereo_depth(baseline_m, t_s, noise)
        return left, right, disp, truths

    def render_stereo_depth(self, baseline_m: float, t_s: float = 0.0, noise: bool = True):
        """:meth:`render_stereo` plus the left view's depth: (left, right, depth_left_m Z float32,
        disparity_left_px, truths); both NaN where no surface."""
        if not baseline_m > 0:
            raise ValueError(f"render_stereo: baseline_m must be > 0, got {baseline_m}")
        w, h = self.camera.image_size_wh
        pin = CameraModel(self.camera.K, np.zeros(5), (w, h))
        left_v = _View(pin, np.zeros(3))
        right_v = _View(pin, np.array([baseline_m, 0.0, 0.0]))
        cl, depth_l, ids, own, near = self._raster(left_v, t_s)
        cr = self._raster(right_v, t_s)[0]
        rng_key = int(round(t_s * 1e3))
        left = self._finish(cl, noise, np.random.default_rng([self.seed, rng_key, 1]))
        right = self._finish(cr, noise, np.random.default_rng([self.seed, rng_key, 2]))
        z = _z_of(depth_l, camera_rays(pin))
        with np.errstate(divide="ignore", invalid="ignore"):
            disp = (pin.fx * baseline_m / z).astype(np.float32)  # NaN stays NaN
        return left, right, z, disp, self._truths(left_v, t_s, ids, own, near)

    # ----- raster ---------------------------------------------------------------------------------
    def _prims_in_cam(self, t_s: float):
        R, t = self._world_to_cam(t_s)
        return [p.transformed(R, t) for p in self._prims], R, t

    def _raster(self, view: _View, t_s: float):
        """Two passes: depth (nearest primitive per pixel), then shading of visible pixels only.
        Returns (colour float32 HxWx3 in 0..1, ray distance HxW (inf: nothing), object id HxW
        (-1: none), own silhouette pixel counts per object id, ids of the objects whose sparse
        outline reaches the image)."""
        cam = view.camera
        w, h = cam.image_size_wh
        rays = camera_rays(cam)
        o = view.origin
        o32 = o.astype(np.float32)
        prims, R_cw, t_cw = self._prims_in_cam(t_s)
        light = Light(R_cw @ self._light_world, self._ambient, self._diffuse, self._light_colour)
        floor_t, floor_xy = self._floor_hits(rays, o, R_cw, t_cw)
        zbuf = floor_t.copy()
        pid = np.where(np.isfinite(zbuf), _FLOOR, _SKY).astype(np.int32)
        rects = self._rects(cam, o, prims)
        own: dict[int, int] = {}
        for i, (prim, rect) in enumerate(zip(prims, rects)):
            if rect is None:
                continue
            x0, y0, x1, y1 = rect
            t = prim.intersect(rays[y0:y1, x0:x1], o)
            if prim.obj >= 0:
                n_hit = int(np.count_nonzero(t < np.inf))
                if n_hit:
                    own[prim.obj] = own.get(prim.obj, 0) + n_hit
            zsub = zbuf[y0:y1, x0:x1]
            win = t < zsub
            np.copyto(zsub, t, where=win)
            np.copyto(pid[y0:y1, x0:x1], np.int32(i), where=win)
        floor = pid == _FLOOR
        if floor.any():
            colour = self._shade_floor(floor_t, floor_xy[0], floor_xy[1], R_cw, light)
        else:
            colour = np.empty((h, w, 3), np.float32)
        sky = pid == _SKY
        if sky.any():  # bright above the horizon, darker below
            up = (R_cw @ np.array([0, 0, 1.0])).astype(np.float32)
            gain = rays @ (np.float32(0.35) * up) + np.float32(0.75)
            np.copyto(colour, gain[..., None] * self._sky, where=sky[..., None])
        for i, (prim, rect) in enumerate(zip(prims, rects)):
            if rect is None:
                continue
            x0, y0, x1, y1 = rect
            m = pid[y0:y1, x0:x1] == i
            if not m.any():
                continue
            colour[y0:y1, x0:x1][m] = prim.shade(rays[y0:y1, x0:x1][m], zbuf[y0:y1, x0:x1][m], o32, light)
        obj_of = np.array([p.obj for p in prims] + [-1, -1], np.int32)  # _FLOOR, _SKY index the tail
        ids = obj_of[pid]
        near = {p.obj for p, r in zip(prims, rects) if r is not None and p.obj >= 0}
        return colour, zbuf, ids, own, near

    def _floor_hits(self, rays, o, R_cw, t_cw):
        """Ray distance to the floor (inf where the ray misses it) and the world x, y there."""
        n = R_cw @ np.array([0, 0, 1.0])
        dist = float(n @ t_cw - n @ o)  # n·p = n·t_cw for floor points
        den = rays @ n.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(dist) / den
        hit = (t > 1e-4) & (t < 80.0)
        t = np.where(hit, t, np.float32(np.inf))
        tz = np.where(hit, t, np.float32(0))
        # world x, y of the hit: p_w = R_cw^T (o + t·d - t_cw)
        off = (o - t_cw) @ R_cw
        xw = tz * (rays @ R_cw[:, 0].astype(np.float32)) + np.float32(off[0])
        yw = tz * (rays @ R_cw[:, 1].astype(np.float32)) + np.float32(off[1])
        return t, (xw, yw)

    def _shade_floor(self, t, xw, yw, R_cw, light) -> np.ndarray:
        """Floor colour over the whole frame (HxWx3; the caller keeps the floor pixels)."""
        tex = floor_texture(self._floor_kind)
        px_per_m = np.float32(128.0 if self._floor_kind == "warehouse" else 256.0)
        col8 = cv2.remap(tex, yw * px_per_m, xw * px_per_m, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        n = (R_cw @ np.array([0, 0, 1.0])).astype(np.float32)
        gain = self._light_gain(light, n).astype(np.float32) / np.float32(200.0)
        col = col8.astype(np.float32)
        col *= gain
        if self._floor_kind == "warehouse":
            lane = np.abs(np.abs(yw) - np.float32(1.6)) < 0.05
            col[lane] *= np.array([0.1, 0.75, 0.85], np.float32) / 0.55
        else:
            rail = np.minimum(np.abs(xw - self._rail_x), np.abs(xw - self._rail_x - 0.55)) < 0.025
            col[rail] = 0.55 * gain * 200.0
        # distance fog hides the aliasing far away
        far = t > 8.0
        if far.any():
            fog = np.clip((t[far] - 8.0) / 30.0, 0, 0.8)[:, None]
            col[far] = col[far] * (1 - fog) + (self._sky * 0.7) * fog
        return col

    @staticmethod
    def _light_gain(light: "Light", n: np.ndarray) -> np.ndarray:
        lam = max(0.0, float(n @ light.direction))
        return (light.ambient + light.diffuse * lam) * light.colour

    @staticmethod
    def _rects(cam: CameraModel, o: np.ndarray, prims) -> list:
        """Pixel rectangles (x0, y0, x1, y1), end exclusive, that each primitive can cover, from
        a sparse outline of every primitive projected in one call."""
        w, h = cam.image_size_wh
        rects: list = [None] * len(prims)
        groups: dict[type, list[int]] = {}
        for i, p in enumerate(prims):
            groups.setdefault(type(p), []).append(i)
        pts, owners = [], []
        if Sphere in groups:
            idx = groups[Sphere]
            C = np.array([prims[i].c for i in idx]) - o
            r = np.array([prims[i].r for i in idx])
            d = np.linalg.norm(C, axis=1)
            ok = d > r * 1.001
            C, r, d, idx = C[ok], r[ok], d[ok], [i for i, k in zip(idx, ok) if k]
            if idx:
                cen = C * (1 - r**2 / d**2)[:, None]
                rho = r * np.sqrt(d**2 - r**2) / d
                nn = C / d[:, None]
                a = np.where(np.abs(nn[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
                u = np.cross(nn, a)
                u /= np.linalg.norm(u, axis=1, keepdims=True)
                v = np.cross(nn, u)
                ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
                q = cen[:, None] + rho[:, None, None] * (np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * v[:, None])
                q *= 1.02  # margin against the sparse polygon lying inside the circle
                pts.append(q.reshape(-1, 3))
                owners.append(np.repeat(idx, 16))
        if Plate in groups:
            idx_all = groups[Plate]
            big = [max(prims[i].half_w, prims[i].half_h) > 0.3 for i in idx_all]
            for ab, want in ((_PLATE_PATTERN, False), (_PLATE_PATTERN_FINE, True)):
                idx = [i for i, bg in zip(idx_all, big) if bg == want]
                if not idx:
                    continue
                C = np.array([prims[i].c for i in idx]) - o
                U = np.array([prims[i].u * prims[i].half_w for i in idx])
                V = np.array([prims[i].v * prims[i].half_h for i in idx])
                q = C[:, None] + ab[None, :, :1] * U[:, None] + ab[None, :, 1:] * V[:, None]
                pts.append(q.reshape(-1, 3))
                owners.append(np.repeat(idx, len(ab)))
        if Cuboid in groups:
            idx = groups[Cuboid]
            C = np.array([prims[i].c for i in idx]) - o
            A = np.array([prims[i].R * prims[i].half for i in idx])  # columns scaled by half sizes
            q = C[:, None] + np.einsum("kj,nij->nki", _CUBE_PATTERN, A)
            pts.append(q.reshape(-1, 3))
            owners.append(np.repeat(idx, len(_CUBE_PATTERN)))
        if not pts:
            return rects
        allp = np.concatenate(pts)
        own = np.concatenate(owners)
        uv = project_outline(cam, allp)
        behind = allp[:, 2] <= 1e-6
        order = np.argsort(own, kind="stable")
        own, uv, behind = own[order], uv[order], behind[order]
        starts = np.flatnonzero(np.r_[True, own[1:] != own[:-1]])
        ends = np.r_[starts[1:], len(own)]
        umin = np.minimum.reduceat(uv[:, 0], starts)
        umax = np.maximum.reduceat(uv[:, 0], starts)
        vmin = np.minimum.reduceat(uv[:, 1], starts)
        vmax = np.maximum.reduceat(uv[:, 1], starts)
        nb = np.add.reduceat(behind.astype(np.int64), starts)
        for k, (s0, s1) in enumerate(zip(starts, ends)):
            i = int(own[s0])
            if nb[k] == s1 - s0:
                continue  # entirely behind the camera
            if nb[k] > 0:
                rects[i] = (0, 0, w, h)  # crosses the camera plane: bounds unreliable
                continue
            x0 = max(int(math.floor(umin[k])) - 2, 0)
            y0 = max(int(math.floor(vmin[k])) - 2, 0)
            x1 = min(int(math.ceil(umax[k])) + 3, w)
            y1 = min(int(math.ceil(vmax[k])) + 3, h)
            if x1 > x0 and y1 > y0:
                rects[i] = (x0, y0, x1, y1)
        return rects

    def _finish(self, colour: np.ndarray, noise: bool, rng: np.random.Generator) -> np.ndarray:
        h, w = colour.shape[:2]
        img = colour * np.float32(255.0 * self.exposure)
        if self.vignette:
            img *= vignette_map(w, h, round(float(self.vignette), 3))[..., None]
        if noise and self.blur_sigma > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma)
        if noise and self.noise_sigma > 0:
            field_ = noise_field()
            fh, fw = field_.shape[:2]
            if fh >= h and fw >= w:
                y0, x0 = int(rng.integers(0, fh - h + 1)), int(rng.integers(0, fw - w + 1))
                img += field_[y0:y0 + h, x0:x0 + w] * np.float32(self.noise_sigma)
            else:
                img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.noise_sigma)
        out = np.clip(img, 0, 255).astype(np.uint8)
        if noise and 0 < self.jpeg_quality < 100:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            if ok:
                out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out

    # ----- truth ----------------------------------------------------------------------------------
    def _truths(self, view: _View, t_s: float, ids: np.ndarray, own: dict, near: set) -> tuple[TruthObject, ...]:
        R_cw, t_cw = self._world_to_cam(t_s)
        return view_truths(self._objects, self.mount, R_cw, t_cw, view.camera, view.origin, ids, own, near)
