"""The detector graph, its decode and the ONNX export (layout, metadata, numbers)."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from detectors.training.export import export_onnx  # noqa: E402
from detectors.training.model import (C2f, Detector, ExportWrapper, ModelConfig, decode_branches,  # noqa: E402
                                      export_form)

TINY = ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 1, 1, 1), reg_max=8)


def _force_box_bins(model: Detector, bins_ltrb: tuple[int, int, int, int]) -> None:
    """Make every cell predict exactly ``bins_ltrb`` (in stride units) and class logits 0, 2, -2."""
    heads = [model.head] + ([model.head2] if model.cfg.p2 else [])
    with torch.no_grad():
        for box, cls in ((b, c) for h in heads for b, c in zip(h.box, h.cls)):
            rm = box[-1].out_channels // 4  # the level's bins
            box[-1].weight.zero_()
            bias = torch.full((4, rm), -50.0)
            for side, b in enumerate(bins_ltrb):
                bias[side, b] = 50.0
            box[-1].bias.copy_(bias.view(-1))
            cls[-1].weight.zero_()
            cls[-1].bias.copy_(torch.tensor([0.0, 2.0, -2.0]))


@pytest.mark.parametrize("form", ["decode", "export"])
@pytest.mark.parametrize("p2", [False, True, "thin"], ids=["p3-p5", "p2-p5", "thin-p2-6-bins"])
@pytest.mark.parametrize("size_hw", [(64, 64), (64, 96)])
def test_decode_known_distances(size_hw: tuple[int, int], p2, form: str) -> None:
    torch.manual_seed(0)
    extra = {"p2": True, "p2_width": 8, "p2_bins": 6} if p2 == "thin" else {"p2": p2}
    model = Detector(ModelConfig(**{**TINY.to_dict(), **extra})).eval()
    _force_box_bins(model, (2, 3, 4, 5))
    x = torch.rand(1, 3, *size_hw)
    with torch.no_grad():
        raw = model.decode(model(x)) if form == "decode" else ExportWrapper(model)(x)
        out = raw[0].numpy()  # 4+nc, N
    h, w = size_hw
    cells = [(s, h // s, w // s) for s in ((4, 8, 16, 32) if p2 else (8, 16, 32))]
    assert out.shape == (7, sum(gh * gw for _, gh, gw in cells))
    # independent expectation: cell centres, l=2s t=3s r=4s b=5s
    exp = []
    for s, gh, gw in cells:
        for iy in range(gh):
            for ix in range(gw):
                ax, ay = (ix + 0.5) * s, (iy + 0.5) * s
                exp.append((ax + (4 - 2) * s / 2, ay + (5 - 3) * s / 2, 6 * s, 8 * s))
    np.testing.assert_allclose(out[:4].T, np.array(exp), rtol=1e-5, atol=1e-3)
    sig = 1 / (1 + np.exp(-np.array([0.0, 2.0, -2.0])))
    np.testing.assert_allclose(out[4:].T, np.broadcast_to(sig, (out.shape[1], 3)), rtol=1e-5)


def test_export_decoding_matches_the_reference_form_on_wild_logits() -> None:
    """The export's channels-first decoding gives :meth:`Detector.decode`'s numbers, also where
    softmax needs its shift: logits in the hundreds, one side far below another, ties."""
    cfg = ModelConfig(**{**TINY.to_dict(), "p2": True, "p2_width": 8, "p2_bins": 4})
    model = Detector(cfg).eval()
    g = torch.Generator().manual_seed(7)
    maps = []
    for k, (h, w) in zip(cfg.level_bins, ((16, 24), (8, 12), (4, 6), (2, 3))):
        box = torch.randn(1, 4 * k, h, w, generator=g) * 30.0
        box[:, :k] += 400.0  # left side far above the others: a shared shift would flush them
        box[:, 2 * k:3 * k, 0, 0] = -300.0  # right side all equal at one cell: its middle bin
        maps.append(torch.cat((box, torch.randn(1, cfg.nc, h, w, generator=g) * 5.0), 1))
    ref = model.decode(maps)
    got = decode_branches([(m[:, :-cfg.nc], m[:, -cfg.nc:]) for m in maps], cfg.strides, cfg.level_bins)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-4)
    # the tied cell: r = (k-1)/2 cells at stride 4, so xc - anchor = (r - l)/2 * 4
    l0 = float((maps[0][0, :4, 0, 0].softmax(0) * torch.arange(4.0)).sum())
    assert float(got[0, 0, 0]) == pytest.approx(2.0 + ((4 - 1) / 2 - l0) / 2 * 4, abs=1e-4)


def _random_batchnorm(model: Detector, seed: int) -> Detector:
    """Running statistics and affine terms far from identity, so folding them is tested."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(n, generator=g) * 2.0 + 0.2)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.rand(n, generator=g) * 0.6 - 0.3)
    return model.eval()


@pytest.mark.parametrize("p2", [False, True, "thin"], ids=["p3-p5", "p2-p5", "thin-p2"])
def test_the_export_form_gives_the_same_maps(p2) -> None:
    """The export's form of the network (BatchNorm folded; a C2f's first 1x1 convolution split,
    its upsampled input's part run at low resolution before the nearest upsampling; every C2f's
    last convolution as a sum over its parts instead of over a Concat) computes what the
    training graph does."""
    torch.manual_seed(3)
    extra = {"p2": True, "p2_width": 8, "p2_bins": 4} if p2 == "thin" else {"p2": p2}
    model = _random_batchnorm(Detector(ModelConfig(**{**TINY.to_dict(), **extra, "act": "relu"})), 4)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        ref = model.branches(x)
        with export_form(model):
            late = model.branches(x)
        assert not any(m.export_form for m in model.modules() if isinstance(m, C2f))  # restored
        assert len(ref) == len(late) == (4 if p2 else 3)
        for (rb, rc), (lb, lc) in zip(ref, late):
            assert rb.std() > 0.01 and rc.std() > 0.01  # varied numbers, not constants
            torch.testing.assert_close(lb, rb, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(lc, rc, rtol=1e-4, atol=1e-4)
        # folding uses the running statistics: training mode is refused, not silently wrong
        model.train()
        with pytest.raises(RuntimeError, match="eval mode only"):
            with export_form(model):
                pass


def test_export_layout_and_metadata(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = Detector(TINY)
    path = export_onnx(model, tmp_path / "m.onnx", (64, 96), names=("tomato", "label", "box"))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert sess.get_inputs()[0].shape == [1, 3, 64, 96]
    x = np.random.default_rng(0).random((1, 3, 64, 96), dtype=np.float32)
    (y,) = sess.run(None, {sess.get_inputs()[0].name: x})
    n = sum((64 // s) * (96 // s) for s in (8, 16, 32))
    assert y.shape == (1, 7, n)
    with torch.no_grad():
        ref = model.eval().decode(model(torch.from_numpy(x))).numpy()
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-3)
    assert ((y[0, 4:] >= 0) & (y[0, 4:] <= 1)).all()
    meta = sess.get_modelmeta().custom_metadata_map
    assert ast.literal_eval(meta["names"]) == {0: "tomato", 1: "label", 2: "box"}
    assert ast.literal_eval(meta["imgsz"]) == [64, 96]
    assert ast.literal_eval(meta["stride"]) == 32
    assert meta["task"] == "detect"
    for key in ("version", "license", "description", "date"):
        assert meta[key]
    assert ModelConfig.from_dict(json.loads(meta["model_cfg"])) == TINY  # what from_onnx rebuilds


@pytest.mark.parametrize("reference_decode", [False, True], ids=["channels-first", "reference-form"])
def test_both_export_forms_of_a_stride4_4bin_model_give_the_decode_numbers(tmp_path: Path,
                                                                            reference_decode: bool) -> None:
    torch.manual_seed(5)
    model = Detector(ModelConfig(**{**TINY.to_dict(), "p2": True, "p2_width": 8, "p2_bins": 4})).eval()
    path = export_onnx(model, tmp_path / "m.onnx", (64, 96), reference_decode=reference_decode)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).random((1, 3, 64, 96), dtype=np.float32)
    (y,) = sess.run(None, {"images": x})
    with torch.no_grad():
        ref = model.decode(model(torch.from_numpy(x))).numpy()
    assert y.shape == ref.shape == (1, 7, sum((64 // s) * (96 // s) for s in (4, 8, 16, 32)))
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-3)
    # the benchmark's reference keeps the bins-last softmax; ours has none and no transposes
    graph = onnx.load(str(path)).graph
    ops = {n.op_type for n in graph.node}
    # ours: no Concat inside a C2f block (its last convolution is a sum over the parts), the
    # neck's two joins and SPPF's remain; the reference keeps the training graph's Concats
    concats = sorted(n.name for n in graph.node if n.op_type == "Concat" and n.name.startswith("/model/"))
    if reference_decode:
        assert "/model/s2/s2.1/Concat" in concats and len(concats) > 3
    else:
        assert concats == ["/model/Concat", "/model/Concat_1", "/model/s5/s5.2/Concat"]
    assert ({"Softmax", "Transpose"} <= ops) == reference_decode
    assert reference_decode or not ops & {"Softmax", "Transpose"}


def test_export_rejects_bad_size(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="multiples of 32"):
        export_onnx(Detector(TINY), tmp_path / "m.onnx", (60, 64), names=("a", "b", "c"))


def test_a_p2_model_warm_starts_from_one_without_and_the_runtime_reads_its_export(tmp_path: Path) -> None:
    from detectors.yolo import YoloDetector

    torch.manual_seed(3)
    old = Detector(TINY).eval()
    new = Detector(ModelConfig(**{**TINY.to_dict(), "p2": True})).eval()
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert not unexpected
    assert missing and all(k.startswith(("up2.", "head2.")) for k in missing)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        old_maps, new_maps = old(x), new(x)
    assert len(new_maps) == 4 and new_maps[0].shape[-2:] == (16, 24)  # stride 4
    for a, b in zip(old_maps, new_maps[1:]):  # strides 8-32 unchanged by the new branch
        torch.testing.assert_close(a, b)
    path = export_onnx(new, tmp_path / "p2.onnx", (64, 96), names=("tomato", "label", "box"))
    det = YoloDetector(path, threads=1, confidence=0.0001, max_detections=5000)
    n = sum((64 // s) * (96 // s) for s in (4, 8, 16, 32))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert sess.get_outputs()[0].shape == [1, 7, n]
    assert det.input_hw == (64, 96) and det.layout.value == "v8"
    got = det.detect(np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8))
    assert len(got) > 0


def test_head_widths_per_level_and_their_errors() -> None:
    m = Detector(ModelConfig(**{**TINY.to_dict(), "head_widths": (12, 6, 16, 8, 20, 10)}))
    assert [(b[0].conv.out_channels, c[0].conv.out_channels) for b, c in zip(m.head.box, m.head.cls)] == \
        [(12, 6), (16, 8), (20, 10)]
    assert ModelConfig.from_dict(m.cfg.to_dict()).head_widths == (12, 6, 16, 8, 20, 10)
    assert ModelConfig.from_dict({k: v for k, v in TINY.to_dict().items() if k != "head_widths"}).head_widths == ()
    for bad in ((12, 6, 16), (12, 0, 16, 8, 20, 10)):
        with pytest.raises(ValueError, match="positive \\(box, class\\) pair for each of the 3 levels"):
            Detector(ModelConfig(**{**TINY.to_dict(), "head_widths": bad}))
