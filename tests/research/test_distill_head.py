"""The separable head (ModelConfig.head_sep) and distilling a trained head into it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from detectors.training.export import export_onnx  # noqa: E402
from detectors.training.model import ConvBNAct, Detector, ModelConfig  # noqa: E402
from detectors.training.train import ModelEMA, init_from  # noqa: E402
from research.distill_head import (calibrate_head_bn, distill, distill_loss, main,  # noqa: E402
                                   save_checkpoint, student_from)

TINY = ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 1, 1, 1), reg_max=8, p2=True, p2_width=8,
                   p2_bins=4, act="relu")


def _macs(model: Detector, hw: tuple[int, int], prefix: str) -> int:
    total = 0

    def hook(mod, _inp, out):
        nonlocal total
        total += out.shape[2] * out.shape[3] * mod.out_channels * mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]

    hs = [m.register_forward_hook(hook) for n, m in model.named_modules()
          if isinstance(m, torch.nn.Conv2d) and n.startswith(prefix)]
    with torch.no_grad():
        model.eval()(torch.zeros(1, 3, *hw))
    for h in hs:
        h.remove()
    return total


def _varied_bn(model: Detector, seed: int) -> Detector:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.rand(n, generator=g) * 0.4 - 0.1)
    return model.eval()


def test_a_separable_head_is_depthwise_then_pointwise_and_exports_the_same_numbers(tmp_path: Path) -> None:
    cfg = ModelConfig(**{**TINY.to_dict(), "head_sep": True})
    torch.manual_seed(0)
    sep, full = Detector(cfg), Detector(TINY)
    # every 3x3 of the head branches is depthwise (one input channel per output) and followed by a 1x1
    for name, m in sep.named_modules():
        if name.startswith(("head.", "head2.")) and isinstance(m, ConvBNAct):
            k = m.conv.kernel_size[0]
            assert (k == 3 and m.conv.groups == m.conv.in_channels == m.conv.out_channels) or (k == 1 and m.conv.groups == 1)
    # the same maps, at a fraction of the head's multiply-adds; the trunk is untouched
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        a, b = sep.eval()(x), full.eval()(x)
    assert [t.shape for t in a] == [t.shape for t in b]
    hw = (128, 192)
    assert _macs(sep, hw, "head") < 0.5 * _macs(full, hw, "head")
    assert _macs(sep, hw, "s") == _macs(full, hw, "s")
    # grouped convolutions survive BatchNorm folding and the export: onnxruntime = torch's decode
    _varied_bn(sep, 3)
    with torch.no_grad():  # class scores near 0.5 (not the low prior), so their error shows
        for c in (*sep.head.cls, *sep.head2.cls):
            c[-1].bias.zero_()
    path = export_onnx(sep, tmp_path / "sep.onnx", (64, 96))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    xn = np.random.default_rng(2).random((1, 3, 64, 96), dtype=np.float32)
    (y,) = sess.run(None, {"images": xn})
    with torch.no_grad():
        ref = sep.decode(sep(torch.from_numpy(xn))).numpy()
    assert ref[:, 4:].std() > 0.01 and ref[:, :4].std() > 1.0
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-3)


def test_the_student_keeps_the_teachers_trunk_and_distillation_fits_its_head() -> None:
    torch.manual_seed(1)
    teacher = _varied_bn(Detector(TINY), 5)
    for p in teacher.parameters():
        p.requires_grad_(False)
    student = student_from(teacher, head_sep=True)
    assert student.cfg.head_sep and not teacher.cfg.head_sep
    g = torch.Generator().manual_seed(7)
    batches = [torch.rand(4, 3, 64, 96, generator=g) for _ in range(4)]
    with torch.no_grad():
        tf, sf = teacher.features(batches[0]), student.eval().features(batches[0])
    for t, s in zip(tf, sf):
        torch.testing.assert_close(s, t)  # the trunk is the teacher's

    def gap(model: Detector) -> float:
        """Mean |class probability difference| to the teacher on a batch not trained on."""
        x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(99))
        with torch.no_grad():
            t, s = teacher.decode(teacher(x)), model.eval().decode(model(x))
        return float((t[:, 4:] - s[:, 4:]).abs().mean())

    before = gap(student)
    losses = distill(teacher, student, (batches[i % 4] for i in range(10 ** 6)), lr=0.01, total_steps=150, log_every=0)
    calibrate_head_bn(teacher, student, iter(batches), 4)
    # the loss less its floor (the teacher against itself: its own entropy) shrinks
    with torch.no_grad():
        floor = float(np.mean([sum(distill_loss(o, o, student.cfg.level_bins))
                               for o in (teacher.head_branches(teacher.features(x)) for x in batches)]))
    assert len(losses) == 150 and np.mean(losses[-10:]) - floor < 0.3 * (np.mean(losses[:10]) - floor)
    assert gap(student) < 0.3 * before, (before, gap(student))
    # the trunk did not move
    with torch.no_grad():
        for t, s in zip(tf, student.eval().features(batches[0])):
            torch.testing.assert_close(s, t)


def test_the_loss_is_least_where_the_student_is_the_teacher() -> None:
    g = torch.Generator().manual_seed(0)
    t = [(torch.randn(2, 4 * 8, 5, 6, generator=g), torch.randn(2, 3, 5, 6, generator=g))]
    same = distill_loss(t, t, (8,))
    other = distill_loss([(tb + torch.randn(tb.shape, generator=g), tc + torch.randn(tc.shape, generator=g))
                          for tb, tc in t], t, (8,))
    assert other[0] > same[0] and other[1] > same[1]


def test_init_from_takes_a_distilled_checkpoint_and_refuses_a_full_head_for_a_separable_model(tmp_path: Path) -> None:
    torch.manual_seed(2)
    teacher = _varied_bn(Detector(TINY), 6)
    student = student_from(teacher, head_sep=True)
    path = tmp_path / "d.pt"
    save_checkpoint(student.eval(), path, {"steps": 0})
    model = Detector(student.cfg)
    assert init_from(model, ModelEMA(model), path) == []
    for k, v in student.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v)
    # a checkpoint with the full head is another network for a separable model
    full = tmp_path / "full.pt"
    save_checkpoint(teacher, full, {})
    with pytest.raises(SystemExit, match="not the same network"):
        init_from(model, ModelEMA(model), full)


def test_the_cli_refuses_a_head_that_is_the_teachers(tmp_path: Path) -> None:
    ck = tmp_path / "t.pt"
    save_checkpoint(Detector(TINY), ck, {})
    with pytest.raises(SystemExit, match="the new head is the teacher's"):
        main(["--teacher", str(ck), "--out", str(tmp_path / "o.pt"), "--real", str(tmp_path / "none"),
              "--synth", str(tmp_path / "none")])
    with pytest.raises(SystemExit):
        main(["--teacher", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o.pt")])
