"""Which nodes quantize keeps float in another exporter's file (no torch needed: the graphs are
built with onnx.helper in the shape the exporters write)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from detectors.training.quantize import decode_nodes  # noqa: E402


def _nms_export_graph(prefix: str):
    """A stem convolution and two head convolutions (box, class), then the decoding (a sigmoid
    and a concatenation), under ``prefix`` as Ultralytics names them; the NMS part outside it."""
    w = lambda name, shape: numpy_helper.from_array(np.ones(shape, np.float32), name)  # noqa: E731
    nodes = [
        helper.make_node("Conv", ["images", "w0"], ["c0"], name=f"{prefix}model.0/conv/Conv", kernel_shape=[3, 3],
                         pads=[1, 1, 1, 1]),
        helper.make_node("Conv", ["c0", "wb"], ["box"], name=f"{prefix}model.1/cv2/Conv", kernel_shape=[1, 1]),
        helper.make_node("Conv", ["c0", "wc"], ["cls"], name=f"{prefix}model.1/cv3/Conv", kernel_shape=[1, 1]),
        helper.make_node("Sigmoid", ["cls"], ["score"], name=f"{prefix}model.1/Sigmoid"),
        helper.make_node("Concat", ["box", "score"], ["decoded"], name=f"{prefix}model.1/Concat", axis=1),
        helper.make_node("Transpose", ["decoded"], ["output0"], name="/Transpose", perm=[0, 2, 3, 1]),
    ]
    graph = helper.make_graph(
        nodes, "nms_export", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 8, 8, 6])],
        initializer=[w("w0", (4, 3, 3, 3)), w("wb", (4, 4, 1, 1)), w("wc", (2, 4, 1, 1))])
    return graph


def test_an_ultralytics_nms_export_keeps_its_decoding_float():
    # nms=True wraps the model: every node of it is named /model/model.N/..., as this project's
    # exporter names its network /model/...; its decoding there was quantized, and the int8 file
    # found nothing (F1 0 against the float model).
    keep = set(decode_nodes(_nms_export_graph("/model/"), Path("yolo11n_nms.onnx")))
    assert {"/model/model.1/Sigmoid", "/model/model.1/Concat", "/Transpose"} <= keep
    assert not keep & {"/model/model.0/conv/Conv", "/model/model.1/cv2/Conv", "/model/model.1/cv3/Conv"}
    # the plain export (/model.N/...) is read by the same structure
    assert {"/model.1/Sigmoid", "/model.1/Concat"} <= set(decode_nodes(_nms_export_graph("/"), Path("m.onnx")))
