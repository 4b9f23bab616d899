"""Structured pruning: the weights of a wider (or deeper) :class:`Detector` cut to a narrower one,
as a warm start for fine-tuning (``train --init-weights`` with smaller ``--widths`` / ``--depths``).

The network's channels live in *spaces*: the output of a layer and every input that reads it
(a stage's output feeds the next stage and the neck's Concats; a residual bottleneck adds its
output into the space of its input; the stride-4 branch adds two 1x1 outputs). A space is cut
as a whole: it keeps the channels of largest summed |BatchNorm scale| over the layers that
write it (a channel whose scale and shift are 0 is 0 after the ReLU and reaches nothing, so
cutting such channels leaves the outputs unchanged), and every layer keeps the rows of the
output channels and the columns of the input channels that survive. Fewer C2f bottlenecks keep
the first ones. Layers the checkpoint lacks (a stride-4 branch it never had) are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from detectors.training.model import Detector, ModelConfig

Part = tuple[str, int]  # (space, width)


@dataclass(frozen=True)
class Layer:
    name: str            # module path: ``name.conv.weight`` / ``name.bn.*`` or ``name.weight`` / ``name.bias``
    out: tuple[Part, ...]
    ins: tuple[Part, ...]
    bn: bool = True      # ConvBNAct (False: a plain output convolution with a bias)
    depthwise: bool = False  # one input channel per output (ins = out): the weight's rows only


def layer_spec(model: Detector) -> list[Layer]:
    """Every convolution of ``model`` with the spaces of its output and input channels, in order."""
    cfg = model.cfg
    w0, w1, w2, w3, w4 = cfg.widths
    d1, d2, d3, d4 = cfg.depths
    n = max(1, d4)
    spec: list[Layer] = []

    def conv(name, out, ins, bn=True, depthwise=False):
        spec.append(Layer(name, tuple(out), tuple(ins), bn, depthwise))

    def c2f(prefix, ins, out, c_out, reps, shortcut):
        c = c_out // 2
        a, b = (f"{prefix}.a", c), (f"{prefix}.b", c)
        conv(f"{prefix}.cv1", [a, b], ins)
        parts, prev = [a, b], b
        for i in range(reps):
            h = (f"{prefix}.m{i}.h", c)
            conv(f"{prefix}.m.{i}.cv1", [h], [prev])
            o = b if shortcut else (f"{prefix}.m{i}.o", c)  # a residual adds into its input's space
            conv(f"{prefix}.m.{i}.cv2", [o], [h])
            parts.append(o)
            prev = o
        conv(f"{prefix}.cv2", [out], parts)

    conv("stem", [("p1", w0)], [("image", 3)])
    conv("s2.0", [("s2.in", w1)], [("p1", w0)])
    c2f("s2.1", [("s2.in", w1)], ("p2", w1), w1, d1, True)
    conv("s3.0", [("s3.in", w2)], [("p2", w1)])
    c2f("s3.1", [("s3.in", w2)], ("p3", w2), w2, d2, True)
    conv("s4.0", [("s4.in", w3)], [("p3", w2)])
    c2f("s4.1", [("s4.in", w3)], ("p4", w3), w3, d3, True)
    conv("s5.0", [("s5.in", w4)], [("p4", w3)])
    c2f("s5.1", [("s5.in", w4)], ("s5.c2f", w4), w4, d4, True)
    m = ("sppf", w4 // 2)
    conv("s5.2.cv1", [m], [("s5.c2f", w4)])
    conv("s5.2.cv2", [("p5", w4)], [m, m, m, m])  # x and its three max-pools: channel-wise
    c2f("up4", [("p5", w4), ("p4", w3)], ("u4", w3), w3, n, False)
    c2f("up3", [("u4", w3), ("p3", w2)], ("n3", w2), w2, n, False)
    conv("down3", [("d3", w2)], [("n3", w2)])
    c2f("out4", [("d3", w2), ("u4", w3)], ("n4", w3), w3, n, False)
    conv("down4", [("d4", w3)], [("n4", w3)])
    c2f("out5", [("d4", w3), ("p5", w4)], ("n5", w4), w4, n, False)

    def head(prefix, feats, bins):
        for k, feat in enumerate(feats):
            for branch, fixed in (("box", 4 * bins[k]), ("cls", cfg.nc)):
                seq = getattr(getattr(model, prefix), branch)[k]
                name = f"{prefix}.{branch}.{k}"
                cw = seq[-2].conv.out_channels
                s0, s1 = (f"{prefix}.{branch}{k}.0", cw), (f"{prefix}.{branch}{k}.1", cw)
                if cfg.head_sep:  # depthwise 3x3 (channel for channel), 1x1, twice
                    conv(f"{name}.0", [feat], [feat], depthwise=True)
                    conv(f"{name}.1", [s0], [feat])
                    conv(f"{name}.2", [s0], [s0], depthwise=True)
                    conv(f"{name}.3", [s1], [s0])
                    conv(f"{name}.4", [(f"{prefix}.{branch}{k}.out", fixed)], [s1], bn=False)
                else:
                    conv(f"{name}.0", [s0], [feat])
                    conv(f"{name}.1", [s1], [s0])
                    conv(f"{name}.2", [(f"{prefix}.{branch}{k}.out", fixed)], [s1], bn=False)

    head("head", [("n3", w2), ("n4", w3), ("n5", w4)], cfg.level_bins[-3:])
    if cfg.p2 and cfg.p2_width:
        c = cfg.p2_width
        conv("lat2", [("p2.sum", c)], [("p2", w1)])
        conv("red3", [("p2.sum", c)], [("n3", w2)])  # added to lat2's output after the upsampling
        conv("fuse2", [("n2", c)], [("p2.sum", c)])
        head("head2", [("n2", c)], cfg.level_bins[:1])
    elif cfg.p2:
        c2f("up2", [("n3", w2), ("p2", w1)], ("n2", w1), w1, n, False)
        head("head2", [("n2", w1)], cfg.level_bins[:1])
    return spec


FIXED_SPACES = ("image",)  # and every head's output (``*.out``)


def _fixed(space: str) -> bool:
    return space in FIXED_SPACES or space.endswith(".out")


def _offsets(parts: tuple[Part, ...]) -> list[int]:
    out, o = [], 0
    for _, w in parts:
        out.append(o)
        o += w
    return out


def prune_state(state: dict, old_cfg: ModelConfig, model: Detector) -> tuple[dict, list[str]]:
    """``state`` (weights of a ``Detector(old_cfg)``, head widths as in the state) cut to
    ``model``'s widths and depths. Returns the new state (only the layers both networks have;
    the stride-4 branch's, when the checkpoint has none, are left out) and the spaces cut.
    Raises ValueError for what no cut can bridge: other classes or bins, another head form, a
    stride-4 level the model lacks or has in the other form."""
    _check_cuttable(old_cfg, model.cfg)
    old = Detector(_with_head_widths(old_cfg, state))
    old_spec = {ly.name: ly for ly in layer_spec(old)}
    new_spec = layer_spec(model)
    # summed |BatchNorm scale| of every space's channels, over the layers writing it
    importance: dict[str, torch.Tensor] = {}
    for ly in old_spec.values():
        # (a depthwise layer passes its input's channels on: the writers of that space rank them)
        g = state.get(f"{ly.name}.bn.weight") if ly.bn and not ly.depthwise else None
        if g is None:
            continue
        for (space, w), o in zip(ly.out, _offsets(ly.out)):
            importance[space] = importance.get(space, torch.zeros(w)) + g[o:o + w].abs().float()
    old_width = {s: w for ly in old_spec.values() for s, w in ly.out + ly.ins}
    keep: dict[str, torch.Tensor] = {}
    cut = []
    for ly in new_spec:
        for space, w in ly.out + ly.ins:
            if space in keep or space not in old_width:
                continue
            ow = old_width[space]
            if w > ow:
                raise ValueError(f"prune: {space} is {ow} channels wide in the checkpoint, {w} in the model: "
                                 f"a pruned start can only be narrower")
            if w == ow or _fixed(space):
                keep[space] = torch.arange(ow)
            else:
                keep[space] = torch.sort(torch.topk(importance[space], w).indices).values
                cut.append(space)
    out_state = {}
    for ly in new_spec:
        src = old_spec.get(ly.name)
        key_w = f"{ly.name}.conv.weight" if ly.bn else f"{ly.name}.weight"
        if src is None or key_w not in state:
            continue  # a layer the checkpoint does not have
        if len(ly.ins) > len(src.ins) or [s for s, _ in ly.ins] != [s for s, _ in src.ins[:len(ly.ins)]]:
            raise ValueError(f"prune: {ly.name} reads {[s for s, _ in ly.ins]}, the checkpoint's "
                             f"{[s for s, _ in src.ins]}")
        rows = torch.cat([o + keep[s] for (s, _), o in zip(src.out, _offsets(src.out))])
        cols = torch.cat([o + keep[s] for (s, _), o in zip(src.ins[:len(ly.ins)], _offsets(src.ins))])
        out_state[key_w] = (state[key_w][rows] if ly.depthwise else state[key_w][rows][:, cols]).clone()
        if ly.bn:
            for t in ("weight", "bias", "running_mean", "running_var"):
                out_state[f"{ly.name}.bn.{t}"] = state[f"{ly.name}.bn.{t}"][rows].clone()
            nbt = f"{ly.name}.bn.num_batches_tracked"
            if nbt in state:
                out_state[nbt] = state[nbt].clone()
        else:
            out_state[f"{ly.name}.bias"] = state[f"{ly.name}.bias"][rows].clone()
    return out_state, cut


def _check_cuttable(old: ModelConfig, new: ModelConfig) -> None:
    """ValueError when ``old``'s weights cannot be cut into ``new`` whatever the widths."""
    for field in ("nc", "reg_max", "head_sep"):
        a, b = getattr(old, field), getattr(new, field)
        if a != b:
            hint = " (distill_head gives a checkpoint a separable head)" if field == "head_sep" and b else ""
            raise ValueError(f"{field} is {a} in the checkpoint, {b} in the model{hint}")
    if old.p2 and not new.p2:
        raise ValueError("the checkpoint has a stride-4 level (p2) the model lacks")
    if old.p2 and new.p2 and bool(old.p2_width) != bool(new.p2_width):
        form = {True: "thin (p2_width {})", False: "full (p2_width 0)"}
        raise ValueError(f"the stride-4 level is {form[bool(old.p2_width)].format(old.p2_width)} in the "
                         f"checkpoint, {form[bool(new.p2_width)].format(new.p2_width)} in the model")
    if old.p2 and new.p2 and old.level_bins[0] != new.level_bins[0]:
        raise ValueError(f"the stride-4 level has {old.level_bins[0]} DFL bins in the checkpoint, "
                         f"{new.level_bins[0]} in the model")


def _with_head_widths(cfg: ModelConfig, state: dict) -> ModelConfig:
    """``cfg`` with the head widths the state's weights have (a checkpoint of a cut head)."""
    widths = []
    for k in range(3):
        for branch in ("box", "cls"):
            w = state.get(f"head.{branch}.{k}.{1 if cfg.head_sep else 0}.conv.weight")
            if w is None:
                return cfg
            widths.append(int(w.shape[0]))
    d = cfg.to_dict()
    d["head_widths"] = tuple(widths)
    return ModelConfig.from_dict(d)
