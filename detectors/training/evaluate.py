"""Quick in-training evaluation: torch inference on letterboxed images, NMS, COCO-style AP.

(The product's full evaluator is ``edge eval``; this one is here so training code stays within
``detectors/`` and can print a cheap AP50 every few epochs.)
"""

from __future__ import annotations

from typing import Sequence, Union

import cv2
import numpy as np
import torch

from detectors.training import augment as A
from detectors.training.model import Detector
from edge.metrics import IOU_THRESHOLDS_50_95, average_precision_101, match_detections, nms_xyxy, ranked_pr

# Detections kept per image after NMS.
MAX_DETECTIONS = 300


@torch.no_grad()
def predict(model: Detector, images_bgr: Sequence[np.ndarray], size: Union[int, Sequence[int]], conf_thres: float = 0.001,
            iou: float = 0.7, batch_size: int = 8,
            max_candidates: int = 3000) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Detections per image in original pixels: (xyxy float32, conf float32, cls int64)."""
    model.eval()
    size_hw = (size, size) if isinstance(size, int) else (int(size[0]), int(size[-1]))
    out = []
    for start in range(0, len(images_bgr), batch_size):
        chunk = images_bgr[start:start + batch_size]
        lbs = [A.letterbox(im, size_hw) for im in chunk]
        x = np.stack([lb[0][:, :, ::-1] for lb in lbs]).transpose(0, 3, 1, 2)
        pred = model.decode(model(torch.from_numpy(np.ascontiguousarray(x)).float() / 255.0)).numpy()
        for p, (_, r, (px, py)), im in zip(pred, lbs, chunk):
            scores = p[4:].T
            cls = scores.argmax(1)
            conf = scores[np.arange(len(cls)), cls]
            m = conf > conf_thres
            if m.sum() > max_candidates:
                m = np.zeros_like(m)
                m[np.argsort(-conf)[:max_candidates]] = True
            xc, yc, w, h = p[:4, m]
            xyxy = np.stack([xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2], 1)
            xyxy = (xyxy - np.array([px, py, px, py])) / r
            hh, ww = im.shape[:2]
            xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, ww)
            xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, hh)
            keep = nms_xyxy(xyxy, conf[m], cls[m], iou)
            keep = keep[np.argsort(-conf[m][keep])][:MAX_DETECTIONS]
            out.append((xyxy[keep].astype(np.float32), conf[m][keep].astype(np.float32), cls[m][keep].astype(np.int64)))
    return out


def average_precision(preds, gts, class_id: int, iou_thresholds: Sequence[float] = (0.5,)) -> list[float]:
    """COCO 101-point AP for one class, one value per IoU threshold (NaN without ground truth).
    ``preds``/``gts`` per image: (xyxy, conf, cls) / (xyxy, cls); matching and AP are
    :mod:`edge.metrics`' (those of ``edge eval``)."""
    n_gt = sum(int((g[1] == class_id).sum()) for g in gts)
    if n_gt == 0:
        return [float("nan")] * len(iou_thresholds)
    confs, tps = [], []
    for (pb, pc, pk), (gb, gk) in zip(preds, gts):
        pm = np.flatnonzero(pk == class_id)
        pm = pm[np.argsort(-pc[pm])]  # an image's ranking (ties in numpy's default sort order)
        confs.append(pc[pm])
        tps.append(match_detections(pb[pm], pc[pm], pk[pm], gb, gk, iou_thresholds).tp)
    if not tps:
        return [0.0] * len(iou_thresholds)
    tp = np.concatenate(tps)[np.argsort(-np.concatenate(confs), kind="stable")]
    return [average_precision_101(*ranked_pr(tp[:, t], n_gt)) for t in range(len(iou_thresholds))]


def evaluate(model: Detector, images_bgr, gts, size: Union[int, Sequence[int]], names: Sequence[str]) -> dict:
    """Per-class AP50 and AP50-95 (``gts`` per image: (xyxy, cls)); ``size`` N or (H, W)."""
    preds = predict(model, images_bgr, size)
    out = {}
    for c, name in enumerate(names):
        aps = average_precision(preds, gts, c, IOU_THRESHOLDS_50_95)
        if not np.isnan(aps[0]):
            out[name] = {"ap50": aps[0], "ap50_95": float(np.mean(aps))}
    return out


def main(argv=None) -> int:
    """``python -m detectors.training.evaluate --weights RUN/last.pt --data DIR [DIR...] [--imgsz N]``:
    per-class AP50 / AP50-95 of the checkpoint's EMA weights (torch, no ONNX needed)."""
    import argparse
    import json
    from pathlib import Path

    from detectors.datasets import load_folder, load_yolo_folder
    from detectors.training.data import read_sizes_file
    from detectors.training.export import load_checkpoint_model

    ap = argparse.ArgumentParser(description="score a training checkpoint on VOC/YOLO folders")
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--data", type=Path, nargs="+", required=True)
    ap.add_argument("--imgsz", type=int, nargs="+", default=None, help="inference size N or H W (default: training size)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, ckpt = load_checkpoint_model(args.weights)
    names = list(ckpt.get("names", ("tomato", "label", "box")))
    size = tuple(args.imgsz) if args.imgsz else int(ckpt.get("args", {}).get("imgsz", 320))
    report = {"weights": str(args.weights), "imgsz": size, "epoch": ckpt.get("epoch")}
    for folder in args.data:
        if (folder / "annotations").is_dir():
            items = load_folder(folder, names)
        else:
            items = load_yolo_folder(folder, num_classes=len(names), image_sizes_wh=read_sizes_file(folder))
        imgs = [cv2.imread(str(it.path), cv2.IMREAD_COLOR) for it in items]
        report[str(folder)] = evaluate(model, imgs, [(it.xyxy, it.class_id) for it in items], size, names)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
