"""How faithfully a quantized detector reproduces its float model, on training images.

    python -m detectors.training.quant_fidelity --float $CACHE/out/real3_448x608.onnx \
        --quantized detectors/models/edgerange-n.onnx [more.onnx ...] \
        --images ../shared/data/tomato/train $CACHE/realobjects_split/train $CACHE/synth_code [--n 40]

For ``--n`` images drawn from each folder (``quantize.calibration_images`` with its own seed, the
same draw for every file; the images quantize's default draw from the same folders calibrated
on are left out), both models detect at
the operating threshold (confidence 0.25, NMS IoU 0.6); a quantized detection matches a float one
of its class at IoU >= 0.5 (greedy, best first). Printed per quantized file: F1 of its detections
against the float ones (1.0: the same detections), the counts, and the mean |confidence change| of
the matched ones. The float model is the reference, not the truth: this picks a quantization
without looking at the data figures are measured on (use training folders only).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from detectors.training.quantize import CALIBRATION_N, QuantizeError, calibration_images

CONFIDENCE, NMS_IOU, MATCH_IOU = 0.25, 0.6, 0.5


@dataclass(frozen=True)
class Fidelity:
    n_float: int  # float detections
    n_quantized: int
    matched: int
    mean_abs_confidence_change: float  # over the matched pairs (nan without any)

    @property
    def f1(self) -> float:
        total = self.n_float + self.n_quantized
        return 2.0 * self.matched / total if total else 1.0


def compare(float_model: Path, quantized: Sequence[Path], images: Sequence[Path]) -> list[Fidelity]:
    """Each quantized model's detections against the float model's on ``images`` (each image
    read, and run through the float model, once)."""
    from detectors.yolo import YoloDetector
    from edge.metrics import box_iou_xyxy, greedy_match

    def detector(path: Path) -> YoloDetector:
        return YoloDetector(path, confidence=CONFIDENCE, iou=NMS_IOU, max_detections=300)

    ref, dets = detector(float_model), [detector(q) for q in quantized]
    n_f, n_q, matched = 0, [0] * len(dets), [0] * len(dets)
    changes: list[list[float]] = [[] for _ in dets]
    for path in images:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"quant_fidelity: {path} cannot be read as an image")
        a = ref.detect(img)
        n_f += len(a.xyxy)
        for k, det in enumerate(dets):
            b = det.detect(img)
            n_q[k] += len(b.xyxy)
            for c in set(a.class_id.tolist()) & set(b.class_id.tolist()):
                ia, ib = np.nonzero(a.class_id == c)[0], np.nonzero(b.class_id == c)[0]
                pairs = greedy_match(box_iou_xyxy(a.xyxy[ia], b.xyxy[ib]), MATCH_IOU)
                matched[k] += len(pairs)
                changes[k] += [abs(float(a.confidence[ia[r]]) - float(b.confidence[ib[j]])) for r, j in pairs]
    return [Fidelity(n_f, n_q[k], matched[k], float(np.mean(changes[k])) if changes[k] else float("nan"))
            for k in range(len(dets))]


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--float", dest="float_model", type=Path, required=True, help="the float ONNX model")
    ap.add_argument("--quantized", type=Path, nargs="+", required=True, help="quantized files of it")
    ap.add_argument("--images", type=Path, nargs="+", required=True, help="training image folders")
    ap.add_argument("--n", type=int, default=40, help="images per folder")
    args = ap.parse_args(argv)
    for p in [args.float_model, *args.quantized]:
        if not p.is_file():
            ap.exit(2, f"quant_fidelity: {p} does not exist\n")
    try:
        # the images quantize's default draw from these folders calibrates on are left out
        calibrated = set(calibration_images(args.images, CALIBRATION_N))
        drawn = calibration_images(args.images, (args.n + CALIBRATION_N) * len(args.images), seed=7)
        images = [p for p in drawn if p not in calibrated][: args.n * len(args.images)]
    except QuantizeError as exc:
        ap.exit(2, f"quant_fidelity: {exc}\n")
    if not images:
        ap.exit(2, f"quant_fidelity: no images to compare on: every image of {', '.join(map(str, args.images))} "
                   f"is among the {CALIBRATION_N} that quantize calibrates on by default, and those are left out; "
                   "give more training images or another training folder\n")
    print(f"{len(images)} images; detections at confidence >= {CONFIDENCE}, matched at IoU >= {MATCH_IOU}")
    for q, f in zip(args.quantized, compare(args.float_model, args.quantized, images)):
        print(f"{q}: F1 against the float model {f.f1:.4f} (float {f.n_float}, quantized {f.n_quantized}, "
              f"matched {f.matched}; mean |confidence change| {f.mean_abs_confidence_change:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
