"""Textures of the simulated scenes: floors, foliage, walls, cardboard boxes, stickers, chessboards,
and the per-frame vignette and sensor noise.

Base textures are generated from fixed seeds and cached (deterministic); an object's own
texture is made from its own seed on first use (:class:`Lazy`), so objects never seen cost
nothing. Textures are float32 BGR in 0..1 (the floor: uint8, 200 = albedo 1).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import cv2
import numpy as np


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
def floor_texture(kind: str) -> np.ndarray:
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
def foliage_texture() -> np.ndarray:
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
def wall_texture() -> np.ndarray:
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


def draw_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, ink, thickness: int = 1) -> None:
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


def sticker_texture(rng: np.random.Generator, aspect_wh: float) -> np.ndarray:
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
        draw_text(tex, _rand_text(rng), (int(rng.integers(4, 20)), y + int(22 * scale)), scale, ink, thick)
        y += int(30 * scale) + 4
        lines += 1
    if rng.random() < 0.5:
        cv2.rectangle(tex, (1, 1), (W - 2, H - 2), ink, 1)
    return tex


def box_atlas(rng: np.random.Generator, albedo: np.ndarray, size_m: np.ndarray, tape: bool) -> np.ndarray:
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
                draw_text(t, _rand_text(rng), (int(rng.integers(4, 30)), int(rng.integers(40, 110))),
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
def vignette_map(w: int, h: int, strength: float) -> np.ndarray:
    yy, xx = np.ogrid[:h, :w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    m = (1 - strength * r2 / 2).astype(np.float32)
    m.flags.writeable = False
    return m


@lru_cache(maxsize=1)
def noise_field() -> np.ndarray:
    """Sensor noise, unit std, drawn once (fixed seed); frames take random crops of it. Part of
    it is shared by the three channels (luma noise), the rest is per channel."""
    rng = np.random.default_rng(6006)
    luma = rng.standard_normal((1088, 1088, 1), dtype=np.float32)
    chroma = rng.standard_normal((1088, 1088, 3), dtype=np.float32)
    f = 0.6 * luma + 0.8 * chroma
    f.flags.writeable = False
    return f


class Lazy:
    """A texture made on first use (objects never seen cost nothing); deterministic because
    it is made from its own seed."""

    def __init__(self, make, *args) -> None:
        self._make, self._args, self._tex = make, args, None

    def get(self) -> np.ndarray:
        if self._tex is None:
            self._tex = self._make(*self._args)
        return self._tex


def tex_of(tex):
    return tex.get() if isinstance(tex, Lazy) else tex


def sample_texture(tex: np.ndarray, x_px: np.ndarray, y_px: np.ndarray, wrap: bool = False) -> np.ndarray:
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
