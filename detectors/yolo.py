"""A YOLO ONNX detector on onnxruntime: the thin I/O shell around :mod:`detectors.yolo_ops`.

Works with any Ultralytics YOLO ONNX export (v5u/v8/v11 ``[1, 4+nc, N]``, v10/YOLO26
end-to-end ``[1, K, 6]``), YOLOv5 exports ``[1, N, 5+nc]`` and edgerange's own bundled model.
Class names, input size and stride are read from the model's metadata and can be overridden.
"""

from __future__ import annotations

import importlib.resources
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import cv2
import numpy as np
import onnxruntime as ort

from detectors.model_meta import ModelMeta, parse_metadata
from detectors.yolo_ops import (
    Layout,
    Letterbox,
    LetterboxBlob,
    check_names,
    class_thresholds,
    detect_layout,
    postprocess,
)
from edge.errors import ModelError
from edge.types import Detections

__all__ = [
    "BUNDLED_MODEL",
    "DetectTiming",
    "YoloDetector",
    "bundled_model_path",
    "check_names",
]

log = logging.getLogger(__name__)

#: The bundled default model, relative to the ``detectors`` package.
BUNDLED_MODEL = "models/edgerange-n.onnx"

_HOW_TO_GET_A_MODEL = (
    "train the bundled one with `python -m detectors.training.train`, "
    "or set detector.model to any Ultralytics YOLO ONNX export"
)

_FLOAT_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16}


def packaged_file(package: str, relative: str) -> Path:
    """Path of a data file shipped inside ``package`` (found with importlib.resources, so an
    installed wheel works too); raises :class:`ModelError` when it is not there."""
    ref = importlib.resources.files(package).joinpath(*relative.split("/"))
    if not ref.is_file():
        raise ModelError(
            f"the bundled model {package}/{relative} is missing; {_HOW_TO_GET_A_MODEL}"
        )
    return Path(str(ref))


def bundled_model_path() -> Path:
    """Path of ``detectors/models/edgerange-n.onnx``; :class:`ModelError` when it is missing."""
    return packaged_file("detectors", BUNDLED_MODEL)


INPUT_POOL = 3  # rotating input buffers of prepare_input


@dataclass(frozen=True)
class DetectTiming:
    """Where the last :meth:`YoloDetector.detect` call spent its time (monotonic ns)."""

    preprocess_ns: int
    run_ns: int
    postprocess_ns: int


def _dim(value) -> Optional[int]:
    """An ONNX dim as an int, or None when it is symbolic/unknown."""
    return int(value) if isinstance(value, (int, np.integer)) and value > 0 else None


def _as_hw(imgsz: Union[int, Sequence[int]], where: str) -> tuple[int, int]:
    if isinstance(imgsz, (int, np.integer)) and not isinstance(imgsz, bool):
        hw = (int(imgsz), int(imgsz))
    elif isinstance(imgsz, (list, tuple)) and len(imgsz) == 2:
        hw = (int(imgsz[0]), int(imgsz[1]))
    else:
        raise ModelError(f"{where}: imgsz must be a size or [h, w], got {imgsz!r}")
    if hw[0] <= 0 or hw[1] <= 0:
        raise ModelError(f"{where}: imgsz must be positive, got {imgsz!r}")
    return hw


class YoloDetector:
    """Run a YOLO ONNX model on BGR images and return :class:`edge.types.Detections` in the
    original image's pixels.

    ``confidence`` is the score threshold of every class, ``class_confidence`` overrides it per
    class name; ``iou`` is the NMS overlap threshold; ``imgsz`` (a size or (h, w)) and ``names``
    override the model's metadata (``imgsz`` is needed for a dynamic input without metadata);
    ``layout`` ("v5", "v8", "end2end") settles a layout the output shape cannot; ``threads``
    sets onnxruntime's intra-op threads (None: its default); ``providers`` its execution
    providers (default CPU). One instance serves one thread at a time (it reuses its buffers).

    ``detect`` is also three steps (``staged``): :meth:`prepare_input`, :meth:`infer` (the
    ``session.run`` alone) and :meth:`decode`.
    """

    staged = True

    def __init__(
        self,
        model_path: Union[str, Path],
        *,
        confidence: float = 0.25,
        iou: float = 0.45,
        class_confidence: Optional[Mapping[str, float]] = None,
        max_detections: int = 100,
        imgsz: Union[int, Sequence[int], None] = None,
        names: Optional[Sequence[str]] = None,
        threads: Optional[int] = None,
        providers: Optional[Sequence] = None,
        layout: Union[Layout, str, None] = None,
    ) -> None:
        path = Path(model_path)
        self._path = path
        if not path.is_file():
            raise ModelError(f"model file {path} does not exist; {_HOW_TO_GET_A_MODEL}")
        if not 0.0 <= float(iou) <= 1.0:
            raise ValueError(f"iou: {iou!r} is not between 0 and 1")
        if int(max_detections) < 1:
            raise ValueError(f"max_detections must be at least 1, got {max_detections!r}")
        self._iou = float(iou)
        self._max_detections = int(max_detections)

        self._session = self._open_session(path, threads, providers)
        self.threads: Optional[int] = None if threads is None else int(threads)  # None: onnxruntime's default
        try:
            self._meta = parse_metadata(self._session.get_modelmeta().custom_metadata_map)
        except ModelError as exc:
            raise ModelError(f"{path}: {exc}") from exc
        if self._meta.task not in (None, "detect"):
            raise ModelError(
                f"{path}: task {self._meta.task!r} is not supported (only 'detect'): export a detection "
                "model (yolo11n.pt, not yolo11n-seg.pt, -pose or -obb)"
            )

        self._names = tuple(str(n) for n in names) if names is not None else self._meta.names
        if not self._names:
            raise ModelError(
                f"{path}: the model has no 'names' metadata; pass the class names (detector.names)"
            )
        self._stride = self._meta.stride or 32
        self._setup_input(path, imgsz)
        self._setup_output(path, layout)
        try:
            self._thresholds = class_thresholds(self._names, confidence, class_confidence)
        except ModelError as exc:
            raise ModelError(f"{path}: {exc}") from exc
        self._last_timing = DetectTiming(0, 0, 0)
        self._last_letterbox: Optional[Letterbox] = None
        log.info(
            "loaded %s: input %dx%d, layout %s, %d classes, providers %s",
            path, self._input_hw[1], self._input_hw[0], self._layout.value, len(self._names),
            self._session.get_providers(),
        )

    # -- start-up ---------------------------------------------------------------------------

    @staticmethod
    def _open_session(path: Path, threads: Optional[int], providers) -> ort.InferenceSession:
        # A robot's detector reports nothing about its use to anyone: onnxruntime's usage events
        # (on by default in some builds) are switched off before the first session.
        if hasattr(ort, "disable_telemetry_events"):
            ort.disable_telemetry_events()
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads is not None:
            if int(threads) < 1:
                raise ValueError(f"threads must be at least 1, got {threads!r}")
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        try:
            return ort.InferenceSession(
                str(path), sess_options=opts, providers=list(providers or ["CPUExecutionProvider"])
            )
        except Exception as exc:  # onnxruntime raises several unrelated types here
            hint = ""
            with open(path, "rb") as f:
                if f.read(2) == b"PK":  # a zip file: what torch.save writes, not an ONNX protobuf
                    hint = ("; this is not an ONNX model but a PyTorch checkpoint: export it, e.g. "
                            "`yolo export model=best.pt format=onnx`, and name the .onnx file")
            raise ModelError(f"{path}: onnxruntime cannot load the model{hint}: {exc}") from exc

    def _setup_input(self, path: Path, imgsz) -> None:
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(
                f"{path}: expected one input image, the model has {len(inputs)} inputs"
            )
        inp = inputs[0]
        shape = list(inp.shape)
        dims = [_dim(d) for d in shape]
        if len(dims) != 4 or dims[0] not in (1, None) or dims[1] not in (3, None):
            raise ModelError(f"{path}: input {inp.name!r} has shape {shape}, expected [1, 3, H, W]")
        if inp.type not in _FLOAT_TYPES:
            raise ModelError(f"{path}: input {inp.name!r} is {inp.type}, expected a float tensor")
        wanted = _as_hw(imgsz, str(path)) if imgsz is not None else None
        if dims[2] is not None and dims[3] is not None:
            hw = (dims[2], dims[3])
            if wanted is not None and wanted != hw:
                raise ModelError(
                    f"{path}: the model's input is fixed at {hw[0]}x{hw[1]} (h x w); "
                    f"imgsz {wanted[0]}x{wanted[1]} cannot be used (detector.imgsz: leave it out, or give [{hw[0]}, {hw[1]}])"
                )
            if self._meta.imgsz is not None and self._meta.imgsz != hw:
                log.warning("%s: metadata imgsz %s differs from the input %s; using the input",
                            path, self._meta.imgsz, hw)
        else:
            hw = wanted or self._meta.imgsz
            if hw is None:
                raise ModelError(
                    f"{path}: the input size is dynamic and the model has no 'imgsz' metadata; "
                    "set detector.imgsz"
                )
            for size, fixed in zip(hw, dims[2:]):
                if fixed is not None and fixed != size:
                    raise ModelError(f"{path}: imgsz {hw} does not fit the input shape {shape}")
                if fixed is None and size % self._stride:
                    raise ModelError(
                        f"{path}: imgsz {hw} is not a multiple of the model's stride {self._stride}"
                    )
        self._input_name = inp.name
        self._input_dtype = _FLOAT_TYPES[inp.type]
        self._input_hw = hw
        self._prepare = LetterboxBlob(hw)
        # Buffers for prepare_input: the loop has at most two inputs in flight (one in
        # session.run, one queued) while it prepares a third.
        self._pool = [LetterboxBlob(hw) for _ in range(INPUT_POOL)]
        self._pool_next = 0

    def _setup_output(self, path: Path, layout) -> None:
        outputs = self._session.get_outputs()
        out = outputs[0]
        self._output_name = out.name
        shape = [_dim(d) for d in out.shape]
        if len(shape) == 3 and (shape[1] is None or shape[2] is None):
            # Dynamic output dims: learn the real shape from one run on a blank input.
            shape = list(self._run(self._blank_blob()).shape)
        try:
            self._layout = detect_layout(
                shape, len(self._names), hint=layout, end2end=self._meta.end2end,
                input_hw=self._input_hw,
            )
        except ModelError as exc:
            more = ""
            if len(outputs) > 1:
                shapes = ", ".join(str(list(o.shape)) for o in outputs)
                more = (f"; the model has {len(outputs)} outputs ({shapes}) where a detection model has "
                        "one (a segmentation model's second output holds its mask prototypes)")
            raise ModelError(f"{path}: output {out.name!r}: {exc}{more}") from exc
        meta_names = self._meta.names
        if self._layout is Layout.END2END and meta_names and len(meta_names) != len(self._names):
            # [1, K, 6] carries class ids, not one score per class: only the metadata can tell
            # that the names are too few (detections of the classes past them would be dropped)
            raise ModelError(
                f"{path}: detector.names gives {len(self._names)} class name(s), the model has "
                f"{len(meta_names)} classes ({', '.join(repr(n) for n in meta_names)} in its "
                "metadata); give one name per class, in the model's class order"
            )

    def _blank_blob(self) -> np.ndarray:
        h, w = self._input_hw
        return np.zeros((1, 3, h, w), self._input_dtype)

    def _run(self, blob: np.ndarray) -> np.ndarray:
        return self._session.run([self._output_name], {self._input_name: blob})[0]

    # -- the hot path -----------------------------------------------------------------------

    def detect(self, image_bgr: np.ndarray) -> Detections:
        """Detect objects in one BGR uint8 image (H, W, 3); a grey (H, W) image is accepted."""
        t0 = time.perf_counter_ns()
        if isinstance(image_bgr, np.ndarray) and image_bgr.ndim == 2:
            image_bgr = cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
        blob, box = self._prepare(image_bgr)
        if self._input_dtype is not np.float32:
            blob = blob.astype(self._input_dtype)
        t1 = time.perf_counter_ns()
        raw = self._run(blob)
        t2 = time.perf_counter_ns()
        found = postprocess(
            raw, self._layout, self._thresholds, self._iou, self._max_detections, box
        )
        dets = Detections(found.xyxy, found.score, found.class_id, self._names)
        t3 = time.perf_counter_ns()
        self._last_timing = DetectTiming(t1 - t0, t2 - t1, t3 - t2)
        self._last_letterbox = box
        return dets

    __call__ = detect

    # -- the same in three steps, for a loop that runs session.run in its own thread -----------

    def prepare_input(self, image_bgr: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """Letterbox and blob one image for :meth:`infer`. The blob lives in one of
        ``INPUT_POOL`` rotating buffers: it is overwritten ``INPUT_POOL`` calls later, so at most
        ``INPUT_POOL - 1`` prepared inputs may wait for or be in :meth:`infer` at a time."""
        if isinstance(image_bgr, np.ndarray) and image_bgr.ndim == 2:
            image_bgr = cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
        prep = self._pool[self._pool_next]
        self._pool_next = (self._pool_next + 1) % len(self._pool)
        blob, box = prep(image_bgr)
        if self._input_dtype is not np.float32:
            blob = blob.astype(self._input_dtype)
        return blob, box

    def infer(self, blob: np.ndarray) -> np.ndarray:
        """``session.run`` on a prepared input: the raw output (safe to call from another thread)."""
        return self._run(blob)

    def decode(self, raw: np.ndarray, box: Letterbox) -> Detections:
        """Raw output of :meth:`infer` -> detections in the source image's pixels."""
        found = postprocess(raw, self._layout, self._thresholds, self._iou, self._max_detections, box)
        return Detections(found.xyxy, found.score, found.class_id, self._names)

    # -- what it is -------------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        """Class names, indexed by class id."""
        return self._names

    @property
    def input_hw(self) -> tuple[int, int]:
        """The model's input size (h, w) in pixels."""
        return self._input_hw

    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def meta(self) -> ModelMeta:
        """The model's metadata as read (before overrides)."""
        return self._meta

    @property
    def model_path(self) -> Path:
        return self._path

    @property
    def stride(self) -> int:
        return self._stride

    @property
    def thresholds(self) -> np.ndarray:
        """Per-class score thresholds (copy), indexed by class id."""
        return self._thresholds.copy()

    @property
    def last_timing(self) -> DetectTiming:
        """Timing of the last :meth:`detect` call (zeros before the first)."""
        return self._last_timing

    @property
    def last_letterbox(self) -> Optional[Letterbox]:
        """The letterbox of the last :meth:`detect` call."""
        return self._last_letterbox

    def __repr__(self) -> str:
        return (
            f"YoloDetector({str(self._path)!r}, input_hw={self._input_hw}, "
            f"layout={self._layout.value!r}, names={self._names})"
        )
