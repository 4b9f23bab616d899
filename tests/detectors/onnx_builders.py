"""Small ONNX models built with onnx.helper for tests and benchmarks.

* :func:`build_constant_yolo`: a model whose output is a KNOWN constant (whatever the image), in
  any YOLO layout, with Ultralytics-style metadata, so decoded boxes can be checked by hand.
* :func:`build_random_conv_yolo`: a real (tiny) conv net with random weights in the YOLOv8
  layout ``[1, 4+nc, N]``, for pipeline and benchmark tests that need genuine compute.

Import as ``from tests.detectors.onnx_builders import ...`` (run pytest as ``python -m pytest``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
IR_VERSION = 8  # accepted by every onnxruntime >= 1.14


def _array(value: np.ndarray, name: str) -> onnx.TensorProto:
    return numpy_helper.from_array(value, name)


def _meta_props(model: onnx.ModelProto, meta: Mapping[str, Optional[str]]) -> None:
    for key, value in meta.items():
        if value is not None:
            entry = model.metadata_props.add()
            entry.key, entry.value = key, str(value)


def default_meta(
    names: Sequence[str], input_hw: tuple[int, int], *, stride: int = 32, end2end: bool = False
) -> dict[str, str]:
    """Metadata as an Ultralytics ONNX export writes it (dict/list reprs)."""
    return {
        "description": "edgerange test model",
        "author": "edgerange tests",
        "version": "0.0.test",
        "license": "Apache-2.0",
        "task": "detect",
        "stride": str(stride),
        "batch": "1",
        "imgsz": str([int(input_hw[0]), int(input_hw[1])]),
        "names": str({i: n for i, n in enumerate(names)}),
        "end2end": str(bool(end2end)),
    }


def _finish(
    graph: onnx.GraphProto, path: Union[str, Path], meta: Mapping[str, Optional[str]]
) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    _meta_props(model, meta)
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def _input_info(input_hw, dynamic_input: bool, name: str = "images", elem=TensorProto.FLOAT):
    if dynamic_input:
        return helper.make_tensor_value_info(name, elem, [1, 3, "height", "width"])
    shape = [1, 3, int(input_hw[0]), int(input_hw[1])]
    return helper.make_tensor_value_info(name, elem, shape)


def build_constant_yolo(
    path: Union[str, Path],
    layout: str,
    raw_output: np.ndarray,
    input_hw: tuple[int, int],
    names: Sequence[str],
    extra_meta: Optional[Mapping[str, Optional[str]]] = None,
    *,
    dynamic_input: bool = False,
    dynamic_output: bool = False,
    half: bool = False,
    second_output: Optional[np.ndarray] = None,
) -> Path:
    """Write an ONNX model whose single output ``output0`` always equals ``raw_output``.

    ``layout`` ("v5", "v8", "end2end") only sets the ``end2end`` metadata (the runtime must
    find the layout from the shape). ``extra_meta`` adds or replaces metadata keys; a value of
    ``None`` removes the key. ``dynamic_input`` makes H and W symbolic, ``dynamic_output`` the
    output's last two dims; ``half`` makes the input and output float16 (a ``half=True``
    export); ``second_output`` adds a constant ``output1`` (a segmentation model's mask
    prototypes). The input is consumed (0 * max(image) is added) so onnxruntime keeps it.
    """
    dtype = np.float16 if half else np.float32
    elem = TensorProto.FLOAT16 if half else TensorProto.FLOAT
    raw = np.ascontiguousarray(raw_output, dtype=dtype)
    if raw.ndim != 3 or raw.shape[0] != 1:
        raise ValueError(f"raw_output must be (1, A, B), got {raw.shape}")
    nodes = [
        helper.make_node("Constant", [], ["raw"], value=_array(raw, "raw_value")),
        helper.make_node("ReduceMax", ["images"], ["img_max"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=_array(np.zeros((), dtype), "zero_value")),
        helper.make_node("Mul", ["img_max", "zero"], ["nothing"]),
        helper.make_node("Add", ["raw", "nothing"], ["output0"]),
    ]
    out_shape = [1, "a", "b"] if dynamic_output else list(raw.shape)
    outputs = [helper.make_tensor_value_info("output0", elem, out_shape)]
    if second_output is not None:
        extra = np.ascontiguousarray(second_output, dtype=dtype)
        nodes.append(helper.make_node("Constant", [], ["output1"], value=_array(extra, "output1_value")))
        outputs.append(helper.make_tensor_value_info("output1", elem, list(extra.shape)))
    graph = helper.make_graph(
        nodes, "constant_yolo", [_input_info(input_hw, dynamic_input, elem=elem)], outputs
    )
    meta: dict[str, Optional[str]] = default_meta(names, input_hw, end2end=(layout == "end2end"))
    meta.update(extra_meta or {})
    return _finish(graph, path, meta)


def build_random_conv_yolo(
    path: Union[str, Path],
    input_hw: tuple[int, int] = (320, 320),
    nc: int = 3,
    seed: int = 0,
    *,
    names: Optional[Sequence[str]] = None,
    width: int = 16,
    score_bias: float = -4.0,
    score_gain: float = 8.0,
) -> Path:
    """Write a tiny real conv net (three 3x3 stride-2 convs, a 1x1 head) with random weights,
    output ``[1, 4+nc, (H/8)*(W/8)]`` in the YOLOv8 layout: sigmoid boxes scaled to the input
    (xc, yc in 0..W/H, w, h in 0..W/4, H/4) and sigmoid class scores whose logits are spread by
    ``score_gain`` around ``score_bias`` (the defaults put a few percent of them above 0.25 on
    a random image, like a busy frame). ``width`` scales the compute. ``input_hw`` must be
    multiples of 8."""
    h, w = int(input_hw[0]), int(input_hw[1])
    if h % 8 or w % 8:
        raise ValueError(f"input_hw must be multiples of 8, got {input_hw}")
    names = list(names) if names is not None else [f"class{i}" for i in range(nc)]
    if len(names) != nc:
        raise ValueError(f"expected {nc} names, got {len(names)}")
    rng = np.random.default_rng(seed)
    inits = []
    nodes = []
    chans = [3, width, width * 2, width * 4]
    x = "images"
    for i in range(3):
        wname, bname = f"conv{i}_w", f"conv{i}_b"
        fan_in = chans[i] * 9
        weights = rng.standard_normal((chans[i + 1], chans[i], 3, 3)) / np.sqrt(fan_in)
        inits.append(_array(weights.astype(np.float32), wname))
        inits.append(_array(np.zeros(chans[i + 1], np.float32), bname))
        nodes.append(helper.make_node("Conv", [x, wname, bname], [f"c{i}"], kernel_shape=[3, 3],
                                      strides=[2, 2], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"c{i}"], [f"r{i}"]))
        x = f"r{i}"
    out_c = 4 + nc
    head_b = np.zeros(out_c, np.float32)
    head_b[4:] = score_bias
    head_w = rng.standard_normal((out_c, chans[3], 1, 1)) / np.sqrt(chans[3])
    head_w[4:] *= score_gain  # spread the class logits like a trained head's
    inits.append(_array(head_w.astype(np.float32), "head_w"))
    inits.append(_array(head_b, "head_b"))
    n_anchors = (h // 8) * (w // 8)
    scale = np.ones((1, out_c, 1), np.float32)
    scale[0, :4, 0] = [w, h, w / 4.0, h / 4.0]
    inits.append(_array(scale, "scale"))
    inits.append(_array(np.array([1, out_c, n_anchors], np.int64), "out_shape"))
    nodes += [
        helper.make_node("Conv", [x, "head_w", "head_b"], ["head"], kernel_shape=[1, 1]),
        helper.make_node("Reshape", ["head", "out_shape"], ["flat"]),
        helper.make_node("Sigmoid", ["flat"], ["sig"]),
        helper.make_node("Mul", ["sig", "scale"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes,
        "random_conv_yolo",
        [_input_info(input_hw, False)],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, out_c, n_anchors])],
        initializer=inits,
    )
    return _finish(graph, path, default_meta(names, input_hw))


def write_corrupt_model(path: Union[str, Path]) -> Path:
    """Write bytes that are not an ONNX model (for load-error tests)."""
    path = Path(path)
    path.write_bytes(b"this is not an onnx model\x00\x01\x02" * 8)
    return path
