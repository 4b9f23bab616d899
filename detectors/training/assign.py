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

        Returns target_xyxy [B,N,4], target_scores [B,N,nc], fg [B,N] bool.
        """
        b, n, nc = scores.shape
        m = gt_xyxy.shape[1]
        if m == 0:
            return (torch.zeros_like(pred_xyxy), torch.zeros_like(scores),
                    torch.zeros(b, n, dtype=torch.bool))
        # candidates, [B,M,N]: anchor centre strictly inside the gt box; on the finest level
        # inside the box widened to at least min_extent strides about its centre
        ax, ay = anchors[:, 0], anchors[:, 1]
        gx1, gy1, gx2, gy2 = (gt_xyxy[..., i:i + 1] for i in range(4))
        inside = torch.minimum(torch.minimum(ax - gx1, ay - gy1), torch.minimum(gx2 - ax, gy2 - ay)) > 1e-9
        if strides is not None and self.min_extent > 0:
            st = strides.reshape(-1).to(anchors.dtype)  # N
            fine = st == st.min()
            half = 0.5 * self.min_extent * st
            hw = torch.maximum((gx2 - gx1) * 0.5, half)
            hh = torch.maximum((gy2 - gy1) * 0.5, half)
            near = (((ax - (gx1 + gx2) * 0.5).abs() < hw - 1e-9)
                    & ((ay - (gy1 + gy2) * 0.5).abs() < hh - 1e-9))
            inside = inside | (near & fine)
        inside = inside & gt_mask[..., None]
        # alignment metric
        cls_idx = gt_cls.clamp(min=0)
        s = scores.gather(2, cls_idx[:, None, :].expand(b, n, m)).permute(0, 2, 1)  # B,M,N
        iou = box_iou_xyxy(gt_xyxy[:, :, None, :], pred_xyxy[:, None, :, :]).clamp(min=0)
        iou = torch.where(inside, iou, torch.zeros_like(iou))
        metric = torch.where(inside, s.pow(self.alpha) * iou.pow(self.beta), torch.zeros_like(iou))
        k = min(self.topk, n)
        top_val, top_idx = metric.topk(k, dim=-1)
        topk_mask = torch.zeros_like(metric, dtype=torch.bool)
        topk_mask.scatter_(-1, top_idx, top_val > EPS)
        pos = topk_mask & inside
        # resolve anchors claimed by several gts: keep the highest IoU
        multi = pos.sum(1) > 1  # B,N
        if multi.any():
            best = iou.argmax(1)  # B,N
            one_hot = torch.zeros_like(pos)
            one_hot.scatter_(1, best[:, None, :], True)
            pos = torch.where(multi[:, None, :], one_hot & inside, pos)
        fg = pos.any(1)  # B,N
        gt_idx = pos.float().argmax(1)  # B,N
        bidx = torch.arange(b)[:, None]
        target_xyxy = gt_xyxy[bidx, gt_idx]  # B,N,4
        target_cls = cls_idx[bidx, gt_idx]  # B,N
        # normalised alignment: per gt, scale so max over its positives equals max IoU there
        metric = metric * pos
        iou_pos = iou * pos
        max_metric = metric.amax(-1, keepdim=True)
        max_iou = iou_pos.amax(-1, keepdim=True)
        norm = (metric * max_iou / (max_metric + EPS)).amax(1)  # B,N
        target_scores = torch.zeros_like(scores)
        target_scores.scatter_(2, target_cls[..., None], 1.0)
        target_scores = target_scores * (norm * fg)[..., None]
        return target_xyxy, target_scores, fg
