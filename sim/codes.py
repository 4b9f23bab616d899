"""Printed code regions of labels: EAN-13 barcodes with their digits, and QR-code-like symbols."""

from __future__ import annotations

import cv2
import numpy as np

from sim.textures import draw_text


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
    draw_text(tex, digits[0], (0, bar_h + digits_h - 2), 0.3, (ink,) * 3)
    draw_text(tex, digits[1:7], (int(w * 0.1), bar_h + digits_h - 2), 0.42, (ink,) * 3)
    draw_text(tex, digits[7:], (int(w * 0.54), bar_h + digits_h - 2), 0.42, (ink,) * 3)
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
