"""Pure numpy/OpenCV pieces of the YOLO runtime: letterbox, blob, output layouts, decoding, NMS.

Nothing here touches onnxruntime, so every step is tested without a model:

* :func:`letterbox` resizes (keeping the aspect) and pads an image to the model's input, and
  returns a :class:`Letterbox` that maps boxes between the input and the original image.
* :func:`detect_layout` tells the three output layouts apart from the output shape and the
  number of classes: YOLOv5 ``[1, N, 5+nc]`` (xcycwh, objectness, class scores), YOLOv8/11
  ``[1, 4+nc, N]`` (xcycwh, class scores) and end-to-end ``[1, K, 6]`` (x1 y1 x2 y2 score class,
  YOLOv10 / YOLO26 or an export with NMS inside).
* :func:`decode_v5`, :func:`decode_v8`, :func:`decode_end2end` turn a raw output into
  candidates (xyxy in input pixels, score, class id) above per-class thresholds;
  :func:`nms_xyxy` is class-aware NMS; :func:`postprocess` chains them and maps the boxes back.
* :func:`detectors.model_meta.parse_metadata` reads what a model says about itself.

Score thresholds are strict (a candidate is kept when ``score > threshold``), like Ultralytics
and YOLOv5; NMS suppresses a box whose IoU with a better box of the same class is ``> iou``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Iterable, Mapping, NamedTuple, Optional, Sequence

import cv2
import numpy as np

from edge import metrics
from edge.errors import ModelError
from edge.types import centres_to_edges, edges_to_centres

#: Strides of the three detection scales of YOLOv5/v8-style heads (used to count anchors).
HEAD_STRIDES: tuple[int, ...] = (8, 16, 32)
#: YOLOv5 predicts this many anchors per grid cell.
V5_ANCHORS_PER_CELL = 3
#: Most candidates handed to NMS (the best-scoring ones). OpenCV's NMS is O(n^2): about 4 ms
#: for 1000 boxes on one core here, so this bounds what a pathological frame costs.
MAX_NMS_CANDIDATES = 1000


# --------------------------------------------------------------------------------------------
# Letterbox
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Letterbox:
    """How an image of ``source_hw`` was resized by ``ratio`` and padded by ``pad_xy`` (left,
    top, in input pixels) into an input of ``input_hw``.

    The resized content is ``round(w * ratio) x round(h * ratio)`` pixels, so the exact scale of
    each axis is :attr:`scale_xy` (it differs from ``ratio`` by under half a pixel over the
    image); both mappings use it, so :meth:`to_source` is the exact inverse of :meth:`to_input`
    and of the resize itself.
    """

    ratio: float
    pad_xy: tuple[float, float]
    input_hw: tuple[int, int]
    source_hw: tuple[int, int]

    @property
    def resized_hw(self) -> tuple[int, int]:
        """Size of the resized image content inside the input, before padding."""
        h, w = self.source_hw
        # at least one pixel each way: a very thin image (4x10000) still resizes
        return max(1, int(round(h * self.ratio))), max(1, int(round(w * self.ratio)))

    @property
    def scale_xy(self) -> tuple[float, float]:
        """Exact input-pixels-per-source-pixel of each axis."""
        rh, rw = self.resized_hw
        return rw / self.source_hw[1], rh / self.source_hw[0]

    def to_input(self, xyxy: np.ndarray) -> np.ndarray:
        """Boxes (N, 4) xyxy in source pixels (pixel-centre convention, as Detections) -> input
        pixels (pixel-edge convention, as the network's training labels) (new float32 array)."""
        sx, sy = self.scale_xy
        px, py = self.pad_xy
        out = centres_to_edges(xyxy)
        out *= np.array([sx, sy, sx, sy], np.float32)
        out += np.array([px, py, px, py], np.float32)
        return out

    def to_source(self, xyxy: np.ndarray) -> np.ndarray:
        """Boxes (N, 4) xyxy in input pixels (pixel-edge convention: a network predicts boxes
        the way its annotation files draw them) -> source pixels in the pixel-centre convention
        of :class:`~edge.types.Detections`, clipped to the source image ([-0.5, w - 0.5]) (new
        float32 array). The resize is a pure scale in edge coordinates (OpenCV aligns pixel
        centres, so edges map to edges), hence the conversion after it."""
        sx, sy = self.scale_xy
        px, py = self.pad_xy
        out = np.array(xyxy, dtype=np.float32, copy=True).reshape(-1, 4)
        out -= np.array([px, py, px, py], np.float32)
        out /= np.array([sx, sy, sx, sy], np.float32)
        h, w = self.source_hw
        np.clip(out[:, 0::2], 0.0, float(w), out=out[:, 0::2])
        np.clip(out[:, 1::2], 0.0, float(h), out=out[:, 1::2])
        return edges_to_centres(out)


def _check_bgr(image_bgr: np.ndarray) -> None:
    if not isinstance(image_bgr, np.ndarray) or image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        got = getattr(image_bgr, "shape", type(image_bgr))
        raise ValueError(f"expected a BGR image of shape (H, W, 3), got {got}")
    if image_bgr.dtype != np.uint8:
        raise ValueError(f"expected a uint8 BGR image, got dtype {image_bgr.dtype}")
    if image_bgr.shape[0] == 0 or image_bgr.shape[1] == 0:
        raise ValueError(f"expected a non-empty image, got shape {image_bgr.shape}")


def letterbox_geometry(
    source_hw: tuple[int, int], input_hw: tuple[int, int], stride: int = 32, auto: bool = False
) -> Letterbox:
    """The :class:`Letterbox` :func:`letterbox` applies to an image of ``source_hw``."""
    in_h, in_w = int(input_hw[0]), int(input_hw[1])
    if in_h <= 0 or in_w <= 0:
        raise ValueError(f"input_hw must be positive, got {input_hw}")
    src_h, src_w = int(source_hw[0]), int(source_hw[1])
    ratio = min(in_h / src_h, in_w / src_w)
    new_w, new_h = max(1, int(round(src_w * ratio))), max(1, int(round(src_h * ratio)))  # as resized_hw
    pad_w, pad_h = in_w - new_w, in_h - new_h
    if auto:
        pad_w, pad_h = pad_w % stride, pad_h % stride
    return Letterbox(
        ratio=float(ratio),
        pad_xy=(float(pad_w // 2), float(pad_h // 2)),
        input_hw=(new_h + pad_h, new_w + pad_w),
        source_hw=(src_h, src_w),
    )


def letterbox(
    image_bgr: np.ndarray,
    input_hw: tuple[int, int],
    stride: int = 32,
    auto: bool = False,
    color: int = 114,
) -> tuple[np.ndarray, Letterbox]:
    """Resize ``image_bgr`` (keeping its aspect, cv2.INTER_LINEAR) to fit ``input_hw`` and pad it
    centred with ``color``. With ``auto`` the padding is only up to the next multiple of
    ``stride`` (for models with a dynamic input), so the result can be smaller than ``input_hw``.

    Returns the padded image (the input array itself when nothing had to change; never mutate
    it) and the :class:`Letterbox` that maps boxes back.
    """
    _check_bgr(image_bgr)
    box = letterbox_geometry(image_bgr.shape[:2], input_hw, stride, auto)
    rh, rw = box.resized_hw
    left, top = int(box.pad_xy[0]), int(box.pad_xy[1])
    right, bottom = box.input_hw[1] - rw - left, box.input_hw[0] - rh - top
    out = image_bgr
    if (rh, rw) != box.source_hw:
        out = cv2.resize(out, (rw, rh), interpolation=cv2.INTER_LINEAR)
    if left or top or right or bottom:
        out = cv2.copyMakeBorder(
            out, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(color, color, color)
        )
    return out, box


_INV_255 = np.float32(1.0 / 255.0)


def make_blob(image_bgr: np.ndarray) -> np.ndarray:
    """BGR uint8 HxWx3 -> float32 NCHW (1, 3, H, W), RGB, scaled to 0..1 (one OpenCV call)."""
    _check_bgr(image_bgr)
    return cv2.dnn.blobFromImage(image_bgr, scalefactor=1.0 / 255.0, swapRB=True, crop=False)


class LetterboxBlob:
    """:func:`letterbox` then :func:`make_blob` for one fixed input size, into buffers kept from
    call to call (no per-frame allocation: 2-4x faster than the two functions on a busy 2-core
    machine). The returned blob is overwritten by the next call; not thread-safe."""

    def __init__(self, input_hw: tuple[int, int], color: int = 114) -> None:
        h, w = int(input_hw[0]), int(input_hw[1])
        if h <= 0 or w <= 0:
            raise ValueError(f"input_hw must be positive, got {input_hw}")
        self.input_hw = (h, w)
        self._color = int(color)
        self._canvas = np.full((h, w, 3), self._color, np.uint8)
        self._blob = np.empty((1, 3, h, w), np.float32)
        self._box: Optional[Letterbox] = None

    def __call__(self, image_bgr: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        _check_bgr(image_bgr)
        box = self._box
        if box is None or box.source_hw != image_bgr.shape[:2]:
            box = letterbox_geometry(image_bgr.shape[:2], self.input_hw)
            self._canvas[...] = self._color
            self._box = box
        rh, rw = box.resized_hw
        left, top = int(box.pad_xy[0]), int(box.pad_xy[1])
        view = self._canvas[top:top + rh, left:left + rw]
        if (rh, rw) == box.source_hw:
            np.copyto(view, image_bgr)
        else:
            cv2.resize(image_bgr, (rw, rh), dst=view, interpolation=cv2.INTER_LINEAR)
        for c in range(3):  # BGR -> RGB planes, scaled
            np.multiply(self._canvas[:, :, 2 - c], _INV_255, out=self._blob[0, c], dtype=np.float32)
        return self._blob, box


# --------------------------------------------------------------------------------------------
# Output layouts
# --------------------------------------------------------------------------------------------


class Layout(str, enum.Enum):
    """Output layouts of YOLO ONNX exports."""

    V5 = "v5"  # [1, N, 5+nc]: xc yc w h, objectness, class scores
    V8 = "v8"  # [1, 4+nc, N]: xc yc w h, class scores (v8, v11, Ultralytics v5u/v9)
    END2END = "end2end"  # [1, K, 6]: x1 y1 x2 y2 score class, already NMS'd (v10, YOLO26)

    @classmethod
    def parse(cls, value: "Layout | str") -> "Layout":
        try:
            return cls(value.value if isinstance(value, Layout) else str(value).lower())
        except ValueError:
            raise ModelError(
                f"unknown output layout {value!r}; expected one of {[m.value for m in cls]}"
            ) from None


def v5_anchor_count(input_hw: tuple[int, int], strides: Sequence[int] = HEAD_STRIDES) -> int:
    """Number of predictions a YOLOv5 head makes for ``input_hw`` (3 anchors per cell)."""
    h, w = input_hw
    return V5_ANCHORS_PER_CELL * sum(-(-h // s) * -(-w // s) for s in strides)


def _shape_text(shape: Sequence[Optional[int]]) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def detect_layout(
    shape: Sequence[Optional[int]],
    nc: int,
    *,
    hint: "Layout | str | None" = None,
    end2end: Optional[bool] = None,
    input_hw: Optional[tuple[int, int]] = None,
) -> Layout:
    """Which layout an output of ``shape`` (``None`` for a dynamic dim) has, for ``nc`` classes.

    ``hint`` (from config) names the layout outright; it must fit the shape. ``end2end`` (from
    metadata: Ultralytics writes ``end2end``, or ``args`` with ``nms``) settles the one real
    ambiguity, a ``[1, N, 6]`` output of a one-class model (YOLOv5 with nc=1 or end-to-end);
    failing that, an ``N`` equal to YOLOv5's anchor count for ``input_hw`` means YOLOv5.
    Raises :class:`ModelError` when the shape fits no layout or cannot be decided.
    """
    if nc < 1:
        raise ModelError(f"the model must have at least one class, got nc={nc}")
    dims = [None if d is None else int(d) for d in shape]
    if len(dims) != 3 or dims[0] not in (1, None):
        raise ModelError(
            f"output shape {_shape_text(dims)} is not a YOLO detection output "
            "(expected [1, 4+nc, N], [1, N, 5+nc] or [1, K, 6])"
        )
    _, a, b = dims
    fits = []
    if a == 4 + nc:
        fits.append(Layout.V8)
    if b == 5 + nc:
        fits.append(Layout.V5)
    if b == 6:
        fits.append(Layout.END2END)
    if hint is not None:
        wanted = Layout.parse(hint)
        if wanted not in fits:
            raise ModelError(
                f"output shape {_shape_text(dims)} does not fit the configured layout "
                f"{wanted.value!r} for {nc} classes"
            )
        return wanted
    if len(fits) == 1:
        return fits[0]
    if not fits:
        raise ModelError(_no_fit_message(dims, nc))
    if set(fits) == {Layout.V5, Layout.END2END}:
        if end2end is not None:
            return Layout.END2END if end2end else Layout.V5
        if input_hw is not None and a is not None and a == v5_anchor_count(input_hw):
            return Layout.V5
    raise ModelError(
        f"output shape {_shape_text(dims)} with {nc} classes fits layouts "
        f"{[f.value for f in fits]}; set the layout in the config (detector.layout)"
    )


# Rows after the box and the nc class scores of a [1, 4+nc+k, N] output of another YOLO task.
_OTHER_TASK_ROWS = {1: "an oriented-box (OBB) model's ({nc} classes and an angle)",
                    32: "a segmentation model's ({nc} classes and 32 mask coefficients)",
                    51: "a pose model's ({nc} classes and 17 keypoints x 3)"}


def _no_fit_message(dims: list[Optional[int]], nc: int) -> str:
    _, a, b = dims
    guess = ""
    if a is not None and b is not None:
        if a < b and a > 4:
            guess = f"; it looks like a YOLOv8 output with {a - 4} classes"
            if a - 4 - nc in _OTHER_TASK_ROWS:
                guess += ", or " + _OTHER_TASK_ROWS[a - 4 - nc].format(nc=nc) + ", which edge does not read"
        elif b > 5 and a > b:
            guess = f"; it looks like a YOLOv5 output with {b - 5} classes"
    return (
        f"output shape {_shape_text(dims)} fits no YOLO layout for {nc} classes "
        f"(v8 [1, {4 + nc}, N], v5 [1, N, {5 + nc}], end2end [1, K, 6]){guess}; "
        "check the class names (metadata or detector.names) and that it is a detection model"
    )


# --------------------------------------------------------------------------------------------
# Decoding and NMS
# --------------------------------------------------------------------------------------------


class Candidates(NamedTuple):
    """Decoded boxes: ``xyxy`` (M, 4) float32 pixels, ``score`` (M,) float32,
    ``class_id`` (M,) int32."""

    xyxy: np.ndarray
    score: np.ndarray
    class_id: np.ndarray

    @classmethod
    def empty(cls) -> "Candidates":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32))

    def take(self, index: np.ndarray) -> "Candidates":
        return Candidates(self.xyxy[index], self.score[index], self.class_id[index])


def xcycwh_to_xyxy(xcycwh: np.ndarray) -> np.ndarray:
    """(N, 4) centre x, centre y, width, height -> (N, 4) x1 y1 x2 y2 (new float32 array)."""
    b = np.asarray(xcycwh, dtype=np.float32).reshape(-1, 4)
    half = b[:, 2:4] * 0.5
    return np.concatenate([b[:, 0:2] - half, b[:, 0:2] + half], axis=1)


def _squeeze_batch(raw: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(raw)
    if arr.ndim == 3:
        if arr.shape[0] != 1:
            raise ValueError(f"{name}: expected a batch of 1, got shape {arr.shape}")
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a (1, A, B) or (A, B) output, got shape {arr.shape}")
    if arr.dtype != np.float32:
        arr = arr.astype(np.float32)
    return arr


def _check_thresholds(thresholds: np.ndarray, nc: int, name: str) -> np.ndarray:
    thr = np.asarray(thresholds, dtype=np.float32).reshape(-1)
    if thr.shape[0] != nc:
        raise ValueError(f"{name}: expected {nc} class thresholds, got {thr.shape[0]}")
    return thr


def decode_v8(raw: np.ndarray, thresholds: np.ndarray) -> Candidates:
    """YOLOv8/11 output (1, 4+nc, N) or (4+nc, N): rows xc yc w h, then nc class scores.
    Keeps each prediction's best class when its score is above ``thresholds[class]``."""
    out = _squeeze_batch(raw, "decode_v8")
    nc = out.shape[0] - 4
    thr = _check_thresholds(thresholds, nc, "decode_v8")
    scores = out[4:]
    best = scores.max(axis=0)
    idx = np.flatnonzero(best > thr.min())
    if idx.size == 0:
        return Candidates.empty()
    cls = scores[:, idx].argmax(axis=0)
    conf = best[idx]
    ok = conf > thr[cls]
    idx, cls, conf = idx[ok], cls[ok], conf[ok]
    return Candidates(xcycwh_to_xyxy(out[:4, idx].T), conf, cls.astype(np.int32))


def decode_v5(raw: np.ndarray, thresholds: np.ndarray) -> Candidates:
    """YOLOv5 output (1, N, 5+nc) or (N, 5+nc): columns xc yc w h, objectness, nc class
    scores; score = objectness * class score (best class per prediction)."""
    out = _squeeze_batch(raw, "decode_v5")
    nc = out.shape[1] - 5
    thr = _check_thresholds(thresholds, nc, "decode_v5")
    # Class scores are probabilities, so obj * cls <= obj: filter on objectness first.
    idx = np.flatnonzero(out[:, 4] > thr.min())
    if idx.size == 0:
        return Candidates.empty()
    rows = out[idx]
    scores = rows[:, 5:] * rows[:, 4:5]
    cls = scores.argmax(axis=1)
    conf = scores[np.arange(cls.size), cls]
    ok = conf > thr[cls]
    return Candidates(xcycwh_to_xyxy(rows[ok, :4]), conf[ok], cls[ok].astype(np.int32))


def decode_end2end(raw: np.ndarray, thresholds: np.ndarray) -> Candidates:
    """End-to-end output (1, K, 6) or (K, 6): x1 y1 x2 y2 score class, already NMS'd.
    Rows with a class id outside 0..nc-1 (padding of some exports) are dropped."""
    out = _squeeze_batch(raw, "decode_end2end")
    if out.shape[1] != 6:
        raise ValueError(f"decode_end2end: expected 6 columns, got shape {out.shape}")
    thr = np.asarray(thresholds, dtype=np.float32).reshape(-1)
    nc = thr.shape[0]
    conf = out[:, 4]
    idx = np.flatnonzero(conf > thr.min())
    if idx.size == 0:
        return Candidates.empty()
    cls = np.rint(out[idx, 5])
    valid = (cls >= 0) & (cls < nc)
    idx, cls = idx[valid], cls[valid].astype(np.int32)
    ok = conf[idx] > thr[cls]
    idx, cls = idx[ok], cls[ok]
    return Candidates(out[idx, :4].copy(), conf[idx].copy(), cls)


DECODERS = {Layout.V5: decode_v5, Layout.V8: decode_v8, Layout.END2END: decode_end2end}


def nms_xyxy(cand: Candidates, iou: float, max_detections: int) -> np.ndarray:
    """Class-aware NMS (:func:`edge.metrics.nms_xyxy`): indices into ``cand`` of the kept boxes,
    best score first, at most ``max_detections``. A box is suppressed by a better box of its class
    with IoU > ``iou``. Only the :data:`MAX_NMS_CANDIDATES` best-scoring candidates take part
    (NMS is O(n^2))."""
    n = cand.score.shape[0]
    if n == 0 or max_detections <= 0:
        return np.zeros(0, np.int64)
    order = None
    if n > MAX_NMS_CANDIDATES:
        order = np.argpartition(-cand.score, MAX_NMS_CANDIDATES)[:MAX_NMS_CANDIDATES]
        cand = cand.take(order)
    keep = metrics.nms_xyxy(cand.xyxy, cand.score, cand.class_id, iou, max_detections)
    return keep if order is None else order[keep]


def postprocess(
    raw: np.ndarray,
    layout: Layout,
    thresholds: np.ndarray,
    iou: float,
    max_detections: int,
    box: Letterbox,
) -> Candidates:
    """Raw model output -> final detections in source-image pixels: decode, drop boxes that lie
    wholly in the letterbox padding, NMS (not for the end-to-end layout, whose output is already
    NMS'd), keep the best ``max_detections`` and map them back through ``box``."""
    cand = DECODERS[layout](raw, thresholds)
    if cand.score.size:
        cand = cand.take(np.flatnonzero(_overlaps_content(cand.xyxy, box)))
    if layout is Layout.END2END:
        keep = np.argsort(-cand.score, kind="stable")[:max_detections]
    else:
        keep = nms_xyxy(cand, iou, max_detections)
    cand = cand.take(keep)
    return Candidates(box.to_source(cand.xyxy), cand.score, cand.class_id)


def _overlaps_content(xyxy: np.ndarray, box: Letterbox) -> np.ndarray:
    """Mask of input-pixel boxes that overlap the resized image (not only the padding)."""
    px, py = box.pad_xy
    rh, rw = box.resized_hw
    return (
        (xyxy[:, 2] > px) & (xyxy[:, 0] < px + rw) & (xyxy[:, 3] > py) & (xyxy[:, 1] < py + rh)
        & (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
    )


# --------------------------------------------------------------------------------------------
# Class names and thresholds
# --------------------------------------------------------------------------------------------


def check_names(model_names: Sequence[str], wanted_names: Iterable[str], where: str) -> None:
    """Raise :class:`ModelError` when a name in ``wanted_names`` (e.g. the classes configured for
    ranging) is not one of the model's classes; ``where`` says which setting named them."""
    known = set(model_names)
    missing = [n for n in wanted_names if n not in known]
    if missing:
        raise ModelError(
            f"{where}: class(es) {', '.join(repr(m) for m in missing)} not in the model; "
            f"the model's classes are: {', '.join(repr(n) for n in model_names)}"
        )


def class_thresholds(
    names: Sequence[str],
    confidence: float,
    class_confidence: Optional[Mapping[str, float]] = None,
    where: str = "detector.class_confidence",
) -> np.ndarray:
    """Per-class score thresholds (nc,) float32: ``confidence`` for every class, overridden by
    ``class_confidence`` {name: threshold}. Unknown names raise :class:`ModelError`."""
    _check_unit(confidence, "confidence")
    thr = np.full(len(names), float(confidence), np.float32)
    if class_confidence:
        check_names(names, class_confidence.keys(), where)
        index = {n: i for i, n in enumerate(names)}
        for name, value in class_confidence.items():
            _check_unit(value, f"{where}.{name}")
            thr[index[name]] = float(value)
    return thr


def _check_unit(value: float, name: str) -> None:
    if not isinstance(value, (int, float, np.floating)) or not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name}: {value!r} is not between 0 and 1")
