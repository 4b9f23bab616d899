"""Detection evaluation for ``edge eval``: COCO-style AP, precision and recall, PR plots.

Metrics are pure numpy (no torch, scipy or pycocotools):

- **Matching** (:func:`match_detections`): per image and class, predictions are taken in order of
  descending confidence (stable for ties); each takes the unmatched ground-truth box of its class
  with the highest IoU, if that IoU is ``>=`` the threshold; each ground-truth box is matched at
  most once, so duplicates are false positives. A prediction that matches no ground truth but
  overlaps an *ignore* box (a barely visible simulated object) by ``>=`` the threshold is neither
  a true nor a false positive; an ignore box may absorb any number of predictions (like COCO's
  crowd regions).
- **AP** (:func:`average_precision_101`): COCO's 101-point interpolation. Predictions of a class
  from all images are ranked by confidence; the precision envelope (the running maximum from the
  right) is sampled at recall 0, 0.01, ..., 1.00 (the first ranked point whose recall reaches
  each level, 0 beyond the highest recall) and averaged. AP50 uses IoU 0.50, AP50-95 is the mean
  over IoU 0.50, 0.55, ..., 0.95. Unlike pycocotools there is no per-image cap on detections and
  no area ranges.
  With ``voc`` interpolation (:func:`average_precision_voc`) AP is VOC's all-point area under
  the precision envelope instead.
- **Annotated classes**: a YOLO folder's ``sources.json`` says which classes each source (file
  name prefix) annotates; in an image, detections of a class its source does not annotate are
  neither true nor false positives (the object may be there unlabelled), and AP is also
  reported per source. Classes named *absent* (known to be in none of the images) count as
  annotated everywhere.
- **False positives on empty images**: per class, the detections at the confidence threshold
  per image that annotates the class and holds no object (nor ignore box) of it: a tomato
  detector's detections per warehouse photo, say.
- **Precision and recall** at a confidence threshold use IoU 0.50 and the predictions with
  ``confidence >= threshold``. Because matching is greedy in confidence order, the matches of those
  predictions are the same as if only they had been produced, so one low-threshold detection pass
  gives the full PR curve and the operating point.

Classes without ground truth have no AP, precision or recall (``None``, shown as ``n/a``) and are
left out of the means; a class with ground truth and no predictions has AP 0.
"""

from __future__ import annotations

import json as _json
import logging
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple, Optional, Sequence, TextIO, Union

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import ConfigError, EdgeError
from edge.interfaces import Detector as _Detector
from edge.types import Detections, edges_to_centres, truth_to_gt
from edge.urls import parse_url

log = logging.getLogger(__name__)

IOU_50: float = 0.5
# COCO's 0.50:0.05:0.95, rounded so each threshold is the double nearest its decimal value
# (np.linspace gives 0.8999999999999999 for 0.90).
IOU_THRESHOLDS_50_95: tuple[float, ...] = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))
RECALL_LEVELS_101: np.ndarray = np.linspace(0.0, 1.0, 101)
RECALL_LEVELS_101.flags.writeable = False
# Run the detector this low for AP (full PR curve); the configured threshold is applied after.
AP_DETECT_CONF: float = 0.001
DEFAULT_SIM_SEEDS: tuple[int, ...] = tuple(range(1_000_000, 1_000_200))
# Camera for sim:// sets when none is given: 640x480, 70 degrees horizontal, no distortion.
DEFAULT_SIM_SIZE_WH: tuple[int, int] = (640, 480)
DEFAULT_SIM_HFOV_DEG: float = 70.0


# --------------------------------------------------------------------------------------------
# Pure metrics
# --------------------------------------------------------------------------------------------

def _boxes(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 4), np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{name}: expected shape (N, 4) xyxy, got {arr.shape}")
    return arr


def _vector(a, n: int, dtype, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} values to match the boxes, got {arr.shape[0]}")
    return arr


def _box_size(xyxy: np.ndarray) -> np.ndarray:
    """Square root of the area of (N, 4) xyxy boxes (0 for empty ones)."""
    wh = np.clip(xyxy[:, 2:] - xyxy[:, :2], 0.0, None)
    return np.sqrt(wh[:, 0] * wh[:, 1])


def box_iou_xyxy(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` (N, 4) with every box in ``b`` (M, 4): (N, M) float64."""
    a = _boxes(a_xyxy, "a_xyxy")
    b = _boxes(b_xyxy, "b_xyxy")
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0.0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou


class ImageMatches(NamedTuple):
    """Result of matching one image: ``tp`` and ``ignored`` are (N_pred, T) bool, one column
    per IoU threshold, rows in the caller's prediction order; a row neither TP nor ignored is
    a false positive at that threshold."""

    tp: np.ndarray
    ignored: np.ndarray


def match_detections(
    pred_xyxy,
    pred_conf,
    pred_cls,
    gt_xyxy,
    gt_cls,
    iou_thresholds: Sequence[float] = IOU_THRESHOLDS_50_95,
    *,
    ignore_xyxy=None,
    ignore_cls=None,
) -> ImageMatches:
    """Greedy matching of one image's predictions to its ground truth at each IoU threshold.

    Per class, predictions in descending confidence order each take the unmatched ground-truth
    box with the highest IoU (``>=`` threshold); each ground-truth box is matched once. Ignore
    boxes (optional) absorb unmatched predictions of their class that overlap them by the
    threshold. Inputs are not modified.
    """
    pred = _boxes(pred_xyxy, "pred_xyxy")
    n = pred.shape[0]
    conf = _vector(pred_conf, n, np.float64, "pred_conf")
    pcls = _vector(pred_cls, n, np.int64, "pred_cls")
    gt = _boxes(gt_xyxy, "gt_xyxy")
    gcls = _vector(gt_cls, gt.shape[0], np.int64, "gt_cls")
    ign = _boxes(ignore_xyxy if ignore_xyxy is not None else np.zeros((0, 4)), "ignore_xyxy")
    icls = _vector(ignore_cls if ignore_cls is not None else np.zeros(0), ign.shape[0], np.int64, "ignore_cls")
    thr = np.asarray(iou_thresholds, dtype=np.float64).reshape(-1)
    if thr.size == 0 or np.any((thr <= 0) | (thr > 1)):
        raise ValueError(f"iou_thresholds: expected values in (0, 1], got {thr.tolist()}")
    n_thr = thr.shape[0]
    tp = np.zeros((n, n_thr), dtype=bool)
    ignored = np.zeros((n, n_thr), dtype=bool)
    order = np.argsort(-conf, kind="stable")
    for c in np.unique(pcls):
        p_idx = order[pcls[order] == c]  # this class's predictions, best first
        g_sel = gcls == c
        i_sel = icls == c
        iou_gt = box_iou_xyxy(pred[p_idx], gt[g_sel])  # (P, G)
        iou_ign = box_iou_xyxy(pred[p_idx], ign[i_sel])  # (P, I)
        best_ign = iou_ign.max(axis=1) if iou_ign.shape[1] else np.zeros(len(p_idx))
        ign_hit = best_ign[:, None] >= thr[None, :]  # (P, T)
        if iou_gt.shape[1] == 0:
            ignored[p_idx] = ign_hit
            continue
        taken = np.zeros((n_thr, iou_gt.shape[1]), dtype=bool)  # (T, G)
        can_match = iou_gt.max(axis=1) >= thr.min()
        for row, i in enumerate(p_idx):
            if not can_match[row]:
                ignored[i] = ign_hit[row]
                continue
            ious = iou_gt[row]
            cand = (ious[None, :] >= thr[:, None]) & ~taken  # (T, G)
            scored = np.where(cand, ious[None, :], -1.0)
            best = scored.argmax(axis=1)
            hit = cand[np.arange(n_thr), best]
            taken[np.arange(n_thr)[hit], best[hit]] = True
            tp[i] = hit
            ignored[i] = ~hit & ign_hit[row]
    return ImageMatches(tp, ignored)


def precision_envelope(precision: np.ndarray) -> np.ndarray:
    """Running maximum of ``precision`` from the right (monotone non-increasing)."""
    p = np.asarray(precision, dtype=np.float64)
    return np.maximum.accumulate(p[::-1])[::-1] if p.size else p.copy()


def average_precision_101(recall: np.ndarray, precision: np.ndarray) -> float:
    """COCO 101-point interpolated AP of a ranked list.

    ``recall`` (non-decreasing) and ``precision`` are the cumulative values after each ranked
    prediction. At each recall level r in 0, 0.01, ..., 1 the interpolated precision is the
    envelope at the first rank whose recall reaches r, or 0 if none does; AP is their mean.
    """
    rec = np.asarray(recall, dtype=np.float64).reshape(-1)
    prec = np.asarray(precision, dtype=np.float64).reshape(-1)
    if rec.shape != prec.shape:
        raise ValueError(f"recall and precision: expected equal lengths, got {rec.size} and {prec.size}")
    if rec.size == 0:
        return 0.0
    env = precision_envelope(prec)
    idx = np.searchsorted(rec, RECALL_LEVELS_101, side="left")
    sampled = np.where(idx < rec.size, env[np.minimum(idx, rec.size - 1)], 0.0)
    return float(sampled.mean())


def average_precision_voc(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC's all-point AP (VOC 2010 on): the area under the precision envelope, summed over
    every rank where recall rises. ``recall``/``precision`` are the ranked cumulative values."""
    rec = np.asarray(recall, dtype=np.float64).reshape(-1)
    prec = np.asarray(precision, dtype=np.float64).reshape(-1)
    if rec.size == 0:
        return 0.0
    env = precision_envelope(prec)
    d_rec = np.diff(np.concatenate([[0.0], rec]))
    return float(np.sum(d_rec * env))


AP_INTERPOLATIONS = {"coco-101": average_precision_101, "voc": average_precision_voc}


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ClassMetrics:
    """Metrics of one class. ``n_pred`` counts predictions at the report's confidence threshold;
    AP, precision and recall are ``None`` where undefined (no ground truth; precision also
    without predictions)."""

    class_id: int
    name: str
    n_gt: int
    n_pred: int
    ap50: Optional[float]
    ap50_95: Optional[float]
    precision: Optional[float]
    recall: Optional[float]


@dataclass(frozen=True, eq=False)
class PRCurve:
    """Ranked precision-recall points of one class at IoU 0.50 (raw, not interpolated);
    ``confidence`` is the score at each rank."""

    class_id: int
    name: str
    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    ap50: Optional[float]


def _mean(values: Iterable[Optional[float]]) -> Optional[float]:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _fmt(v: Optional[float]) -> str:
    return "n/a" if v is None else f"{v:.3f}"


@dataclass(frozen=True)
class EmptyImageFP:
    """Detections of one class (at the report's confidence threshold) on the images that
    annotate the class but hold no object of it: every one a false positive."""

    class_id: int
    name: str
    n_images: int
    n_det: int

    @property
    def per_image(self) -> Optional[float]:
        return self.n_det / self.n_images if self.n_images else None


@dataclass(frozen=True)
class EvalReport:
    """Per-class metrics and their means (over classes with ground truth) for a data set."""

    classes: tuple[ClassMetrics, ...]
    n_images: int
    conf_threshold: float
    iou_thresholds: tuple[float, ...] = IOU_THRESHOLDS_50_95
    interpolation: str = "coco-101"
    source: str = ""
    curves: tuple[PRCurve, ...] = field(default=(), compare=False, repr=False)
    min_size_px: float = 0.0
    # (source prefix, its report) per source of a folder with sources.json
    per_source: tuple[tuple[str, "EvalReport"], ...] = ()
    # per class: images that annotate it and hold none of it, and its detections on them at the
    # confidence threshold
    empty_fp: tuple[EmptyImageFP, ...] = ()

    def _evaluated(self) -> list[ClassMetrics]:
        return [c for c in self.classes if c.n_gt > 0]

    @property
    def map50(self) -> Optional[float]:
        return _mean(c.ap50 for c in self._evaluated())

    @property
    def map50_95(self) -> Optional[float]:
        return _mean(c.ap50_95 for c in self._evaluated())

    @property
    def mean_precision(self) -> Optional[float]:
        return _mean(c.precision for c in self._evaluated())

    @property
    def mean_recall(self) -> Optional[float]:
        return _mean(c.recall for c in self._evaluated())

    def by_name(self, name: str) -> ClassMetrics:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(f"EvalReport: no class {name!r} (have {[c.name for c in self.classes]})")

    def to_dict(self) -> dict:
        """Plain JSON-ready dict (``None`` for n/a)."""
        return {
            "source": self.source,
            "n_images": self.n_images,
            "conf_threshold": self.conf_threshold,
            "iou_thresholds": list(self.iou_thresholds),
            "interpolation": self.interpolation,
            "min_size_px": self.min_size_px,
            "classes": [
                {"class_id": c.class_id, "name": c.name, "n_gt": c.n_gt, "n_pred": c.n_pred,
                 "ap50": c.ap50, "ap50_95": c.ap50_95, "precision": c.precision, "recall": c.recall}
                for c in self.classes
            ],
            "mean": {"ap50": self.map50, "ap50_95": self.map50_95,
                     "precision": self.mean_precision, "recall": self.mean_recall},
            "per_source": {name: {"n_images": r.n_images,
                                  "classes": {c.name: {"n_gt": c.n_gt, "ap50": c.ap50, "ap50_95": c.ap50_95}
                                              for c in r.classes if c.n_gt > 0},
                                  "fp_on_empty_images": {e.name: {"n_images": e.n_images, "n_det": e.n_det,
                                                                  "per_image": e.per_image}
                                                         for e in r.empty_fp if e.n_images}}
                           for name, r in self.per_source},
            "fp_on_empty_images": [{"class_id": e.class_id, "name": e.name, "n_images": e.n_images,
                                    "n_det": e.n_det, "per_image": e.per_image} for e in self.empty_fp],
        }

    def format_table(self) -> str:
        """A fixed-width table for people, one row per class and a mean row."""
        width = max([len("class"), len("mean")] + [len(c.name) for c in self.classes])
        head = f"{'class':<{width}}  {'n_gt':>6}  {'n_pred':>6}  {'AP50':>6}  {'AP50-95':>7}  {'P':>6}  {'R':>6}"
        lines = [
            f"{self.source or 'data'}: {self.n_images} images, P/R at confidence >= "
            f"{self.conf_threshold:g} and IoU 0.50, AP {self.interpolation}"
            + (f", objects under {self.min_size_px:g} px left out" if self.min_size_px > 0 else ""),
            head,
            "-" * len(head),
        ]
        for c in self.classes:
            lines.append(f"{c.name:<{width}}  {c.n_gt:>6}  {c.n_pred:>6}  {_fmt(c.ap50):>6}  "
                         f"{_fmt(c.ap50_95):>7}  {_fmt(c.precision):>6}  {_fmt(c.recall):>6}")
        ev = self._evaluated()
        lines.append("-" * len(head))
        lines.append(f"{'mean':<{width}}  {sum(c.n_gt for c in ev):>6}  "
                     f"{sum(c.n_pred for c in self.classes):>6}  {_fmt(self.map50):>6}  "
                     f"{_fmt(self.map50_95):>7}  {_fmt(self.mean_precision):>6}  "
                     f"{_fmt(self.mean_recall):>6}")
        if self.per_source:
            lines.append("")
            lines.append("per source (AP50-95 in brackets; classes each source annotates):")
            w = max(len(n) for n, _ in self.per_source)
            for name, r in self.per_source:
                parts = [f"{c.name} {_fmt(c.ap50)} ({_fmt(c.ap50_95)}) of {c.n_gt}" for c in r.classes if c.n_gt > 0]
                fps = [f"{e.name} {e.per_image:.3f}" for e in r.empty_fp if e.n_images]
                lines.append(f"  {name:<{w}}  {r.n_images:>5} images  " + ("; ".join(parts) or "no objects")
                             + (f"; false positives per image without the class: {', '.join(fps)}" if fps else ""))
        if self.empty_fp:
            lines.append("")
            lines.append(f"false positives on images without the class (confidence >= {self.conf_threshold:g}):")
            for e in self.empty_fp:
                per = "n/a" if e.per_image is None else f"{e.per_image:.3f}"
                lines.append(f"  {e.name:<{width}}  {e.n_det:>5} detections on {e.n_images:>5} images: {per} per image")
        return "\n".join(lines)


class DetectionEvaluator:
    """Accumulates matched images and builds an :class:`EvalReport`.

    ``names`` gives the classes to report (class id = index). ``iou_thresholds`` must contain
    0.50 (for AP50, precision and recall).
    """

    def __init__(self, names: Sequence[str], iou_thresholds: Sequence[float] = IOU_THRESHOLDS_50_95,
                 min_size_px: float = 0.0, interpolation: str = "coco-101"):
        if interpolation not in AP_INTERPOLATIONS:
            raise ValueError(f"DetectionEvaluator: interpolation {interpolation!r} is not one of "
                             f"{sorted(AP_INTERPOLATIONS)}")
        self.interpolation = interpolation
        self.names = tuple(str(n) for n in names)
        if not (math.isfinite(min_size_px) and min_size_px >= 0):
            raise ValueError(f"DetectionEvaluator: min_size_px must be >= 0, got {min_size_px}")
        self.min_size_px = float(min_size_px)
        if not self.names:
            raise ValueError("DetectionEvaluator: names is empty; need at least one class")
        self.iou_thresholds = tuple(float(t) for t in iou_thresholds)
        if IOU_50 not in self.iou_thresholds:
            raise ValueError(f"DetectionEvaluator: iou_thresholds must contain 0.5, got {self.iou_thresholds}")
        self._i50 = self.iou_thresholds.index(IOU_50)
        self._conf: list[np.ndarray] = []
        self._cls: list[np.ndarray] = []
        self._tp: list[np.ndarray] = []
        self._ign: list[np.ndarray] = []
        self._n_gt = np.zeros(len(self.names), dtype=np.int64)
        self.n_images = 0
        self._empty_images = np.zeros(len(self.names), dtype=np.int64)
        self._empty_conf: list[list[np.ndarray]] = [[] for _ in self.names]

    def add(self, pred_xyxy, pred_conf, pred_cls, gt_xyxy, gt_cls, *, ignore_xyxy=None, ignore_cls=None,
            annotated: Optional[Iterable[int]] = None) -> ImageMatches:
        """Match one image and keep its results; returns the matches.

        With ``min_size_px`` set (COCO's area ranges), ground truth whose size (square root of
        the box area, image pixels) is below it becomes an ignore box, and a prediction that
        small which matches nothing is ignored too, not a false positive. ``annotated``: the
        class ids the image's annotation covers (``None``: all); predictions of other classes
        are ignored (neither true nor false positives)."""
        ann = None if annotated is None else frozenset(int(c) for c in annotated)
        pcls_all = np.asarray(pred_cls, dtype=np.int64).reshape(-1)
        gcls_all = np.asarray(gt_cls, dtype=np.int64).reshape(-1)
        icls_all = np.asarray(ignore_cls if ignore_cls is not None else np.zeros(0), np.int64).reshape(-1)
        pconf_all = np.asarray(pred_conf, dtype=np.float64).reshape(-1)
        for c in range(len(self.names)):
            if (ann is None or c in ann) and not np.any(gcls_all == c) and not np.any(icls_all == c):
                self._empty_images[c] += 1
                self._empty_conf[c].append(pconf_all[pcls_all == c])
        if self.min_size_px > 0:
            gt_xyxy, gt_cls, ignore_xyxy, ignore_cls = self._split_small(gt_xyxy, gt_cls, ignore_xyxy, ignore_cls)
        m = match_detections(pred_xyxy, pred_conf, pred_cls, gt_xyxy, gt_cls, self.iou_thresholds,
                             ignore_xyxy=ignore_xyxy, ignore_cls=ignore_cls)
        if self.min_size_px > 0 and len(m.tp):
            small = _box_size(_boxes(pred_xyxy, "pred_xyxy")) < self.min_size_px
            m = ImageMatches(m.tp, m.ignored | (small[:, None] & ~m.tp))
        if ann is not None and len(m.tp):
            other = ~np.isin(pcls_all, list(ann))
            m = ImageMatches(m.tp & ~other[:, None], m.ignored | other[:, None])
        gcls = np.asarray(gt_cls, dtype=np.int64).reshape(-1)
        valid = (gcls >= 0) & (gcls < len(self.names))
        self._n_gt += np.bincount(gcls[valid], minlength=len(self.names))
        self._conf.append(np.asarray(pred_conf, dtype=np.float64).reshape(-1))
        self._cls.append(np.asarray(pred_cls, dtype=np.int64).reshape(-1))
        self._tp.append(m.tp)
        self._ign.append(m.ignored)
        self.n_images += 1
        return m

    def _split_small(self, gt_xyxy, gt_cls, ignore_xyxy, ignore_cls):
        gt = _boxes(gt_xyxy, "gt_xyxy")
        gc = _vector(gt_cls, gt.shape[0], np.int64, "gt_cls")
        ig = _boxes(ignore_xyxy if ignore_xyxy is not None else np.zeros((0, 4)), "ignore_xyxy")
        ic = _vector(ignore_cls if ignore_cls is not None else np.zeros(0), ig.shape[0], np.int64, "ignore_cls")
        small = _box_size(gt) < self.min_size_px
        return gt[~small], gc[~small], np.concatenate([ig, gt[small]]), np.concatenate([ic, gc[small]])

    def add_detections(self, det: Detections, gt_xyxy, gt_cls, *, ignore_xyxy=None, ignore_cls=None) -> ImageMatches:
        return self.add(det.xyxy, det.confidence, det.class_id, gt_xyxy, gt_cls,
                        ignore_xyxy=ignore_xyxy, ignore_cls=ignore_cls)

    def report(self, conf_threshold: float, source: str = "") -> EvalReport:
        """Metrics over everything added; precision/recall at ``conf_threshold``."""
        if not 0.0 <= conf_threshold <= 1.0:
            raise ValueError(f"conf_threshold: {conf_threshold} is not between 0 and 1")
        n_thr = len(self.iou_thresholds)
        conf = np.concatenate(self._conf) if self._conf else np.zeros(0)
        cls = np.concatenate(self._cls) if self._cls else np.zeros(0, np.int64)
        tp = np.concatenate(self._tp) if self._tp else np.zeros((0, n_thr), bool)
        ign = np.concatenate(self._ign) if self._ign else np.zeros((0, n_thr), bool)
        classes, curves = [], []
        for c, name in enumerate(self.names):
            sel = np.flatnonzero(cls == c)
            sel = sel[np.argsort(-conf[sel], kind="stable")]
            n_gt = int(self._n_gt[c])
            n_pred = int(np.count_nonzero(conf[sel] >= conf_threshold))
            if n_gt == 0:
                classes.append(ClassMetrics(c, name, 0, n_pred, None, None, None, None))
                continue
            aps = []
            for t in range(n_thr):
                keep = ~ign[sel, t]
                hits = tp[sel, t][keep]
                ctp = np.cumsum(hits)
                cfp = np.cumsum(~hits)
                rec = ctp / n_gt
                prec = ctp / np.maximum(ctp + cfp, 1)
                aps.append(AP_INTERPOLATIONS[self.interpolation](rec, prec))
                if t == self._i50:
                    cf = conf[sel][keep]
                    curves.append(PRCurve(c, name, rec, prec, cf, aps[-1]))
                    k = int(np.count_nonzero(cf >= conf_threshold))
                    tp_k = int(ctp[k - 1]) if k else 0
                    precision = tp_k / k if k else None
                    recall = tp_k / n_gt
            classes.append(ClassMetrics(c, name, n_gt, n_pred, aps[self._i50],
                                        float(np.mean(aps)), precision, recall))
        empty = tuple(
            EmptyImageFP(c, name, int(self._empty_images[c]),
                         int(sum(np.count_nonzero(v >= conf_threshold) for v in self._empty_conf[c])))
            for c, name in enumerate(self.names))
        return EvalReport(tuple(classes), self.n_images, float(conf_threshold),
                          self.iou_thresholds, interpolation=self.interpolation, source=source,
                          curves=tuple(curves), min_size_px=self.min_size_px, empty_fp=empty)


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------

def plot_pr(report: Union[EvalReport, Sequence[PRCurve]], path_png: Union[str, Path]) -> Path:
    """Write precision-recall curves per class at IoU 0.50 to a PNG; returns the path.

    Each class shows its interpolated curve (the precision envelope that AP samples) and, faint,
    the raw ranked precision/recall points.

    Needs matplotlib (extras ``[dev]`` or ``[train]``); raises :class:`EdgeError` naming the
    fix when it is missing.
    """
    curves = report.curves if isinstance(report, EvalReport) else tuple(report)
    try:
        import matplotlib
        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise EdgeError(
            f"cannot write the PR plot {path_png}: matplotlib is not installed "
            "(pip install 'edgerange[dev]' or matplotlib>=3.7)") from exc
    path = Path(path_png)
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    try:
        for cv in curves:
            if cv.recall.size == 0:
                ax.plot([], [], label=f"{cv.name} AP50 {_fmt(cv.ap50)} (no predictions)")
                continue
            # Solid: the interpolated (envelope) curve AP averages; faint: the raw ranked points.
            env = precision_envelope(cv.precision)
            (line,) = ax.step(np.concatenate([[0.0], cv.recall]), np.concatenate([[env[0]], env]),
                              where="pre", linewidth=1.6, label=f"{cv.name} AP50 {_fmt(cv.ap50)}")
            ax.plot(cv.recall, cv.precision, linewidth=0.8, alpha=0.35, color=line.get_color())
        ax.set_xlim(0.0, 1.0)
        ax.set_ylim(0.0, 1.05)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_title("precision-recall at IoU 0.50")
        ax.grid(True, alpha=0.3)
        if curves:
            ax.legend(loc="lower left")
        try:
            fig.savefig(path, format="png")
        except OSError as exc:
            raise EdgeError(f"cannot write the PR plot {path}: {exc}") from exc
    finally:
        plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------

class EvalSample(NamedTuple):
    """One evaluation image: BGR uint8 image, ground truth (N, 4) float32 xyxy and (N,) int64
    class ids, boxes to ignore (barely visible simulated objects) and where it came from."""

    image_bgr: np.ndarray
    gt_xyxy: np.ndarray
    gt_cls: np.ndarray
    ignore_xyxy: np.ndarray
    ignore_cls: np.ndarray
    source: str
    # class ids the annotation covers (None: all) and the sources.json prefix ("" without one)
    annotated: Optional[frozenset] = None
    group: str = ""


def parse_seeds(text: str, where: str = "seeds") -> tuple[int, ...]:
    """``"5"``, ``"1,4,9"``, ``"1000000-1000199"`` (inclusive) or a mix, e.g. ``"1-3,7"``."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo_s, dash, hi_s = part.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if dash else lo
        except ValueError:
            raise ConfigError(f"{where}: {part!r} is not a seed, a list 'a,b' or a range 'a-b'") from None
        if lo < 0 or hi < lo:
            raise ConfigError(f"{where}: {part!r} is not a range of non-negative seeds (a-b, a <= b)")
        seeds.extend(range(lo, hi + 1))
    if not seeds:
        raise ConfigError(f"{where}: no seeds in {text!r}")
    return tuple(seeds)


def _iter_sim(spec: str, names, camera, mount, limit) -> Iterator[EvalSample]:
    import sim  # local: the simulator is only needed for sim:// sets

    parsed = parse_url(spec, error=ConfigError)
    kind = parsed.target.strip("/").lower()
    if kind not in sim.SCENE_KINDS:
        raise ConfigError(f"{spec}: unknown scene {kind!r}; expected sim://KIND?seeds=A-B with KIND "
                          f"one of {list(sim.SCENE_KINDS)}")
    query = parsed.options.check(("seeds",), "an evaluation set")
    seeds = parse_seeds(",".join(query.all("seeds")), f"{spec}: seeds") if "seeds" in query else DEFAULT_SIM_SEEDS
    if camera is None:
        camera = CameraModel.from_fov(*DEFAULT_SIM_SIZE_WH, DEFAULT_SIM_HFOV_DEG)
    if mount is None:
        mount = sim.default_mount(kind)
    for k, seed in enumerate(seeds):
        if limit is not None and k >= limit:
            return
        image, truths = sim.make_scene(kind, seed, camera, mount).render()
        gt, gc, ig, ic = truth_to_gt(truths, names)
        yield EvalSample(image, gt, gc, ig, ic, f"sim://{kind}?seeds={seed}")


def _iter_folder(spec: str, names, limit) -> Iterator[EvalSample]:
    import cv2  # local: keeps the metrics importable without OpenCV's start-up cost

    from detectors import datasets

    items = datasets.load_folder(Path(spec), list(names))
    for k, item in enumerate(items):
        if limit is not None and k >= limit:
            return
        image = cv2.imread(str(item.path), cv2.IMREAD_COLOR)
        if image is None:
            raise datasets.DatasetError(f"{item.path}: cannot decode image")
        # annotation files draw boxes in pixel edges; detections are in pixel centres
        yield EvalSample(image, edges_to_centres(item.xyxy),
                         np.asarray(item.class_id, np.int64).reshape(-1),
                         edges_to_centres(item.ignore_xyxy),
                         np.asarray(item.ignore_class_id, np.int64).reshape(-1), str(item.path),
                         item.annotated, item.source)


def iter_eval_data(spec: str, names: Sequence[str], *, camera=None, mount=None,
                   limit: Optional[int] = None) -> Iterator[EvalSample]:
    """Yield :class:`EvalSample` s from a VOC folder (``images/`` + ``annotations/*.xml``), a
    YOLO folder (``images/`` + ``labels/*.txt``, and ignore boxes from ``ignore/*.txt`` where
    the folder has them: ``render_synth`` writes them) or a ``sim://KIND?seeds=A-B`` scene set.

    ``names`` maps class names to ids (index). For ``sim://``, see :func:`truth_to_gt` for what
    counts as ground truth and what is ignored; ``camera`` (``None``: 640x480, 70 degrees, no
    distortion) and ``mount`` (``None``: the scene kind's default) go to the simulator; seeds
    default to 1000000-1000199 (training must not use them). ``limit`` caps the number of images.
    """
    if limit is not None and limit < 0:
        raise ConfigError(f"limit: {limit} is negative")
    if spec.startswith("sim://"):
        yield from _iter_sim(spec, names, camera, mount, limit)
        return
    if "://" in spec:
        raise ConfigError(f"{spec}: unknown data set scheme; expected a folder or sim://KIND?seeds=A-B")
    if not Path(spec).is_dir():
        raise ConfigError(f"{spec}: data set folder not found")
    yield from _iter_folder(spec, names, limit)


# --------------------------------------------------------------------------------------------
# Running a detector over a data set
# --------------------------------------------------------------------------------------------

def run_eval(
    data_spec: str,
    detector: _Detector,
    names: Optional[Sequence[str]] = None,
    *,
    conf_threshold: float,
    out_png: Union[str, Path, None] = None,
    limit: Optional[int] = None,
    camera=None,
    mount=None,
    min_size_px: float = 0.0,
    interpolation: str = "coco-101",
    absent: Sequence[str] = (),
) -> EvalReport:
    """Run ``detector`` over a data set and measure it.

    The detector should be built with a low confidence threshold (:data:`AP_DETECT_CONF`) so AP
    sees the whole PR curve; precision, recall and ``n_pred`` use ``conf_threshold``. ``names``
    defaults to ``detector.names``. ``min_size_px`` leaves objects smaller than that out (see
    :meth:`DetectionEvaluator.add`). Writes the PR plot to ``out_png`` when given (raising
    :class:`EdgeError` if matplotlib is missing, after the metrics are computed).
    """
    names = tuple(names) if names is not None else tuple(detector.names)
    unknown = [a for a in absent if a not in names]
    if unknown:
        raise ConfigError(f"--absent: {unknown[0]!r} is not one of the classes {list(names)}")
    absent_ids = frozenset(names.index(a) for a in absent)
    ev = DetectionEvaluator(names, min_size_px=min_size_px, interpolation=interpolation)
    per_source: dict[str, DetectionEvaluator] = {}
    for sample in iter_eval_data(data_spec, names, camera=camera, mount=mount, limit=limit):
        if sample.annotated is not None and sample.annotated & absent_ids:
            both = names[min(sample.annotated & absent_ids)]
            raise ConfigError(f"--absent {both}: source {sample.group!r} of {data_spec} annotates {both!r}, "
                              f"so it is not absent from these images")
        det = detector.detect(sample.image_bgr)
        ann = None if sample.annotated is None else sample.annotated | absent_ids
        kw = dict(ignore_xyxy=sample.ignore_xyxy, ignore_cls=sample.ignore_cls, annotated=ann)
        ev.add(det.xyxy, det.confidence, det.class_id, sample.gt_xyxy, sample.gt_cls, **kw)
        if sample.group:
            sub = per_source.setdefault(sample.group, DetectionEvaluator(
                names, min_size_px=min_size_px, interpolation=interpolation))
            sub.add(det.xyxy, det.confidence, det.class_id, sample.gt_xyxy, sample.gt_cls, **kw)
    if ev.n_images == 0:
        raise ConfigError(f"{data_spec}: no images to evaluate")
    report = ev.report(conf_threshold, source=data_spec)
    if per_source:
        report = replace(report, per_source=tuple(
            (name, sub.report(conf_threshold, source=name)) for name, sub in sorted(per_source.items())))
    log.info("%s: %d images, mAP50 %s, mAP50-95 %s", data_spec, report.n_images,
             _fmt(report.map50), _fmt(report.map50_95))
    if out_png is not None:
        plot_pr(report, out_png)
    return report


def eval_and_print(
    data_spec: str,
    detector: _Detector,
    names: Optional[Sequence[str]] = None,
    *,
    conf_threshold: float,
    out_png: Union[str, Path, None] = None,
    as_json: bool = False,
    limit: Optional[int] = None,
    camera=None,
    mount=None,
    min_size_px: float = 0.0,
    interpolation: str = "coco-101",
    absent: Sequence[str] = (),
    stdout: Optional[TextIO] = None,
    stderr: Optional[TextIO] = None,
) -> int:
    """Evaluate, print the table (or JSON), write the plot; returns the exit code. The metrics
    are printed even when the plot cannot be written (exit 1 then)."""
    out = stdout if stdout is not None else sys.stdout
    err = stderr if stderr is not None else sys.stderr
    report = run_eval(data_spec, detector, names, conf_threshold=conf_threshold, limit=limit,
                      camera=camera, mount=mount, min_size_px=min_size_px,
                      interpolation=interpolation, absent=absent)
    out.write((_json.dumps(report.to_dict(), indent=2) if as_json else report.format_table()) + "\n")
    out.flush()
    if out_png is None:
        return 0
    try:
        plot_pr(report, out_png)
    except EdgeError as exc:
        err.write(f"edge eval: {exc}\n")
        return 1
    if not as_json:
        out.write(f"precision-recall plot: {out_png}\n")
    return 0


def eval_main(args, *, detector: Optional[_Detector] = None, stdout: Optional[TextIO] = None,
              stderr: Optional[TextIO] = None) -> int:
    """``edge eval DATA [--model M] [--config C] [--json] [--plot P] [--limit N] [--min-size PX]``.

    ``args`` is the argparse namespace (``data``, ``model``, ``config``, ``json``, ``plot``,
    ``limit``, ``min_size``). The configured ``detector.confidence`` is the operating point for precision and
    recall; the detector itself runs at :data:`AP_DETECT_CONF` with per-class thresholds off so
    AP sees the whole curve. The camera and mount of the config go to ``sim://`` scenes.
    ``detector`` replaces the configured one (tests).
    """
    from edge.app import build_detector, camera_from_config, mount_from_config
    from edge.config import default_config_path, load_config

    config_path = getattr(args, "config", None)
    config = load_config(Path(config_path) if config_path else default_config_path())
    conf_threshold = float(config.detector.confidence)
    if detector is None:
        update: dict = {"class_confidence": {}}
        if getattr(args, "model", None):
            update["model"] = Path(args.model)
        nms_iou = getattr(args, "nms_iou", None)
        if nms_iou is not None:
            if not (math.isfinite(nms_iou) and 0 < nms_iou <= 1):
                raise ConfigError(f"--nms-iou: {nms_iou} must be in (0, 1]")
            update["iou"] = float(nms_iou)
        eval_config = config.model_copy(update={"detector": config.detector.model_copy(update=update)})
        detector = build_detector(eval_config, confidence=AP_DETECT_CONF)
    plot = getattr(args, "plot", None)
    min_size = getattr(args, "min_size", None)
    min_size = 0.0 if min_size is None else float(min_size)
    if not (math.isfinite(min_size) and min_size >= 0):
        raise ConfigError(f"--min-size: {min_size} must be a size in pixels >= 0")
    return eval_and_print(
        str(args.data), detector, conf_threshold=conf_threshold, out_png=plot,
        as_json=bool(getattr(args, "json", False)), limit=getattr(args, "limit", None),
        camera=camera_from_config(config), mount=mount_from_config(config),
        min_size_px=min_size, interpolation="voc" if getattr(args, "ap", "coco") == "voc" else "coco-101",
        absent=tuple(getattr(args, "absent", None) or ()), stdout=stdout, stderr=stderr)
