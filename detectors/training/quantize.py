"""Static int8 quantization of an exported detector (onnxruntime's QDQ format).

    python -m detectors.training.quantize --model $CACHE/out/real3_448x608.onnx \
        --out detectors/models/edgerange-n.onnx \
        --calib $CACHE/synth_code ../shared/data/tomato/train

The model is a float ONNX detector from ``detectors.training.export`` or from another exporter
(Ultralytics, YOLOv5): in our files the network is the nodes named ``/model/...``; in others it
is everything up to the head's last learned convolutions (:func:`head_decode_nodes`).

Weights become int8 per output channel, activations uint8 with ranges measured on calibration
images letterboxed exactly as the runtime does (``YoloDetector.prepare_input``). By default
(``--calibrate percentile``, onnxruntime's percentile calibration in its symmetric form) the range
of an activation is ±the 99.999th percentile of its absolute values over those images, clipped to
the values' minimum and maximum: after a ReLU, from 0 to that percentile. ``--calibrate minmax``
takes the minimum and maximum themselves, so that a handful of extreme values stretches the
uint8 steps for all the others. Checked with ``detectors.training.quant_fidelity``, which compares
a quantized file's detections with the float model's on training images: F1 0.979 for the
percentile file of the bundled weights, 0.978 for min/max, 0.947 at the 99.99th percentile (too
much clipped).
Only the network is quantized: the box decoding after the head (DFL expectation, anchor offsets,
concatenating pixel coordinates with 0..1 scores) stays float, as one shared uint8 scale would
crush the scores. The first convolution (the stem, 3 input channels, reading the image) stays
float too: onnxruntime's int8 kernel is slow at 3 input channels (measured: the int8 stem took
9 % of ``session.run`` at 480x640; float, the whole run is about 4 % faster), and the image then
needs no quantizing. The result is a plain ONNX file with the same input, output layout and
metadata (plus ``quantization``), so the runtime reads it like the float model; onnxruntime fuses
each DequantizeLinear -> Conv -> QuantizeLinear into one int8 convolution (and a following ReLU
into its output range). Calibration images must come from training data, never from the data
a figure is measured on.

After quantizing, each DFL softmax's stabilising shift (the bins' largest logit, a ReduceMax and a
Sub per level) becomes a constant folded into the zero point of the box logits' DequantizeLinear
(:func:`fold_softmax_shift`): a uint8 tensor's values are at most ``scale * (255 - zero_point)``,
so with the zero point set to 255 every logit comes out shifted by that bound, at most 0, and
the softmax is the same (it does not change when all of a side's logits move together). Two nodes
per level fewer, and one DequantizeLinear fewer in onnxruntime's optimised graph (it moves the
DequantizeLinear past the Reshape, one copy per reader): about 3 % of ``session.run`` at 480x640.

Needs ``onnx`` (the ``[train]`` extra); the quantized model itself needs only onnxruntime.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path
from typing import Iterable, Optional, Sequence

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
# Our exporter names the network's nodes "/model/..."; the decoding after the head is top-level.
NETWORK_PREFIX = "/model/"


class QuantizeError(ValueError):
    """A model or calibration set that cannot be quantized; the message names which and why."""


def calibration_images(folders: Iterable[Path], n: int, seed: int = 0) -> list[Path]:
    """``n`` image paths drawn (seeded) from ``folders``, in equal shares as far as each allows.
    A folder may hold the images or an ``images/`` sub-folder (VOC and YOLO layouts)."""
    if n < 1:
        raise QuantizeError(f"calibration: n must be at least 1, got {n}")
    pools = []
    for folder in folders:
        folder = Path(folder)
        root = folder / "images" if (folder / "images").is_dir() else folder
        if not root.is_dir():
            raise QuantizeError(f"calibration: {folder} is not a folder")
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise QuantizeError(f"calibration: {root} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        pools.append(files)
    if not pools:
        raise QuantizeError("calibration: no folders given")
    rng = np.random.default_rng(seed)
    picked: list[Path] = []
    share = [n // len(pools) + (i < n % len(pools)) for i in range(len(pools))]
    for files, k in zip(pools, share):
        idx = rng.choice(len(files), size=min(k, len(files)), replace=False)
        picked += [files[i] for i in sorted(idx)]
    return picked


def float_nodes(model_path: Path, shown: Optional[Path] = None) -> list[str]:
    """Names of the nodes that stay float: the box decoding after the network and the stem.
    ``shown`` is the file an error names (the user's model, where ``model_path`` is a
    pre-processed copy of it)."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    return decode_nodes(graph, shown or model_path) + stem_nodes(graph)


def decode_nodes(graph, model_path: Path) -> list[str]:
    """Names of the nodes after the network (the box decoding) in ``graph`` (of ``model_path``):
    in a file from ``detectors.training.export`` every node outside ``NETWORK_PREFIX``; in another
    exporter's file (Ultralytics, YOLOv5) every node downstream of the network's last learned
    convolutions (:func:`head_decode_nodes`). An Ultralytics export with NMS inside names its whole
    model ``/model/model.N/...``, decoding included: the prefix tells only where the decoding
    found by structure lies outside it."""
    nodes = head_decode_nodes(graph)
    if any(n.op_type == "Conv" and n.name.startswith(NETWORK_PREFIX) for n in graph.node) and not any(
            n.name.startswith(NETWORK_PREFIX) for n in nodes):
        return [n.name for n in graph.node if not n.name.startswith(NETWORK_PREFIX)]
    if not nodes:
        raise QuantizeError(f"{model_path}: no box decoding found after the network's last convolutions: "
                            "not a YOLO detection model")
    return [n.name for n in nodes]


def _is_dfl_conv(node, init) -> bool:
    """A DFL expectation written as a convolution (as Ultralytics exports it): 1x1, one output
    channel, the fixed weights 0, 1, ..., k-1."""
    from onnx import numpy_helper

    if node.op_type != "Conv" or len(node.input) < 2 or node.input[1] not in init:
        return False
    w = numpy_helper.to_array(init[node.input[1]])
    return w.ndim == 4 and w.shape[0] == 1 and w.shape[2:] == (1, 1) and np.array_equal(w.ravel(), np.arange(w.shape[1]))


def head_decode_nodes(graph) -> list:
    """The nodes downstream of the head's last convolutions, in graph order: the head
    convolutions are the learned ones (not a DFL expectation, :func:`_is_dfl_conv`) from which
    no other learned convolution can be reached. What follows them (reshapes, concatenations,
    the DFL softmax and expectation, anchor offsets and strides, sigmoids, an NMS) is decoding."""
    init = {i.name: i for i in graph.initializer}
    readers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)

    def downstream(node) -> dict[int, object]:
        seen: dict[int, object] = {}
        stack = list(node.output)
        while stack:
            for r in readers.get(stack.pop(), ()):
                if id(r) not in seen:
                    seen[id(r)] = r
                    stack.extend(r.output)
        return seen

    learned = [n for n in graph.node if n.op_type == "Conv" and not _is_dfl_conv(n, init)]
    learned_ids = {id(n) for n in learned}
    after: dict[int, object] = {}
    for conv in learned:
        below = downstream(conv)
        if not learned_ids & below.keys():
            after.update(below)
    return [n for n in graph.node if id(n) in after]


def stem_nodes(graph) -> list[str]:
    """Names of the first convolution in ``graph`` (the one reading the graph input) and of the
    activation right after it."""
    inputs = {i.name for i in graph.input}
    first = [n for n in graph.node if n.op_type == "Conv" and n.input[0] in inputs]
    names = [n.name for n in first]
    outs = {o for n in first for o in n.output}
    names += [n.name for n in graph.node if n.op_type in ("Relu", "Sigmoid", "Mul")
              and any(i in outs for i in n.input)]
    return names


# exp(-x) stays a normal float32 (> 1.2e-38) for x up to 87; a shifted logit is at least
# -scale * 255, so the shift is folded only where that range is at most this (measured: 15-34).
MAX_SHIFTED_RANGE = 80.0


def fold_softmax_shift(model) -> int:
    """Rewrite, in ``model`` (an ``onnx.ModelProto``, in place), every ``Exp(Sub(x,
    ReduceMax(x, keepdims=1)))`` whose ``x`` is a per-tensor uint8 DequantizeLinear's output
    (directly or through one Reshape that only the two read) as ``Exp`` of that DequantizeLinear
    with zero point 255: no ReduceMax nor Sub, and every exp multiplied by one constant, so a
    softmax made from them (exp over its sum, as the export's decoding does) is the same. Skipped
    where ``scale * 255`` exceeds :data:`MAX_SHIFTED_RANGE` (exp could underflow), where anything
    but an Exp reads the Sub, or where a tensor of the pattern is read elsewhere or is a graph
    output. Returns how many were folded."""
    from onnx import numpy_helper

    g = model.graph
    init = {i.name: i for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    readers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    outputs = {o.name for o in g.output}
    drop, unread, folded = [], set(), 0
    for rmax in [n for n in g.node if n.op_type == "ReduceMax"]:
        x = rmax.input[0]
        subs = readers.get(rmax.output[0], [])
        if len(subs) != 1 or subs[0].op_type != "Sub" or list(subs[0].input) != [x, rmax.output[0]]:
            continue
        sub = subs[0]
        keepdims = next((a.i for a in rmax.attribute if a.name == "keepdims"), 1)
        exps = readers.get(sub.output[0], [])
        if keepdims != 1 or not exps or any(n.op_type != "Exp" for n in exps):
            continue
        if {id(n) for n in readers.get(x, [])} != {id(rmax), id(sub)} or \
                {x, rmax.output[0], sub.output[0]} & outputs:
            continue
        src = producer.get(x)
        if src is not None and src.op_type == "Reshape":
            if len(readers.get(src.input[0], [])) != 1:
                continue
            src = producer.get(src.input[0])
        if src is None or src.op_type != "DequantizeLinear" or len(src.input) < 3:
            continue
        # (x's readers are the two; through a Reshape, the Reshape is the DequantizeLinear's only one)
        if src.output[0] in outputs or src.input[1] not in init or src.input[2] not in init:
            continue
        scale = numpy_helper.to_array(init[src.input[1]])
        zp = numpy_helper.to_array(init[src.input[2]])
        if scale.size != 1 or zp.dtype != np.uint8 or zp.size != 1 or not float(scale) * 255 <= MAX_SHIFTED_RANGE:
            continue
        name = f"{src.output[0]}_shifted_zero_point"
        g.initializer.append(numpy_helper.from_array(np.full(zp.shape, 255, np.uint8), name))
        unread.add(src.input[2])
        unread.update(rmax.input[1:])  # ReduceMax's axes, an input since opset 18
        src.input[2] = name
        for n in exps:  # the Sub's readers read x instead
            for j, i in enumerate(n.input):
                if i == sub.output[0]:
                    n.input[j] = x
        drop += [rmax, sub]
        folded += 1
    for n in drop:
        g.node.remove(n)
    used = {i for n in g.node for i in n.input}
    for i in [i for i in g.initializer if i.name in unread and i.name not in used]:  # read by no node after the fold
        g.initializer.remove(i)
    gone = {o for n in drop for o in n.output}
    for v in [v for v in g.value_info if v.name in gone]:
        g.value_info.remove(v)
    return folded


def _name_nodes(path: Path) -> None:
    """Give every unnamed node of the model at ``path`` a unique name (in place): the nodes that
    stay float are named to the quantizer, and some exporters leave nodes unnamed."""
    import onnx

    model = onnx.load(str(path))
    taken = {n.name for n in model.graph.node if n.name}
    unnamed = [n for n in model.graph.node if not n.name]
    for i, n in enumerate(unnamed):
        name = f"{n.op_type}_{i}"
        while name in taken:
            name += "_"
        n.name = name
        taken.add(name)
    if unnamed:
        onnx.save(model, str(path))


CALIBRATE = ("percentile", "minmax")
PERCENTILE = 99.999
CALIBRATION_N = 64  # calibration images by default


def quantize_model(model_path: Path, out_path: Path, images: Sequence[Path], calibrate: str = "percentile") -> dict:
    """Quantize ``model_path`` into ``out_path`` with ``images`` as calibration data, activation
    ranges by ``calibrate`` (``CALIBRATE``). Returns the metadata written (the float model's, plus
    ``quantization``)."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from detectors.yolo import YoloDetector

    model_path, out_path = Path(model_path), Path(out_path)
    if not images:
        raise QuantizeError("calibration: no images")
    if calibrate not in CALIBRATE:
        raise QuantizeError(f"calibrate: {calibrate!r} is not one of {', '.join(CALIBRATE)}")
    det = YoloDetector(model_path, threads=1)
    src = onnx.load(str(model_path))
    input_name = src.graph.input[0].name

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._paths = iter(images)

        def get_next(self):
            p = next(self._paths, None)
            if p is None:
                return None
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise QuantizeError(f"calibration: {p} cannot be read as an image")
            blob, _ = det.prepare_input(img)
            return {input_name: np.array(blob, dtype=np.float32, copy=True)}

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model_path), str(pre), skip_symbolic_shape=True)
        _name_nodes(pre)
        keep_float = float_nodes(pre, shown=model_path)
        try:
            quantize_static(
                str(pre), str(out_path), Reader(),
                quant_format=QuantFormat.QDQ, per_channel=True,
                activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.Percentile if calibrate == "percentile" else CalibrationMethod.MinMax,
                extra_options={"CalibPercentile": PERCENTILE, "CalibTensorRangeSymmetric": True}
                if calibrate == "percentile" else {},
                nodes_to_exclude=keep_float,
            )
        except ValueError as exc:
            # onnxruntime's calibrator stacks each tensor over the calibration images; the tensors
            # after an NMS inside the model change size from image to image
            nms = any(n.op_type == "NonMaxSuppression" for n in src.graph.node)
            hint = ("it holds an NMS (an export with nms=True), whose outputs change size from image to "
                    "image: quantize an export without it (edge runs the NMS), or run this one in float"
                    if nms else "onnxruntime's calibration could not combine a tensor over the images")
            raise QuantizeError(f"{model_path}: cannot be quantized: {hint} ({type(exc).__name__}: "
                                f"{str(exc)[:160]})") from None
    meta = {p.key: p.value for p in src.metadata_props}
    ranges = (f"the {PERCENTILE:g}th percentile of |x| (within min/max)" if calibrate == "percentile" else "min/max")
    meta["quantization"] = (f"int8 static (onnxruntime QDQ): weights int8 per channel, activations uint8, "
                            f"{ranges} over {len(images)} calibration images; stem convolution and box decoding float")
    out = onnx.load(str(out_path))
    folded = fold_softmax_shift(out)
    if folded:
        meta["quantization"] += f"; softmax shift folded into {folded} zero points"
    # The pre-processing pass stamps every domain onnxruntime knows (ai.onnx.ml 5, com.microsoft,
    # ...) on the model; older onnxruntime releases refuse a file that imports an opset newer
    # than they know even when no node uses it. Keep the domains the nodes use.
    used = {n.domain for n in out.graph.node} | {""}
    keep = [o for o in out.opset_import if o.domain in used]
    del out.opset_import[:]
    out.opset_import.extend(keep)
    del out.metadata_props[:]
    for k, v in meta.items():
        out.metadata_props.add(key=k, value=v)
    out.doc_string = src.doc_string
    onnx.save(out, str(out_path))
    log.info("quantized %s -> %s (%d -> %d bytes)", model_path, out_path,
             model_path.stat().st_size, out_path.stat().st_size)
    return meta


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True,
                    help="float ONNX detector (from detectors.training.export, Ultralytics or YOLOv5)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--calib", type=Path, nargs="+", required=True,
                    help="training image folders (never the measuring sets)")
    ap.add_argument("--n", type=int, default=CALIBRATION_N, help="calibration images, shared among the folders")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibrate", choices=CALIBRATE, default="percentile",
                    help=f"activation ranges: +-the {PERCENTILE:g}th percentile of |x| within min/max (default), "
                         "or min/max")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        images = calibration_images(args.calib, args.n, args.seed)
        quantize_model(args.model, args.out, images, args.calibrate)
    except QuantizeError as exc:
        ap.exit(2, f"quantize: {exc}\n")
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
