"""The primitives the ray caster intersects: spheres (tomatoes), flat plates (labels, leaves,
walls) and upright cuboids (boxes, shelves, pallets), and the light that shades them.

World frame = the robot frame at t = 0; a render moves every primitive into the camera frame
(:meth:`Prim.transformed`). ``intersect`` gives each ray's distance to the surface (inf where
it misses), ``shade`` the colour where it is the nearest surface (Lambert + ambient, a specular
highlight on tomatoes, UV textures on plates and cuboids).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from sim.rays import cross3, normalize, perp_basis
from sim.textures import sample_texture, tex_of


@dataclass
class Prim:
    obj: int = -1  # index of the truth object it belongs to, -1 for clutter

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "Prim":
        raise NotImplementedError


@dataclass
class Sphere(Prim):
    c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    r: float = 0.04
    albedo: np.ndarray = field(default_factory=lambda: np.ones(3))
    spec: float = 0.0
    shininess: float = 30.0
    pole: np.ndarray = field(default_factory=lambda: np.array([0, 0, 1.0]))
    calyx: bool = False
    mottle: float = 0.0

    def transformed(self, R, t):
        return Sphere(self.obj, R @ self.c + t, self.r, self.albedo, self.spec, self.shininess,
                       R @ self.pole, self.calyx, self.mottle)

    def outline(self, o: np.ndarray, n_pts: int) -> np.ndarray:
        """The tangent-cone silhouette circle as seen from ``o`` (camera-frame points)."""
        oc = self.c - o
        d = float(np.linalg.norm(oc))
        if d <= self.r * 1.0001:
            return np.zeros((0, 3))
        centre = o + oc * (1 - self.r**2 / d**2)
        rho = self.r * math.sqrt(d**2 - self.r**2) / d
        u, v = perp_basis(oc)
        a = np.linspace(0, 2 * math.pi, n_pts, endpoint=False)
        return centre + rho * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)

    def intersect(self, d: np.ndarray, o: np.ndarray) -> np.ndarray:
        oc = (self.c - o).astype(np.float32)
        b = d @ oc  # distance along the ray to the closest approach
        q2 = np.sum((d * b[..., None] - oc) ** 2, axis=-1)
        disc = np.float32(self.r * self.r) - q2
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(disc)
        return np.where((disc >= 0) & (t > 1e-4), t, np.inf)

    def shade(self, d, t, o, light):
        p = o + d * t[:, None]
        n = (p - self.c) / self.r
        col = np.broadcast_to(self.albedo, n.shape).astype(np.float32)
        if self.mottle:
            k = np.clip(n @ self.pole.astype(np.float32), -1, 1)
            col = col * (1 + self.mottle * (k[:, None] - 0.3))
        if self.calyx:
            up = n @ self.pole.astype(np.float32)
            u, v = perp_basis(self.pole)
            ang = np.arctan2(n @ v.astype(np.float32), n @ u.astype(np.float32))
            star = 0.86 + 0.09 * np.abs(np.cos(2.5 * ang))
            m = up > star
            col = np.where(m[:, None], np.array([0.12, 0.45, 0.2], np.float32), col)
            spec = np.where(m, 0.0, self.spec)
        else:
            spec = self.spec
        return light.shade(col, n, d, spec, self.shininess)


@dataclass
class Plate(Prim):
    """A flat rectangle/ellipse/leaf centred at ``c`` spanning ±half_w along ``u`` and ±half_h
    along ``v`` (v points down the printed texture)."""

    c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    u: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0]))
    v: np.ndarray = field(default_factory=lambda: np.array([0, 1.0, 0]))
    half_w: float = 0.1
    half_h: float = 0.1
    shape: str = "rect"
    albedo: np.ndarray = field(default_factory=lambda: np.ones(3))
    tex: Optional[np.ndarray] = None
    tex_scale: float = 1.0  # for tiled textures: texture pixels per metre (0 = stretch)
    spec: float = 0.0

    def transformed(self, R, t):
        return Plate(self.obj, R @ self.c + t, R @ self.u, R @ self.v, self.half_w, self.half_h,
                      self.shape, self.albedo, self.tex, self.tex_scale, self.spec)

    @property
    def normal(self) -> np.ndarray:
        return cross3(self.u, self.v)

    def outline(self, o: np.ndarray, n_per_edge: int) -> np.ndarray:
        s = np.linspace(-1, 1, n_per_edge)
        one = np.ones_like(s)
        a = np.concatenate([s, one, -s, -one])
        b = np.concatenate([-one, s, one, -s])
        return self.c + (a * self.half_w)[:, None] * self.u + (b * self.half_h)[:, None] * self.v

    def intersect(self, d, o):
        n = self.normal.astype(np.float32)
        den = d @ n
        oc = (self.c - o).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(oc @ n) / den
        a = (t * (d @ self.u.astype(np.float32)) - np.float32(oc @ self.u)) / np.float32(self.half_w)
        b = (t * (d @ self.v.astype(np.float32)) - np.float32(oc @ self.v)) / np.float32(self.half_h)
        if self.shape == "rect":
            inside = (np.abs(a) <= 1) & (np.abs(b) <= 1)
        elif self.shape == "ellipse":
            inside = a * a + b * b <= 1
        else:  # leaf: pointed at both ends along u
            inside = (np.abs(a) <= 1) & (np.abs(b) <= (1 - a * a) * (1.1 - 0.35 * a))
        return np.where(inside & (t > 1e-4), t, np.inf)

    def shade(self, d, t, o, light):
        n = self.normal
        if n @ (self.c - o) > 0:  # two-sided: use the side facing the camera
            n = -n
        lam = float(n @ light.direction)
        if self.shape == "leaf":  # thin leaves let light through from behind
            lam = max(lam, 0.0) + 0.35 * max(-lam, 0.0)
        gain = (light.ambient + light.diffuse * max(lam, 0.0)) * light.colour
        if self.tex is None:
            col = (self.albedo * gain).astype(np.float32)
            if self.shape != "leaf":
                return np.broadcast_to(col, (len(t), 3))
            b = ((d @ self.v.astype(np.float32)) * t - np.float32((self.c - o) @ self.v)) / np.float32(self.half_h)
            rib = (np.abs(b) < 0.07)[:, None]
            return np.where(rib, col * np.float32(1.3), col)
        p = o + d * t[:, None] - self.c
        a = p @ self.u / self.half_w
        b = p @ self.v / self.half_h
        tex = tex_of(self.tex)
        if self.tex_scale > 0:
            col = sample_texture(tex, (a * self.half_w) * self.tex_scale, (b * self.half_h) * self.tex_scale, wrap=True)
        else:
            th, tw = tex.shape[:2]
            col = sample_texture(tex, (a + 1) * 0.5 * tw - 0.5, (b + 1) * 0.5 * th - 0.5)
        return col * (self.albedo * gain).astype(np.float32)


@dataclass
class Cuboid(Prim):
    """An upright box: local axes = columns of ``R`` (x width, y depth, z up), half sizes ``half``."""

    c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    half: np.ndarray = field(default_factory=lambda: np.full(3, 0.2))
    albedo: np.ndarray = field(default_factory=lambda: np.ones(3))
    atlas: Optional[np.ndarray] = None
    tex: Optional[np.ndarray] = None  # tiled texture for all faces (wood, metal)
    tex_scale: float = 200.0

    def transformed(self, R, t):
        return Cuboid(self.obj, R @ self.c + t, R @ self.R, self.half, self.albedo, self.atlas, self.tex, self.tex_scale)

    def corners(self) -> np.ndarray:
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return self.c + (s * self.half) @ self.R.T

    def outline(self, o: np.ndarray, n_per_edge: int) -> np.ndarray:
        cs = self.corners()
        s = np.linspace(0, 1, n_per_edge)[:, None]
        segs = []
        for i in range(8):
            for bit in (1, 2, 4):
                j = i | bit
                if j != i:
                    segs.append(cs[i] + s * (cs[j] - cs[i]))
        return np.concatenate(segs)

    def intersect(self, d, o):
        Rf = self.R.astype(np.float32)
        dl = d @ Rf
        ol = ((o - self.c) @ self.R).astype(np.float32)
        h = self.half.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (-h - ol) * inv
            t2 = (h - ol) * inv
        lo = np.minimum(t1, t2)
        hi = np.maximum(t1, t2)
        # elementwise over the three slabs (a reduce over a length-3 last axis is slow)
        tmin = np.maximum(np.maximum(lo[..., 0], lo[..., 1]), lo[..., 2])
        tmax = np.minimum(np.minimum(hi[..., 0], hi[..., 1]), hi[..., 2])
        hit = (tmax >= tmin) & (tmin > 1e-4)
        return np.where(hit, tmin, np.inf)

    def shade(self, d, t, o, light):
        pl = (o + d * t[:, None] - self.c) @ self.R / self.half  # local, in [-1, 1]
        ap = np.abs(pl)
        axis = np.where(ap[:, 0] >= ap[:, 1], np.where(ap[:, 0] >= ap[:, 2], 0, 2), np.where(ap[:, 1] >= ap[:, 2], 1, 2))
        sign = np.sign(pl[np.arange(len(t)), axis])
        nl = np.zeros((len(t), 3), np.float32)
        nl[np.arange(len(t)), axis] = sign
        n = nl @ self.R.T.astype(np.float32)
        if self.atlas is not None:
            # face ±x: u = ±y, face ±y: u = ∓x (so print reads left to right seen from outside),
            # v = down the face; top/bottom: (u=x, v=y)
            u = np.where(axis == 0, pl[:, 1] * sign, np.where(axis == 1, -pl[:, 0] * sign, pl[:, 0]))
            v = np.where(axis == 2, pl[:, 1], -pl[:, 2])
            tile = np.where(axis == 0, 0, np.where(axis == 1, 1, 2))
            x = (np.clip(u, -1, 1) + 1) * 0.5 * 127 + 128 * tile
            y = (np.clip(v, -1, 1) + 1) * 0.5 * 127
            col = sample_texture(tex_of(self.atlas), x, y)
        elif self.tex is not None:
            pm = pl * self.half
            u = np.where(axis == 0, pm[:, 1], pm[:, 0]) * self.tex_scale
            v = np.where(axis == 2, pm[:, 1], pm[:, 2]) * self.tex_scale
            col = sample_texture(self.tex, u, v, wrap=True) * self.albedo
        else:
            col = np.broadcast_to(self.albedo, (len(t), 3)).astype(np.float32)
        return light.shade(col, n, d, 0.0, 10.0)


@dataclass
class Light:
    direction: np.ndarray  # unit vector toward the light, camera frame
    ambient: float
    diffuse: float
    colour: np.ndarray  # BGR multipliers

    def shade(self, albedo: np.ndarray, n: np.ndarray, d: np.ndarray, spec, shininess: float) -> np.ndarray:
        L = self.direction.astype(np.float32)
        lam = np.clip(n @ L, 0.0, None)
        # light from behind the surface still leaks a little (translucent leaves, bounce light)
        out = albedo * (self.ambient + self.diffuse * lam)[:, None]
        if np.any(np.asarray(spec) > 0):
            hv = L[None, :] - d
            hv /= np.linalg.norm(hv, axis=1, keepdims=True)
            s = np.clip(np.sum(n * hv, axis=1), 0.0, None) ** shininess
            out = out + (np.asarray(spec, np.float32) * s)[:, None]
        return out * self.colour


def front_face(cub: Cuboid, o: np.ndarray):
    """The vertical face of a cuboid that faces the camera most: (centre, outward normal, size
    (face width, height, depth))."""
    best = None
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            n = cub.R[:, axis] * sign
            fc = cub.c + n * cub.half[axis]
            facing = float(n @ normalize(o - fc))
            if best is None or facing > best[0]:
                best = (facing, axis, fc, n)
    _, axis, fc, n = best
    other = 1 - axis
    size = (2 * cub.half[other], 2 * cub.half[2], 2 * cub.half[axis])
    return fc, tuple(float(v) for v in n), size
