"""A trainable model recovered from an export (float and int8): the same network, and BatchNorm
statistics under which training mode starts where eval mode is."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from detectors.training.export import export_onnx  # noqa: E402
from detectors.training.model import Detector, ModelConfig  # noqa: E402
from detectors.training.quantize import quantize_model  # noqa: E402
from research.from_onnx import RecoverError, calibrate_batchnorm, main, recover_weights  # noqa: E402

from tests.detectors.training.calib_images import image_folder  # noqa: E402

# The shipped network's structure (stride-4 level, thin branch, 4 bins, ReLU, cut head) at toy widths
CFG = ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 2, 1, 1), reg_max=8, act="relu",
                  p2=True, p2_width=8, p2_bins=4, head_widths=(16, 8, 16, 16, 16, 16))
HW = (64, 96)


def _random_model(seed: int) -> Detector:
    torch.manual_seed(seed)
    model = Detector(CFG)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.3, 3.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    return model.eval()


def _images(seed: int, n: int = 6) -> torch.Tensor:
    return torch.rand(n, 3, *HW, generator=torch.Generator().manual_seed(seed))


def _run_onnx(path: Path, x: torch.Tensor) -> np.ndarray:
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.concatenate([s.run(None, {"images": x[i:i + 1].numpy()})[0] for i in range(len(x))])


def test_float_export_recovers_the_network_exactly(tmp_path):
    model = _random_model(0)
    path = export_onnx(model, tmp_path / "m.onnx", HW)
    rec, meta = recover_weights(path, CFG)
    assert meta["imgsz"] == repr(list(HW))
    x = _images(1)
    with torch.no_grad():
        want = [m.numpy() for m in model(x)]
        got = [m.numpy() for m in rec(x)]
    for w, g in zip(want, got):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=2e-4)
    # and through its own export: the same file's numbers
    np.testing.assert_allclose(_run_onnx(export_onnx(rec, tmp_path / "r.onnx", HW), x),
                               _run_onnx(path, x), rtol=1e-4, atol=2e-3)


def test_batchnorm_calibration_keeps_eval_and_matches_training_mode(tmp_path):
    rec, _ = recover_weights(export_onnx(_random_model(2), tmp_path / "m.onnx", HW), CFG)
    x = _images(3, 8)
    with torch.no_grad():
        before = [m.numpy() for m in rec.eval()(x)]
    calibrate_batchnorm(rec, x, batch=4)
    bns = [m for m in rec.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert all(not torch.allclose(b.running_var, torch.ones_like(b.running_var), atol=1e-2) for b in bns[:3])
    with torch.no_grad():
        after = [m.numpy() for m in rec.eval()(x)]
        # training mode normalises by the batch's own statistics: on the calibration batch
        # itself they are the running ones, so the output is the same network's
        momentum = [b.momentum for b in bns]
        for b in bns:
            b.momentum = 0.0  # leave the running statistics as they are
        train_out = [m.numpy() for m in rec.train()(x)]
        for b, mo in zip(bns, momentum):
            b.momentum = mo
    for a, b in zip(before, after):
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-3)
    for a, t in zip(before, train_out):
        np.testing.assert_allclose(t, a, rtol=1e-2, atol=2e-2)
    # without calibration, training mode is another network (what the calibration is for)
    rec2, _ = recover_weights(tmp_path / "m.onnx", CFG)
    with torch.no_grad():
        raw_train = [m.numpy() for m in rec2.train()(x)]
    assert max(np.abs(r - a).max() for r, a in zip(raw_train, before)) > 0.5


def test_int8_file_recovers_close_to_the_float_network(tmp_path):
    model = _random_model(4)
    fp = export_onnx(model, tmp_path / "m.onnx", HW)
    calib = image_folder(tmp_path / "calib", 12, seed=5)
    from detectors.training.quantize import calibration_images

    q = tmp_path / "q.onnx"
    quantize_model(fp, q, calibration_images([calib], 12))
    rec, _ = recover_weights(q, CFG)
    # weights: each layer within int8 rounding of the float network's (folded)
    from research.from_onnx import _effective, _layers

    want, got = _layers(model), _layers(rec)
    for name, m in want.items():
        w0 = _effective(m)[0].detach().numpy()
        w1 = _effective(got[name])[0].detach().numpy()
        step = np.abs(w0).reshape(len(w0), -1).max(1) / 127  # per output channel
        assert np.all(np.abs(w1 - w0) <= step[:, None, None, None] * 0.51 + 1e-6), name
        b0 = _effective(m)[1].detach().numpy()
        b1 = _effective(got[name])[1].detach().numpy()
        np.testing.assert_allclose(b1, b0, rtol=1e-2, atol=1e-3 if "stem" in name else 2e-2)


def test_another_network_is_refused(tmp_path):
    path = export_onnx(_random_model(6), tmp_path / "m.onnx", HW)
    other = ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 2, 1, 1), reg_max=8, act="relu",
                        p2=True, p2_width=8, p2_bins=4)  # the default (wider) head
    with pytest.raises(RecoverError, match="not an export of this network|matches no layer|has weights"):
        recover_weights(path, other)


def test_cli_writes_a_checkpoint_init_weights_takes(tmp_path, capsys):
    from detectors.training.train import ModelEMA, init_from

    model = _random_model(7)
    path = export_onnx(model, tmp_path / "m.onnx", HW, extra_metadata={"epochs": 20, "train_images": "5 real"})
    calib = image_folder(tmp_path / "calib", 6, seed=8)
    cfg_json = ('{"nc": 3, "widths": [8, 8, 16, 16, 32], "depths": [1, 2, 1, 1], "reg_max": 8, "act": "relu", '
                '"p2": true, "p2_width": 8, "p2_bins": 4, "head_widths": [16, 8, 16, 16, 16, 16]}')
    out = tmp_path / "rec.pt"
    assert main(["--onnx", str(path), "--config", cfg_json, "--calib", str(calib), "--calib-images", "6",
                 "--calib-size", "96", "--out", str(out)]) == 0
    fresh = Detector(CFG)
    ema = ModelEMA(fresh)
    assert init_from(fresh, ema, out) == []
    assert ema.updates == 0  # a recovered start is not an average worth keeping
    x = _images(9, 2)
    with torch.no_grad():
        for a, b in zip(model(x), fresh.eval()(x)):
            np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-3, atol=2e-3)
    assert main(["--onnx", str(path), "--config", "{not json", "--calib", str(calib), "--out", str(out)]) == 2
    assert main(["--onnx", str(path), "--config", '{"widths": [8, 8, 16, 16, 64]}', "--calib", str(calib),
                 "--out", str(out)]) == 2
    assert "from_onnx:" in capsys.readouterr().out
    # exports carry their network's configuration: no --config needed
    out2 = tmp_path / "rec2.pt"
    assert main(["--onnx", str(path), "--calib", str(calib), "--calib-images", "6", "--calib-size", "96",
                 "--out", str(out2)]) == 0
    assert torch.load(str(out2), weights_only=False)["model_cfg"] == CFG.to_dict()
    # exported again, the recovered weights keep the source file's training record
    from detectors.training.export import main as export_main

    again = tmp_path / "again.onnx"
    src_meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert export_main(["--weights", str(out2), "--imgsz", "64", "96", "--out", str(again)]) == 0
    meta = {p.key: p.value for p in onnx.load(str(again)).metadata_props}
    assert (meta["epochs"], meta["train_images"]) == ("20", "5 real")
    assert meta["weights"] == f"recovered by from_onnx from a file of {src_meta['date']}"
    # recovered again from that file: the chain is kept
    out3 = tmp_path / "rec3.pt"
    assert main(["--onnx", str(again), "--calib", str(calib), "--calib-images", "6", "--calib-size", "96",
                 "--out", str(out3)]) == 0
    assert export_main(["--weights", str(out3), "--imgsz", "64", "96", "--out", str(again)]) == 0
    meta3 = {p.key: p.value for p in onnx.load(str(again)).metadata_props}
    assert meta3["weights"] == f"recovered by from_onnx from a file of {meta['date']} ({meta['weights']})"
    assert meta3["epochs"] == "20"
    # a file without it (not written by our exporter), and no file at all
    import onnx as _onnx

    proto = _onnx.load(str(path))
    keep = [p for p in proto.metadata_props if p.key != "model_cfg"]
    del proto.metadata_props[:]
    proto.metadata_props.extend(keep)
    old = tmp_path / "old.onnx"
    _onnx.save(proto, str(old))
    assert main(["--onnx", str(old), "--calib", str(calib), "--out", str(out2)]) == 2
    assert "no model_cfg metadata" in capsys.readouterr().out
    assert main(["--onnx", str(tmp_path / "none.onnx"), "--config", "{}", "--calib", str(calib), "--out", str(out2)]) == 2
    assert "no such file" in capsys.readouterr().out
