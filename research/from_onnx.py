"""A trainable checkpoint from one of our ONNX exports (float or int8), for fine-tuning the
bundled model when its training checkpoint is not at hand.

    python -m research.from_onnx --onnx detectors/models/edgerange-n.onnx \
        --calib $CACHE/synth_code ../shared/data/tomato/train --out $CACHE/rec/recovered.pt

(``$CACHE``: any folder outside the repo.) The network's configuration comes from the file's
``model_cfg`` metadata (``detectors.training.export`` writes it) or ``--config`` (JSON of
``ModelConfig`` fields; the rest default), e.g. for a file without that metadata
``'{"p2": true, "p2_width": 16, "p2_bins": 4, "act": "relu", "widths": [16, 32, 64, 112, 160]}'``.

The export folds every BatchNorm into its convolution and rewrites some convolutions (the neck's
late upsampling splits a C2f's first convolution in two, the C2f's last one becomes one
convolution per part: ``export_form``), so the graph's weights are not the module's. They are
mapped back by exporting a probe: the same network with distinct random weights, exported the
same way; each of its Conv nodes is matched to the module (and the slice of its input channels)
whose folded weights it carries, and the node of the same name in the given file supplies that
slice. int8 weights and biases are dequantized (``DequantizeLinear``).

Every convolution + BatchNorm then gets BatchNorm statistics measured on ``--calib`` images
(letterboxed, the network run in eval mode), chosen so that eval mode computes exactly the
folded convolution while training-mode batches (normalised by their own statistics) start close
to it. The result is a checkpoint ``--init-weights`` accepts (EMA = weights, EMA warm-up restarts).
"""

from __future__ import annotations

import argparse
import ast
import json
import logging
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from torch import nn

from detectors.training.model import ConvBNAct, Detector, ModelConfig


class RecoverError(ValueError):
    """The ONNX file is not an export of the given network."""


def _constants(graph) -> dict[str, np.ndarray]:
    """Initializers, Constant outputs and Identity / DequantizeLinear of those, by tensor name."""
    from onnx import numpy_helper

    vals = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for n in graph.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    vals[n.output[0]] = numpy_helper.to_array(a.t)
    for n in graph.node:  # in topological order
        if n.op_type == "Identity" and n.input[0] in vals:  # the exporter's shared constants
            vals[n.output[0]] = vals[n.input[0]]
        elif n.op_type == "DequantizeLinear" and n.input[0] in vals:
            q = vals[n.input[0]].astype(np.float64)
            scale = vals[n.input[1]].astype(np.float64)
            zp = vals[n.input[2]].astype(np.float64) if len(n.input) > 2 and n.input[2] else 0.0
            axis = next((a.i for a in n.attribute if a.name == "axis"), 1)
            if np.ndim(scale) == 1 and q.ndim > 1:
                shape = [1] * q.ndim
                shape[axis] = -1
                scale = scale.reshape(shape)
                zp = np.reshape(zp, shape) if np.ndim(zp) == 1 else zp
            vals[n.output[0]] = ((q - zp) * scale).astype(np.float32)
    return vals


def conv_weights(model_proto) -> dict[str, tuple[np.ndarray, Optional[np.ndarray]]]:
    """``{node name: (weight, bias or None)}`` of the network's Conv nodes (those named
    ``/model/...``; the fixed decoding convolutions are left out)."""
    vals = _constants(model_proto.graph)
    out = {}
    for n in model_proto.graph.node:
        if n.op_type != "Conv" or not n.name.startswith("/model/"):
            continue
        if n.input[1] not in vals:
            raise RecoverError(f"Conv {n.name}: its weight is not a constant")
        bias = vals[n.input[2]] if len(n.input) > 2 and n.input[2] else None
        out[n.name] = (vals[n.input[1]], bias)
    return out


def _layers(model: Detector) -> dict[str, nn.Module]:
    """Every learnt convolution: ConvBNAct blocks and the heads' plain output convolutions."""
    out = {}
    for name, m in model.named_modules():
        if isinstance(m, ConvBNAct):
            out[name] = m
        elif isinstance(m, nn.Conv2d) and not any(name.startswith(k + ".") for k in out):
            out[name] = m
    return out


def _effective(m: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(m, ConvBNAct):
        return m.folded()
    return m.weight, m.bias


def _export(model: Detector, imgsz_hw: tuple[int, int]):
    import tempfile

    import onnx

    from detectors.training.export import export_onnx

    with tempfile.TemporaryDirectory(prefix="edgerange-from-onnx-") as tmp:
        path = export_onnx(model, Path(tmp) / "probe.onnx", imgsz_hw)
        return onnx.load(str(path))


def node_map(cfg: ModelConfig, imgsz_hw: tuple[int, int], seed: int = 0) -> dict[str, tuple[str, int, bool]]:
    """``{Conv node name: (layer name, first input channel, carries the bias)}`` for ``cfg``'s
    export at ``imgsz_hw``, from a probe with distinct random weights and BatchNorm statistics."""
    g = torch.Generator().manual_seed(seed)
    probe = Detector(cfg).eval()
    with torch.no_grad():
        for p in probe.parameters():
            p.copy_(torch.randn(p.shape, generator=g))
        for m in probe.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    layers = _layers(probe)
    eff = {k: tuple(t.detach().numpy() for t in _effective(m)) for k, m in layers.items()}
    out = {}
    for node, (w, b) in conv_weights(_export(probe, imgsz_hw)).items():
        found = None
        for name, (lw, lb) in eff.items():
            if lw.shape[0] != w.shape[0] or lw.shape[2:] != w.shape[2:] or lw.shape[1] < w.shape[1]:
                continue
            for off in range(lw.shape[1] - w.shape[1] + 1):
                if np.allclose(lw[:, off:off + w.shape[1]], w, rtol=1e-4, atol=1e-5):
                    found = (name, off)
                    break
            if found:
                break
        if found is None:
            raise RecoverError(f"probe export: Conv {node} matches no layer")
        has_bias = b is not None and bool(np.any(b != 0))
        if has_bias and not np.allclose(eff[found[0]][1], b, rtol=1e-4, atol=1e-5):
            raise RecoverError(f"probe export: Conv {node}'s bias is not {found[0]}'s")
        out[node] = (found[0], found[1], has_bias)
    return out


def recover_weights(onnx_path: Path, cfg: ModelConfig) -> tuple[Detector, dict]:
    """``cfg``'s network with every convolution set to the (dequantized, folded) weights of
    ``onnx_path``; BatchNorms are identities (mean 0, variance 1 - eps, scale 1, shift = the
    folded bias), so eval mode computes the file's network. Returns (model, metadata)."""
    import onnx

    proto = onnx.load(str(onnx_path))
    meta = {p.key: p.value for p in proto.metadata_props}
    try:
        h, w = ast.literal_eval(meta["imgsz"])
    except (KeyError, ValueError, SyntaxError, TypeError):
        raise RecoverError(f"{onnx_path}: no imgsz [H, W] in its metadata") from None
    mapping = node_map(cfg, (int(h), int(w)))
    weights = conv_weights(proto)
    if set(weights) != set(mapping):
        extra, missing = sorted(set(weights) - set(mapping)), sorted(set(mapping) - set(weights))
        raise RecoverError(f"{onnx_path}: not an export of this network (Conv nodes only in the file: "
                           f"{extra[:3]}, only in the network: {missing[:3]})")
    model = Detector(cfg).eval()
    layers = _layers(model)
    filled = {k: np.zeros(_effective(m)[0].shape[1], bool) for k, m in layers.items()}
    biased = dict.fromkeys(layers, False)
    new_w = {k: _effective(m)[0].detach().clone() for k, m in layers.items()}
    new_b = {k: torch.zeros(_effective(m)[0].shape[0]) for k, m in layers.items()}
    for node, (name, off, has_bias) in mapping.items():
        wt, bt = weights[node]
        target = new_w[name]
        if tuple(wt.shape) != (target.shape[0], wt.shape[1], *target.shape[2:]) or off + wt.shape[1] > target.shape[1]:
            raise RecoverError(f"{onnx_path}: Conv {node} has weights {tuple(wt.shape)}, the network "
                               f"{name} {tuple(target.shape)}")
        target[:, off:off + wt.shape[1]] = torch.from_numpy(np.array(wt, np.float32))
        filled[name][off:off + wt.shape[1]] = True
        if has_bias:
            if bt is None:
                raise RecoverError(f"{onnx_path}: Conv {node} has no bias")
            new_b[name] = torch.from_numpy(np.array(bt, np.float32))
            biased[name] = True
    for name, m in layers.items():
        if not filled[name].all() or not biased[name]:
            raise RecoverError(f"{onnx_path}: {name}'s weights or bias are not all in the file")
        with torch.no_grad():
            if isinstance(m, ConvBNAct):
                m.conv.weight.copy_(new_w[name])
                bn = m.bn
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
                bn.weight.fill_(1.0)
                bn.bias.copy_(new_b[name])
            else:
                m.weight.copy_(new_w[name])
                if m.bias is not None:
                    m.bias.copy_(new_b[name])
    return model, meta


def calibrate_batchnorm(model: Detector, images: torch.Tensor, batch: int = 8) -> None:
    """Per ConvBNAct, measure the mean ``m`` and variance ``v`` of its convolution's output
    (eval mode) on ``images`` and re-parametrise: weight / sqrt(v), running statistics of the
    scaled output, BatchNorm scale and shift such that eval mode computes the same numbers as
    before, and a training batch with those statistics too."""
    blocks = {n: m for n, m in model.named_modules() if isinstance(m, ConvBNAct)}
    sums = {n: [0.0, 0.0, 0] for n in blocks}

    def hook(name):
        def fn(_m, _inp, out):
            o = out.detach().double()
            s = sums[name]
            s[0] = s[0] + o.sum((0, 2, 3))
            s[1] = s[1] + (o * o).sum((0, 2, 3))
            s[2] += o.shape[0] * o.shape[2] * o.shape[3]
        return fn

    handles = [m.conv.register_forward_hook(hook(n)) for n, m in blocks.items()]
    model.eval()
    try:
        with torch.no_grad():
            for i in range(0, len(images), batch):
                model(images[i:i + batch])
    finally:
        for h in handles:
            h.remove()
    with torch.no_grad():
        for n, m in blocks.items():
            s0, s1, cnt = sums[n]
            mean = (s0 / cnt).float()
            var = (s1 / cnt - (s0 / cnt) ** 2).clamp_min(0).float()
            bn = m.bn
            w_f, b_f = m.folded()  # what eval mode computes now
            k = torch.sqrt(var + bn.eps)  # per channel: the scaled output has variance ~1
            m.conv.weight.copy_(w_f / k[:, None, None, None])
            bn.running_mean.copy_(mean / k)
            bn.running_var.copy_(var / k ** 2)
            # eval: (w_f x / k - mean / k) / sqrt(v' + eps) * gamma + beta with gamma = sqrt(v' + eps) * k
            # gives w_f x - mean + beta: beta = b_f + mean
            bn.weight.copy_(torch.sqrt(bn.running_var + bn.eps) * k)
            bn.bias.copy_(b_f + mean)


def load_calibration(folders: Sequence[Path], n: int, size: int, seed: int = 0) -> torch.Tensor:
    """``n`` images drawn from ``folders`` (image files, also under ``images/``), letterboxed to
    ``size`` x ``size``, RGB 0..1, ``[n, 3, size, size]``."""
    import cv2

    from detectors.training import augment as A
    from detectors.training.quantize import calibration_images

    paths = calibration_images(folders, n, seed=seed)
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise RecoverError(f"{p}: cannot decode image")
        lb, _, _ = A.letterbox(img, (size, size))
        out.append(torch.from_numpy(lb[..., ::-1].copy()).permute(2, 0, 1).float() / 255.0)
    return torch.stack(out)


def file_model_cfg(onnx_path: Path) -> Optional[str]:
    """The ``model_cfg`` metadata (JSON) of an ONNX file, or None (absent, or no such file)."""
    import onnx

    try:
        proto = onnx.load(str(onnx_path), load_external_data=False)
    except Exception:  # noqa: BLE001 - not a readable ONNX file: the caller says so
        return None
    return next((p.value for p in proto.metadata_props if p.key == "model_cfg"), None)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--onnx", type=Path, required=True)
    ap.add_argument("--config", default=None,
                    help="ModelConfig fields as JSON (the rest default); default: the file's model_cfg metadata")
    ap.add_argument("--calib", type=Path, nargs="+", required=True, help="image folders for the BatchNorm statistics")
    ap.add_argument("--calib-images", type=int, default=64)
    ap.add_argument("--calib-size", type=int, default=640)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    from detectors.training.quantize import QuantizeError

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if not args.onnx.is_file():
        print(f"from_onnx: --onnx {args.onnx}: no such file")
        return 2
    where = "--config"
    text = args.config
    if text is None:
        where = f"{args.onnx}: model_cfg metadata"
        text = file_model_cfg(args.onnx)
        if text is None:
            print(f"from_onnx: {args.onnx} has no model_cfg metadata (not written by "
                  f"detectors.training.export); give the network with --config")
            return 2
    try:
        fields = json.loads(text)
        if not isinstance(fields, dict):
            raise ValueError(f"{fields!r} is not an object of ModelConfig fields")
        base = ModelConfig().to_dict()
        base.update(fields)
        cfg = ModelConfig.from_dict(base)
    except (ValueError, TypeError, KeyError) as exc:
        print(f"from_onnx: {where}: {exc}")
        return 2
    try:
        model, meta = recover_weights(args.onnx, cfg)
        images = load_calibration(args.calib, args.calib_images, args.calib_size)
    except (RecoverError, QuantizeError) as exc:
        print(f"from_onnx: {exc}")
        return 2
    calibrate_batchnorm(model, images)
    state = model.state_dict()
    names = [v for _, v in sorted(ast.literal_eval(meta.get("names", "{}")).items())]
    ckpt = {"model_cfg": cfg.to_dict(), "model": state, "ema": state, "ema_updates": 0, "epoch": -1,
            "source_onnx": str(args.onnx), "source_metadata": meta}
    if names:
        ckpt["names"] = names
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, str(args.out))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
