"""Train edgerange-n from scratch on a CPU, on a wall-clock budget, with resumable checkpoints.

    python -m detectors.training.train --run-dir $CACHE/runs/edgerange-n --time-budget-min 115
    python -m detectors.training.train --run-dir $CACHE/runs/edgerange-n --resume

(``$CACHE``: any folder outside the repo; relative defaults are relative to the current folder.)

The learning-rate schedule (linear warm-up, cosine decay to ``lrf * lr``) and the closing of
mosaic run on the fraction of the time budget spent, so a run on shared cores still finishes on
time. Every epoch writes ``last.pt`` (model, EMA, optimizer, epoch, elapsed time, RNG states);
every ``--eval-every`` epochs the EMA model is scored on the validation folder (measuring only).
At the end the EMA weights are exported to ONNX and the metrics written to ``final_metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import sys
import time
from copy import deepcopy
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import torch
from torch import nn

from detectors.datasets import load_folder, load_yolo_folder
from detectors.training.augment import AugmentConfig
from detectors.training.data import TrainPool, read_sizes_file, cache_images, iterate_batches, paste_crops_of
from detectors.training.evaluate import evaluate
from detectors.training.export import DEFAULT_NAMES, export_onnx
from detectors.training.loss import DetectionLoss, LossGains
from detectors.training.model import Detector, ModelConfig, count_parameters
from edge.progress import ClearLiveLine, Progress, enable as enable_progress

log = logging.getLogger("edgerange.train")

REPO_ROOT = Path(__file__).resolve().parents[2]
DATA_ROOT = REPO_ROOT.parent / "shared" / "data"


class ModelEMA:
    """Exponential moving average of weights; decay ramps up as ``d * (1 - exp(-updates / tau))``."""

    def __init__(self, model: nn.Module, decay: float = 0.9999, tau: float = 1000.0, updates: int = 0):
        self.ema = deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, updates

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


# The stride-4 branch's modules (ModelConfig.p2): the ones a warm start may lack.
P2_MODULES = ("up2.", "lat2.", "red3.", "fuse2.", "head2.")


def init_from(model: nn.Module, ema: ModelEMA, path: Path) -> list[str]:
    """Start ``model`` and its EMA from the EMA weights of checkpoint ``path``; a stride-4 branch
    the checkpoint lacks (:data:`P2_MODULES`) keeps its fresh initialisation, a network narrower
    or shallower than the checkpoint's, head branches included, starts from its strongest channels
    and first bottlenecks (:func:`~detectors.training.prune.prune_state`; a checkpoint without
    ``model_cfg`` loads as it is).
    Returns the names of the modules that start fresh; exits when the checkpoint is another
    network. When the activation changes (SiLU weights into a ReLU model), a branch starts fresh
    or the network is cut, the EMA restarts its warm-up."""
    ck = torch.load(str(path), map_location="cpu", weights_only=False)
    state, pruned = ck["ema"], []
    old_cfg = ModelConfig.from_dict(ck["model_cfg"]) if "model_cfg" in ck else None
    if old_cfg is not None:  # every layer the two networks share, cut where the model is narrower
        from detectors.training.prune import prune_state

        try:
            state, pruned = prune_state(state, old_cfg, model)
        except ValueError as exc:
            raise SystemExit(f"--init-weights {path}: not the same network ({exc})") from None
        except (IndexError, KeyError, RuntimeError) as exc:  # model_cfg does not describe the weights
            raise SystemExit(f"--init-weights {path}: its model_cfg does not match its weights "
                             f"({type(exc).__name__}: {exc})") from None
        if old_cfg.depths != model.cfg.depths:
            pruned.append("depths")  # fewer bottlenecks: a cut network too
        if pruned:
            log.info("--init-weights: widths %s depths %s cut to %s %s (narrowed: %s)", old_cfg.widths,
                     old_cfg.depths, model.cfg.widths, model.cfg.depths, ", ".join(pruned))
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a layer of another size
        raise SystemExit(f"--init-weights {path}: not the same network ({str(exc).splitlines()[1].strip()})") from None
    if unexpected or any(not k.startswith(P2_MODULES) for k in missing):
        raise SystemExit(f"--init-weights {path}: not the same network "
                         f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
    ema.ema.load_state_dict(model.state_dict())
    ema.updates = ck["ema_updates"]
    if ck.get("model_cfg", {}).get("act", "silu") != model.cfg.act or missing or pruned:
        # Another activation, a new branch or a cut network: the carried weights are a start, not an average
        # worth keeping (with the checkpoint's update count the EMA's decay is ~0.9995 at once,
        # and the fresh branch's EMA would trail its training by thousands of iterations).
        ema.updates = 0
    return sorted({k.split(".")[0] for k in missing})


def build_optimizer(model: nn.Module, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.ndim > 1 else no_decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=(0.9, 0.999))


def lr_factor(progress: float, lrf: float) -> float:
    """Cosine from 1 to ``lrf`` over progress 0..1."""
    p = min(max(progress, 0.0), 1.0)
    return lrf + (1 - lrf) * 0.5 * (1 + math.cos(math.pi * p))


def load_val(folder: Optional[Path], names: Sequence[str], limit: int = 0):
    if folder is None or not Path(folder).is_dir():
        return [], []
    if (Path(folder) / "labels").is_dir():
        items = load_yolo_folder(folder, num_classes=len(names), image_sizes_wh=read_sizes_file(folder))
    else:
        items = load_folder(folder, names)
    if limit:
        items = items[:limit]
    images = [cv2.imread(str(it.path), cv2.IMREAD_COLOR) for it in items]
    return images, [(it.xyxy, it.class_id) for it in items]


# CPU flags of native bfloat16 arithmetic: x86 AVX512-BF16 and AMX (/proc/cpuinfo "flags"),
# Arm BF16 ("Features"). Without them torch emulates bfloat16, far slower than float32.
BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def cpu_has_native_bf16(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the CPU computes bfloat16 natively (see :data:`BF16_FLAGS`); False where unknown."""
    from edge.sysinfo import read_cpuinfo

    info = read_cpuinfo(cpuinfo)
    return info is not None and bool(info[2] & BF16_FLAGS)


def _optional_path(text: str) -> Optional[Path]:
    """A path option where an empty string means none."""
    return Path(text) if text else None


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="train edgerange-n (CPU, time-budgeted)")
    ap.add_argument("--run-dir", type=Path, default=Path("runs/edgerange-n"),
                    help="where checkpoints, the export and the metrics go (default: runs/edgerange-n, "
                         "relative to the current folder)")
    ap.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt with its saved arguments")
    ap.add_argument("--init-weights", type=Path, default=None,
                    help="fine-tune: start model and EMA from this checkpoint (fresh optimizer and schedule)")
    ap.add_argument("--real", type=Path, default=DATA_ROOT / "tomato" / "train")
    ap.add_argument("--val", type=Path, default=DATA_ROOT / "tomato" / "val", help="measuring only")
    ap.add_argument("--synth", type=Path, default=Path("synth"),
                    help="synthetic training images, as render_synth writes them (default: synth, relative "
                         "to the current folder)")
    ap.add_argument("--synth-heldout", type=Path, default=Path("synth_heldout"),
                    help="held-out synthetic images for monitoring (default: synth_heldout, relative to the "
                         "current folder)")
    ap.add_argument("--synth-per-epoch", type=int, default=300)
    ap.add_argument("--heldout-eval-images", type=int, default=60,
                    help="held-out synthetic images scored at every evaluation (monitoring only)")
    ap.add_argument("--real-repeat", type=int, default=1)
    ap.add_argument("--real-objects", type=_optional_path, default=None,
                    help="real photos of labels and boxes: a YOLO folder whose sources.json says which "
                         "classes each source annotates (the others are ignored in the loss there), "
                         "e.g. the train side of detectors.training.split_real")
    ap.add_argument("--objects-repeat", type=int, nargs=2, default=[1, 1], metavar=("LABEL", "BOX"),
                    help="class balance: each --real-objects image of a label source LABEL times per "
                         "epoch, of a box source BOX times")
    ap.add_argument("--objects-absent", nargs="*", default=["tomato"], metavar="CLASS",
                    help="classes known to be in none of the --real-objects photos: learnt as background "
                         "there although no source annotates them (default: tomato)")
    ap.add_argument("--degrees", type=float, default=AugmentConfig.degrees, help="random rotation, degrees")
    ap.add_argument("--shear", type=float, default=AugmentConfig.shear, help="random shear, degrees")
    ap.add_argument("--perspective", type=float, default=AugmentConfig.perspective,
                    help="random perspective (homography bottom-row terms per pixel, e.g. 0.0003)")
    ap.add_argument("--camera-p", type=float, default=AugmentConfig.camera_p,
                    help="probability of each camera effect (white balance, low light, blur, noise, "
                         "JPEG; detectors.training.augment.camera_effects); 0: off")
    ap.add_argument("--paste-p", type=float, default=0.0,
                    help="probability that a sample gets a stack of real carton faces pasted on "
                         "(cut from the --real-objects photos of sources that annotate boxes)")
    ap.add_argument("--imgsz", type=int, default=320)
    ap.add_argument("--widths", type=int, nargs=5, default=[16, 32, 64, 112, 160])
    ap.add_argument("--depths", type=int, nargs=4, default=[1, 2, 2, 1])
    ap.add_argument("--no-ignore-boxes", action="store_true",
                    help="treat the synthetic folder's ignore boxes (ignore/*.txt: barely seen or tiny "
                         "objects) as background instead of ignoring them (for comparison runs)")
    ap.add_argument("--act", choices=("silu", "relu"), default="silu",
                    help="activation; relu folds into int8 convolutions (see detectors.training.quantize); "
                         "with --init-weights from a SiLU model the weights carry over and adapt")
    ap.add_argument("--p2", action="store_true", help="add a stride-4 head (tiny objects: shelf labels); "
                    "with --init-weights from a model without one, only the new branch starts from scratch")
    ap.add_argument("--p2-width", type=int, default=0,
                    help="with --p2: a thin stride-4 branch of this many channels (0: the 32-channel one)")
    ap.add_argument("--p2-bins", type=int, default=0,
                    help="with --p2: DFL bins of the stride-4 level, 2..16 (0: 16); 4 bins reach 16 px "
                         "per side and make that level's decoding about 4x cheaper")
    ap.add_argument("--head-widths", type=int, nargs=6, default=None, metavar="W",
                    help="box and class branch widths at strides 8, 16, 32 (b8 c8 b16 c16 b32 c32); "
                         "default YOLOv8's rule; with --init-weights from a wider head, each branch "
                         "keeps its channels of largest BatchNorm scale")
    ap.add_argument("--head-sep", action="store_true",
                    help="separable head: each 3x3 of the head branches as a depthwise 3x3 + 1x1")
    ap.add_argument("--scale", type=float, default=AugmentConfig.scale,
                    help="random scale of every training image in [1-SCALE, 1+SCALE] (after mosaic or letterbox)")
    ap.add_argument("--class-weights", type=float, nargs="+", default=None, metavar="W",
                    help="one weight per class (tomato label box) on its class, box and DFL loss "
                         "terms, e.g. 1 2 1 to weigh labels twice; default all 1")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=0.002)
    ap.add_argument("--lrf", type=float, default=0.01)
    ap.add_argument("--weight-decay", type=float, default=0.025)
    ap.add_argument("--warmup-iters", type=int, default=150)
    ap.add_argument("--time-budget-min", type=float, default=115.0)
    ap.add_argument("--max-epochs", type=int, default=1000)
    ap.add_argument("--close-mosaic-frac", type=float, default=0.1)
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--early-export-min", type=float, default=20.0)
    ap.add_argument("--early-export-ap50", type=float, default=0.3)
    ap.add_argument("--export-out", type=_optional_path, default=None,
                    help="also copy the run's ONNX here (the early and the final export); default: "
                         "the run folder only, so a training run never replaces the bundled model "
                         "unless asked to (detectors/models/edgerange-n.onnx)")
    ap.add_argument("--threads", default="auto",
                    help="torch threads, or 'auto': 1 or 2, whichever runs an iteration faster (probed) "
                         "(2 threads stall badly when other processes share the 2 cores)")
    ap.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                    help="bfloat16 autocast for the forward pass; default: on where the CPU computes "
                         "bfloat16 natively (AVX512-BF16, AMX, Arm BF16: about 1.8x faster than float32), "
                         "off elsewhere (emulated on AVX2 it measured 12x slower)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iters", type=int, default=0, help="stop after this many iterations (smoke tests)")
    args = ap.parse_args(argv)
    if not 0.0 <= args.scale < 1.0:
        ap.error(f"--scale {args.scale} is not in [0, 1)")
    if not 0.0 <= args.paste_p <= 1.0:
        ap.error(f"--paste-p {args.paste_p} is not in [0, 1]")
    if args.paste_p > 0 and args.real_objects is None:
        ap.error("--paste-p needs --real-objects: the carton faces are cut from those photos")
    if not 0.0 <= args.camera_p <= 1.0:
        ap.error(f"--camera-p {args.camera_p} is not in [0, 1]")
    if min(args.objects_repeat) < 0:
        ap.error(f"--objects-repeat {args.objects_repeat}: repeats must be >= 0")
    if args.class_weights is not None:
        if len(args.class_weights) != len(DEFAULT_NAMES):
            ap.error(f"--class-weights: {len(args.class_weights)} weights for {len(DEFAULT_NAMES)} "
                     f"classes ({' '.join(DEFAULT_NAMES)})")
        bad = [w for w in args.class_weights if not (math.isfinite(w) and w > 0)]
        if bad:
            ap.error(f"--class-weights: {bad[0]} is not a positive number")
    if (args.p2_width or args.p2_bins) and not args.p2:
        ap.error("--p2-width and --p2-bins need --p2")
    if args.head_widths and min(args.head_widths) < 1:
        ap.error(f"--head-widths {' '.join(map(str, args.head_widths))}: every width must be at least 1")
    if args.p2_width < 0 or args.p2_bins < 0 or args.p2_bins == 1 or args.p2_bins > 16:
        ap.error(f"--p2-width {args.p2_width} must be >= 0 and --p2-bins {args.p2_bins} 0 or 2..16")
    return args


def _jsonable(args: argparse.Namespace) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}


def _from_saved(saved: dict, cli: argparse.Namespace, argv: Sequence[str]) -> argparse.Namespace:
    """Saved arguments of the run, except options given explicitly on this command line
    (e.g. ``--resume --synth-per-epoch 600`` changes the data mix from here on)."""
    merged = vars(parse_args([])).copy()
    for k, v in saved.items():
        if k in merged:
            merged[k] = Path(v) if isinstance(merged[k], Path) else v
    given = {a.split("=")[0][2:].replace("-", "_") for a in argv if a.startswith("--")}
    for k in given:
        if k in merged:
            merged[k] = getattr(cli, k)
    merged["resume"] = True
    merged["run_dir"] = cli.run_dir
    return argparse.Namespace(**merged)


def real_object_images(folder: Path, names: Sequence[str], size: int,
                       repeat_label_box: Sequence[int], absent: Sequence[str] = ()) -> list:
    """The cached photos of a YOLO folder with ``sources.json``, each listed as often as its
    source's class asks (``repeat_label_box``: per epoch, an image of a label source and of a box
    source); a class its source does not annotate rides along as a whole-image ignore box,
    except the ``absent`` classes (known to be in none of the photos: learnt as background)."""
    unknown = [a for a in absent if a not in names]
    if unknown:
        raise SystemExit(f"--objects-absent: {unknown[0]!r} is not one of {list(names)}")
    absent_ids = frozenset(names.index(a) for a in absent)
    items = [replace(it, annotated=it.annotated | absent_ids) if it.annotated is not None else it
             for it in load_yolo_folder(folder, num_classes=len(names), class_names=names)]
    cached = cache_images(items, size, "real", num_classes=len(names))
    label_id, box_id = names.index("label"), names.index("box")
    out = []
    for it, c in zip(items, cached):
        ann = it.annotated if it.annotated is not None else frozenset(range(len(names)))
        reps = max(repeat_label_box[0] if label_id in ann else 0, repeat_label_box[1] if box_id in ann else 0)
        out += [c] * reps
    return out


class SynthCache:
    """Synthetic images, re-scanned each epoch so images rendered during training join the pool."""

    def __init__(self, folder: Path, size: int, with_ignore: bool = True):
        self.folder, self.size, self.with_ignore = folder, size, with_ignore
        self.items: list = []
        self.stems: set[str] = set()

    def refresh(self) -> int:
        sizes = read_sizes_file(self.folder) if self.folder.is_dir() else None
        if not sizes:
            return 0
        new = {s: wh for s, wh in sizes.items() if s not in self.stems
               and (self.folder / "labels" / f"{s}.txt").is_file()}
        if not new:
            return 0
        items = [it for it in load_yolo_folder(self.folder, num_classes=3, image_sizes_wh=sizes)
                 if it.path.stem in new]
        self.items += cache_images(items, self.size, "synth", with_ignore=self.with_ignore)
        self.stems.update(it.path.stem for it in items)
        return len(items)


class ThreadChooser:
    """Pick torch's thread count (1 or 2) by measured time per iteration.

    Two threads are twice as fast on idle cores but stall badly when other processes share
    them, so every ``probe_every`` iterations the other count is tried for ``probe_len``
    iterations (the first of them not timed) and the faster one is kept. One iteration counts
    at most ``max_jump`` times the running estimate: a single stall (the process paused, a burst
    of other work) does not flip the choice, while a lasting slowdown still raises the estimate
    by ~30 % per iteration.
    """

    def __init__(self, setting: str, probe_every: int = 60, probe_len: int = 4, max_jump: float = 2.0):
        self.fixed = None if str(setting) == "auto" else int(setting)
        self.probe_every, self.probe_len, self.max_jump = probe_every, probe_len, max_jump
        self.s_per_iter: dict[int, float] = {}
        self.current = self.fixed or 2
        self.best = self.current
        self.i = 0

    def next(self) -> int:
        """Thread count for the next iteration."""
        if self.fixed is not None:
            return self.fixed
        phase = self.i % self.probe_every
        if len(self.s_per_iter) < 2 and self.i < 2 * self.probe_len:
            n = 2 if self.i < self.probe_len else 1
        elif phase < self.probe_len:
            n = 3 - self.best
        else:
            n = self.best
        self.i += 1
        return n

    def record(self, n: int, seconds: float, warm: bool) -> None:
        if not warm:
            return
        old = self.s_per_iter.get(n)
        self.s_per_iter[n] = seconds if old is None else 0.7 * old + 0.3 * min(seconds, self.max_jump * old)
        if len(self.s_per_iter) == 2:
            self.best = min(self.s_per_iter, key=self.s_per_iter.get)


def _copy_export(onnx_path: Path, args: argparse.Namespace) -> Optional[Path]:
    """Copy the run's ONNX to ``--export-out`` when one is given; returns where (None: not copied)."""
    if not args.export_out:
        return None
    export_out = Path(args.export_out)  # a resumed run's saved value is a str
    export_out.parent.mkdir(parents=True, exist_ok=True)
    if export_out.resolve() != Path(onnx_path).resolve():  # --export-out into the run folder
        shutil.copy(onnx_path, export_out)
    return export_out


def train(args: argparse.Namespace) -> dict:
    threads = ThreadChooser(args.threads)
    use_bf16 = cpu_has_native_bf16() if args.bf16 is None else bool(args.bf16)
    log.info("bfloat16 autocast %s%s", "on" if use_bf16 else "off", " (CPU flags)" if args.bf16 is None else "")
    run_dir: Path = args.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    names = list(DEFAULT_NAMES)
    cfg = ModelConfig(nc=len(names), widths=tuple(args.widths), depths=tuple(args.depths), p2=args.p2,
                      act=args.act, p2_width=args.p2_width, p2_bins=args.p2_bins,
                      head_widths=tuple(args.head_widths or ()), head_sep=args.head_sep)
    torch.manual_seed(args.seed)
    model = Detector(cfg)
    ema = ModelEMA(model)
    opt = build_optimizer(model, args.lr, args.weight_decay)
    rng = np.random.default_rng(args.seed)
    start_epoch, elapsed_s, it_total, history = 0, 0.0, 0, []
    early_exported = False
    last_pt = run_dir / "last.pt"
    if args.resume and last_pt.is_file():
        ck = torch.load(str(last_pt), map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        ema.ema.load_state_dict(ck["ema"])
        ema.updates = ck["ema_updates"]
        opt.load_state_dict(ck["optimizer"])
        start_epoch, elapsed_s, it_total = ck["epoch"] + 1, ck["elapsed_s"], ck["iters"]
        history, early_exported = ck.get("history", []), ck.get("early_exported", False)
        rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        log.info("resumed from %s: epoch %d, %.1f min spent", last_pt, start_epoch, elapsed_s / 60)
    elif args.init_weights is not None:
        new = init_from(model, ema, args.init_weights)
        log.info("fine-tuning from %s (EMA weights, %d updates)%s", args.init_weights, ema.updates,
                 f"; new: {new}" if new else "")
    with open(run_dir / "args.json", "w") as f:
        json.dump(_jsonable(args), f, indent=1)

    real_items = load_folder(args.real, names) if args.real and Path(args.real).is_dir() else []
    real = cache_images(real_items, args.imgsz, "real")
    n_tomato_photos = len(real)
    if args.real_objects is not None:
        real += real_object_images(Path(args.real_objects), names, args.imgsz, args.objects_repeat,
                                   absent=args.objects_absent)
    box_id = names.index("box")
    crops = []
    if args.paste_p > 0:
        crops = paste_crops_of(real[n_tomato_photos:], box_id)
        log.info("pasting carton stacks into %.0f %% of the samples: %d real carton faces",
                 100 * args.paste_p, len(crops))
    synth = SynthCache(Path(args.synth), args.imgsz, with_ignore=not args.no_ignore_boxes)
    synth.refresh()
    val_images, val_gts = load_val(args.val, names)
    held_images, held_gts = load_val(args.synth_heldout, names, limit=args.heldout_eval_images)
    log.info("model %s: %d parameters; %d real (%d tomato photos, %d label/box photo draws), "
             "%d synthetic images; %d val images", cfg.widths, count_parameters(model), len(real),
             n_tomato_photos, len(real) - n_tomato_photos, len(synth.items), len(val_images))
    loss_fn = DetectionLoss(model, LossGains(class_weights=tuple(args.class_weights or ())))
    budget_s = args.time_budget_min * 60
    last_epoch_s = 0.0
    aug = AugmentConfig(scale=args.scale, degrees=args.degrees, shear=args.shear,
                        perspective=args.perspective, camera_p=args.camera_p)
    epoch = start_epoch
    for epoch in range(start_epoch, args.max_epochs):
        if elapsed_s + 0.5 * last_epoch_s > budget_s:
            break
        n_new = synth.refresh()
        if n_new:
            log.info("added %d synthetic images (now %d)", n_new, len(synth.items))
        pool = TrainPool(real, synth.items, args.imgsz, args.real_repeat, args.synth_per_epoch, aug,
                         paste_crops=crops, paste_class=box_id, paste_p=args.paste_p)
        progress0 = elapsed_s / budget_s
        mosaic = progress0 < 1 - args.close_mosaic_frac
        model.train()
        t0 = time.monotonic()
        used_threads: dict[int, int] = {}
        prev_threads = -1
        sums, n_b = torch.zeros(3), 0
        bar = Progress(f"training epoch {epoch}", every=100)
        for x, targets in iterate_batches(pool, args.batch, rng, mosaic):
            progress = (elapsed_s + time.monotonic() - t0) / budget_s
            bar.step(f"batches, {100 * min(progress, 1.0):.0f} % of the time budget")
            f = lr_factor(progress, args.lrf) * min(1.0, (it_total + 1) / args.warmup_iters)
            for g in opt.param_groups:
                g["lr"] = args.lr * f
            n_threads = threads.next()
            if n_threads != torch.get_num_threads():
                torch.set_num_threads(n_threads)
            used_threads[n_threads] = used_threads.get(n_threads, 0) + 1
            t_it = time.monotonic()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
                maps = model(x)
            loss, parts = loss_fn([m.float() for m in maps], targets)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            ema.update(model)
            threads.record(n_threads, time.monotonic() - t_it, warm=n_threads == prev_threads)
            prev_threads = n_threads
            sums += parts
            n_b += 1
            it_total += 1
            if args.max_iters and it_total >= args.max_iters:
                break
            if progress >= 1.0:  # the budget ends inside an epoch on a slow or busy CPU: stop there
                break
        bar.close()
        last_epoch_s = time.monotonic() - t0
        elapsed_s += last_epoch_s
        mean = (sums / max(n_b, 1)).tolist()
        rec = {"epoch": epoch, "iters": it_total, "elapsed_min": round(elapsed_s / 60, 2),
               "epoch_s": round(last_epoch_s, 1), "lr": opt.param_groups[0]["lr"], "mosaic": mosaic,
               "loss_box": round(mean[0], 4), "loss_cls": round(mean[1], 4), "loss_dfl": round(mean[2], 4),
               "n_synth": len(synth.items), "threads": used_threads,
               "s_per_iter": {k: round(v, 3) for k, v in threads.s_per_iter.items()}}
        done = (args.max_iters and it_total >= args.max_iters) or elapsed_s + 0.5 * last_epoch_s > budget_s
        if val_images and ((epoch + 1) % args.eval_every == 0 or done):
            t1 = time.monotonic()
            m = evaluate(ema.ema, val_images, val_gts, args.imgsz, names)
            rec["val"] = m
            if held_images:  # monitoring only: never used to pick weights
                rec["heldout_synth"] = {k: round(v["ap50"], 4) for k, v in
                                        evaluate(ema.ema, held_images, held_gts, args.imgsz, names).items()}
            eval_s = time.monotonic() - t1
            elapsed_s += eval_s
            ap50 = m.get("tomato", {}).get("ap50", 0.0)
            if (not early_exported and elapsed_s / 60 >= args.early_export_min
                    and ap50 >= args.early_export_ap50):
                early = export_onnx(ema.ema, run_dir / "edgerange-n.onnx", (args.imgsz, args.imgsz),
                                    names, extra_metadata={"epochs": epoch + 1, "note": "early checkpoint"})
                early_exported = True
                rec["early_export"] = str(_copy_export(early, args) or early)
        history.append(rec)
        log.info("%s", json.dumps(rec))
        ck = {"model": model.state_dict(), "ema": ema.ema.state_dict(), "ema_updates": ema.updates,
              "optimizer": opt.state_dict(), "epoch": epoch, "elapsed_s": elapsed_s, "iters": it_total,
              "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "history": history,
              "model_cfg": cfg.to_dict(), "names": names, "args": _jsonable(args),
              "early_exported": early_exported, "train_images": f"{len(real)} real + {len(synth.items)} synthetic"}
        tmp = run_dir / "last.pt.tmp"
        torch.save(ck, str(tmp))
        os.replace(tmp, last_pt)
        if done:
            break
    return finish(args, ema.ema, names, history, elapsed_s, epoch)


def finish(args: argparse.Namespace, model: Detector, names: list[str], history: list, elapsed_s: float, epoch: int) -> dict:
    """Export the EMA model, score it on val and on held-out synthetic scenes, write the JSON."""
    run_dir: Path = args.run_dir
    onnx_path = export_onnx(model, run_dir / "edgerange-n.onnx", (args.imgsz, args.imgsz), names,
                            extra_metadata={"epochs": epoch + 1})
    shutil.copy(run_dir / "last.pt", run_dir / "final.pt")
    metrics = {"epochs": epoch + 1, "elapsed_min": round(elapsed_s / 60, 1), "imgsz": args.imgsz,
               "onnx": str(onnx_path), "onnx_bytes": onnx_path.stat().st_size}
    val_images, val_gts = load_val(args.val, names)
    if val_images:
        metrics["val_tomato"] = evaluate(model, val_images, val_gts, args.imgsz, names)
    held = Path(args.synth_heldout)
    if held.is_dir() and (held / "labels").is_dir():
        items = load_yolo_folder(held, num_classes=3, image_sizes_wh=read_sizes_file(held))
        imgs = [cv2.imread(str(it.path), cv2.IMREAD_COLOR) for it in items]
        metrics["synth_heldout"] = evaluate(model, imgs, [(it.xyxy, it.class_id) for it in items],
                                            args.imgsz, names)
        metrics["synth_heldout_images"] = len(items)
    copied = _copy_export(onnx_path, args)
    if copied is not None:
        metrics["exported_to"] = str(copied)
    with open(run_dir / "final_metrics.json", "w") as f:
        json.dump({"metrics": metrics, "history": history}, f, indent=1)
    log.info("final: %s", json.dumps(metrics))
    return metrics


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    for handler in logging.getLogger().handlers:
        handler.addFilter(ClearLiveLine())  # a log line erases the progress line first
    enable_progress(sys.stderr)
    if args.resume and (args.run_dir / "last.pt").is_file():
        saved = torch.load(str(args.run_dir / "last.pt"), map_location="cpu", weights_only=False)["args"]
        args = _from_saved(saved, args, argv)
        log.info("resuming with %s", json.dumps(_jsonable(args)))
    train(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
