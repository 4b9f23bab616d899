"""Box geometry and detection metrics: IoU, matching, NMS, precision-recall and AP.

Pure numpy (NMS calls OpenCV, imported when first used). A vocabulary module: ``drivers/``,
``detectors/`` and ``sim/`` may import it; ``edge eval``, the tracker and the training
evaluator share it, so all of them count a hit the same way.

- **IoU** (:func:`box_iou_xyxy`): the (N, M) matrix of two box sets in x1 y1 x2 y2; a box of
  zero area (or reversed corners) has IoU 0 with everything.
- **Matching** (:func:`match_detections`): per image and class, predictions are taken in order of
  descending confidence (stable for ties); each takes the unmatched ground-truth box of its class
  with the highest IoU, if that IoU is ``>=`` the threshold; each ground-truth box is matched at
  most once, so duplicates are false positives. A prediction that matches no ground truth but
  overlaps an *ignore* box by ``>=`` the threshold is neither a true nor a false positive; an
  ignore box may absorb any number of predictions (like COCO's crowd regions).
  :func:`greedy_match` pairs the rows and columns of any IoU matrix, highest first (tracking).
- **AP** (:func:`average_precision_101`): COCO's 101-point interpolation. Predictions of a class
  from all images are ranked by confidence; the precision envelope (the running maximum from the
  right) is sampled at recall 0, 0.01, ..., 1.00 (the first ranked point whose recall reaches
  each level, 0 beyond the highest recall) and averaged. AP50 uses IoU 0.50, AP50-95 is the mean
  over IoU 0.50, 0.55, ..., 0.95. Unlike pycocotools there is no per-image cap on detections and
  no area ranges. :func:`average_precision_voc` is VOC's all-point area under the envelope.
- **NMS** (:func:`nms_xyxy`): class-aware, OpenCV's batched NMS.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import numpy as np

from edge.lazy import cv2 as _cv2

IOU_50: float = 0.5
# COCO's 0.50:0.05:0.95, rounded so each threshold is the double nearest its decimal value
# (np.linspace gives 0.8999999999999999 for 0.90).
IOU_THRESHOLDS_50_95: tuple[float, ...] = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))
RECALL_LEVELS_101: np.ndarray = np.linspace(0.0, 1.0, 101)
RECALL_LEVELS_101.flags.writeable = False


# --------------------------------------------------------------------------------------------
# Boxes and IoU
# --------------------------------------------------------------------------------------------

def as_boxes(a, name: str) -> np.ndarray:
    """``a`` as an (N, 4) float64 xyxy array ((0, 4) when empty); ValueError on another shape."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 4), np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{name}: expected shape (N, 4) xyxy, got {arr.shape}")
    return arr


def as_vector(a, n: int, dtype, name: str) -> np.ndarray:
    """``a`` flattened to ``n`` values of ``dtype``; ValueError when the count differs."""
    arr = np.asarray(a, dtype=dtype).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} values to match the boxes, got {arr.shape[0]}")
    return arr


def box_size(xyxy: np.ndarray) -> np.ndarray:
    """Square root of the area of (N, 4) xyxy boxes (0 for empty ones)."""
    wh = np.clip(xyxy[:, 2:] - xyxy[:, :2], 0.0, None)
    return np.sqrt(wh[:, 0] * wh[:, 1])


def box_overlap_xyxy(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The intersection areas of every box in ``a`` (N, 4) with every box in ``b`` (M, 4), (N, M),
    and the boxes' own areas, (N,) and (M,) (0 for reversed corners)."""
    a = as_boxes(a_xyxy, "a_xyxy")
    b = as_boxes(b_xyxy, "b_xyxy")
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0.0, None), axis=1)
    return inter, area_a, area_b


def box_iou_xyxy(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` (N, 4) with every box in ``b`` (M, 4): (N, M) float64.

    Boxes of zero area (or reversed corners) have IoU 0 with everything."""
    return iou_of_overlap(*box_overlap_xyxy(a_xyxy, b_xyxy))


def iou_of_overlap(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    """IoU from :func:`box_overlap_xyxy`'s intersections and areas (0 where the union is empty)."""
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


# --------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------

def greedy_match(iou: np.ndarray, iou_min: float) -> list[tuple[int, int]]:
    """Pairs (row, col) of ``iou`` taken highest first, each row and column once, IoU >= iou_min.

    Ties go to the lower row, then the lower column, so the result is deterministic."""
    rows, cols = np.nonzero(iou >= iou_min)
    if rows.size == 0:
        return []
    order = np.lexsort((cols, rows, -iou[rows, cols]))
    used_rows: set[int] = set()
    used_cols: set[int] = set()
    pairs: list[tuple[int, int]] = []
    for k in order:
        r, c = int(rows[k]), int(cols[k])
        if r in used_rows or c in used_cols:
            continue
        used_rows.add(r)
        used_cols.add(c)
        pairs.append((r, c))
    return pairs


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
    pred = as_boxes(pred_xyxy, "pred_xyxy")
    n = pred.shape[0]
    conf = as_vector(pred_conf, n, np.float64, "pred_conf")
    pcls = as_vector(pred_cls, n, np.int64, "pred_cls")
    gt = as_boxes(gt_xyxy, "gt_xyxy")
    gcls = as_vector(gt_cls, gt.shape[0], np.int64, "gt_cls")
    ign = as_boxes(ignore_xyxy if ignore_xyxy is not None else np.zeros((0, 4)), "ignore_xyxy")
    icls = as_vector(ignore_cls if ignore_cls is not None else np.zeros(0), ign.shape[0], np.int64, "ignore_cls")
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


# --------------------------------------------------------------------------------------------
# Precision, recall and AP
# --------------------------------------------------------------------------------------------

def ranked_pr(hits: np.ndarray, n_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative recall and precision after each prediction of a ranked list (best first);
    ``hits`` (N,) bool marks the true positives, ``n_gt`` > 0 counts the ground truth."""
    h = np.asarray(hits, dtype=bool).reshape(-1)
    ctp = np.cumsum(h)
    cfp = np.cumsum(~h)
    return ctp / n_gt, ctp / np.maximum(ctp + cfp, 1)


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
# Non-maximum suppression
# --------------------------------------------------------------------------------------------

def nms_xyxy(xyxy: np.ndarray, score: np.ndarray, class_id: np.ndarray, iou: float,
             max_detections: Optional[int] = None) -> np.ndarray:
    """Class-aware NMS (OpenCV's batched NMS): indices of the kept boxes, best score first, at
    most ``max_detections`` (``None``: all). A box is suppressed by a better box of its class
    with IoU > ``iou``. Widths are computed in the boxes' own dtype (float32 boxes stay float32)."""
    n = len(score)
    if n == 0 or (max_detections is not None and max_detections <= 0):
        return np.zeros(0, np.int64)
    xywh = np.array(xyxy, copy=True)
    xywh[:, 2:4] -= xywh[:, 0:2]
    keep = _cv2().dnn.NMSBoxesBatched(xywh, np.asarray(score), np.asarray(class_id, np.int32), 0.0, float(iou))
    keep = np.asarray(keep, dtype=np.int64).reshape(-1)
    return keep if max_detections is None else keep[:max_detections]
