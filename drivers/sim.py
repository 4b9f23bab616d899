"""Simulated scenes with ground truth: a greenhouse with tomatoes, a warehouse with boxes and labels.

A small deterministic (per seed) ray caster in numpy. Every pixel's ray comes from
``CameraModel.pixel_to_ray`` (so the lens distortion is exact, cached per camera) and is
intersected with the scene's primitives in the camera frame: the floor plane, spheres (tomatoes),
flat plates (labels, chessboards, leaves, walls) and cuboids (boxes, shelves, pallets). Each
primitive is only intersected inside the pixel rectangle its projected outline covers, and its
colour is shaded where it is the nearest surface (Lambert + ambient, a specular highlight on
tomatoes, UV textures on plates and cuboids). Blur, noise and JPEG artefacts are optional.

Ground truth (``edge.types.TruthObject``) is computed analytically: ``box_xyxy`` is the tight box of the
object's full outline (the tangent-cone silhouette circle of a sphere, the edges of a plate or a
cuboid) projected through the distortion, clipped to the image; ``visible_fraction`` comes from the
raster (own silhouette pixels that are not hidden by nearer surfaces); ``in_frame_fraction`` is the
share of the projected outline's convex hull inside the image; ``seen_box_xyxy`` (what detectors
are trained on and scored against) is ``box_xyxy`` cut back, on each side hidden by a nearer
object or the image border, to the object's pixels in the raster.

Public API: :func:`make_scene`, :class:`SimScene` (``render``, ``render_stereo``),
:func:`training_sample`, :func:`render_chessboard`, :class:`SimSource` (``sim://`` URLs).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Optional, Sequence

import cv2
import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.errors import CameraError
from edge.types import TruthObject
from drivers.sim_url import parse_sim_url
from drivers.source import Pacer, ThreadedSource

log = logging.getLogger(__name__)

CLASS_IDS: dict[str, int] = {"tomato": 0, "label": 1, "box": 2}
SCENE_KINDS = ("greenhouse", "warehouse")

_RAY_CACHE: "OrderedDict[tuple, np.ndarray]" = OrderedDict()
_RAY_CACHE_MAX = 24
_RAY_LOCK = threading.Lock()


# ================================================================================================
# camera helpers
# ================================================================================================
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


def _clip_box(uv: np.ndarray, size_wh: tuple[int, int]) -> Optional[tuple[float, float, float, float]]:
    w, h = size_wh
    x1, y1 = np.min(uv, axis=0)
    x2, y2 = np.max(uv, axis=0)
    x1, x2 = max(x1, -0.5), min(x2, w - 0.5)
    y1, y2 = max(y1, -0.5), min(y2, h - 0.5)
    if x2 <= x1 or y2 <= y1:
        return None
    return (float(x1), float(y1), float(x2), float(y2))


_SEEN_BOX_SLACK_PX = 0.25


def _seen_box(box: tuple[float, float, float, float], ids: np.ndarray,
              k: int) -> Optional[tuple[float, float, float, float]]:
    """Tight box of the part of object ``k`` that is seen: its pixels in the id raster ``ids``
    (HxW), with the analytic ``box`` (full outline, clipped) kept on every side the object's own
    outline bounds. Pixel centres sample the scene, so an outline edge lies within one pixel
    beyond the outermost pixel it covers: a side of ``box`` no more than 1 px (plus
    ``_SEEN_BOX_SLACK_PX`` for a pixel centre that the sampled outline and the ray tracer place
    on different sides of the edge) beyond the seen pixels is that edge (exact); a side further
    out is hidden there (by a nearer object or the border), and the seen part ends half way to
    the next pixel (+-0.5 px). ``None`` when no pixel is seen."""
    h, w = ids.shape
    x0, y0 = max(0, int(math.floor(box[0] + 0.5))), max(0, int(math.floor(box[1] + 0.5)))
    x1, y1 = min(w, int(math.ceil(box[2] + 0.5))), min(h, int(math.ceil(box[3] + 0.5)))
    if x1 <= x0 or y1 <= y0:
        return None
    mine = ids[y0:y1, x0:x1] == k
    cols = np.flatnonzero(mine.any(axis=0))
    if cols.size == 0:
        return None
    rows = np.flatnonzero(mine.any(axis=1))
    lo_x, hi_x = x0 + cols[0], x0 + cols[-1]
    lo_y, hi_y = y0 + rows[0], y0 + rows[-1]
    tol = 1.0 + _SEEN_BOX_SLACK_PX
    bx1 = box[0] if box[0] >= lo_x - tol else lo_x - 0.5
    by1 = box[1] if box[1] >= lo_y - tol else lo_y - 0.5
    bx2 = box[2] if box[2] <= hi_x + tol else hi_x + 0.5
    by2 = box[3] if box[3] <= hi_y + tol else hi_y + 0.5
    return (float(bx1), float(by1), float(bx2), float(by2))


def _in_frame_fraction(uv: np.ndarray, size_wh: tuple[int, int]) -> float:
    """Share of the convex hull of projected outline points ``uv`` (N, 2) inside the image
    (pixel edges at -0.5 and size - 0.5); 1.0 for a degenerate hull inside it."""
    w, h = size_wh
    hull = cv2.convexHull(np.ascontiguousarray(uv, dtype=np.float32))
    area = float(cv2.contourArea(hull))
    if area <= 1e-9:
        return 1.0 if (uv.min(axis=0) >= -0.5).all() and (uv.max(axis=0) <= (w - 0.5, h - 0.5)).all() else 0.0
    frame = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)
    inside, _ = cv2.intersectConvexConvex(hull, frame)
    return float(min(1.0, max(0.0, inside / area)))


def _normalize(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of 3-vectors (np.cross is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _perp_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = _normalize(n)
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = _normalize(_cross(n, a))
    return u, _cross(n, u)


# ================================================================================================
# textures (base textures are generated from fixed seeds and cached: deterministic)
# ================================================================================================
def _noise(rng: np.random.Generator, size_hw: tuple[int, int], octaves: Sequence[tuple[int, float]]) -> np.ndarray:
    """Tileable (periodic) smooth noise: white noise low-passed in the Fourier domain, one band
    per octave (``cells`` features across the larger side, amplitude ``amp`` in std units)."""
    h, w = size_hw
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.fftfreq(w)[None, :] * w
    f = np.sqrt((fx * max(h, w) / w) ** 2 + (fy * max(h, w) / h) ** 2)
    out = np.zeros((h, w), np.float32)
    for cells, amp in octaves:
        spec = np.fft.fft2(rng.standard_normal((h, w))) * np.exp(-0.5 * (f / max(cells, 1)) ** 2)
        band = np.real(np.fft.ifft2(spec))
        out += (amp * band / max(band.std(), 1e-12)).astype(np.float32)
    return out


@lru_cache(maxsize=None)
def _cardboard_base() -> np.ndarray:
    rng = np.random.default_rng(1001)
    g = _noise(rng, (256, 256), [(4, 0.04), (16, 0.03), (64, 0.02)])
    fib = rng.standard_normal((256, 256)).astype(np.float32)
    fib = cv2.GaussianBlur(fib, (0, 0), sigmaX=6.0, sigmaY=0.6) * 0.15
    tex = np.clip(1.0 + g + fib, 0.7, 1.2)
    tex.flags.writeable = False
    return tex


@lru_cache(maxsize=None)
def _floor_texture(kind: str) -> np.ndarray:
    """A tileable uint8 BGR floor texture (200 = albedo 1), 512 px over 4 m (greenhouse: 2 m)."""
    rng = np.random.default_rng(2002 if kind == "warehouse" else 2003)
    if kind == "warehouse":
        g = 0.55 + _noise(rng, (512, 512), [(3, 0.05), (12, 0.04), (64, 0.03), (256, 0.03)])
        tex = np.dstack([g * 1.0, g * 0.98, g * 0.95])
        for _ in range(12):  # stains
            c = rng.integers(0, 512, 2)
            r = int(rng.integers(8, 60))
            yy, xx = np.ogrid[:512, :512]
            m = ((xx - c[0]) ** 2 + (yy - c[1]) ** 2) < r * r
            tex[m] *= float(rng.uniform(0.8, 0.95))
        # expansion joints every 2 m (256 px)
        tex[:, 0:3] *= 0.6
        tex[0:3, :] *= 0.6
    else:
        g = 0.68 + _noise(rng, (512, 512), [(6, 0.07), (24, 0.05), (128, 0.03)])
        tex = np.dstack([g * 0.97, g * 0.99, g * 1.0])  # white ground sheet
    tex = cv2.GaussianBlur(tex.astype(np.float32), (0, 0), 0.8)
    tex = np.clip(tex * 200.0, 0, 255).astype(np.uint8)  # 8-bit: remap is several times faster
    tex.flags.writeable = False
    return tex


@lru_cache(maxsize=None)
def _foliage_texture() -> np.ndarray:
    rng = np.random.default_rng(3003)
    tex = np.zeros((256, 512, 3), np.float32)
    tex[:] = (0.12, 0.3, 0.15)
    for _ in range(500):
        c = (int(rng.integers(0, 512)), int(rng.integers(0, 256)))
        ax = (int(rng.integers(4, 18)), int(rng.integers(2, 8)))
        col = (float(rng.uniform(0.05, 0.25)), float(rng.uniform(0.2, 0.5)), float(rng.uniform(0.08, 0.3)))
        cv2.ellipse(tex, c, ax, float(rng.uniform(0, 180)), 0, 360, col, -1)
    for _ in range(20):
        x = int(rng.integers(0, 512))
        cv2.line(tex, (x, 0), (x, 255), (0.6, 0.65, 0.6), 1)
    tex = cv2.GaussianBlur(tex, (0, 0), 1.5)
    tex.flags.writeable = False
    return tex


@lru_cache(maxsize=None)
def _wall_texture() -> np.ndarray:
    rng = np.random.default_rng(4004)
    g = 0.7 + _noise(rng, (256, 512), [(4, 0.04), (32, 0.02)])
    tex = np.dstack([g * 0.95, g, g]).astype(np.float32)
    for y in range(0, 256, 32):  # cladding panels
        tex[y:y + 2] *= 0.8
    tex.flags.writeable = False
    return tex


_WORDS = ("FRAGILE", "THIS SIDE UP", "HANDLE WITH CARE", "KEEP DRY", "MADE IN EU", "NET 12KG",
          "ACME", "LOT 4471", "BATCH 09", "EXPRESS", "PARTS", "ORDER", "QTY 24", "SHELF B3",
          "ZONE 7", "PICK", "RETURN", "STOCK", "A-12-03", "C-04-11")


def _rand_text(rng: np.random.Generator) -> str:
    if rng.random() < 0.5:
        return str(rng.choice(_WORDS))
    alphabet = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789- "
    return "".join(rng.choice(list(alphabet), size=int(rng.integers(4, 11))))


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, ink, thickness: int = 1) -> None:
    """cv2.putText onto a float32 image (putText itself only draws on 8-bit images): drawn
    into an 8-bit coverage mask of the text's box and blended there."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    h, w = img.shape[:2]
    x0, y0 = max(org[0] - 2, 0), max(org[1] - th - 2, 0)
    x1, y1 = min(org[0] + tw + 2, w), min(org[1] + base + 2, h)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.putText(mask, text, (org[0] - x0, org[1] - y0), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thickness, cv2.LINE_AA)
    a = (mask.astype(np.float32) / 255.0)[..., None]
    roi = img[y0:y1, x0:x1]
    roi *= 1 - a
    roi += a * np.asarray(ink, np.float32)


# EAN-13's digit patterns (L and R codes; G is R reversed): seven modules per digit, 1 = bar
_EAN_L = ("0001101", "0011001", "0010011", "0111101", "0100011", "0110001", "0101111", "0111011",
          "0110111", "0001011")
_EAN_PARITY = ("LLLLLL", "LLGLGG", "LLGGLG", "LLGGGL", "LGLLGG", "LGGLLG", "LGGGLL", "LGLGLG",
               "LGLGGL", "LGGLGL")


def ean13_modules(digits: str) -> str:
    """The 95 modules (1 = bar) of an EAN-13 symbol for 13 digits (the check digit as given):
    start guard 101, six left digits in L/G codes chosen by the first digit, centre 01010, six
    right digits in R codes, end guard 101."""
    if len(digits) != 13 or not digits.isdigit():
        raise ValueError(f"ean13_modules: expected 13 digits, got {digits!r}")
    r_code = ["".join("1" if c == "0" else "0" for c in code) for code in _EAN_L]
    left = "".join(_EAN_L[int(d)] if par == "L" else r_code[int(d)][::-1]
                   for d, par in zip(digits[1:7], _EAN_PARITY[int(digits[0])]))
    right = "".join(r_code[int(d)] for d in digits[7:])
    return "101" + left + "01010" + right + "101"


def ean13_check_digit(first12: str) -> str:
    total = sum(int(d) * (3 if i % 2 else 1) for i, d in enumerate(first12))
    return str((10 - total % 10) % 10)


def _barcode_texture(rng: np.random.Generator) -> np.ndarray:
    """A printed EAN-13 code region as real labels are annotated: the bars (guards longer) and
    the digits under them, on the paper's own shade, with a little ink spread."""
    first12 = "".join(str(int(d)) for d in rng.integers(0, 10, 12))
    digits = first12 + ean13_check_digit(first12)
    mods = ean13_modules(digits)
    m = 3  # texture pixels per module
    w = len(mods) * m
    bar_h = int(w * rng.uniform(0.45, 0.75))
    digits_h = int(w * 0.11)
    paper = float(rng.uniform(0.82, 0.97))
    ink = float(rng.uniform(0.03, 0.15))
    tex = np.full((bar_h + digits_h, w, 3), paper, np.float32)
    guards = {0, 1, 2, 45, 46, 47, 48, 49, 92, 93, 94}
    for k, bit in enumerate(mods):
        if bit == "1":
            h = bar_h + digits_h // 2 if k in guards else bar_h
            tex[:h, k * m:(k + 1) * m] = ink
    _text(tex, digits[0], (0, bar_h + digits_h - 2), 0.3, (ink,) * 3)
    _text(tex, digits[1:7], (int(w * 0.1), bar_h + digits_h - 2), 0.42, (ink,) * 3)
    _text(tex, digits[7:], (int(w * 0.54), bar_h + digits_h - 2), 0.42, (ink,) * 3)
    if rng.random() < 0.5:  # ink spread / print blur
        tex = cv2.GaussianBlur(tex, (3, 3), 0)
    return tex


def _qr_texture(rng: np.random.Generator) -> np.ndarray:
    """A QR-code-like symbol (the code region only): three finder patterns (7x7 squares in
    three corners), timing rows, random data modules; 21 to 41 modules a side."""
    n = int(rng.choice([21, 25, 29, 33, 41]))
    mods = (rng.random((n, n)) < 0.5).astype(np.float32)
    for r0, c0 in ((0, 0), (0, n - 7), (n - 7, 0)):
        f = np.zeros((7, 7), np.float32)
        f[0, :] = f[-1, :] = f[:, 0] = f[:, -1] = 1
        f[2:5, 2:5] = 1
        # the light separator around each finder, then the finder
        mods[max(r0 - 1, 0):min(r0 + 8, n), max(c0 - 1, 0):min(c0 + 8, n)] = 0
        mods[r0:r0 + 7, c0:c0 + 7] = f
    mods[6, 8:n - 8] = np.arange(n - 16) % 2 == 0
    mods[8:n - 8, 6] = np.arange(n - 16) % 2 == 0
    px = max(4, 160 // n)
    paper = float(rng.uniform(0.82, 0.97))
    ink = float(rng.uniform(0.03, 0.15))
    img = cv2.resize(mods, (n * px, n * px), interpolation=cv2.INTER_NEAREST)
    tex = (paper * (1 - img) + ink * img)[..., None].repeat(3, axis=2).astype(np.float32)
    if rng.random() < 0.4:
        tex = cv2.GaussianBlur(tex, (3, 3), 0)
    return tex


def code_texture(rng: np.random.Generator, qr_p: float = 0.5) -> np.ndarray:
    """The printed code region of a label (what the ``label`` class boxes): an EAN-13 barcode
    with its digits or a QR code."""
    return _qr_texture(rng) if rng.random() < qr_p else _barcode_texture(rng)


def chessboard_texture(squares_xy: tuple[int, int], px_per_square: int = 16, margin_sq: float = 0.5) -> np.ndarray:
    """A float32 grey chessboard texture with a white margin (used for labels)."""
    nx, ny = squares_xy
    m = int(round(margin_sq * px_per_square))
    tex = np.full((ny * px_per_square + 2 * m, nx * px_per_square + 2 * m, 3), 0.92, np.float32)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                tex[m + j * px_per_square:m + (j + 1) * px_per_square, m + i * px_per_square:m + (i + 1) * px_per_square] = 0.05
    return tex


def _sticker_texture(rng: np.random.Generator, aspect_wh: float) -> np.ndarray:
    """A printed sticker or sign without a code: white with text lines, a coloured header band
    and a frame, or (one time in ten) a chessboard. The code region a sticker may carry, the
    ``label`` class, is a plate of its own (:func:`_add_label`)."""
    if rng.choice(2, p=[0.9, 0.1]) == 1:  # a chessboard
        nx = int(rng.integers(4, 9))
        ny = max(3, int(round(nx / max(aspect_wh, 0.3))))
        return chessboard_texture((nx, ny), 16, 0.6)
    W = 256
    H = max(48, int(round(W / max(aspect_wh, 0.25))))
    paper = float(rng.uniform(0.85, 0.97))
    tex = np.full((H, W, 3), paper, np.float32)
    tex *= np.array([rng.uniform(0.95, 1.0), 1.0, rng.uniform(0.97, 1.0)], np.float32)
    if rng.random() < 0.3:  # coloured header band (yellow / red / blue)
        band = [(0.1, 0.8, 0.95), (0.15, 0.15, 0.8), (0.7, 0.4, 0.1)][int(rng.integers(0, 3))]
        tex[: H // 5] = band
    ink = (0.05, 0.05, 0.05)
    y = H // 5 + 6 if rng.random() < 0.5 else 8
    lines = 0
    while y + 16 < H and lines < 6:
        scale = float(rng.uniform(0.45, 0.9)) if lines == 0 else float(rng.uniform(0.35, 0.6))
        thick = 2 if lines == 0 and rng.random() < 0.6 else 1
        _text(tex, _rand_text(rng), (int(rng.integers(4, 20)), y + int(22 * scale)), scale, ink, thick)
        y += int(30 * scale) + 4
        lines += 1
    if rng.random() < 0.5:
        cv2.rectangle(tex, (1, 1), (W - 2, H - 2), ink, 1)
    return tex


def _box_atlas(rng: np.random.Generator, albedo: np.ndarray, size_m: np.ndarray, tape: bool) -> np.ndarray:
    """Texture atlas of a cardboard box: tiles [faces ±x | faces ±y | top/bottom], 128 px each."""
    base = _cardboard_base()
    ox, oy = (int(v) for v in rng.integers(0, 128, 2))
    tiles = []
    sx, sy, sz = size_m
    face_wh = [(sy, sz), (sx, sz), (sx, sy)]  # (u extent, v extent) of each tile, metres
    ink = tuple(float(c) for c in (rng.choice([0.05, 0.1]), rng.choice([0.05, 0.1]), rng.choice([0.05, 0.1, 0.5])))
    for k in range(3):
        t = base[oy:oy + 128, ox:ox + 128, None] * albedo[None, None, :]
        t = np.ascontiguousarray(t, dtype=np.float32)
        uw, vh = face_wh[k]
        tw_u = 0.05 / max(uw, 0.05) * 128
        tape_col = np.array([0.55, 0.75, 0.85], np.float32) if rng.random() < 0.6 else np.array([0.85, 0.86, 0.86], np.float32)
        if k == 2:
            # flaps seam across the top along x, and the tape over it
            t[62:66] *= 0.55
            if tape:
                a, b = int(64 - 0.05 / max(vh, 0.05) * 64), int(64 + 0.05 / max(vh, 0.05) * 64)
                t[max(0, a):b] = t[max(0, a):b] * 0.4 + tape_col * 0.6
        else:
            if tape and k == 1:
                a, b = int(64 - tw_u / 2), int(64 + tw_u / 2)
                depth = int(128 * rng.uniform(0.1, 0.25))
                t[:depth, max(0, a):b] = t[:depth, max(0, a):b] * 0.4 + tape_col * 0.6
            t[:2] *= 0.7  # edges slightly darker
            t[-2:] *= 0.7
            if rng.random() < 0.55:
                _text(t, _rand_text(rng), (int(rng.integers(4, 30)), int(rng.integers(40, 110))),
                      float(rng.uniform(0.35, 0.6)), ink)
            if rng.random() < 0.3:
                c = (int(rng.integers(20, 108)), int(rng.integers(20, 108)))
                cv2.arrowedLine(t, (c[0], c[1] + 15), (c[0], c[1] - 15), ink, 2, tipLength=0.4)
            if rng.random() < 0.25:
                p0 = (int(rng.integers(5, 60)), int(rng.integers(5, 60)))
                cv2.rectangle(t, p0, (p0[0] + int(rng.integers(20, 60)), p0[1] + int(rng.integers(10, 40))), ink, 1)
        tiles.append(t)
    return np.ascontiguousarray(np.concatenate(tiles, axis=1))


@lru_cache(maxsize=8)
def _vignette_map(w: int, h: int, strength: float) -> np.ndarray:
    yy, xx = np.ogrid[:h, :w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    m = (1 - strength * r2 / 2).astype(np.float32)
    m.flags.writeable = False
    return m


@lru_cache(maxsize=1)
def _noise_field() -> np.ndarray:
    """Sensor noise, unit std, drawn once (fixed seed); frames take random crops of it. Part of
    it is shared by the three channels (luma noise), the rest is per channel."""
    rng = np.random.default_rng(6006)
    luma = rng.standard_normal((1088, 1088, 1), dtype=np.float32)
    chroma = rng.standard_normal((1088, 1088, 3), dtype=np.float32)
    f = 0.6 * luma + 0.8 * chroma
    f.flags.writeable = False
    return f


class _Lazy:
    """A texture made on first use (objects never seen cost nothing); deterministic because
    it is made from its own seed."""

    def __init__(self, make, *args) -> None:
        self._make, self._args, self._tex = make, args, None

    def get(self) -> np.ndarray:
        if self._tex is None:
            self._tex = self._make(*self._args)
        return self._tex


def _tex_of(tex):
    return tex.get() if isinstance(tex, _Lazy) else tex


def _sample(tex: np.ndarray, x_px: np.ndarray, y_px: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Bilinear texture lookup at (n,) pixel coordinates through cv2.remap; returns (n, C)."""
    n = x_px.shape[0]
    if n == 0:
        return np.zeros((0, tex.shape[2] if tex.ndim == 3 else 1), np.float32)
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.pad(x_px.astype(np.float32), (0, pad)).reshape(rows, cols)
    my = np.pad(y_px.astype(np.float32), (0, pad)).reshape(rows, cols)
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    out = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=border)
    c = 1 if out.ndim == 2 else out.shape[2]
    return out.reshape(-1, c)[:n]


# ================================================================================================
# primitives (world frame = the robot frame at t = 0; everything is moved into the camera frame
# for a render)
# ================================================================================================
@dataclass
class _Prim:
    obj: int = -1  # index of the truth object it belongs to, -1 for clutter

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "_Prim":
        raise NotImplementedError


@dataclass
class _Sphere(_Prim):
    c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    r: float = 0.04
    albedo: np.ndarray = field(default_factory=lambda: np.ones(3))
    spec: float = 0.0
    shininess: float = 30.0
    pole: np.ndarray = field(default_factory=lambda: np.array([0, 0, 1.0]))
    calyx: bool = False
    mottle: float = 0.0

    def transformed(self, R, t):
        return _Sphere(self.obj, R @ self.c + t, self.r, self.albedo, self.spec, self.shininess,
                       R @ self.pole, self.calyx, self.mottle)

    def outline(self, o: np.ndarray, n_pts: int) -> np.ndarray:
        """The tangent-cone silhouette circle as seen from ``o`` (camera-frame points)."""
        oc = self.c - o
        d = float(np.linalg.norm(oc))
        if d <= self.r * 1.0001:
            return np.zeros((0, 3))
        centre = o + oc * (1 - self.r**2 / d**2)
        rho = self.r * math.sqrt(d**2 - self.r**2) / d
        u, v = _perp_basis(oc)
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
            u, v = _perp_basis(self.pole)
            ang = np.arctan2(n @ v.astype(np.float32), n @ u.astype(np.float32))
            star = 0.86 + 0.09 * np.abs(np.cos(2.5 * ang))
            m = up > star
            col = np.where(m[:, None], np.array([0.12, 0.45, 0.2], np.float32), col)
            spec = np.where(m, 0.0, self.spec)
        else:
            spec = self.spec
        return light.shade(col, n, d, spec, self.shininess)


@dataclass
class _Plate(_Prim):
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
        return _Plate(self.obj, R @ self.c + t, R @ self.u, R @ self.v, self.half_w, self.half_h,
                      self.shape, self.albedo, self.tex, self.tex_scale, self.spec)

    @property
    def normal(self) -> np.ndarray:
        return _cross(self.u, self.v)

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
        tex = _tex_of(self.tex)
        if self.tex_scale > 0:
            col = _sample(tex, (a * self.half_w) * self.tex_scale, (b * self.half_h) * self.tex_scale, wrap=True)
        else:
            th, tw = tex.shape[:2]
            col = _sample(tex, (a + 1) * 0.5 * tw - 0.5, (b + 1) * 0.5 * th - 0.5)
        return col * (self.albedo * gain).astype(np.float32)


@dataclass
class _Cuboid(_Prim):
    """An upright box: local axes = columns of ``R`` (x width, y depth, z up), half sizes ``half``."""

    c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    half: np.ndarray = field(default_factory=lambda: np.full(3, 0.2))
    albedo: np.ndarray = field(default_factory=lambda: np.ones(3))
    atlas: Optional[np.ndarray] = None
    tex: Optional[np.ndarray] = None  # tiled texture for all faces (wood, metal)
    tex_scale: float = 200.0

    def transformed(self, R, t):
        return _Cuboid(self.obj, R @ self.c + t, R @ self.R, self.half, self.albedo, self.atlas, self.tex, self.tex_scale)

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
            col = _sample(_tex_of(self.atlas), x, y)
        elif self.tex is not None:
            pm = pl * self.half
            u = np.where(axis == 0, pm[:, 1], pm[:, 0]) * self.tex_scale
            v = np.where(axis == 2, pm[:, 1], pm[:, 2]) * self.tex_scale
            col = _sample(self.tex, u, v, wrap=True) * self.albedo
        else:
            col = np.broadcast_to(self.albedo, (len(t), 3)).astype(np.float32)
        return light.shade(col, n, d, 0.0, 10.0)


def _plate_pattern(n_per_edge: int) -> np.ndarray:
    s = np.linspace(-1, 1, n_per_edge)
    one = np.ones_like(s)
    return np.column_stack([np.concatenate([s, one, -s, -one]), np.concatenate([-one, s, one, -s])])


def _cube_pattern(n_per_edge: int) -> np.ndarray:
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
class _Light:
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


# ================================================================================================
# objects (ground truth)
# ================================================================================================
@dataclass
class _Object:
    class_name: str
    shape: str
    prim: _Prim  # the primitive whose geometry is the object's (sphere, plate, cuboid)
    on_floor: bool = False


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


# ================================================================================================
# the scene
# ================================================================================================
class SimScene:
    """A simulated scene seen by ``camera`` mounted at ``mount`` on a robot that drives forward
    (robot +x) at ``speed_mps``; build it with :func:`make_scene`."""

    def __init__(self, kind: str, seed: int, camera: CameraModel, mount: MountPose, *,
                 speed_mps: float, prims: list, objects: list, light_world: np.ndarray,
                 ambient: float, diffuse: float, light_colour: np.ndarray,
                 floor_kind: str, sky_bgr: tuple, blur_sigma: float, noise_sigma: float,
                 jpeg_quality: int, vignette: float, exposure: float) -> None:
        self.kind = kind
        self.seed = seed
        self.camera = camera
        self.mount = mount
        self.speed_mps = speed_mps
        self._prims = prims
        self._objects = objects
        self._light_world = _normalize(light_world)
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

    # ----- frames -------------------------------------------------------------------------------
    def _world_to_cam(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        R_rc = self.mount.R_robot_cam
        R_cw = R_rc.T
        t_cw = -R_cw @ (self.mount.t_robot_m + np.array([self.speed_mps * t_s, 0.0, 0.0]))
        return R_cw, t_cw

    def render(self, t_s: float = 0.0, noise: bool = True) -> tuple[np.ndarray, tuple[TruthObject, ...]]:
        """The BGR uint8 image at time ``t_s`` and the ground truth of the objects in view."""
        img, _, truths = self._render_mono(t_s, noise)
        return img, truths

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
        light = _Light(R_cw @ self._light_world, self._ambient, self._diffuse, self._light_colour)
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
        tex = _floor_texture(self._floor_kind)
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
    def _light_gain(light: "_Light", n: np.ndarray) -> np.ndarray:
        lam = max(0.0, float(n @ light.direction))
        return (light.ambient + light.diffuse * lam) * light.colour

    _rail_x = 10.0  # greenhouse heating pipes (world x of the first pipe), set by the builder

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
        if _Sphere in groups:
            idx = groups[_Sphere]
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
        if _Plate in groups:
            idx_all = groups[_Plate]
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
        if _Cuboid in groups:
            idx = groups[_Cuboid]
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
            img *= _vignette_map(w, h, round(float(self.vignette), 3))[..., None]
        if noise and self.blur_sigma > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma)
        if noise and self.noise_sigma > 0:
            field_ = _noise_field()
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
        cam = view.camera
        o = view.origin
        R_cw, t_cw = self._world_to_cam(t_s)
        shown = np.bincount(ids[ids >= 0].ravel(), minlength=len(self._objects))
        n_floor = R_cw @ np.array([0, 0, 1.0])
        pending = []  # (object index, centre, size, normal, outline points relative to o)
        for k, ob in enumerate(self._objects):
            if k not in near:
                continue  # its outline (with a margin) misses the image
            prim = ob.prim.transformed(R_cw, t_cw)
            if isinstance(prim, _Sphere):
                pts = prim.outline(o, 180)
                centre, size, normal = prim.c, (2 * prim.r,) * 3, None
            elif isinstance(prim, _Plate):
                pts = prim.outline(o, 32)
                centre, size = prim.c, (2 * prim.half_w, 2 * prim.half_h, 0.0)
                nrm = prim.normal
                normal = tuple(float(v) for v in (nrm if nrm @ (prim.c - o) < 0 else -nrm))
            else:
                pts = prim.outline(o, 24)
                centre, normal, size = _front_face(prim, o)
            if len(pts) == 0:
                continue
            rel = pts - o
            if np.all(rel[:, 2] <= 1e-6):
                continue
            pending.append((k, centre, size, normal, rel))
        if not pending:
            return ()
        uv_all = project_outline(cam, np.concatenate([p[4] for p in pending]))
        splits = np.cumsum([len(p[4]) for p in pending])[:-1]
        out = []
        for (k, centre, size, normal, _), uv in zip(pending, np.split(uv_all, splits)):
            box = _clip_box(uv, cam.image_size_wh)
            if box is None:
                continue
            in_frame = _in_frame_fraction(uv, cam.image_size_wh)
            seen_box = _seen_box(box, ids, k)
            ob = self._objects[k]
            contact = None
            if ob.on_floor:
                # floor point straight below the reference point (along the floor normal)
                h_above = float(n_floor @ (centre - t_cw))  # n·p - n·t_cw = height above floor
                contact = tuple(float(v) for v in (centre - n_floor * h_above - o))
            n_own = own.get(k, 0)
            vis = float(shown[k]) / n_own if n_own else 0.0
            out.append(TruthObject(
                class_name=ob.class_name, class_id=CLASS_IDS[ob.class_name], shape=ob.shape,
                size_m=tuple(float(s) for s in size),
                centre_cam_m=tuple(float(v) for v in centre - o),
                centre_robot_m=tuple(float(v) for v in self.mount.cam_to_robot(centre)),
                box_xyxy=box, visible_fraction=min(1.0, vis), contact_cam_m=contact,
                normal_cam=normal, in_frame_fraction=in_frame, seen_box_xyxy=seen_box,
            ))
        return tuple(out)


def _front_face(cub: _Cuboid, o: np.ndarray):
    """The vertical face of a cuboid that faces the camera most: (centre, outward normal, size
    (face width, height, depth))."""
    best = None
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            n = cub.R[:, axis] * sign
            fc = cub.c + n * cub.half[axis]
            facing = float(n @ _normalize(o - fc))
            if best is None or facing > best[0]:
                best = (facing, axis, fc, n)
    _, axis, fc, n = best
    other = 1 - axis
    size = (2 * cub.half[other], 2 * cub.half[2], 2 * cub.half[axis])
    return fc, tuple(float(v) for v in n), size


# ================================================================================================
# scene builders
# ================================================================================================
def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class _Builder:
    def __init__(self, rng: np.random.Generator, camera: CameraModel, mount: MountPose):
        self.rng = rng
        self.camera = camera
        self.mount = mount
        self.prims: list = []
        self.objects: list = []
        w, _ = camera.image_size_wh
        self.half_hfov = math.atan2(w / 2, camera.fx) * 1.15 + 0.05  # barrel widens the view

    def add_object(self, class_name: str, shape: str, prim: _Prim, on_floor: bool = False) -> None:
        prim.obj = len(self.objects)
        self.objects.append(_Object(class_name, shape, prim, on_floor))
        self.prims.append(prim)

    def visible_z_band(self, dist_m: float) -> tuple[float, float]:
        """Heights (robot z) the camera sees at a forward distance, with a margin."""
        _, h = self.camera.image_size_wh
        half_v = math.atan2(h / 2, self.camera.fy) * 1.15 + 0.05
        pitch = math.radians(self.mount.pitch_deg)
        lo = self.mount.z_m - dist_m * math.tan(min(half_v + pitch, 1.45)) - 0.1
        hi = self.mount.z_m + dist_m * math.tan(min(max(half_v - pitch, -1.45), 1.45)) + 0.1
        return lo, hi

    def cam_dir_world(self) -> np.ndarray:
        return self.mount.R_robot_cam @ np.array([0, 0, 1.0])

    def point_along_pixel(self, u: float, v: float, range_m: float) -> np.ndarray:
        ray = self.camera.pixel_to_ray(np.array([[u, v]]))[0]
        return self.mount.cam_to_robot(ray * range_m)

    def billboard_axes(self, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal u (to the right as seen from the camera) and downward v for a vertical
        plate facing the camera at ``centre``."""
        to_cam = self.mount.t_robot_m - centre
        to_cam[2] = 0
        n = _normalize(to_cam) if np.linalg.norm(to_cam) > 1e-6 else np.array([-1.0, 0, 0])
        v = np.array([0, 0, -1.0])
        u = _cross(v, n)  # right-handed: u × v = n (toward the camera)
        return _normalize(u), v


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
    b.prims.append(_Plate(-1, c, -side, np.array([0, 0, -1.0]), 40.0, 1.6, "rect",
                          np.array([1.0, 1.0, 1.0], np.float32), _foliage_texture(), 60.0))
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
    axis_v = _normalize(-(np.array([0, 0, top]) + lean))
    b.prims.append(_Plate(-1, mid, u, axis_v, rng.uniform(0.006, 0.01), top / 2, "rect", green * 0.9))
    b.prims.append(_Plate(-1, mid + np.array([0, 0, 0.2]) + u * 0.02, u, v, 0.0015, top / 2 + 0.5, "rect",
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
        n = _normalize(np.array([0, 0, 0.6]) - fwd * rng.uniform(0.2, 1.0) + rng.normal(0, 0.5, 3))
        lu, lv = _perp_basis(n)
        length = rng.uniform(0.045, 0.11)
        col = green * rng.uniform(0.75, 1.25)
        b.prims.append(_Plate(-1, c, lu, lv, length, length * rng.uniform(0.4, 0.6), "leaf", col))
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
            pole = _normalize(np.array([0, 0, 1.0]) + rng.normal(0, 0.3, 3))
            b.add_object("tomato", "sphere", _Sphere(-1, c, float(r), col.astype(np.float32),
                                                      float(rng.uniform(0.25, 0.6)), float(rng.uniform(15, 60)),
                                                      pole, bool(rng.random() < 0.8), float(rng.uniform(0, 0.25))))
            count += 1
        # a peduncle (small stem) to the truss
        cu, cv_ = b.billboard_axes(truss)
        b.prims.append(_Plate(-1, (truss + stem_pt) / 2 + np.array([0, 0, 0.03]), cu,
                              _normalize(truss - stem_pt + np.array([0, 0, 0.06])), 0.004,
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
    n = _cross(u, v)
    sticker_rng = np.random.default_rng(int(rng.integers(2**31)))
    b.prims.append(_Plate(-1, centre, u, v, lw / 2, lh / 2, "rect", np.ones(3, np.float32),
                          _Lazy(_sticker_texture, sticker_rng, lw / lh), 0.0))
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
    b.add_object("label", "plate", _Plate(-1, centre + n * 0.0008 + off, u, v, cw / 2, ch / 2, "rect",
                                          np.ones(3, np.float32),
                                          _Lazy(code_texture, code_rng, 1.0 if qr else 0.0), 0.0))


def _add_box(b: _Builder, centre: np.ndarray, size: np.ndarray, yaw: float, on_floor: bool,
             label_p: float = 0.35) -> None:
    rng = b.rng
    R = _rot_z(yaw)
    atlas = _Lazy(_box_atlas, np.random.default_rng(int(rng.integers(2**31))), _box_colour(rng), size,
                  bool(rng.random() < 0.8))
    cub = _Cuboid(-1, centre, R, size / 2, np.ones(3, np.float32), atlas)
    b.add_object("box", "cuboid", cub, on_floor)
    if rng.random() < label_p:
        # a shipping label on the face toward the camera
        fc, n, fsize = _front_face(cub, b.mount.t_robot_m)
        n = np.array(n)
        lw = min(fsize[0] * 0.8, rng.uniform(0.08, 0.2))
        lh = min(fsize[1] * 0.8, lw * rng.uniform(0.5, 1.2))
        v = np.array([0, 0, -1.0])
        u = _cross(v, n)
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
            b.prims.append(_Cuboid(-1, pos + np.array([0, 0, pal[2] / 2]), _rot_z(byaw), pal / 2, wood))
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
    b.prims.append(_Plate(-1, wall_c, -side, np.array([0, 0, -1.0]), 40.0, 4.0, "rect",
                          np.array([1.0, 1.0, 1.0], np.float32) * rng.uniform(0.7, 1.1), _wall_texture(), 40.0))
    for _ in range(int(rng.integers(0, 3))):  # signs / chessboards on pillars closer in
        dist = rng.uniform(1.5, 5.0)
        az = yaw + rng.uniform(-b.half_hfov, b.half_hfov)
        c = cam_xy + dist * np.array([math.cos(az), math.sin(az), 0]) + np.array([0, 0, rng.uniform(0.4, 1.8)])
        pillar = _Cuboid(-1, np.array([c[0], c[1], 2.0]) + fwd * 0.11, _rot_z(yaw), np.array([0.1, 0.1, 2.0]),
                         np.array([0.6, 0.6, 0.62], np.float32) * rng.uniform(0.6, 1.1))
        b.prims.append(pillar)
        lw = rng.uniform(0.15, 0.35)
        lh = lw * rng.uniform(0.5, 1.4)
        u, v = b.billboard_axes(c)
        _add_label(b, c, u, v, lw, lh, code_p=0.6)
    return {"floor_kind": "warehouse", "sky": (0.55, 0.55, 0.55), "rail_x": 0.0}


def _add_shelf(b: _Builder, front_centre: np.ndarray, along_yaw: float, rng: np.random.Generator) -> None:
    """A pallet-rack bay: two uprights, beams at 2-4 levels with labels, boxes on the levels."""
    R = _rot_z(along_yaw)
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
            b.prims.append(_Cuboid(-1, c, R, np.array([0.04, 0.04, height / 2]), colour))
    levels = int(rng.integers(2, 5))
    beam_colour = [np.array([0.1, 0.4, 0.9]), np.array([0.2, 0.7, 0.9]), colour][int(rng.integers(0, 3))].astype(np.float32)
    for k in range(levels):
        zb = 0.1 + k * (height - 0.3) / max(levels - 1, 1) if levels > 1 else 0.1
        zb = min(zb, height - 0.1)
        for dd in (0.0, depth):
            c = front_centre + depth_dir * dd + np.array([0, 0, zb])
            b.prims.append(_Cuboid(-1, c, R, np.array([width / 2, 0.025, 0.05]), beam_colour))
        # shelf deck
        b.prims.append(_Cuboid(-1, front_centre + depth_dir * depth / 2 + np.array([0, 0, zb + 0.06]), R,
                               np.array([width / 2, depth / 2, 0.01]), np.array([0.45, 0.5, 0.55], np.float32)))
        # beam labels, vertical, on the front face of the front beam
        n_lab = int(rng.integers(1, 4))
        for j in range(n_lab):
            lw = rng.uniform(0.08, 0.2)
            lh = min(0.09, lw * rng.uniform(0.4, 0.7))
            x = (j + 0.5) / n_lab - 0.5
            c = front_centre + ax * x * width * 0.9 + np.array([0, 0, zb]) - depth_dir * 0.027
            u, v = ax, np.array([0, 0, -1.0])
            if _cross(u, v) @ (-depth_dir) < 0:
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
    )
    scene._rail_x = env["rail_x"]
    return scene


# ================================================================================================
# training samples
# ================================================================================================
_TRAIN_POOL = 16


@lru_cache(maxsize=64)
def _training_camera(index: int, size_wh: tuple[int, int]) -> CameraModel:
    rng = np.random.default_rng([77, index])
    w, h = size_wh
    for _ in range(20):
        hfov = rng.uniform(55, 90)
        k1 = -rng.uniform(0.02, 0.4)
        k2 = rng.uniform(0.5, 1.2) * k1 * k1 + rng.uniform(0.0, 0.05)
        p = rng.normal(0, 0.0015, 2)
        k3 = rng.uniform(-0.01, 0.01)
        cam = CameraModel.from_fov(w, h, hfov, [k1, k2, p[0], p[1], k3])
        K = cam.K.copy()
        K[0, 2] += rng.normal(0, 0.01 * w)
        K[1, 2] += rng.normal(0, 0.01 * h)
        K[1, 1] *= 1 + rng.normal(0, 0.003)
        cam = CameraModel(K, cam.dist, (w, h))
        corner_r = float(np.max(np.linalg.norm(cam.undistort_normalized(
            np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)), axis=1)))
        if corner_r < valid_radius(cam) * 0.95:
            return cam
    return CameraModel.from_fov(w, h, 70, [-0.1, 0.02, 0, 0, 0])


def training_sample(seed: int, size_wh: tuple[int, int] = (640, 480)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One random synthetic training image with its boxes: (BGR uint8 image, xyxy (N, 4) float32,
    class_id (N,) int64; tomato 0, label 1, box 2). See :func:`training_sample_with_ignore`."""
    image, xyxy, cls, _, _ = training_sample_with_ignore(seed, size_wh)
    return image, xyxy, cls


def training_sample_with_ignore(
    seed: int, size_wh: tuple[int, int] = (640, 480),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One random synthetic training image: (BGR uint8 image, xyxy (N, 4) float32, class_id (N,)
    int64, ignore_xyxy (M, 4) float32, ignore_class_id (M,) int64); tomato 0, label 1, box 2.
    Ignore boxes are the objects in view that the labelling rule leaves out (``label_box_xyxy``):
    present in the image, but neither to be found nor a false positive when found.

    The scene kind, the camera (one of 16 cameras per image size: 55-90 deg horizontal field of
    view, k1 from -0.02 to -0.4, small tangential terms, principal point jitter), the mount
    (height, pitch, yaw), light, blur, noise and JPEG quality are all drawn from ``seed``.
    Labelling rule (``TruthObject.is_labelled``): an object is labelled when at least 30 % of
    it is seen (``seen_fraction``: not hidden by nearer objects, not outside the image) and its
    box, clipped to the image, has an area of at least 30 px² and both sides at least 3 px.
    """
    rng = np.random.default_rng([int(seed), 99])
    kind = SCENE_KINDS[int(rng.integers(0, 2))]
    cam = _training_camera(int(rng.integers(0, _TRAIN_POOL)), (int(size_wh[0]), int(size_wh[1])))
    if kind == "greenhouse":
        mount = MountPose(z_m=float(rng.uniform(0.4, 1.5)), pitch_deg=float(rng.uniform(-15, 20)),
                          roll_deg=float(rng.normal(0, 2)), yaw_deg=float(rng.normal(0, 5)))
    else:
        mount = MountPose(z_m=float(rng.uniform(0.2, 1.3)), pitch_deg=float(rng.uniform(-5, 25)),
                          roll_deg=float(rng.normal(0, 2)), yaw_deg=float(rng.normal(0, 5)))
    opts = {"blur_sigma": float(rng.choice([0.0, rng.uniform(0.3, 1.6)])),
            "noise_sigma": float(rng.uniform(0.5, 7.0)),
            "jpeg_quality": int(rng.choice([0, int(rng.integers(35, 96))]))}
    scene = make_scene(kind, int(rng.integers(0, 2**31)), cam, mount, **opts)
    image, truths = scene.render(t_s=float(rng.uniform(0, 5)), noise=True)
    from edge.evaluation import truth_to_gt  # local: edge.evaluation imports this module lazily

    names = sorted(CLASS_IDS, key=CLASS_IDS.__getitem__)
    return (image, *truth_to_gt(truths, names))


# ================================================================================================
# chessboard
# ================================================================================================
def render_chessboard(camera: CameraModel, board_pose_cam, inner_corners: tuple[int, int] = (9, 6),
                      square_m: float = 0.025, background=110, supersample: int = 4,
                      margin_squares: float = 1.0, blur_sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat chessboard seen through the distorted ``camera``: (BGR uint8 image, true inner
    corner pixels (N, 2) float64).

    ``board_pose_cam = (R, t)`` maps board coordinates to the camera frame (p_cam = R p + t); the
    inner corner (i, j) sits at board (i·square_m, j·square_m, 0), i along the first of
    ``inner_corners``; ``corners_px`` lists them row by row (index j·nx + i). The board has
    (nx+1) x (ny+1) squares and a white margin of ``margin_squares``; ``background`` is a grey
    level or a BGR image of the camera's size. Each pixel is antialiased by ``supersample``²
    samples, placed through the local Jacobian of the exact pixel-to-board mapping, then blurred
    by a Gaussian lens PSF of ``blur_sigma`` px (a symmetric PSF moves no corner; without it,
    perfectly sharp 1-px edges make cornerSubPix lock to pixels by up to ~0.15 px).
    """
    R = np.asarray(board_pose_cam[0], dtype=np.float64).reshape(3, 3)
    t = np.asarray(board_pose_cam[1], dtype=np.float64).reshape(3)
    nx, ny = (int(v) for v in inner_corners)
    w, h = camera.image_size_wh
    rays = camera_rays(camera).astype(np.float64)
    n = R[:, 2]
    den = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ t) / den
    P = rays * s[..., None] - t
    bx = P @ R[:, 0] / square_m  # board coordinates in squares; inner corners at integers
    by = P @ R[:, 1] / square_m
    valid = np.isfinite(s) & (s > 0)
    bx = np.where(valid, bx, 1e6)
    by = np.where(valid, by, 1e6)
    # Jacobian of board coords w.r.t. pixel (central differences)
    gx_u, gx_v = np.gradient(bx, axis=1), np.gradient(bx, axis=0)
    gy_u, gy_v = np.gradient(by, axis=1), np.gradient(by, axis=0)
    ss = max(1, int(supersample))
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    acc = np.zeros((h, w), np.float64)
    cover = np.zeros((h, w), np.float64)
    lo_x, hi_x = -1 - margin_squares, nx + margin_squares
    lo_y, hi_y = -1 - margin_squares, ny + margin_squares
    for du in offs:
        for dv in offs:
            X = bx + gx_u * du + gx_v * dv
            Y = by + gy_u * du + gy_v * dv
            on = (X >= lo_x) & (X <= hi_x) & (Y >= lo_y) & (Y <= hi_y) & valid
            sq = (X >= -1) & (X <= nx) & (Y >= -1) & (Y <= ny)
            black = sq & ((np.floor(X) + np.floor(Y)) % 2 == 1)
            acc += np.where(on, np.where(black, 25.0, 235.0), 0.0)
            cover += on
    cover /= ss * ss
    acc /= ss * ss
    if isinstance(background, np.ndarray):
        bg = np.asarray(background, dtype=np.float64)
        if bg.shape[:2] != (h, w):
            raise ValueError(f"render_chessboard: background must be {h}x{w}, got {bg.shape[:2]}")
        bg = bg if bg.ndim == 3 else bg[..., None].repeat(3, axis=2)
    else:
        bg = np.full((h, w, 3), float(background))
    img = acc[..., None] + (1 - cover)[..., None] * bg
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma))
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    ij = np.array([[i, j] for j in range(ny) for i in range(nx)], dtype=np.float64) * square_m
    obj = np.column_stack([ij, np.zeros(len(ij))]) @ R.T + t
    return img, camera.project(obj)


# ================================================================================================
# the sim:// frame source
# ================================================================================================
class SimSource(ThreadedSource):
    """``sim://greenhouse`` or ``sim://warehouse`` with query options ``seed`` (0), ``fps`` (15;
    0 = as fast as the consumer reads, no frames dropped), ``stereo`` (baseline in metres: frames
    carry ``right``), ``depth`` (1: frames carry ``depth_m``, Z in metres aligned to the image,
    NaN where nothing is hit; for stereo, the left view's), ``loop`` (1: the drive restarts every ``period`` seconds, 0: the source ends
    after one period), ``period`` (10 s), ``noise`` (1), ``cache`` (0; 1 keeps the frames of the
    first period and replays them on later loops, so a long run costs the CPU no rendering after
    the first period: about 0.9 MB per 640x480 frame, fps·period frames). Frame time on the
    scene's clock is seq / fps (seq / 15 when fps = 0)."""

    def __init__(self, url: str, camera: CameraModel, mount: Optional[MountPose] = None) -> None:
        super().__init__(url)
        options = parse_sim_url(url, CameraError)
        kind = options.kind
        if kind not in SCENE_KINDS:
            raise CameraError(f"{url}: unknown scene {kind!r}; expected sim://greenhouse or sim://warehouse")
        self.seed, self.fps, self.baseline_m, self.depth = options.seed, options.fps, options.baseline_m, options.depth
        self.loop, self.period_s, self.noise, self.cache = options.loop, options.period_s, options.noise, options.cache
        self.kind = kind
        self.camera = camera
        self.mount = mount if mount is not None else default_mount(kind)
        self.scene: Optional[SimScene] = None
        self._pacer: Optional[Pacer] = None
        self._n = 0
        self._cached: dict[int, tuple[np.ndarray, dict]] = {}

    def _open_device(self) -> None:
        self.scene = make_scene(self.kind, self.seed, self.camera, self.mount)
        self._pacer = Pacer(self.fps, self._stop)
        self._n = 0
        self.synchronous = self.fps <= 0  # rendered on demand in read(): nothing dropped
        log.info("%s: %dx%d, %s fps, %d objects", self.name, *self.camera.image_size_wh,
                 self.fps or "max", len(self.scene._objects))

    def _frame_extras(self) -> Optional[tuple[np.ndarray, dict]]:
        clock_fps = self.fps if self.fps > 0 else 15.0
        t_s = self._n / clock_fps
        if t_s >= self.period_s:
            if not self.loop:
                return None
            t_s = t_s % self.period_s
        index = int(round(t_s * clock_fps))
        self._n += 1
        hit = self._cached.get(index) if self.cache else None
        if hit is not None:
            return hit
        if self.baseline_m > 0:
            left, right, z, _, truths = self.scene.render_stereo_depth(self.baseline_m, t_s, self.noise)
            out = (left, {"right": right, "truth": truths})
            if self.depth:
                out[1]["depth_m"] = z
        elif self.depth:
            img, depth_m, truths = self.scene.render_depth(t_s, self.noise)
            out = (img, {"depth_m": depth_m, "truth": truths})
        else:
            img, truths = self.scene.render(t_s, self.noise)
            out = (img, {"truth": truths})
        if self.cache:
            out[0].flags.writeable = False  # replayed frames are shared: nobody may draw on them
            for key in ("right", "depth_m"):
                if key in out[1]:
                    out[1][key].flags.writeable = False
            self._cached[index] = out
        return out

    def _grab(self) -> Optional[tuple[np.ndarray, dict]]:
        self._pacer.wait()
        if self._stop.is_set():
            return None
        return self._frame_extras()

    def _close_device(self) -> None:
        self.scene = None
