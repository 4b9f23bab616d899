"""PnP on real photos: how often the corners of a real printed code are found, per source of
``../shared/data/realobjects/train`` (the label sources: QR codes and products' EAN barcodes),
each code ranged from its annotated box, and for QR codes how often the symbol reads from the
corners found (OpenCV's decoder, given the four corners in any order a symbol can have: it needs
the module grid right to a fraction of a module, the check these photos allow without 3D truth).
The camera is a nominal pinhole (f = the image width); the corners do not depend on it. A QR
code is a square; a barcode (``off_``) an EAN-13 of its nominal shape, upright or turned a quarter.

    python benchmarks/pnp_real.py [--data ../shared/data/realobjects/train] [--blob-only] [--detector [MODEL]]

``--detector`` ranges the detector's label boxes instead of the annotated ones (a detector
trained on boxes drawn around a QR code's quiet zone draws them so too); every line then also
says how much larger than the quad found the boxes are (square root of the areas): what
known_size, which ranges the box, would be off by with the symbol's size.

The time is PnPRanger.solve's per code, with the photos' codes hundreds of pixels wide.

``--blob-only`` leaves out the QR symbol's own quad (OpenCV's ``QRCodeDetector``), for comparison.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import edge.ranging.label_quad as label_quad  # noqa: E402
import edge.ranging.pnp as pnp  # noqa: E402
from detectors.datasets import load_yolo_folder  # noqa: E402
from edge.camera_model import CameraModel  # noqa: E402
from edge.lazy import cv2 as _cv2  # noqa: E402
from edge.types import Frame  # noqa: E402

LABEL = 1
QR_M = (0.03, 0.03)  # a square symbol
EAN_M = (0.0373, 0.0259)  # an EAN-13's bars and digits at nominal size (the range scales with it; the corners do not)


def reads(gray: np.ndarray, corners: np.ndarray) -> bool:
    """Whether the QR symbol reads from these corners (in any of the orders a symbol can have)."""
    cv2 = _cv2()
    det = cv2.QRCodeDetector()
    q = np.asarray(corners, np.float32)
    for order in [np.roll(q, k, axis=0) for k in range(4)] + [np.roll(q[::-1], k, axis=0) for k in range(4)]:
        try:
            text, _ = det.decode(gray, order.reshape(1, 4, 2))
        except cv2.error:
            continue
        if text:
            return True
    return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    data = Path(os.environ.get("EDGERANGE_DATA") or ROOT.parent / "shared" / "data")
    ap.add_argument("--data", type=Path, default=data / "realobjects" / "train",
                    help="the real label photos (default: $EDGERANGE_DATA or ../shared/data, realobjects/train)")
    ap.add_argument("--blob-only", action="store_true", help="without the QR symbol's own quad")
    ap.add_argument("--detector", metavar="MODEL", nargs="?", const="bundled", default=None,
                    help="range the detector's label boxes (confidence 0.25; default model: the bundled one) "
                         "instead of the annotated ones, and print how much larger than the quad found they are")
    args = ap.parse_args(argv)
    if not (args.data / "sources.json").is_file():
        print(f"pnp_real: {args.data} has no sources.json (a YOLO folder of the real label photos)", file=sys.stderr)
        return 2
    if args.blob_only:
        label_quad._qr_quad = lambda crop: label_quad.NO_QUAD
    cv2 = _cv2()
    detector = None
    if args.detector is not None:
        from detectors.yolo import YoloDetector, bundled_model_path

        detector = YoloDetector(bundled_model_path() if args.detector == "bundled" else args.detector, confidence=0.25)
    reasons: dict[str, Counter] = defaultdict(Counter)
    read: Counter = Counter()
    looseness: dict[str, list] = defaultdict(list)  # detection box / quad box, square root of the areas
    times = []
    for it in load_yolo_folder(args.data, num_classes=3):
        if not (it.class_id == LABEL).any():
            continue
        img = cv2.imread(str(it.path))
        h, w = img.shape[:2]
        cam = CameraModel(np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]]), np.zeros(5), (w, h))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        frame = Frame(img, 0, 0)
        if detector is None:
            boxes = it.xyxy[it.class_id == LABEL]
        else:
            det = detector.detect(img)
            boxes = det.xyxy[det.class_id == LABEL]
        for box in boxes:
            t0 = time.perf_counter()
            out = pnp.PnPRanger(cam, *(QR_M if "qr" in it.source else EAN_M)).solve(box, frame)
            times.append(time.perf_counter() - t0)
            reasons[it.source][out.fallback or "found"] += 1
            if out.pose is not None and "qr" in it.source:
                read[it.source] += reads(gray, out.pose.corners_px)
            if out.pose is not None:
                q = out.pose.corners_px
                quad_area = float(np.prod(q.max(axis=0) - q.min(axis=0)))
                looseness[it.source].append(math.sqrt(float((box[2] - box[0]) * (box[3] - box[1])) / quad_area))
    boxes_of = "annotated boxes" if detector is None else f"detector boxes ({args.detector})"
    print(f"pnp_real: {args.data}, {boxes_of}{', blob quad only' if args.blob_only else ''}; "
          f"{1e3 * np.median(times):.1f} ms per code (median), p90 {1e3 * np.percentile(times, 90):.1f} ms, "
          f"max {1e3 * max(times):.0f} ms")
    for src, c in sorted(reasons.items()):
        n, found = sum(c.values()), c["found"]
        line = f"  {src:10s} {n:4d} codes  corners found {100 * found / n:5.1f} %"
        if "qr" in src:
            line += f"  read from them {100 * read[src] / max(found, 1):5.1f} %"
        others = ", ".join(f"{k} {v}" for k, v in c.most_common() if k != "found")
        if looseness[src]:
            p10, p50, p90 = np.percentile(looseness[src], [10, 50, 90])
            others += f"; box {p50:.2f}x the quad's (p10-p90 {p10:.2f}-{p90:.2f})"
        print(f"{line}  ({others})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
