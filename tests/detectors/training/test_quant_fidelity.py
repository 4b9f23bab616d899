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
