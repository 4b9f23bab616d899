"""Task-aligned label assignment (TAL, from the TOOD paper) and box IoU helpers.

For every ground-truth box the ``topk`` candidate anchors whose alignment metric
``score**alpha * iou**beta`` is largest become positives. Candidates are the anchors whose centre
lies inside the box; with anchor strides given, on the finest level the box is first widened
about its centre to at least ``min_extent`` strides, so a box smaller than a cell (a shelf label
of 5 px at stride 8) still has a candidate there instead of none (with centres strictly inside,
such a box has no anchor about half of the time and is never learnt). Boxes are regressed as
distances from the anchor centre, so a box not holding its anchor's centre is predicted
stretched to it: with one stride of widening the centre is at most half a stride off, which
keeps a 5 px box's best reachable IoU above 0.5; coarser levels keep the strict rule. An anchor
claimed by several boxes keeps the one it overlaps most. Soft class targets are the alignment
metric normalised so that each box's best anchor gets that anchor's IoU.

The candidates are found as a boolean ``objects x anchors`` mask from per-row and per-column
tests; IoU, metric, top-k, conflicts and soft scores are then computed on the candidate pairs
only (an object and an anchor whose centre lies in it): with a stride-4 level and 80 objects per
image the dense float form spent ten times the forward pass on pairs that could never match.
Ties in the metric at the top-k cut keep the lowest anchor index.
"""

from __future__ import annotations

import math

import torch

EPS = 1e-9


def box_iou_xyxy(a: torch.Tensor, b: torch.Tensor, ciou: bool = False) -> torch.Tensor:
    """Element-wise IoU (or CIoU) of broadcastable ``[..., 4]`` xyxy boxes."""
    ax1, ay1, ax2, ay2 = a.unbind(-1)
    bx1, by1, bx2, by2 = b.unbind(-1)
    iw = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp(min=0)
    ih = (torch.minimum(ay2, by2) - torch.maximum(ay1, by1)).clamp(min=0)
    inter = iw * ih
    wa, ha = ax2 - ax1, ay2 - ay1
    wb, hb = bx2 - bx1, by2 - by1
    union = wa * ha + wb * hb - inter + EPS
    iou = inter / union
    if not ciou:
        return iou
    cw = torch.maximum(ax2, bx2) - torch.minimum(ax1, bx1)
    ch = torch.maximum(ay2, by2) - torch.minimum(ay1, by1)
    c2 = cw ** 2 + ch ** 2 + EPS
    rho2 = ((bx1 + bx2 - ax1 - ax2) ** 2 + (by1 + by2 - ay1 - ay2) ** 2) / 4
    v = (4 / math.pi ** 2) * (torch.atan(wb / (hb + EPS)) - torch.atan(wa / (ha + EPS))) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + EPS))
    return iou - (rho2 / c2 + v * alpha)


class TaskAlignedAssigner:
    """TAL assigner. Inputs per batch of B images, N anchors, M (padded) ground truths."""

    def __init__(self, topk: int = 10, alpha: float = 0.5, beta: float = 6.0, min_extent: float = 1.0):
        self.topk, self.alpha, self.beta, self.min_extent = topk, alpha, beta, min_extent

    @torch.no_grad()
    def __call__(self, scores: torch.Tensor, pred_xyxy: torch.Tensor, anchors: torch.Tensor,
                 gt_cls: torch.Tensor, gt_xyxy: torch.Tensor, gt_mask: torch.Tensor,
                 strides: "torch.Tensor | None" = None):
        """scores [B,N,nc] (sigmoid), pred_xyxy [B,N,4], anchors [N,2], gt_cls [B,M] long,
        gt_xyxy [B,M,4], gt_mask [B,M] bool, strides [N] or [N,1] (each anchor's stride; None:
        candidates strictly inside the box only).

        Returns target_xyxy [B,N,4] (zeros off the positives), target_scores [B,N,nc], fg [B,N] bool.
        """
        b, n, nc = scores.shape
        target_xyxy = torch.zeros_like(pred_xyxy)
        target_scores = torch.zeros_like(scores)
        fg = torch.zeros(b, n, dtype=torch.bool, device=scores.device)
        gb, gm = gt_mask.nonzero(as_tuple=True)  # the g real objects: image, slot
        g = len(gb)
        if g == 0:
            return target_xyxy, target_scores, fg
        box = gt_xyxy[gb, gm]  # g,4
        cls = gt_cls[gb, gm].clamp(min=0)  # g
        # P candidate pairs (object, anchor); the widening needs the strides
        pg, pn = centres_inside(box, anchors, strides, self.min_extent if strides is not None else 0.0)
        pb = gb[pg]
        iou = box_iou_xyxy(box[pg], pred_xyxy[pb, pn]).clamp(min=0)
        metric = scores[pb, pn, cls[pg]].pow(self.alpha) * iou.pow(self.beta)
        # each object's topk pairs by metric (and metric > 0): sort by metric, then stably by object
        order = metric.argsort(descending=True, stable=True)
        order = order[pg[order].argsort(stable=True)]
        g_sorted = pg[order]
        counts = torch.bincount(pg, minlength=g)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(order)
        rank[order] = torch.arange(len(order), device=order.device) - starts[g_sorted]
        pos = (rank < min(self.topk, n)) & (metric > EPS)
        # an anchor that several objects take goes to the object it overlaps most (of all the
        # objects holding its centre; on a tie the first)
        key = pb * n + pn
        n_pos = torch.bincount(key[pos], minlength=b * n)
        multi = n_pos[key] > 1
        if multi.any():
            best_iou = torch.zeros(b * n, dtype=iou.dtype, device=iou.device)
            best_iou.scatter_reduce_(0, key, iou, "amax")
            is_best = iou == best_iou[key]
            first = torch.full((b * n,), g, dtype=pg.dtype, device=pg.device)
            first.scatter_reduce_(0, key[is_best], pg[is_best], "amin")
            pos = torch.where(multi, is_best & (pg == first[key]), pos)
        pg, pn, pb, iou, metric = pg[pos], pn[pos], pb[pos], iou[pos], metric[pos]
        # soft targets: per object, its metric scaled so its best positive gets its best IoU
        max_metric = torch.zeros(g, dtype=metric.dtype, device=metric.device).scatter_reduce_(
            0, pg, metric, "amax")
        max_iou = torch.zeros(g, dtype=iou.dtype, device=iou.device).scatter_reduce_(0, pg, iou, "amax")
        norm = metric * max_iou[pg] / (max_metric[pg] + EPS)
        fg[pb, pn] = True
        target_xyxy[pb, pn] = box[pg]
        target_scores[pb, pn, cls[pg]] = norm
        return target_xyxy, target_scores, fg


def centres_inside(box: torch.Tensor, anchors: torch.Tensor, strides: "torch.Tensor | None" = None,
                   min_extent: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Index pairs ``(box, anchor)`` of the anchor centres strictly inside each of ``box`` [G,4]
    xyxy; with ``min_extent`` > 0 (and ``strides`` [N] or [N,1]), on the finest level also those
    inside the box widened to at least ``min_extent`` strides about its centre.

    Anchors laid out as :func:`~detectors.training.model.make_anchors` makes them (each level a
    row-major grid) are tested per level as rows and columns (float comparisons on boxes x (rows +
    columns)), combined into one boolean boxes x cells mask per level; any other layout (and
    ``strides=None``, one run of equal strides over all levels) compares every box with every
    anchor centre in float."""
    if strides is None:
        st = torch.ones(len(anchors), dtype=anchors.dtype, device=anchors.device)
    else:
        st = strides.reshape(-1).to(anchors.dtype)
    gx1, gy1, gx2, gy2 = (box[:, i:i + 1] for i in range(4))
    widen = strides is not None and min_extent > 0
    if widen:
        half = 0.5 * min_extent * st.min()
        hw = torch.maximum((gx2 - gx1) * 0.5, half)
        hh = torch.maximum((gy2 - gy1) * 0.5, half)
        cx, cy = (gx1 + gx2) * 0.5, (gy1 + gy2) * 0.5
    grids = _grid_levels(anchors, st)
    if grids is None:
        ax, ay = anchors[:, 0], anchors[:, 1]
        inside = ((ax - gx1 > 1e-9) & (gx2 - ax > 1e-9)) & ((ay - gy1 > 1e-9) & (gy2 - ay > 1e-9))
        if widen:
            fine = st == st.min()
            near = ((ax - cx).abs() < hw - 1e-9) & ((ay - cy).abs() < hh - 1e-9)
            inside |= near & fine
        pg, pn = inside.nonzero(as_tuple=True)
        return pg, pn
    out_g, out_n = [], []
    for offset, xs, ys, fine in grids:
        in_x = (xs - gx1 > 1e-9) & (gx2 - xs > 1e-9)  # G,W
        in_y = (ys - gy1 > 1e-9) & (gy2 - ys > 1e-9)  # G,H
        cand = in_y[:, :, None] & in_x[:, None, :]  # G,H,W
        if widen and fine:
            near_x = (xs - cx).abs() < hw - 1e-9
            near_y = (ys - cy).abs() < hh - 1e-9
            cand |= near_y[:, :, None] & near_x[:, None, :]
        g, iy, ix = cand.nonzero(as_tuple=True)
        out_g.append(g)
        out_n.append(offset + iy * len(xs) + ix)
    return torch.cat(out_g), torch.cat(out_n)


def _grid_levels(anchors: torch.Tensor, st: torch.Tensor):
    """``[(offset, xs [W], ys [H], finest)]`` when each run of equal strides is a row-major grid of
    anchor centres, else None."""
    change = (st[1:] != st[:-1]).nonzero().reshape(-1) + 1
    bounds = [0, *change.tolist(), len(st)]
    levels = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        a = anchors[lo:hi]
        if len(a) == 0 or not a.is_contiguous():
            return None
        w = int((a[:, 1] == a[0, 1]).sum())
        if w == 0 or (hi - lo) % w:
            return None
        grid = a.view(-1, w, 2)
        xs, ys = grid[0, :, 0], grid[:, 0, 1]
        if not (torch.equal(grid[..., 0], xs.expand_as(grid[..., 0]))
                and torch.equal(grid[..., 1], ys[:, None].expand_as(grid[..., 1]))):
            return None
        levels.append((lo, xs, ys, bool(st[lo] == st.min())))
    return levels
