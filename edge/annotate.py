"""The annotated frame a person looks at: each target's box, and a label with its track id, class,
range +- sigma and method (or the status that says why it has no range), plus a footer line with
the loop's fps and state. Pure OpenCV drawing on a copy of the image, shared by the live preview
(``edge run --preview``) and the rendered recordings and measurements.

Colours: a ranged target's box has its class's colour (:func:`class_colour`, fixed per class id,
so a class keeps its colour from frame to frame and run to run); a target with no range is
grey; a predicted (coasted) target is drawn with a thin box. Hershey fonts know only ASCII, so
the label writes ``+-`` for plus-minus.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Iterable, Optional

import numpy as np

from edge.lazy import cv2 as _cv2
from edge.types import FLAG_PREDICTED, Target

#: BGR box colours by class id (id modulo the length): saturated, far apart, none grey.
PALETTE_BGR: tuple[tuple[int, int, int], ...] = (
    (0, 200, 255),  # amber
    (255, 160, 0),  # azure
    (60, 220, 60),  # green
    (230, 60, 230),  # magenta
    (40, 40, 230),  # red
    (230, 230, 0),  # cyan
    (0, 110, 255),  # orange
    (170, 0, 255),  # pink
)
#: BGR colour of a target with no range (any status but ``ok``).
UNRANGED_BGR: tuple[int, int, int] = (160, 160, 160)
_TEXT_DARK = (0, 0, 0)
_TEXT_LIGHT = (255, 255, 255)
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
_LINE_AA = 16  # cv2.LINE_AA


def class_colour(class_id: int) -> tuple[int, int, int]:
    """The BGR box colour of a ranged target of ``class_id``."""
    return PALETTE_BGR[int(class_id) % len(PALETTE_BGR)]


def target_colour(target: Target) -> tuple[int, int, int]:
    """The BGR colour a target is drawn in: its class's when ranged, grey otherwise."""
    return class_colour(target.class_id) if target.range_m is not None else UNRANGED_BGR


def label_text(target: Target) -> str:
    """``#3 box 2.41+-0.05m known_size``; ``#3`` only when tracked, the status instead of the
    range when there is none (``box no_ranging_configured``)."""
    head = f"#{target.track_id} " if target.track_id else ""
    if target.range_m is None:
        return f"{head}{target.class_name} {target.status}"
    sigma = "" if target.sigma_m is None else f"+-{target.sigma_m:.2f}"
    return f"{head}{target.class_name} {target.range_m:.2f}{sigma}m {target.method}"


def _scale(shape_hw: tuple[int, int]) -> tuple[float, int]:
    """Font scale and line thickness for an image of ``shape_hw``: legible from 320 to 4K rows."""
    h = shape_hw[0]
    scale = float(np.clip(h / 1100.0, 0.35, 1.6))
    return scale, max(1, int(round(h / 360.0)))


@lru_cache(maxsize=16)
def _font_metrics(scale: float, thick: int) -> tuple[dict[str, float], int, int]:
    """Per-character advances (px) of the Hershey font at ``scale`` and the text's height and
    baseline (the same for every string), measured once with cv2.getTextSize: text widths are
    then sums in Python, with no OpenCV call per label."""
    cv2 = _cv2()

    def width(text: str) -> int:
        return cv2.getTextSize(text, _FONT, scale, thick)[0][0]

    adv = {chr(c): (width(chr(c) * 40) - width(chr(c) * 20)) / 20 for c in range(32, 127)}
    adv[""] = width("")  # what every string adds besides its characters
    (_, th), baseline = cv2.getTextSize("Hg", _FONT, scale, thick)
    return adv, th, baseline


def _text_width(text: str, scale: float, thick: int) -> int:
    """The width cv2.getTextSize gives ``text``, to a pixel or two, without calling it."""
    adv, _, _ = _font_metrics(scale, thick)
    wide = max(adv.values())
    return int(round(adv[""] + sum(adv.get(c, wide) for c in text)))


class _Canvas:
    """The drawing of one frame, batched: boxes and label bands are collected by colour and drawn
    with one OpenCV call per colour, then the texts. Each OpenCV call releases Python's GIL and
    takes it back, which costs the loop's threads a hand-over each time; a frame with twenty
    targets takes about 25 calls instead of 80."""

    def __init__(self, img: np.ndarray, scale: float, thick: int) -> None:
        self.img, self.scale, self.thick = img, scale, thick
        self.boxes: dict[tuple, list[np.ndarray]] = {}  # (colour, thickness) -> rectangles
        self.bands: dict[tuple, list[np.ndarray]] = {}  # colour -> filled rectangles
        self.texts: list[tuple[str, tuple[int, int], tuple[int, int, int]]] = []

    @staticmethod
    def _rect(x1: int, y1: int, x2: int, y2: int) -> np.ndarray:
        return np.array([[x1, y1], [x2, y1], [x2, y2], [x1, y2]], np.int32)

    def box(self, p1: tuple[int, int], p2: tuple[int, int], colour, thickness: int) -> None:
        self.boxes.setdefault((tuple(colour), thickness), []).append(self._rect(*p1, *p2))

    def label(self, text: str, x: int, y: int, colour) -> None:
        """``text`` on a filled band of ``colour`` whose bottom-left corner is at (x, y), moved to
        stay inside the image; dark text on light colours, light on dark."""
        h, w = self.img.shape[:2]
        _, th, base = _font_metrics(self.scale, self.thick)
        pad = max(2, self.thick)
        bw, bh = _text_width(text, self.scale, self.thick) + 2 * pad, th + base + 2 * pad
        x = int(min(max(x, 0), max(0, w - bw)))
        y = int(min(max(y, bh), h))
        self.bands.setdefault(tuple(colour), []).append(self._rect(x, y - bh, x + bw, y))
        luma = 0.114 * colour[0] + 0.587 * colour[1] + 0.299 * colour[2]
        self.texts.append((text, (x + pad, y - pad - base), _TEXT_DARK if luma > 110 else _TEXT_LIGHT))

    def draw(self) -> np.ndarray:
        cv2 = _cv2()
        for (colour, thickness), rects in self.boxes.items():
            cv2.polylines(self.img, rects, True, colour, thickness)
        for colour, rects in self.bands.items():
            cv2.fillPoly(self.img, rects, colour)
        for text, org, ink in self.texts:
            cv2.putText(self.img, text, org, _FONT, self.scale, ink, self.thick, _LINE_AA)
        return self.img


def footer_text(fps: Optional[float] = None, status: Optional[str] = None) -> str:
    """The footer line: ``9.8 fps  camera ok, link ok`` (either part may be missing)."""
    parts = []
    if fps is not None and np.isfinite(fps):
        parts.append(f"{fps:.1f} fps")
    if status:
        parts.append(str(status))
    return "  ".join(parts)


def annotate(image_bgr: np.ndarray, targets: Iterable[Target], *, fps: Optional[float] = None,
             status: Optional[str] = None) -> np.ndarray:
    """A copy of ``image_bgr`` (BGR uint8 HxWx3, or HxW grey) with every target's box and label,
    and a footer line (``fps``, ``status``) at the bottom left, where boxes rarely are, when either
    is given. Boxes are drawn first, then the label bands over them, then the texts. The input is
    never written to."""
    cv2 = _cv2()
    img = np.array(image_bgr, dtype=np.uint8, copy=True)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h, w = img.shape[:2]
    canvas = _Canvas(img, *_scale((h, w)))
    for t in targets:
        x1, y1, x2, y2 = (float(v) for v in t.box_xyxy)
        if not all(np.isfinite((x1, y1, x2, y2))):
            continue
        p1 = (int(round(min(max(x1, 0), w - 1))), int(round(min(max(y1, 0), h - 1))))
        p2 = (int(round(min(max(x2, 0), w - 1))), int(round(min(max(y2, 0), h - 1))))
        colour = target_colour(t)
        canvas.box(p1, p2, colour, 1 if t.flags & FLAG_PREDICTED else max(2, canvas.thick))
        canvas.label(label_text(t), p1[0], p1[1], colour)
    foot = footer_text(fps, status)
    if foot:
        canvas.label(foot, 0, h, (32, 32, 32))
    return canvas.draw()
