"""quant_fidelity's command line (the comparison itself is tested with real int8 files in
test_quantize.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")

from detectors.training.quant_fidelity import main  # noqa: E402
from tests.detectors.onnx_builders import build_random_conv_yolo  # noqa: E402


def test_a_folder_wholly_taken_by_the_calibration_draw_is_an_error_not_a_perfect_f1(tmp_path, capsys):
    # 12 images: quantize's default draw (64) calibrates on all of them, so none is left to compare
    # on; "F1 1.0000 (float 0, quantized 0)" over no image said the int8 file was perfect.
    images = tmp_path / "train" / "images"
    images.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(12):
        cv2.imwrite(str(images / f"im{i:02d}.png"), rng.integers(0, 255, (48, 64, 3), np.uint8))
    model = build_random_conv_yolo(tmp_path / "m.onnx", input_hw=(64, 64))
    with pytest.raises(SystemExit) as exc:
        main(["--float", str(model), "--quantized", str(model), "--images", str(tmp_path / "train"), "--n", "4"])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert "no images to compare on" in err and str(tmp_path / "train") in err and "F1" not in err


def test_a_model_whose_tensors_change_size_per_image_is_a_quantize_error_naming_the_nms(tmp_path, monkeypatch):
    # onnxruntime's percentile calibration stacks every tensor over the images and fails with a
    # ValueError on an export with nms=True (the tensors after its NMS change size per image);
    # quantize says what the model holds and what to do instead of a traceback
    import onnx
    import onnxruntime.quantization as ortq
    from onnx import TensorProto, helper

    from detectors.training.quantize import QuantizeError, quantize_model

    path = build_random_conv_yolo(tmp_path / "m.onnx", input_hw=(64, 64))
    m = onnx.load(str(path))
    m.graph.initializer.extend([
        onnx.numpy_helper.from_array(np.zeros((1, 4, 4), np.float32), "nms_boxes"),
        onnx.numpy_helper.from_array(np.zeros((1, 1, 4), np.float32), "nms_scores")])
    m.graph.node.append(helper.make_node("NonMaxSuppression", ["nms_boxes", "nms_scores"], ["kept"], name="/nms"))
    m.graph.output.append(helper.make_tensor_value_info("kept", TensorProto.INT64, [None, 3]))
    onnx.save(m, str(path))
    images = tmp_path / "calib"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), np.full((64, 64, 3), 90, np.uint8))

    def stacking_fails(*_args, **_kwargs):
        np.asarray([np.zeros(3), np.zeros(5)], dtype=np.float32)  # what the calibrator does with them

    monkeypatch.setattr(ortq, "quantize_static", stacking_fails)
    with pytest.raises(QuantizeError) as exc:
        quantize_model(path, tmp_path / "q.onnx", [images / "a.png"])
    msg = str(exc.value)
    assert str(path) in msg and "nms=True" in msg and "export without it" in msg
