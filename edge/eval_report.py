"""The report of ``edge eval``: per-class AP, precision and recall, their table, JSON and plot.

:class:`DetectionEvaluator` matches each image's detections (:mod:`edge.metrics`), keeps the
results and builds an :class:`EvalReport`:

- **Annotated classes**: an image may annotate only some classes (a YOLO folder's
  ``sources.json``); its detections of the other classes are neither true nor false positives
  (the object may be there unlabelled). Classes named *absent* (known to be in none of the
  images) count as annotated everywhere.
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

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from edge.errors import EdgeError
from edge.metrics import (AP_INTERPOLATIONS, IOU_50, IOU_THRESHOLDS_50_95, ImageMatches, as_boxes, as_vector,
                          box_size, match_detections, precision_envelope, ranked_pr)
from edge.types import Detections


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


def fmt_metric(v: Optional[float]) -> str:
    """A metric to 3 decimals, ``n/a`` for None."""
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
            lines.append(f"{c.name:<{width}}  {c.n_gt:>6}  {c.n_pred:>6}  {fmt_metric(c.ap50):>6}  "
                         f"{fmt_metric(c.ap50_95):>7}  {fmt_metric(c.precision):>6}  {fmt_metric(c.recall):>6}")
        ev = self._evaluated()
        lines.append("-" * len(head))
        lines.append(f"{'mean':<{width}}  {sum(c.n_gt for c in ev):>6}  "
                     f"{sum(c.n_pred for c in self.classes):>6}  {fmt_metric(self.map50):>6}  "
                     f"{fmt_metric(self.map50_95):>7}  {fmt_metric(self.mean_precision):>6}  "
                     f"{fmt_metric(self.mean_recall):>6}")
        if self.per_source:
            lines.append("")
            lines.append("per source (AP50-95 in brackets; classes each source annotates):")
            w = max(len(n) for n, _ in self.per_source)
            for name, r in self.per_source:
                parts = [f"{c.name} {fmt_metric(c.ap50)} ({fmt_metric(c.ap50_95)}) of {c.n_gt}" for c in r.classes if c.n_gt > 0]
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
            small = box_size(as_boxes(pred_xyxy, "pred_xyxy")) < self.min_size_px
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
        gt = as_boxes(gt_xyxy, "gt_xyxy")
        gc = as_vector(gt_cls, gt.shape[0], np.int64, "gt_cls")
        ig = as_boxes(ignore_xyxy if ignore_xyxy is not None else np.zeros((0, 4)), "ignore_xyxy")
        ic = as_vector(ignore_cls if ignore_cls is not None else np.zeros(0), ig.shape[0], np.int64, "ignore_cls")
        small = box_size(gt) < self.min_size_px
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
                rec, prec = ranked_pr(hits, n_gt)
                aps.append(AP_INTERPOLATIONS[self.interpolation](rec, prec))
                if t == self._i50:
                    cf = conf[sel][keep]
                    curves.append(PRCurve(c, name, rec, prec, cf, aps[-1]))
                    k = int(np.count_nonzero(cf >= conf_threshold))
                    tp_k = int(np.count_nonzero(hits[:k]))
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

class MissingPackageError(EdgeError):
    """An optional package a requested extra (the PR plot) needs is not installed."""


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
        raise MissingPackageError(
            f"cannot write the PR plot {path_png}: matplotlib is not installed "
            "(pip install 'edgerange[dev]' or matplotlib>=3.7)") from exc
    path = Path(path_png)
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    try:
        for cv in curves:
            if cv.recall.size == 0:
                ax.plot([], [], label=f"{cv.name} AP50 {fmt_metric(cv.ap50)} (no predictions)")
                continue
            # Solid: the interpolated (envelope) curve AP averages; faint: the raw ranked points.
            env = precision_envelope(cv.precision)
            (line,) = ax.step(np.concatenate([[0.0], cv.recall]), np.concatenate([[env[0]], env]),
                              where="pre", linewidth=1.6, label=f"{cv.name} AP50 {fmt_metric(cv.ap50)}")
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

