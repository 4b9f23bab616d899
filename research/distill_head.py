"""Give a trained detector a cheaper head, trained to reproduce the old head's outputs.

The head is ~45 % of the bundled network's multiply-adds (two full 3x3 convolutions per branch
and level). ``--head-sep`` makes each of them a depthwise 3x3 + 1x1 (ModelConfig.head_sep);
``--head-widths`` narrows the branches. The new head starts from scratch, so it is trained here
against the teacher (the checkpoint's EMA weights) on augmented training images, with the
trunk (backbone, neck, stride-4 fusion) the teacher's own and frozen: per level, the class
logits are fitted to the teacher's class probabilities (binary cross-entropy) and each side's
DFL bins to the teacher's distribution (cross-entropy), where the teacher sees an object. Only
the head learns, but the teacher's head runs too: a step costs about what a training step does
(3.1-3.3 s for 16 images at 640 on 2 AVX2 cores); what it buys is a dense target on every cell
instead of the assigned anchors only. The result is a checkpoint that ``train.py --init-weights``
fine-tunes end to end (same ``--head-sep`` and ``--head-widths``)::

    python -m research.distill_head --teacher RUN/final.pt --head-sep \\
        --synth $CACHE/synth_code --out $CACHE/runs/sep/distilled.pt --time-budget-min 20

(``$CACHE``: any folder outside the repo; relative defaults are relative to the current folder.)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from detectors.datasets import load_folder
from detectors.training.augment import AugmentConfig
from detectors.training.data import TrainPool, cache_images, iterate_batches
from detectors.training.export import DEFAULT_NAMES, load_checkpoint_model
from detectors.training.model import Detector
from detectors.training.train import DATA_ROOT, SynthCache

log = logging.getLogger("edgerange.distill_head")

HEAD_MODULES = ("head.", "head2.")


def student_from(teacher: Detector, head_sep: bool, head_widths: Sequence[int] = ()) -> Detector:
    """A copy of ``teacher`` with a new head (separable and/or of other widths), its trunk the
    teacher's weights."""
    cfg = dataclasses.replace(teacher.cfg, head_sep=head_sep, head_widths=tuple(head_widths) or teacher.cfg.head_widths)
    if cfg == teacher.cfg:
        raise ValueError("distill_head: the new head is the teacher's (give --head-sep or other --head-widths)")
    student = Detector(cfg)
    trunk = {k: v for k, v in teacher.state_dict().items() if not k.startswith(HEAD_MODULES)}
    missing, unexpected = student.load_state_dict(trunk, strict=False)
    assert not unexpected and all(k.startswith(HEAD_MODULES) for k in missing), (missing, unexpected)
    return student


def head_parameters(model: Detector) -> list[nn.Parameter]:
    return [p for n, p in model.named_parameters() if n.startswith(HEAD_MODULES)]


def distill_loss(student: Sequence[tuple[torch.Tensor, torch.Tensor]],
                 teacher: Sequence[tuple[torch.Tensor, torch.Tensor]],
                 bins: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(class loss, box loss) summed over levels. Class: binary cross-entropy of the student's
    logits against the teacher's probabilities, each cell weighted 1 + 10 x the teacher's best
    class probability (objects are a small share of the cells). Box: per side, the cross-entropy
    of the student's DFL bins against the teacher's softmax, weighted by the teacher's best class
    probability (a box matters where the teacher sees something), normalised by that weight."""
    l_cls = l_box = 0.0
    for (sb, sc), (tb, tc), k in zip(student, teacher, bins):
        p = torch.sigmoid(tc)
        w = p.amax(1, keepdim=True)  # [B,1,H,W]
        l_cls = l_cls + (F.binary_cross_entropy_with_logits(sc, p, reduction="none") * (1 + 10 * w)).mean()
        b, _, h, wd = sb.shape
        logq = F.log_softmax(sb.view(b, 4, k, h, wd), 2)
        pt = F.softmax(tb.view(b, 4, k, h, wd), 2)
        ce = -(pt * logq).sum(2).mean(1, keepdim=True)  # [B,1,H,W]
        l_box = l_box + (ce * w).sum() / w.sum().clamp_min(1.0)
    return l_cls, l_box


def distill(teacher: Detector, student: Detector, batches: Iterable[torch.Tensor], lr: float,
            total_steps: int, deadline_s: float = math.inf, log_every: int = 20) -> list[float]:
    """Train ``student``'s head on ``batches`` (image tensors) against ``teacher``; the trunks are
    run once per batch (the teacher's, frozen, in eval mode; they are the same weights). Returns
    the loss of each step. Stops after ``total_steps`` or at ``deadline_s`` (time.monotonic)."""
    teacher.eval()
    student.train()
    params = head_parameters(student)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    bins = student.cfg.level_bins
    losses: list[float] = []
    t0 = time.monotonic()
    for step, x in enumerate(batches):
        if step >= total_steps or time.monotonic() > deadline_s:
            break
        for g in opt.param_groups:  # cosine from lr to lr/20, after 20 warm-up steps
            g["lr"] = lr * min(1.0, (step + 1) / 20) * (0.05 + 0.475 * (1 + math.cos(math.pi * step / total_steps)))
        with torch.no_grad():
            feats = teacher.features(x)
            t_out = teacher.head_branches(feats)
        s_out = student.head_branches(feats)
        l_cls, l_box = distill_loss(s_out, t_out, bins)
        loss = l_cls + l_box
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        losses.append(float(loss.detach()))
        if log_every and (step + 1) % log_every == 0:
            log.info("step %d/%d: loss %.4f (class %.4f, box %.4f), %.1f s/step", step + 1, total_steps,
                     float(np.mean(losses[-log_every:])), float(l_cls.detach()), float(l_box.detach()),
                     (time.monotonic() - t0) / (step + 1))
    return losses


def calibrate_head_bn(teacher: Detector, student: Detector, batches: Iterable[torch.Tensor], n: int) -> None:
    """Running BatchNorm statistics of the student's head from ``n`` batches (cumulative average),
    so its eval mode matches what it was trained in."""
    head_bns = [m for name, m in student.named_modules()
                if name.startswith(HEAD_MODULES) and isinstance(m, nn.BatchNorm2d)]
    for m in head_bns:
        m.reset_running_stats()
        m.momentum = None
    student.train()
    with torch.no_grad():
        for i, x in enumerate(batches):
            if i >= n:
                break
            student.head_branches(teacher.features(x))
    for m in head_bns:
        m.momentum = 0.03
    student.eval()


def save_checkpoint(student: Detector, path: Path, info: dict) -> None:
    """A checkpoint ``train.py --init-weights`` and ``export.py`` read."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = student.state_dict()
    torch.save({"model": sd, "ema": sd, "ema_updates": 0, "model_cfg": student.cfg.to_dict(),
                "distill": info}, str(path))


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m research.distill_head", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--teacher", type=Path, required=True, help="checkpoint (train.py or from_onnx)")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint to write")
    ap.add_argument("--head-sep", action="store_true", help="depthwise 3x3 + 1x1 in place of each 3x3")
    ap.add_argument("--head-widths", type=int, nargs=6, default=None, metavar="W")
    ap.add_argument("--real", type=Path, default=DATA_ROOT / "tomato" / "train")
    ap.add_argument("--synth", type=Path, default=Path("synth"),
                    help="synthetic training images, as render_synth writes them (default: synth, relative "
                         "to the current folder)")
    ap.add_argument("--synth-per-epoch", type=int, default=2000)
    ap.add_argument("--imgsz", type=int, default=640)
    ap.add_argument("--scale", type=float, default=AugmentConfig.scale)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=0.003)
    ap.add_argument("--steps", type=int, default=600, help="optimizer steps (the cosine schedule's length)")
    ap.add_argument("--time-budget-min", type=float, default=0.0, help="stop early after this long (0: no limit)")
    ap.add_argument("--bn-batches", type=int, default=20, help="batches for the head's BatchNorm statistics")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.teacher.is_file():
        ap.error(f"--teacher {args.teacher}: no such file")
    if args.head_widths and min(args.head_widths) < 1:
        ap.error(f"--head-widths {' '.join(map(str, args.head_widths))}: every width must be at least 1")
    if args.steps < 1 or args.batch < 2:
        ap.error("--steps must be at least 1 and --batch at least 2")
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    teacher, _ = load_checkpoint_model(args.teacher)
    for p in teacher.parameters():
        p.requires_grad_(False)
    try:
        student = student_from(teacher, args.head_sep, args.head_widths or ())
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    names = list(DEFAULT_NAMES)
    real = cache_images(load_folder(args.real, names), args.imgsz, "real") if args.real.is_dir() else []
    synth = SynthCache(args.synth, args.imgsz)
    synth.refresh()
    pool = TrainPool(real, synth.items, args.imgsz, 1, args.synth_per_epoch, AugmentConfig(scale=args.scale))
    rng = np.random.default_rng(args.seed)

    def images():
        while True:
            for x, _ in iterate_batches(pool, args.batch, rng, mosaic=True):
                yield x

    log.info("teacher %s -> head_sep %s, head widths %s; %d real, %d synthetic images", args.teacher,
             student.cfg.head_sep, student.cfg.head_widths or "default", len(real), len(synth.items))
    t0 = time.monotonic()
    deadline = t0 + args.time_budget_min * 60 if args.time_budget_min > 0 else math.inf
    losses = distill(teacher, student, images(), args.lr, args.steps, deadline)
    calibrate_head_bn(teacher, student, images(), args.bn_batches)
    info = {"teacher": str(args.teacher), "steps": len(losses), "minutes": round((time.monotonic() - t0) / 60, 1),
            "loss_first": round(float(np.mean(losses[:10])), 4), "loss_last": round(float(np.mean(losses[-10:])), 4)}
    save_checkpoint(student, args.out, info)
    log.info("wrote %s: %s", args.out, json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
