"""A compact anchor-free YOLO-style detector, written for edgerange.

Architecture (the published YOLOv8 design described in words, re-implemented here): a CSP backbone
of strided 3x3 convs and C2f blocks ending in SPPF, a PAN/FPN neck, and decoupled heads at strides
8/16/32 predicting per grid cell a distribution over ``reg_max`` bins for each of the four
distances (left, top, right, bottom; DFL) and ``nc`` class logits.

``Detector.forward`` in training mode returns the raw per-level maps; ``Detector.decode`` (and
``ExportWrapper``) turn them into the YOLOv8 export layout ``[B, 4 + nc, N]``: ``xc, yc, w, h`` in
input pixels followed by sigmoid class scores.
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import asdict, dataclass
from typing import Optional, Sequence

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

STRIDES = (8, 16, 32)


@dataclass(frozen=True)
class ModelConfig:
    """Widths of the five backbone stages, C2f repeats per stage, classes, DFL bins."""

    nc: int = 3
    widths: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)
    depths: tuple[int, int, int, int] = (1, 2, 2, 1)
    reg_max: int = 16
    p2: bool = False  # an extra stride-4 head (for objects of a few pixels, e.g. shelf labels)
    act: str = "silu"  # "silu" or "relu" (ReLU folds into an int8 convolution; SiLU costs two int8 ops)
    # Thin stride-4 branch: 0 = the 32-channel C2f branch; c > 0 = stage-2 and P3 features cut to
    # c channels (1x1), added, one 3x3 conv, c-channel head branches.
    p2_width: int = 0
    # DFL bins of the stride-4 level (0 = reg_max): fewer bins (at most 4 px * bins per side) make
    # its box decoding, which runs on 4x as many anchors as the stride-8 level, cheap.
    p2_bins: int = 0
    # Head branch widths (box, class) per level at strides 8, 16, 32, flattened: (b8, c8, b16,
    # c16, b32, c32); () = YOLOv8's rule (box max(16, c/4, 4*reg_max), class max(c, nc)).
    head_widths: tuple[int, ...] = ()
    # Separable head: each 3x3 convolution of every head branch as a depthwise 3x3 followed by a
    # 1x1 (as YOLOv11's class branch), about an eighth of the multiply-adds at 64 channels.
    head_sep: bool = False

    @property
    def strides(self) -> tuple[int, ...]:
        return ((4,) if self.p2 else ()) + STRIDES

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return cls(nc=int(d["nc"]), widths=tuple(d["widths"]), depths=tuple(d["depths"]),
                   reg_max=int(d["reg_max"]), p2=bool(d.get("p2", False)), act=str(d.get("act", "silu")),
                   p2_width=int(d.get("p2_width", 0)), p2_bins=int(d.get("p2_bins", 0)),
                   head_widths=tuple(int(v) for v in d.get("head_widths", ())),
                   head_sep=bool(d.get("head_sep", False)))

    @property
    def level_bins(self) -> tuple[int, ...]:
        """DFL bins of each output level, in the order of :attr:`strides`."""
        return ((self.p2_bins or self.reg_max,) if self.p2 else ()) + (self.reg_max,) * len(STRIDES)


# YOLOv8n-sized reference (80 classes), for the inference-cost comparison only.
YOLOV8N_REFERENCE = ModelConfig(nc=80, widths=(16, 32, 64, 128, 256), depths=(1, 2, 2, 1), reg_max=16)


class ConvBNAct(nn.Module):
    """Conv2d (no bias) + BatchNorm + SiLU (ReLU in a model built with ``act="relu"``)."""

    def __init__(self, c_in: int, c_out: int, k: int = 1, s: int = 1, groups: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, s, k // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=1e-3, momentum=0.03)
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(weight, bias) of the convolution with the BatchNorm's running statistics folded in:
        what ``forward`` computes before the activation, in eval mode."""
        bn = self.bn
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        return self.conv.weight * scale[:, None, None, None], bn.bias - bn.running_mean * scale


class Bottleneck(nn.Module):
    """Two 3x3 convs with an optional residual."""

    def __init__(self, c: int, shortcut: bool):
        super().__init__()
        self.cv1 = ConvBNAct(c, c, 3)
        self.cv2 = ConvBNAct(c, c, 3)
        self.add = shortcut

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C2f(nn.Module):
    """CSP block: split in two, run n bottlenecks on one half keeping every output, fuse."""

    def __init__(self, c_in: int, c_out: int, n: int = 1, shortcut: bool = True):
        super().__init__()
        self.c = c_out // 2
        self.cv1 = ConvBNAct(c_in, 2 * self.c, 1)
        self.cv2 = ConvBNAct((2 + n) * self.c, c_out, 1)
        self.m = nn.ModuleList(Bottleneck(self.c, shortcut) for _ in range(n))

    # Set (eval mode, by :func:`export_form`) for the export's form of the last convolution.
    export_form = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._rest(self.cv1(x))

    def _rest(self, y: torch.Tensor) -> torch.Tensor:
        if self.export_form:
            return self._rest_summed(y)
        a, b = y.chunk(2, 1)
        ys = [a, b]
        for m in self.m:
            ys.append(m(ys[-1]))
        return self.cv2(torch.cat(ys, 1))

    def _rest_summed(self, y: torch.Tensor) -> torch.Tensor:
        """The export's form of :meth:`_rest`: cv2 (BatchNorm folded) over ``cat(y, m1, m2, ..)``
        as the sum of one 1x1 convolution per part, so the graph has no Concat (onnxruntime's
        int8 Concat re-scales every input; an int8 Add is cheaper). The same numbers."""
        w, bias = self.cv2.folded()
        c = self.c
        t = y[:, c:]
        out = F.conv2d(y, w[:, :2 * c], bias)
        for i, m in enumerate(self.m):
            t = m(t)
            out = out + F.conv2d(t, w[:, (2 + i) * c:(3 + i) * c])
        return self.cv2.act(out)

    def forward_upsampled(self, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        """``self(cat(upsample2x(low), high))`` in eval mode, with the part of the first 1x1
        convolution that reads ``low`` computed before the (nearest) upsampling: the same numbers,
        the upsampling moves cv1's output channels instead of ``low``'s and the convolution runs
        on a quarter of the cells (exact, as a 1x1 convolution commutes with nearest upsampling)."""
        if self.training:
            raise RuntimeError("C2f.forward_upsampled folds BatchNorm statistics: eval mode only")
        w, b = self.cv1.folded()
        c = low.shape[1]
        y = F.interpolate(F.conv2d(low, w[:, :c]), scale_factor=2.0, mode="nearest") + F.conv2d(high, w[:, c:], b)
        return self._rest(self.cv1.act(y))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained 5x5 max-pools, concatenated."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        c_mid = c_in // 2
        self.cv1 = ConvBNAct(c_in, c_mid, 1)
        self.cv2 = ConvBNAct(c_mid * 4, c_out, 1)
        self.pool = nn.MaxPool2d(5, 1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.cv1(x)
        p1 = self.pool(x)
        p2 = self.pool(p1)
        return self.cv2(torch.cat((x, p1, p2, self.pool(p2)), 1))


class Head(nn.Module):
    """Decoupled box (4*reg_max) and class (nc) branches per level."""

    def __init__(self, nc: int, chs: Sequence[int], reg_max: int, strides: Sequence[int] = STRIDES,
                 widths: Optional[Sequence[int]] = None, sep: bool = False):
        super().__init__()
        self.nc, self.reg_max, self.strides = nc, reg_max, tuple(strides)
        # branch widths (box, class) of each level: YOLOv8's rule from the first level's input,
        # unless given, either one pair for every level (the thin stride-4 head) or one per level
        if not widths:
            widths = (max(16, chs[0] // 4, reg_max * 4), max(chs[0], min(nc, 100))) * len(chs)
        elif len(widths) == 2:
            widths = tuple(widths) * len(chs)
        if len(widths) != 2 * len(chs) or min(widths) < 1:
            raise ValueError(f"model: head widths {tuple(widths)}: need a positive (box, class) pair "
                             f"for each of the {len(chs)} levels")
        self.sep = sep
        self.box = nn.ModuleList(self._branch(c, cb, 4 * reg_max) for c, cb in zip(chs, widths[0::2]))
        self.cls = nn.ModuleList(self._branch(c, cc, nc) for c, cc in zip(chs, widths[1::2]))

    def _branch(self, c_in: int, c: int, c_out: int) -> nn.Sequential:
        """Two 3x3 convolutions to ``c`` channels (each depthwise 3x3 + 1x1 when separable),
        then the 1x1 output layer (with bias)."""
        if self.sep:
            return nn.Sequential(ConvBNAct(c_in, c_in, 3, groups=c_in), ConvBNAct(c_in, c, 1),
                                 ConvBNAct(c, c, 3, groups=c), ConvBNAct(c, c, 1), nn.Conv2d(c, c_out, 1))
        return nn.Sequential(ConvBNAct(c_in, c, 3), ConvBNAct(c, c, 3), nn.Conv2d(c, c_out, 1))

    def init_bias(self, imgsz: int = 320) -> None:
        """Box logits start flat; class logits start at a low prior (~5 objects per image)."""
        for b, c, s in zip(self.box, self.cls, self.strides):
            nn.init.constant_(b[-1].bias, 1.0)
            nn.init.constant_(c[-1].bias, math.log(5 / self.nc / (imgsz / s) ** 2))

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        return [torch.cat(bc, 1) for bc in self.branches(feats)]

    def branches(self, feats: Sequence[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per level (box logits ``[B,4*bins,H,W]``, class logits ``[B,nc,H,W]``), not joined."""
        return [(b(f), c(f)) for f, b, c in zip(feats, self.box, self.cls)]


class Detector(nn.Module):
    """Backbone + PAN neck + head. ``forward`` returns per-level maps ``[B, 4*reg_max+nc, H, W]``."""

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        self.cfg = cfg
        w0, w1, w2, w3, w4 = cfg.widths
        d1, d2, d3, d4 = cfg.depths
        self.stem = ConvBNAct(3, w0, 3, 2)
        self.s2 = nn.Sequential(ConvBNAct(w0, w1, 3, 2), C2f(w1, w1, d1))
        self.s3 = nn.Sequential(ConvBNAct(w1, w2, 3, 2), C2f(w2, w2, d2))
        self.s4 = nn.Sequential(ConvBNAct(w2, w3, 3, 2), C2f(w3, w3, d3))
        self.s5 = nn.Sequential(ConvBNAct(w3, w4, 3, 2), C2f(w4, w4, d4), SPPF(w4, w4))
        n = max(1, d4)
        self.up4 = C2f(w4 + w3, w3, n, shortcut=False)
        self.up3 = C2f(w3 + w2, w2, n, shortcut=False)
        self.down3 = ConvBNAct(w2, w2, 3, 2)
        self.out4 = C2f(w2 + w3, w3, n, shortcut=False)
        self.down4 = ConvBNAct(w3, w3, 3, 2)
        self.out5 = C2f(w3 + w4, w4, n, shortcut=False)
        self.head = Head(cfg.nc, (w2, w3, w4), cfg.reg_max, widths=cfg.head_widths or None, sep=cfg.head_sep)
        self.head.init_bias()
        if not 0 <= cfg.p2_bins <= cfg.reg_max or cfg.p2_bins == 1 or cfg.p2_width < 0:
            raise ValueError(f"model: p2_bins {cfg.p2_bins} must be 0 or 2..reg_max ({cfg.reg_max}), "
                             f"p2_width {cfg.p2_width} at least 0")
        if cfg.p2 and cfg.p2_width:
            # Thin stride-4 branch: both inputs cut to p2_width channels first, so the work at
            # stride 4 stays a few 16-channel convolutions.
            c = cfg.p2_width
            self.lat2 = ConvBNAct(w1, c, 1)
            self.red3 = ConvBNAct(w2, c, 1)
            self.fuse2 = ConvBNAct(c, c, 3)
            self.head2 = Head(cfg.nc, (c,), cfg.level_bins[0], strides=(4,), widths=(c, c), sep=cfg.head_sep)
            self.head2.init_bias()
        elif cfg.p2:
            # Stride-4 branch, top-down only (FPN): P3's fused features upsampled onto stage 2's.
            # Every other output stays what it was, so a model trained without it warm-starts
            # (load_state_dict(strict=False): only these modules are new).
            self.up2 = C2f(w2 + w1, w1, n, shortcut=False)
            self.head2 = Head(cfg.nc, (w1,), cfg.level_bins[0], strides=(4,), widths=(w1, w1), sep=cfg.head_sep)
            self.head2.init_bias()
        if cfg.act not in ("silu", "relu"):
            raise ValueError(f"model: act {cfg.act!r} is not 'silu' or 'relu'")
        if cfg.act == "relu":
            for mod in self.modules():
                if isinstance(mod, ConvBNAct):
                    mod.act = nn.ReLU(inplace=True)
        self.register_buffer("dfl_bins", torch.arange(cfg.reg_max, dtype=torch.float32), persistent=False)

    def forward(self, x: torch.Tensor, joined: bool = True) -> list:
        """Per-level maps (``joined``), or per level (box logits, class logits): :meth:`branches`."""
        levels = self.branches(x)
        return [torch.cat(bc, 1) for bc in levels] if joined else levels

    def branches(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per output level, finest first: (box logits, class logits), as :meth:`forward`
        returns them joined along the channels. Inside :func:`export_form` (eval mode; the
        export): the neck's upsampling after the first 1x1 convolution of the block it feeds
        (:meth:`C2f.forward_upsampled`) and every C2f's last convolution as a sum
        (:meth:`C2f._rest_summed`), the same numbers for less work."""
        return self.head_branches(self.features(x))

    def features(self, x: torch.Tensor) -> tuple:
        """The head's inputs: (stride-4 features or None, P3, P4, P5 of the neck)."""
        upsample_late = self.up4.export_form
        p2 = self.s2(self.stem(x))
        p3 = self.s3(p2)
        p4 = self.s4(p3)
        p5 = self.s5(p4)
        if upsample_late:
            u4 = self.up4.forward_upsampled(p5, p4)
            n3 = self.up3.forward_upsampled(u4, p3)
        else:
            u4 = self.up4(torch.cat((F.interpolate(p5, scale_factor=2.0, mode="nearest"), p4), 1))
            n3 = self.up3(torch.cat((F.interpolate(u4, scale_factor=2.0, mode="nearest"), p3), 1))
        n4 = self.out4(torch.cat((self.down3(n3), u4), 1))
        n5 = self.out5(torch.cat((self.down4(n4), p5), 1))
        n2 = None
        if self.cfg.p2 and self.cfg.p2_width:
            n2 = self.fuse2(self.lat2(p2) + F.interpolate(self.red3(n3), scale_factor=2.0, mode="nearest"))
        elif self.cfg.p2:
            n2 = (self.up2.forward_upsampled(n3, p2) if upsample_late else
                  self.up2(torch.cat((F.interpolate(n3, scale_factor=2.0, mode="nearest"), p2), 1)))
        return n2, n3, n4, n5

    def head_branches(self, feats: tuple) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """:meth:`branches` from the head's inputs (:meth:`features`)."""
        n2, n3, n4, n5 = feats
        maps = self.head.branches((n3, n4, n5))
        return (self.head2.branches((n2,)) + maps) if n2 is not None else maps

    def flatten(self, maps: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-level maps -> (box logits [B,N,4,reg_max], class logits [B,N,nc], anchor xy [N,2]
        in input pixels (cell centres), stride [N,1])."""
        b = maps[0].shape[0]
        rm, nc = self.cfg.reg_max, self.cfg.nc
        boxes, clss = [], []
        for m, k in zip(maps, self.cfg.level_bins):
            f = m.flatten(2)  # B, C, n
            box = f[:, : 4 * k].view(b, 4, k, -1).permute(0, 3, 1, 2)
            if k < rm:  # a level with fewer bins: the missing ones get no probability
                box = F.pad(box, (0, rm - k), value=NO_BIN_LOGIT)
            boxes.append(box)
            clss.append(f[:, 4 * k:].permute(0, 2, 1))
        anchors, strides = make_anchors(maps, self.cfg.strides)
        return torch.cat(boxes, 1), torch.cat(clss, 1), anchors, strides

    def anchor_bins(self, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """DFL bins of each anchor ``[N,1]`` (float), in :meth:`flatten`'s order."""
        return torch.cat([torch.full((m.shape[-2] * m.shape[-1], 1), float(k))
                          for m, k in zip(maps, self.cfg.level_bins)])

    def dfl_distances(self, box_logits: torch.Tensor) -> torch.Tensor:
        """[B,N,4,reg_max] logits -> [B,N,4] expected distances in stride units."""
        return (box_logits.softmax(-1) * self.dfl_bins).sum(-1)

    def decode(self, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """Per-level maps -> ``[B, 4+nc, N]``: xcycwh in input pixels, sigmoid class scores.
        Consecutive levels with the same number of DFL bins are decoded together; a level with
        fewer bins on its own (the numbers of :meth:`flatten`'s padded bins, without a softmax
        over bins it does not have)."""
        bins, strides = self.cfg.level_bins, self.cfg.strides
        out, i = [], 0
        while i < len(maps):
            j = i + 1
            while j < len(maps) and bins[j] == bins[i]:
                j += 1
            out.append(_decode_levels(maps[i:j], strides[i:j], bins[i], self.dfl_bins))
            i = j
        return out[0] if len(out) == 1 else torch.cat(out, 2)


# Logit of a DFL bin a level does not have (softmax weight exp(-1e4) = 0; finite, so no NaN).
NO_BIN_LOGIT = -1.0e4


def _decode_levels(maps: Sequence[torch.Tensor], strides: Sequence[int], k: int,
                   dfl_bins: torch.Tensor) -> torch.Tensor:
    """Box decoding of levels that share one number ``k`` of DFL bins (``dfl_bins``: 0, 1, ...)."""
    b = maps[0].shape[0]
    cat = torch.cat([m.flatten(2) for m in maps], 2)  # B, C, N
    box = cat[:, : 4 * k].view(b, 4, k, -1).permute(0, 3, 1, 2)
    cls = cat[:, 4 * k:].permute(0, 2, 1)
    anchors, stride = make_anchors(maps, strides)
    d = (box.softmax(-1) * dfl_bins[:k]).sum(-1) * stride  # B,N,4 ltrb pixels
    lt, rb = d[..., :2], d[..., 2:]
    xy = anchors + (rb - lt) / 2
    wh = lt + rb
    return torch.cat((xy, wh, cls.sigmoid()), -1).permute(0, 2, 1)


def make_anchors(maps: Sequence[torch.Tensor], strides: Sequence[int] = STRIDES) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres in input pixels ``[N,2]`` and the stride of each ``[N,1]``."""
    if len(maps) != len(strides):
        raise ValueError(f"make_anchors: {len(maps)} maps for strides {tuple(strides)}")
    pts, strs = [], []
    for m, s in zip(maps, strides):
        h, w = m.shape[-2:]
        ys = (torch.arange(h, dtype=torch.float32) + 0.5) * s
        xs = (torch.arange(w, dtype=torch.float32) + 0.5) * s
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        pts.append(torch.stack((gx, gy), -1).view(-1, 2))
        strs.append(torch.full((h * w, 1), float(s)))
    return torch.cat(pts), torch.cat(strs)


@functools.lru_cache(maxsize=None)
def dfl_weights(k: int) -> torch.Tensor:
    """Fixed matrix ``[8, 4k]`` over one cell's box probabilities (unnormalised):
    outputs 0..3 sum ``j * p_j`` over each side's bins, outputs 4..7 sum ``p_j``. Built in numpy
    (in-place torch writes would trace as chains of scatter ops) and cached: :class:`ExportWrapper`
    makes them before the trace, which then takes them as constants. Not to be written to."""
    w = np.zeros((8, 4 * k), np.float32)
    for side in range(4):
        w[side, side * k:(side + 1) * k] = np.arange(k)
        w[4 + side, side * k:(side + 1) * k] = 1.0
    return torch.from_numpy(w)


@functools.lru_cache(maxsize=None)
def ltrb_to_xywh_weights(stride: float) -> torch.Tensor:
    """Fixed matrix ``[4, 4]``: distances (l, t, r, b) in cells -> box centre
    offset from the cell centre and size, in pixels: ``(r - l)/2, (b - t)/2, l + r, t + b``."""
    a = np.array([[-0.5, 0.0, 0.5, 0.0],   # xc: (r - l) / 2
                  [0.0, -0.5, 0.0, 0.5],   # yc: (b - t) / 2
                  [1.0, 0.0, 1.0, 0.0],    # w: l + r
                  [0.0, 1.0, 0.0, 1.0]],   # h: t + b
                 np.float32) * np.float32(stride)
    return torch.from_numpy(a)


def decode_branches(branches: Sequence[tuple[torch.Tensor, torch.Tensor]], strides: Sequence[int],
                    bins: Sequence[int]) -> torch.Tensor:
    """The export's box decoding: per-level (box, class) logits -> ``[B, 4+nc, N]``, the same
    numbers as :meth:`Detector.decode` but computed on the maps as they are (channels first, each
    flattened to ``[B, C, cells]``), with no transposes: the DFL softmax expectation as exp (each
    side's logits less their largest, so every exp is at most 1 and each side's sum at least 1;
    in the int8 file :func:`~detectors.training.quantize.fold_softmax_shift` replaces the largest
    by a bound, so a sum there is at least ``exp(-80)``), one fixed matrix product (numerator and denominator per side) and a division; the box as a
    second fixed matrix product plus the cell centres. Matrix products rather than 1x1
    convolutions: onnxruntime reorders a convolution's input and output into its blocked layout
    and back, which cost more than the products (measured: 0.51 vs 0.91 ms for a 120x160 level)."""
    if not len(branches) == len(strides) == len(bins):
        raise ValueError(f"decode_branches: {len(branches)} levels, strides {tuple(strides)}, bins {tuple(bins)}")
    outs = []
    for (box, cls), s, k in zip(branches, strides, bins):
        b, _, h, w = box.shape
        sides = box.view(b, 4, k, h, w)
        e = torch.exp(sides - sides.amax(2, keepdim=True)).view(b, 4 * k, h * w)
        nd = torch.matmul(dfl_weights(k).to(box.dtype), e)
        d = nd[:, :4] / nd[:, 4:]  # l, t, r, b in cells
        ys = (torch.arange(h, dtype=box.dtype) + 0.5) * s
        xs = (torch.arange(w, dtype=box.dtype) + 0.5) * s
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        centre = torch.stack((gx, gy, torch.zeros_like(gx), torch.zeros_like(gy))).view(1, 4, h * w)
        xywh = torch.matmul(ltrb_to_xywh_weights(s).to(box.dtype), d) + centre
        outs.append(torch.cat((xywh, cls.flatten(2).sigmoid()), 1))
    return outs[0] if len(outs) == 1 else torch.cat(outs, 2)


@contextlib.contextmanager
def export_form(model: nn.Module):
    """Within: ``model``'s C2f blocks compute in the export's form (BatchNorm folded: the neck's
    upsampling late, no Concat before the last convolution); the same numbers. Eval mode only."""
    blocks = [m for m in model.modules() if isinstance(m, C2f)]
    if model.training:
        raise RuntimeError("export_form folds BatchNorm statistics: eval mode only")
    for b in blocks:
        b.export_form = True
    try:
        yield model
    finally:
        for b in blocks:
            b.export_form = False


class ExportWrapper(nn.Module):
    """Graph for ONNX: image ``[1,3,H,W]`` float 0..1 RGB -> ``[1, 4+nc, N]`` (the decoding of
    :func:`decode_branches`; the network in :func:`export_form`)."""

    def __init__(self, model: Detector):
        super().__init__()
        self.model = model
        for k, s in zip(model.cfg.level_bins, model.cfg.strides):  # made outside the trace
            dfl_weights(k), ltrb_to_xywh_weights(s)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cfg = self.model.cfg
        # called as the module (not .branches) so the exported nodes are named /model/...
        with export_form(self.model):
            maps = self.model(x, joined=False)
        return decode_branches(maps, cfg.strides, cfg.level_bins)


class ReferenceExportWrapper(nn.Module):
    """Graph for ONNX with :meth:`Detector.decode`'s form of the decoding (the bins moved last,
    a softmax over them, then back), the form an Ultralytics export also
    takes; the speed benchmark's reference is exported with it."""

    def __init__(self, model: Detector):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model.decode(self.model(x))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
