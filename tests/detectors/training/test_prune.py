"""Structured pruning of a wider or deeper checkpoint into a smaller network (a warm start)."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from detectors.training.model import ConvBNAct, Detector, ModelConfig  # noqa: E402
from detectors.training.prune import layer_spec, prune_state  # noqa: E402
from detectors.training.train import ModelEMA, init_from  # noqa: E402

OLD = ModelConfig(nc=3, widths=(8, 16, 32, 48, 64), depths=(1, 2, 2, 1), reg_max=8, act="relu",
                  p2=True, p2_width=8, p2_bins=4)
NEW = ModelConfig(nc=3, widths=(8, 12, 24, 32, 48), depths=(1, 2, 2, 1), reg_max=8, act="relu",
                  p2=True, p2_width=6, p2_bins=4, head_widths=(16, 8, 16, 12, 16, 8))


def _old_model_with_dead_channels(seed: int, old_cfg: ModelConfig = OLD,
                                  new_cfg: ModelConfig = NEW) -> tuple[Detector, dict[str, torch.Tensor]]:
    """OLD with random BatchNorms, and in every space NEW narrows exactly as many channels dead
    (scale and shift 0 in every layer writing it) as NEW drops: the live ones are what NEW keeps."""
    torch.manual_seed(seed)
    old = Detector(old_cfg).eval()
    new = Detector(new_cfg)
    with torch.no_grad():
        bns = [m for m in old.modules() if isinstance(m, torch.nn.BatchNorm2d)]
        for m in bns:
            m.weight.uniform_(0.5, 1.5)
            m.bias.uniform_(-0.3, 0.3)
            m.momentum = 1.0  # running statistics = those of the next batch
        old.train()(torch.rand(4, 3, 64, 96, generator=torch.Generator().manual_seed(seed + 100)))
        old.eval()  # every layer normalised: a signal that reaches the outputs
    new_w = {s: w for ly in layer_spec(new) for s, w in ly.out + ly.ins}
    g = torch.Generator().manual_seed(seed)
    live = {}
    for ly in layer_spec(old):
        for s, w in ly.out:
            if s in new_w and new_w[s] < w and s not in live:
                live[s] = torch.sort(torch.randperm(w, generator=g)[:new_w[s]]).values
    mods = dict(old.named_modules())
    with torch.no_grad():
        for ly in layer_spec(old):
            if not ly.bn:
                continue
            bn = mods[ly.name].bn
            o = 0
            for s, w in ly.out:
                if s in live:
                    dead = torch.ones(w, dtype=torch.bool)
                    dead[live[s]] = False
                    bn.weight[o:o + w][dead] = 0.0
                    bn.bias[o:o + w][dead] = 0.0
                o += w
    return old, live


@pytest.mark.parametrize("sep", [False, True], ids=["full-head", "separable-head"])
def test_cutting_dead_channels_leaves_every_output_the_same(sep):
    old_cfg, new_cfg = (ModelConfig(**{**c.to_dict(), "head_sep": sep}) for c in (OLD, NEW))
    old, live = _old_model_with_dead_channels(0, old_cfg, new_cfg)
    new = Detector(new_cfg)
    state, cut = prune_state(old.state_dict(), old_cfg, new)
    assert set(cut) == set(live)
    assert {"p2", "p3", "p4", "p5", "s2.1.b", "sppf", "p2.sum", "head.cls1.0"} <= set(cut)
    missing, unexpected = new.load_state_dict(state, strict=True), None
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = old(x)
        got = new.eval()(x)
    assert len(want) == len(got) == 4
    for w, g in zip(want, got):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)
    # the check has teeth: keeping other channels than the live ones changes the outputs
    state2 = dict(state)
    state2["s4.0.conv.weight"] = old.state_dict()["s4.0.conv.weight"][:32][:, :24].clone()
    new.load_state_dict(state2)
    with torch.no_grad():
        assert (new.eval()(x)[2] - want[2]).abs().max() > 0.05


def test_fewer_bottlenecks_keep_the_first_ones_and_every_shape_fits():
    torch.manual_seed(2)
    old = Detector(ModelConfig(**{**OLD.to_dict(), "depths": (1, 2, 2, 2)}))
    new_cfg = ModelConfig(**{**NEW.to_dict(), "depths": (1, 1, 2, 1)})
    new = Detector(new_cfg)
    state, _ = prune_state(old.state_dict(), old.cfg, new)
    new.load_state_dict(state, strict=True)  # every layer, every shape
    # a layer whose spaces are not cut is carried over as it was
    torch.testing.assert_close(state["stem.conv.weight"], old.state_dict()["stem.conv.weight"])
    # s3.1 keeps its first bottleneck; its last conv reads [a, b, m0] of the checkpoint's [a, b, m0, m1]
    assert "s3.1.m.1.cv1.conv.weight" not in state
    assert state["s3.1.cv2.conv.weight"].shape == (24, 36, 1, 1)
    assert old.state_dict()["s3.1.cv2.conv.weight"].shape == (32, 64, 1, 1)


@pytest.mark.parametrize("sep", [False, True], ids=["full-head", "separable-head"])
def test_a_wider_network_is_refused_and_init_from_prunes_a_checkpoint(tmp_path: Path, sep):
    """init_from cuts every narrower space, head branches of either form included (the separable
    head's narrower branches too)."""
    old_cfg, new_cfg = (ModelConfig(**{**c.to_dict(), "head_sep": sep}) for c in (OLD, NEW))
    old, _ = _old_model_with_dead_channels(3, old_cfg, new_cfg)
    with pytest.raises(ValueError, match="can only be narrower"):
        prune_state(Detector(new_cfg).state_dict(), new_cfg, Detector(old_cfg))
    ck = tmp_path / "old.pt"
    torch.save({"model_cfg": old_cfg.to_dict(), "ema": old.state_dict(), "ema_updates": 5000}, str(ck))
    new = Detector(new_cfg)
    ema = ModelEMA(new)
    assert init_from(new, ema, ck) == []
    assert ema.updates == 0  # a cut network's EMA restarts its warm-up
    x = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        for w, g in zip(old(x), new.eval()(x)):
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)
    # the other way round: the narrow checkpoint cannot start the wide network
    torch.save({"model_cfg": new_cfg.to_dict(), "ema": new.state_dict(), "ema_updates": 0}, str(ck))
    with pytest.raises(SystemExit, match="can only be narrower"):
        init_from(Detector(old_cfg), ModelEMA(Detector(old_cfg)), ck)


@pytest.mark.parametrize("sep", [False, True], ids=["full-head", "separable-head"])
def test_init_from_cuts_a_narrower_head_on_the_same_trunk(tmp_path: Path, sep):
    """Only the head branches narrower, trunk widths and depths the checkpoint's: still cut to
    the strongest channels (the same outputs when the dropped ones are dead)."""
    old_cfg = ModelConfig(**{**OLD.to_dict(), "head_sep": sep})
    new_cfg = ModelConfig(**{**old_cfg.to_dict(), "head_widths": (16, 8, 16, 12, 16, 8)})
    old, live = _old_model_with_dead_channels(5, old_cfg, new_cfg)
    assert live and all(s.startswith("head.") for s in live)
    ck = tmp_path / "old.pt"
    torch.save({"model_cfg": old_cfg.to_dict(), "ema": old.state_dict(), "ema_updates": 5000}, str(ck))
    new = Detector(new_cfg)
    ema = ModelEMA(new)
    assert init_from(new, ema, ck) == []
    assert ema.updates == 0
    x = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        for w, g in zip(old(x), new.eval()(x)):
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("change, message", [
    ({"head_sep": True}, "head_sep is False in the checkpoint, True in the model .distill_head"),
    ({"nc": 5}, "nc is 3 in the checkpoint, 5 in the model"),
    ({"reg_max": 16}, "reg_max is 8 in the checkpoint, 16 in the model"),
    ({"p2": False}, "stride-4 level .p2. the model lacks"),
    ({"p2_bins": 8}, "4 DFL bins in the checkpoint, 8 in the model"),
    ({"p2_width": 0}, "thin .p2_width 8. in the checkpoint, full .p2_width 0. in the model"),
])
def test_init_from_names_what_no_cut_can_bridge(tmp_path: Path, change, message):
    ck = tmp_path / "old.pt"
    torch.save({"model_cfg": OLD.to_dict(), "ema": Detector(OLD).state_dict(), "ema_updates": 5}, str(ck))
    model = Detector(ModelConfig(**{**OLD.to_dict(), **change}))
    with pytest.raises(SystemExit, match=f"old.pt: not the same network \\(.*{message}"):
        init_from(model, ModelEMA(model), ck)


def test_a_separable_checkpoint_is_refused_for_a_full_head_and_a_shallower_model_restarts_the_ema(tmp_path: Path):
    sep = ModelConfig(**{**OLD.to_dict(), "head_sep": True})
    ck = tmp_path / "sep.pt"
    torch.save({"model_cfg": sep.to_dict(), "ema": Detector(sep).state_dict(), "ema_updates": 5}, str(ck))
    with pytest.raises(SystemExit, match="head_sep is True in the checkpoint, False in the model"):
        init_from(Detector(OLD), ModelEMA(Detector(OLD)), ck)
    # model_cfg that does not describe the weights (a full head claimed, the weights separable)
    bad = tmp_path / "bad.pt"
    torch.save({"model_cfg": OLD.to_dict(), "ema": Detector(sep).state_dict(), "ema_updates": 5}, str(bad))
    with pytest.raises(SystemExit, match="bad.pt: its model_cfg does not match its weights"):
        init_from(Detector(OLD), ModelEMA(Detector(OLD)), bad)
    # fewer bottlenecks at the same widths: a cut network, whose EMA starts over
    deep = Detector(ModelConfig(**{**OLD.to_dict(), "depths": (1, 2, 2, 2)}))
    torch.save({"model_cfg": deep.cfg.to_dict(), "ema": deep.state_dict(), "ema_updates": 5000}, str(ck))
    shallow = Detector(OLD)
    ema = ModelEMA(shallow)
    assert init_from(shallow, ema, ck) == []
    assert ema.updates == 0
    # the same network: every weight as it was, the EMA's count kept
    torch.save({"model_cfg": OLD.to_dict(), "ema": shallow.state_dict(), "ema_updates": 777}, str(ck))
    again = Detector(OLD)
    ema = ModelEMA(again)
    assert init_from(again, ema, ck) == [] and ema.updates == 777
    for k, v in shallow.state_dict().items():
        torch.testing.assert_close(again.state_dict()[k], v, rtol=0, atol=0)
