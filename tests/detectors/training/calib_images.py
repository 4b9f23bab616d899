"""Calibration images for the quantization tests: seeded noise scenes written as PNG folders."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def scene(rng: np.random.Generator, hw=(120, 160)) -> np.ndarray:
    """Noise with a few filled rectangles and discs: varied activations for calibration."""
    img = rng.integers(40, 200, (*hw, 3), dtype=np.uint8)
    for _ in range(6):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, hw[1] - 20)), int(rng.integers(0, hw[0] - 20))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(8, 40)), y + int(rng.integers(8, 40))), c, -1)
        else:
            cv2.circle(img, (x + 10, y + 10), int(rng.integers(4, 16)), c, -1)
    return img


def image_folder(root: Path, n: int, seed: int, sub: str = "images") -> Path:
    """``n`` PNG scenes under ``root/sub`` (``root`` itself when ``sub`` is empty); returns ``root``."""
    rng = np.random.default_rng(seed)
    d = root / sub if sub else root
    d.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(d / f"{i:03d}.png"), scene(rng))
    return root
