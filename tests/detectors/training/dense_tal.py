"""A dense (objects x anchors) task-aligned assigner, kept only as a reference for tests."""

from __future__ import annotations

import torch

from detectors.training.assign import EPS, TaskAlignedAssigner, box_iou_xyxy


class DenseTaskAlignedAssigner(TaskAlignedAssigner):
    """The assigner as first written, on dense [B,M,N] tensors (same parameters and returns): the
    reference the pair-wise one must agree with."""

    @torch.no_grad()
    def __call__(self, scores, pred_xyxy, anchors, gt_cls, gt_xyxy, gt_mask, strides=None):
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
