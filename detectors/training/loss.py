"""Detection loss: BCE on soft (task-aligned) class targets, CIoU and DFL on positives."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from detectors.training.assign import TaskAlignedAssigner, box_iou_xyxy, centres_inside
from detectors.training.model import Detector


@dataclass(frozen=True)
class LossGains:
    box: float = 7.5
    cls: float = 0.5
    dfl: float = 1.5
    # Per-class weights (one per class, () = all 1): class c's BCE terms, and the box and DFL
    # terms of the anchors assigned to a class-c object, are scaled by class_weights[c].
    class_weights: tuple[float, ...] = ()


def pad_targets(targets: torch.Tensor, batch_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``targets`` [T,6] rows ``(image_idx, cls, x1, y1, x2, y2)`` -> cls [B,M], xyxy [B,M,4], mask [B,M]."""
    if targets.numel() == 0:
        return (torch.zeros(batch_size, 0, dtype=torch.long), torch.zeros(batch_size, 0, 4),
                torch.zeros(batch_size, 0, dtype=torch.bool))
    idx = targets[:, 0].long()
    counts = torch.bincount(idx, minlength=batch_size)
    m = int(counts.max())
    cls = torch.zeros(batch_size, m, dtype=torch.long)
    xyxy = torch.zeros(batch_size, m, 4)
    mask = torch.zeros(batch_size, m, dtype=torch.bool)
    order = torch.argsort(idx, stable=True)
    idx_sorted = idx[order]
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(idx)) - starts[idx_sorted]
    cls[idx_sorted, slot] = targets[order, 1].long()
    xyxy[idx_sorted, slot] = targets[order, 2:6]
    mask[idx_sorted, slot] = True
    return cls, xyxy, mask


class DetectionLoss:
    """Callable ``(maps, targets) -> (total, parts[3] detached: box, cls, dfl)``."""

    def __init__(self, model: Detector, gains: LossGains = LossGains(), topk: int = 10):
        self.model = model
        self.gains = gains
        self.reg_max = model.cfg.reg_max
        self.assigner = TaskAlignedAssigner(topk=topk)
        nc = model.cfg.nc
        if gains.class_weights and len(gains.class_weights) != nc:
            raise ValueError(f"class_weights: {len(gains.class_weights)} weights for {nc} classes")
        if any(not (w > 0) for w in gains.class_weights):
            raise ValueError(f"class_weights: {gains.class_weights} must all be > 0")
        self.class_weights = torch.tensor(gains.class_weights or (1.0,) * nc)

    def __call__(self, maps: list[torch.Tensor], targets: torch.Tensor):
        """``targets`` rows ``(image_idx, cls, x1, y1, x2, y2)``; a negative ``cls`` ``-1 - c``
        marks an ignore box of class ``c`` (an object present but not labelled: barely seen, or
        tiny; or a whole image whose source does not annotate ``c``): anchors whose centre lies
        in one and that no object claims get no class-``c`` loss, so neither finding nor missing
        it is taught; the other classes' losses stay (a barely seen tomato is still no box)."""
        ignore = targets[:, 1] < 0
        ign_targets, targets = targets[ignore], targets[~ignore]
        box_logits, cls_logits, anchors, strides = self.model.flatten(maps)
        b = cls_logits.shape[0]
        dist = self.model.dfl_distances(box_logits)  # B,N,4 stride units
        anchor_s = anchors / strides  # anchor centres in stride units
        pred_xyxy_s = torch.cat((anchor_s - dist[..., :2], anchor_s + dist[..., 2:]), -1)
        pred_xyxy_px = pred_xyxy_s * strides
        gt_cls, gt_xyxy, gt_mask = pad_targets(targets, b)
        t_xyxy, t_scores, fg = self.assigner(
            cls_logits.detach().sigmoid(), pred_xyxy_px.detach(), anchors, gt_cls, gt_xyxy, gt_mask, strides)
        score_sum = t_scores.sum().clamp(min=1.0)
        bce = F.binary_cross_entropy_with_logits(cls_logits, t_scores, reduction="none")
        cw = self.class_weights.to(bce)
        bce = bce * cw
        if len(ign_targets):
            ig, ia = centres_inside(ign_targets[:, 2:6], anchors, strides)  # pairs: ignore box, anchor
            quiet = torch.zeros_like(bce, dtype=torch.bool)  # B,N,C
            quiet[ign_targets[ig, 0].long(), ia, (-1 - ign_targets[ig, 1]).long()] = True
            quiet &= ~fg.unsqueeze(-1)
            bce = bce * (~quiet)
        loss_cls = bce.sum() / score_sum
        if fg.any():
            weight = (t_scores[fg] * cw).sum(-1)  # t_scores is zero but for the assigned class
            ciou = box_iou_xyxy(pred_xyxy_px[fg], t_xyxy[fg], ciou=True)
            loss_box = ((1.0 - ciou) * weight).sum() / score_sum
            t_s = t_xyxy / strides  # stride units
            a_s = anchor_s.expand_as(pred_xyxy_s[..., :2])
            t_ltrb = torch.cat((a_s - t_s[..., :2], t_s[..., 2:] - a_s), -1)[fg]
            # at most the last bin of the anchor's level (a stride-4 level may have fewer bins)
            top = self.model.anchor_bins(maps).to(t_ltrb).expand(b, -1, -1)[fg] - 1 - 0.01  # P,1
            t_ltrb = torch.minimum(t_ltrb.clamp(min=0), top)
            logits = box_logits[fg]  # P,4,reg_max
            left = t_ltrb.floor().long()
            w_left = left.float() + 1 - t_ltrb
            ce_l = F.cross_entropy(logits.reshape(-1, self.reg_max), left.reshape(-1), reduction="none")
            ce_r = F.cross_entropy(logits.reshape(-1, self.reg_max), (left + 1).reshape(-1), reduction="none")
            dfl = (ce_l * w_left.reshape(-1) + ce_r * (1 - w_left).reshape(-1)).view(-1, 4).mean(-1)
            loss_dfl = (dfl * weight).sum() / score_sum
        else:
            loss_box = cls_logits.sum() * 0.0
            loss_dfl = cls_logits.sum() * 0.0
        g = self.gains
        total = g.box * loss_box + g.cls * loss_cls + g.dfl * loss_dfl
        parts = torch.stack((loss_box.detach(), loss_cls.detach(), loss_dfl.detach()))
        return total, parts
