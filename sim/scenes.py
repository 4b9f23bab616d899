"""Scene builders: a greenhouse (tomato plants in rows, a foliage backdrop) and a warehouse (boxes
on the floor and on pallets, pallet racks, labels, a back wall with signs), laid out
deterministically from a seed around the camera's mount so that most of it is in view.
"""

from __future__ import annotations

import math

import numpy as np

from edge.camera_model import CameraModel, MountPose, rot_z
from sim.codes import code_texture
from sim.primitives import Cuboid, Plate, Prim, Sphere, front_face
from sim.rays import cross3, normalize, perp_basis
from sim.render import SimScene
from sim.textures import Lazy, box_atlas, foliage_texture, sticker_texture, wall_texture
from sim.truth import SceneObject

SCENE_KINDS = ("greenhouse", "warehouse")


class _Builder:
    """What a scene builder lays out: the primitives (clutter included) and the objects with
    ground truth, and the camera's view (field of view, visible heights) to place them in."""

    def __init__(self, rng: np.random.Generator, camera: CameraModel, mount: MountPose):
        self.rng = rng
        self.camera = camera
        self.mount = mount
        self.prims: list = []
        self.objects: list = []
        w, _ = camera.image_size_wh
        self.half_hfov = math.atan2(w / 2, camera.fx) * 1.15 + 0.05  # barrel widens the view

    def add_object(self, class_name: str, shape: str, prim: Prim, on_floor: bool = False) -> None:
        prim.obj = len(self.objects)
        self.objects.append(SceneObject(class_name, shape, prim, on_floor))
        self.prims.append(prim)

    def visible_z_band(self, dist_m: float) -> tuple[float, float]:
        """Heights (robot z) the camera sees at a forward distance, with a margin."""
        _, h = self.camera.image_size_wh
        half_v = math.atan2(h / 2, self.camera.fy) * 1.15 + 0.05
        pitch = math.radians(self.mount.pitch_deg)
        lo = self.mount.z_m - dist_m * math.tan(min(half_v + pitch, 1.45)) - 0.1
        hi = self.mount.z_m + dist_m * math.tan(min(max(half_v - pitch, -1.45), 1.45)) + 0.1
        return lo, hi

    def billboard_axes(self, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal u (to the right as seen from the camera) and downward v for a vertical
        plate facing the camera at ``centre``."""
        to_cam = self.mount.t_robot_m - centre
        to_cam[2] = 0
        n = normalize(to_cam) if np.linalg.norm(to_cam) > 1e-6 else np.array([-1.0, 0, 0])
        v = np.array([0, 0, -1.0])
        u = cross3(v, n)  # right-handed: u × v = n (toward the camera)
        return normalize(u), v


def _tomato_albedo(rng: np.random.Generator) -> np.ndarray:
    r = rng.random()
    if r < 0.58:
        c = (rng.uniform(0.05, 0.14), rng.uniform(0.05, 0.16), rng.uniform(0.65, 0.98))  # ripe red
    elif r < 0.75:
        c = (rng.uniform(0.05, 0.12), rng.uniform(0.3, 0.5), rng.uniform(0.75, 0.95))  # orange
    elif r < 0.85:
        c = (rng.uniform(0.1, 0.2), rng.uniform(0.35, 0.5), rng.uniform(0.5, 0.7))  # turning
    else:
        c = (rng.uniform(0.12, 0.25), rng.uniform(0.45, 0.65), rng.uniform(0.3, 0.45))  # green
    return np.array(c, np.float32)


def _build_greenhouse(b: _Builder, opts: dict) -> dict:
    rng = b.rng
    cam_h = b.mount.z_m
    yaw = math.radians(b.mount.yaw_deg)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    row_d = float(opts.get("row_distance_m", rng.uniform(0.45, 1.2)))
    cam_xy = b.mount.t_robot_m * np.array([1, 1, 0])
    n_tomatoes = 0
    d = row_d
    for row in range(2):
        half_w = d * math.tan(b.half_hfov) + 0.4
        z_lo, z_hi = b.visible_z_band(d)
        y = -half_w + rng.uniform(0, 0.3)
        while y < half_w:
            base = cam_xy + fwd * (d + rng.uniform(-0.12, 0.12)) + side * y
            n_tomatoes += _add_plant(b, base, fwd, side, (z_lo, z_hi), dense=(row == 0), fruit=(d < 1.5))
            y += rng.uniform(0.35, 0.6)
        d += rng.uniform(0.7, 1.0)
    # a foliage backdrop (the farther rows) and the greenhouse roof (sky colour) above it
    far = d + rng.uniform(0.3, 1.0)
    c = cam_xy + fwd * far + np.array([0, 0, 1.6])
    b.prims.append(Plate(-1, c, -side, np.array([0, 0, -1.0]), 40.0, 1.6, "rect",
                          np.array([1.0, 1.0, 1.0], np.float32), foliage_texture(), 60.0))
    return {"floor_kind": "greenhouse", "sky": (0.95, 0.93, 0.88), "rail_x": float(cam_xy[0] + row_d - 0.45)}


def _add_plant(b: _Builder, base: np.ndarray, fwd, side, z_band: tuple[float, float], dense: bool,
               fruit: bool) -> int:
    rng = b.rng
    green = np.array([rng.uniform(0.12, 0.25), rng.uniform(0.35, 0.55), rng.uniform(0.15, 0.3)], np.float32)
    top = 2.6
    lean = side * rng.uniform(-0.1, 0.1) + fwd * rng.uniform(-0.05, 0.05)
    # stem: a vertical billboard; a twine string above it
    mid = base + np.array([0, 0, top / 2]) + lean / 2
    u, v = b.billboard_axes(mid)
    axis_v = normalize(-(np.array([0, 0, top]) + lean))
    b.prims.append(Plate(-1, mid, u, axis_v, rng.uniform(0.006, 0.01), top / 2, "rect", green * 0.9))
    b.prims.append(Plate(-1, mid + np.array([0, 0, 0.2]) + u * 0.02, u, v, 0.0015, top / 2 + 0.5, "rect",
                          np.array([0.8, 0.82, 0.85], np.float32)))
    z_lo, z_hi = max(0.15, z_band[0]), min(top - 0.1, z_band[1])
    if z_hi <= z_lo:
        return 0
    span = z_hi - z_lo + 0.3
    n_leaves = int(rng.poisson((13 if dense else 4) * span))
    for _ in range(n_leaves):
        z = rng.uniform(max(0.1, z_lo - 0.15), min(top, z_hi + 0.15))
        stem_pt = base + np.array([0, 0, z]) + lean * (z / top)
        c = stem_pt + side * rng.uniform(-0.3, 0.3) + fwd * rng.uniform(-0.15, 0.12)
        n = normalize(np.array([0, 0, 0.6]) - fwd * rng.uniform(0.2, 1.0) + rng.normal(0, 0.5, 3))
        lu, lv = perp_basis(n)
        length = rng.uniform(0.045, 0.11)
        col = green * rng.uniform(0.75, 1.25)
        b.prims.append(Plate(-1, c, lu, lv, length, length * rng.uniform(0.4, 0.6), "leaf", col))
    if not fruit:
        return 0
    count = 0
    for _ in range(int(rng.poisson(1.2 * span)) + 1):
        z = rng.uniform(z_lo, z_hi)
        stem_pt = base + np.array([0, 0, z]) + lean * (z / top)
        truss = stem_pt + side * rng.uniform(-0.12, 0.12) - fwd * rng.uniform(0.0, 0.08)
        placed: list = []
        ripe_base = _tomato_albedo(rng)
        for _ in range(int(rng.integers(2, 7))):
            r = rng.uniform(0.03, 0.045)
            for _try in range(8):
                off = np.array([0, 0, 0]) + side * rng.normal(0, 0.05) - fwd * rng.normal(0.02, 0.03) \
                    + np.array([0, 0, rng.normal(-0.04, 0.04)])
                c = truss + off
                if all(np.linalg.norm(c - pc) > (r + pr) * 0.98 for pc, pr in placed):
                    break
            else:
                continue
            placed.append((c, r))
            col = ripe_base * rng.uniform(0.9, 1.1) if rng.random() < 0.7 else _tomato_albedo(rng)
            pole = normalize(np.array([0, 0, 1.0]) + rng.normal(0, 0.3, 3))
            b.add_object("tomato", "sphere", Sphere(-1, c, float(r), col.astype(np.float32),
                                                      float(rng.uniform(0.25, 0.6)), float(rng.uniform(15, 60)),
                                                      pole, bool(rng.random() < 0.8), float(rng.uniform(0, 0.25))))
            count += 1
        # a peduncle (small stem) to the truss
        cu, cv_ = b.billboard_axes(truss)
        b.prims.append(Plate(-1, (truss + stem_pt) / 2 + np.array([0, 0, 0.03]), cu,
                              normalize(truss - stem_pt + np.array([0, 0, 0.06])), 0.004,
                              float(np.linalg.norm(truss - stem_pt)) / 2 + 0.03, "rect", green))
    return count


def _box_colour(rng: np.random.Generator) -> np.ndarray:
    r = rng.random()
    if r < 0.75:
        base = np.array([0.36, 0.55, 0.72]) * rng.uniform(0.8, 1.1)  # kraft brown (BGR)
        base += rng.normal(0, 0.03, 3)
    elif r < 0.88:
        base = np.array([0.8, 0.8, 0.8]) * rng.uniform(0.85, 1.05)  # white
    else:
        base = np.array([0.25, 0.38, 0.5]) * rng.uniform(0.8, 1.1)  # dark kraft
    return np.clip(base, 0.05, 1.0).astype(np.float32)


def _add_label(b: _Builder, centre: np.ndarray, u: np.ndarray, v: np.ndarray, lw: float, lh: float,
               code_p: float = 0.8) -> None:
    """A sticker of ``lw`` x ``lh`` metres at ``centre`` (plane spanned by ``u`` right and ``v``
    down, its normal ``u x v`` toward the camera), and on it, with probability ``code_p``, its
    printed code region as the ``label`` object: real barcode and QR labels are annotated that
    way (bars and digits, or the QR code; not the paper around them). A sticker without a code
    is text that is no label, which the detector must learn to leave alone."""
    # one draw from the scene's generator (as a single texture seed would take), so the rest of
    # the scene is laid out the same whatever the label holds
    rng = np.random.default_rng(int(b.rng.integers(2**31)))
    n = cross3(u, v)
    sticker_rng = np.random.default_rng(int(rng.integers(2**31)))
    b.prims.append(Plate(-1, centre, u, v, lw / 2, lh / 2, "rect", np.ones(3, np.float32),
                          Lazy(sticker_texture, sticker_rng, lw / lh), 0.0))
    if rng.random() >= code_p:
        return
    code_rng = np.random.default_rng(int(rng.integers(2**31)))
    qr = rng.random() < 0.45
    if qr:
        side = min(lw, lh) * rng.uniform(0.45, 0.85)
        cw, ch = side, side
    else:
        cw = lw * rng.uniform(0.5, 0.9)
        ch = min(lh * 0.85, cw * rng.uniform(0.45, 0.85))
    off = u * rng.uniform(-1, 1) * (lw - cw) / 2 + v * rng.uniform(-1, 1) * (lh - ch) / 2
    b.add_object("label", "plate", Plate(-1, centre + n * 0.0008 + off, u, v, cw / 2, ch / 2, "rect",
                                          np.ones(3, np.float32),
                                          Lazy(code_texture, code_rng, 1.0 if qr else 0.0), 0.0))


def _add_box(b: _Builder, centre: np.ndarray, size: np.ndarray, yaw: float, on_floor: bool,
             label_p: float = 0.35) -> None:
    rng = b.rng
    R = rot_z(yaw)
    atlas = Lazy(box_atlas, np.random.default_rng(int(rng.integers(2**31))), _box_colour(rng), size,
                  bool(rng.random() < 0.8))
    cub = Cuboid(-1, centre, R, size / 2, np.ones(3, np.float32), atlas)
    b.add_object("box", "cuboid", cub, on_floor)
    if rng.random() < label_p:
        # a shipping label on the face toward the camera
        fc, n, fsize = front_face(cub, b.mount.t_robot_m)
        n = np.array(n)
        lw = min(fsize[0] * 0.8, rng.uniform(0.08, 0.2))
        lh = min(fsize[1] * 0.8, lw * rng.uniform(0.5, 1.2))
        v = np.array([0, 0, -1.0])
        u = cross3(v, n)
        off = u * rng.uniform(-1, 1) * (fsize[0] - lw) / 2 + v * rng.uniform(-1, 1) * (fsize[1] - lh) / 2
        _add_label(b, fc + n * 0.002 + off, u, v, lw, lh)


def _build_warehouse(b: _Builder, opts: dict) -> dict:
    rng = b.rng
    yaw = math.radians(b.mount.yaw_deg)
    cam_xy = b.mount.t_robot_m * np.array([1, 1, 0])
    wood = np.array([0.45, 0.62, 0.75], np.float32)
    # boxes on the floor (some stacked, some on pallets)
    n_stacks = int(opts.get("n_stacks", rng.integers(3, 9)))
    used: list = []
    for _ in range(n_stacks):
        for _try in range(10):
            dist = rng.uniform(0.8, 6.0) ** 1.0
            az = yaw + rng.uniform(-b.half_hfov, b.half_hfov)
            pos = cam_xy + dist * np.array([math.cos(az), math.sin(az), 0])
            if all(np.linalg.norm(pos - q) > 0.9 for q in used):
                break
        else:
            continue
        used.append(pos)
        byaw = rng.uniform(-0.5, 0.5) + (rng.integers(0, 4) * math.pi / 2)
        z = 0.0
        on_floor = True
        if rng.random() < 0.25:  # pallet
            pal = np.array([1.2, 0.8, 0.14])
            b.prims.append(Cuboid(-1, pos + np.array([0, 0, pal[2] / 2]), rot_z(byaw), pal / 2, wood))
            z = pal[2]
            on_floor = False
        size = np.array([rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.6), rng.uniform(0.15, 0.6)])
        for level in range(int(rng.choice([1, 1, 2, 2, 3]))):
            s = size if level == 0 else size * rng.uniform(0.6, 1.0, 3)
            jitter = np.array([rng.normal(0, 0.03), rng.normal(0, 0.03), 0]) if level else 0
            _add_box(b, pos + jitter + np.array([0, 0, z + s[2] / 2]), s, byaw + rng.normal(0, 0.08) * (level > 0),
                     on_floor and level == 0)
            z += s[2]
    # shelving: uprights, beams with labels, boxes on the levels
    for _ in range(int(opts.get("n_shelves", rng.integers(1, 3)))):
        dist = rng.uniform(2.0, 6.0)
        az = yaw + rng.uniform(-b.half_hfov * 0.8, b.half_hfov * 0.8)
        front = cam_xy + dist * np.array([math.cos(az), math.sin(az), 0])
        _add_shelf(b, front, yaw + math.pi / 2 + rng.normal(0, 0.15), rng)
    # the back wall and labels / chessboards on it
    far = rng.uniform(9, 16)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    wall_c = cam_xy + fwd * far + np.array([0, 0, 4.0])
    b.prims.append(Plate(-1, wall_c, -side, np.array([0, 0, -1.0]), 40.0, 4.0, "rect",
                          np.array([1.0, 1.0, 1.0], np.float32) * rng.uniform(0.7, 1.1), wall_texture(), 40.0))
    for _ in range(int(rng.integers(0, 3))):  # signs / chessboards on pillars closer in
        dist = rng.uniform(1.5, 5.0)
        az = yaw + rng.uniform(-b.half_hfov, b.half_hfov)
        c = cam_xy + dist * np.array([math.cos(az), math.sin(az), 0]) + np.array([0, 0, rng.uniform(0.4, 1.8)])
        pillar = Cuboid(-1, np.array([c[0], c[1], 2.0]) + fwd * 0.11, rot_z(yaw), np.array([0.1, 0.1, 2.0]),
                         np.array([0.6, 0.6, 0.62], np.float32) * rng.uniform(0.6, 1.1))
        b.prims.append(pillar)
        lw = rng.uniform(0.15, 0.35)
        lh = lw * rng.uniform(0.5, 1.4)
        u, v = b.billboard_axes(c)
        _add_label(b, c, u, v, lw, lh, code_p=0.6)
    return {"floor_kind": "warehouse", "sky": (0.55, 0.55, 0.55), "rail_x": 0.0}


def _add_shelf(b: _Builder, front_centre: np.ndarray, along_yaw: float, rng: np.random.Generator) -> None:
    """A pallet-rack bay: two uprights, beams at 2-4 levels with labels, boxes on the levels."""
    R = rot_z(along_yaw)
    ax = R[:, 0]  # along the beams
    depth_dir = R[:, 1]
    # make depth_dir point away from the camera
    if depth_dir @ (front_centre - b.mount.t_robot_m) < 0:
        depth_dir = -depth_dir
        R = np.column_stack([-ax, depth_dir, [0, 0, 1.0]])
        ax = R[:, 0]
    width = rng.uniform(1.4, 2.6)
    depth = rng.uniform(0.5, 0.9)
    height = rng.uniform(2.0, 3.2)
    colour = [np.array([0.6, 0.3, 0.1]), np.array([0.1, 0.45, 0.9]), np.array([0.5, 0.5, 0.5])][int(rng.integers(0, 3))]
    colour = colour.astype(np.float32)
    for s in (-1, 1):
        for dd in (0.0, depth):
            c = front_centre + ax * s * width / 2 + depth_dir * dd + np.array([0, 0, height / 2])
            b.prims.append(Cuboid(-1, c, R, np.array([0.04, 0.04, height / 2]), colour))
    levels = int(rng.integers(2, 5))
    beam_colour = [np.array([0.1, 0.4, 0.9]), np.array([0.2, 0.7, 0.9]), colour][int(rng.integers(0, 3))].astype(np.float32)
    for k in range(levels):
        zb = 0.1 + k * (height - 0.3) / max(levels - 1, 1) if levels > 1 else 0.1
        zb = min(zb, height - 0.1)
        for dd in (0.0, depth):
            c = front_centre + depth_dir * dd + np.array([0, 0, zb])
            b.prims.append(Cuboid(-1, c, R, np.array([width / 2, 0.025, 0.05]), beam_colour))
        # shelf deck
        b.prims.append(Cuboid(-1, front_centre + depth_dir * depth / 2 + np.array([0, 0, zb + 0.06]), R,
                               np.array([width / 2, depth / 2, 0.01]), np.array([0.45, 0.5, 0.55], np.float32)))
        # beam labels, vertical, on the front face of the front beam
        n_lab = int(rng.integers(1, 4))
        for j in range(n_lab):
            lw = rng.uniform(0.08, 0.2)
            lh = min(0.09, lw * rng.uniform(0.4, 0.7))
            x = (j + 0.5) / n_lab - 0.5
            c = front_centre + ax * x * width * 0.9 + np.array([0, 0, zb]) - depth_dir * 0.027
            u, v = ax, np.array([0, 0, -1.0])
            if cross3(u, v) @ (-depth_dir) < 0:
                u = -u
            _add_label(b, c, u, v, lw, lh, code_p=0.9)
        # boxes on this level
        if k < levels - 1 or rng.random() < 0.5:
            level_h = (height - 0.3) / max(levels - 1, 1)
            x = -width / 2 + 0.05
            while x < width / 2 - 0.2:
                bw = rng.uniform(0.2, 0.6)
                if x + bw > width / 2 - 0.05:
                    break
                if rng.random() < 0.75:
                    bh = min(rng.uniform(0.15, 0.5), level_h - 0.12)
                    bd = rng.uniform(0.25, depth * 0.95)
                    if bh > 0.08:
                        c = front_centre + ax * (x + bw / 2) + depth_dir * (bd / 2 + rng.uniform(0, depth - bd)) \
                            + np.array([0, 0, zb + 0.07 + bh / 2])
                        _add_box(b, c, np.array([bw, bd, bh]), along_yaw + rng.normal(0, 0.05), False, label_p=0.3)
                x += bw + rng.uniform(0.02, 0.2)


_DEFAULT_MOUNTS = {
    "greenhouse": MountPose(z_m=0.9, pitch_deg=5.0),
    "warehouse": MountPose(z_m=0.6, pitch_deg=8.0),
}


def default_mount(kind: str) -> MountPose:
    """A sensible mount for a scene kind (used by ``sim://`` URLs without a configured mount)."""
    return _DEFAULT_MOUNTS[kind]


def turned_labels_scene(seed: int, camera: CameraModel, mount: MountPose, *, turn_max_deg: float = 60.0,
                        dist_m: tuple[float, float] = (0.5, 1.6), **opts) -> SimScene:
    """Six labels (code region on a sticker on a grey board, upright) in a 3 x 2 grid in front of
    the camera at ``dist_m`` from it, each turned about the vertical by a random angle up to
    ``turn_max_deg`` either way from facing the camera; a wall behind. The shelf-label view
    that PnP is for (``benchmarks/pnp_labels.py --layout turned``). ``opts`` as
    :func:`make_scene`'s camera effects."""
    rng = np.random.default_rng([int(seed), 77])
    b = _Builder(rng, camera, mount)
    cam = mount.t_robot_m
    yaw = math.radians(mount.yaw_deg)
    for col in (-1, 0, 1):
        for row in (-1, 1):
            dist = rng.uniform(*dist_m)
            az = yaw + col * 0.3 * b.half_hfov
            c = cam + dist * np.array([math.cos(az), math.sin(az), 0.0]) + np.array([0.0, 0.0, row * 0.18 * dist])
            turn = math.radians(rng.uniform(0.0, turn_max_deg)) * rng.choice([-1.0, 1.0])
            n = rot_z(turn) @ normalize((cam - c) * np.array([1.0, 1.0, 0.0]))
            v = np.array([0.0, 0.0, -1.0])
            u = normalize(cross3(v, n))
            lw = rng.uniform(0.07, 0.12)
            lh = lw * rng.uniform(0.5, 0.9)
            b.prims.append(Plate(-1, c - n * 0.002, u, v, lw * 0.8, lh * 0.8, "rect",
                                 np.array([0.5, 0.55, 0.6], np.float32) * rng.uniform(0.6, 1.2), None, 0.0))
            _add_label(b, c, u, v, lw, lh, code_p=1.0)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    b.prims.append(Plate(-1, cam * np.array([1, 1, 0]) + fwd * 6.0 + np.array([0, 0, 2.0]), -side,
                         np.array([0, 0, -1.0]), 20.0, 4.0, "rect", np.ones(3, np.float32) * 0.8, wall_texture(), 20.0))
    return scene_of("warehouse", seed, b, {"floor_kind": "warehouse", "sky": (0.55, 0.55, 0.55), "rail_x": 0.0}, opts)


def make_scene(kind: str, seed: int, camera: CameraModel, mount: MountPose, **opts) -> SimScene:
    """Build a scene of ``kind`` (``greenhouse`` or ``warehouse``) deterministically from ``seed``.

    Options: ``speed_mps`` (robot speed, default 0.03 greenhouse / 0.1 warehouse), ``blur_sigma``,
    ``noise_sigma`` (8-bit levels), ``jpeg_quality`` (0 = none), ``vignette``, ``exposure``,
    ``light`` ('random' or 'fixed'); greenhouse: ``row_distance_m``; warehouse: ``n_stacks``,
    ``n_shelves``.
    """
    if kind not in SCENE_KINDS:
        raise ValueError(f"make_scene: unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
    rng = np.random.default_rng([int(seed), SCENE_KINDS.index(kind)])
    b = _Builder(rng, camera, mount)
    env = _build_greenhouse(b, opts) if kind == "greenhouse" else _build_warehouse(b, opts)
    return scene_of(kind, seed, b, env, opts)


def scene_of(kind: str, seed: int, b: _Builder, env: dict, opts: dict) -> SimScene:
    """The :class:`SimScene` of what ``b`` laid out (``env``: the builder's floor kind, sky and
    rail position), its light and camera effects drawn from ``b.rng`` (or taken from ``opts``, as
    :func:`make_scene` describes)."""
    rng, camera, mount = b.rng, b.camera, b.mount
    # light: mostly from above and somewhat from behind the camera
    yaw = math.radians(mount.yaw_deg)
    az = yaw + math.pi + rng.uniform(-1.4, 1.4)
    el = rng.uniform(0.4, 1.3)
    light_world = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
    if opts.get("light") == "fixed":
        light_world = np.array([-0.5, 0.3, 0.8])
    ambient = float(rng.uniform(0.3, 0.55))
    diffuse = float(rng.uniform(0.45, 0.8))
    tint = np.array([rng.uniform(0.9, 1.1), 1.0, rng.uniform(0.9, 1.1)], np.float32)
    scene = SimScene(
        kind, int(seed), camera, mount,
        speed_mps=float(opts.get("speed_mps", 0.03 if kind == "greenhouse" else 0.1)),
        prims=b.prims, objects=b.objects, light_world=light_world, ambient=ambient, diffuse=diffuse,
        light_colour=tint, floor_kind=env["floor_kind"], sky_bgr=env["sky"],
        blur_sigma=float(opts.get("blur_sigma", rng.uniform(0.0, 0.9))),
        noise_sigma=float(opts.get("noise_sigma", rng.uniform(1.0, 4.0))),
        jpeg_quality=int(opts.get("jpeg_quality", rng.integers(60, 96))),
        vignette=float(opts.get("vignette", rng.uniform(0.0, 0.3))),
        exposure=float(opts.get("exposure", rng.uniform(0.85, 1.15))),
        rail_x=env["rail_x"],
    )
    return scene
