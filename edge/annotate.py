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


def _put_label(img: np.ndarray, text: str, x: int, y: int, colour, scale: float, thick: int) -> None:
    """``text`` on a filled band of ``colour`` whose bottom-left corner is at (x, y), moved to
    stay inside the image; dark text on light colours, light on dark."""
    cv2 = _cv2()
    h, w = img.shape[:2]
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, thick)
    pad = max(2, thick)
    bw, bh = tw + 2 * pad, th + base + 2 * pad
    x = int(min(max(x, 0), max(0, w - bw)))
    y = int(min(max(y, bh), h))
    cv2.rectangle(img, (x, y - bh), (x + bw, y), colour, -1)
    luma = 0.114 * colour[0] + 0.587 * colour[1] + 0.299 * colour[2]
    ink = _TEXT_DARK if luma > 110 else _TEXT_LIGHT
    cv2.putText(img, text, (x + pad, y - pad - base), _FONT, scale, ink, thick, _LINE_AA)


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
    is given. The input is
    never written to."""
    cv2 = _cv2()
    img = np.array(image_bgr, dtype=np.uint8, copy=True)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h, w = img.shape[:2]
    scale, thick = _scale((h, w))
    for t in targets:
        x1, y1, x2, y2 = (float(v) for v in t.box_xyxy)
        if not all(np.isfinite((x1, y1, x2, y2))):
            continue
        p1 = (int(round(min(max(x1, 0), w - 1))), int(round(min(max(y1, 0), h - 1))))
        p2 = (int(round(min(max(x2, 0), w - 1))), int(round(min(max(y2, 0), h - 1))))
        colour = target_colour(t)
        box_thick = 1 if t.flags & FLAG_PREDICTED else max(2, thick)
        cv2.rectangle(img, p1, p2, colour, box_thick)
        _put_label(img, label_text(t), p1[0], p1[1], colour, scale, thick)
    head = footer_text(fps, status)
    if head:
        _put_label(img, head, 0, h, (32, 32, 32), scale, thick)
    return img
