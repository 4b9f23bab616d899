"""pnp on real photos: the QR codes of ``../shared/data/realobjects/train`` (the ``boofqr_``
source: printed QR codes photographed at many angles, turned in the image, on desks and
cardboard; skipped when the data is absent), each ranged from its annotated box. The photos
carry no 3D truth, so the corners are checked another way: OpenCV's QR decoder, given the four
corners PnP found, reads the symbol only when they put its module grid right to a fraction of a
module. The camera is a nominal pinhole (f = the image width): the corners do not depend on it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from detectors.datasets import load_yolo_folder
from edge.camera_model import CameraModel
from edge.lazy import cv2 as _cv2
from edge.ranging.pnp import PnPRanger
from edge.types import Frame
from tests.data_paths import SHARED_DATA

REPO = Path(__file__).resolve().parents[3]
REAL = SHARED_DATA / "realobjects" / "train"
LABEL = 1


def _bench():
    spec = importlib.util.spec_from_file_location("pnp_real", REPO / "benchmarks" / "pnp_real.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.skipif(not (REAL / "sources.json").is_file(), reason="../shared/data/realobjects not present")
def test_pnp_finds_the_corners_of_real_qr_codes_and_the_symbols_read_from_them():
    cv2 = _cv2()
    reads_from = _bench().reads  # the decoder check the benchmark prints
    items = [it for it in load_yolo_folder(REAL, num_classes=3) if it.source == "boofqr_" and (it.class_id == LABEL).any()]
    assert len(items) >= 150  # the QR source's photos (446 codes)
    n = found = reads = seed_reads = 0
    for it in items[::2]:  # every other photo (252 codes), for the suite's time
        img = cv2.imread(str(it.path))
        h, w = img.shape[:2]
        cam = CameraModel(np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]]), np.zeros(5), (w, h))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        for box in it.xyxy[it.class_id == LABEL]:
            out = PnPRanger(cam, 0.03, 0.03).solve(box, Frame(img, 0, 0))
            n += 1
            if out.pose is None:
                continue
            found += 1
            assert out.result.method == "pnp" and out.result.ok
            reads += reads_from(gray, out.pose.corners_px)
            # the QR detector's own corners, on the same crop as pnp's (box and 15 % margin)
            x1, y1, x2, y2 = box
            m = 0.15 * max(x2 - x1, y2 - y1)
            x0, y0 = max(0, int(np.floor(x1 - m))), max(0, int(np.floor(y1 - m)))
            crop = gray[y0:int(np.ceil(y2 + m)) + 1, x0:int(np.ceil(x2 + m)) + 1]
            ok, seed = cv2.QRCodeDetector().detect(crop)
            seed_reads += bool(ok) and seed is not None and reads_from(gray, np.asarray(seed).reshape(4, 2) + (x0, y0))
    # measured on all 446: corners on 62 % of the codes, 74 % of those read from them (on
    # these 252: 62 % and 67 %); without the symbol's own quad, corners on 2.5 %
    assert found >= 0.55 * n, (found, n)
    assert reads >= 0.6 * found, (reads, found)
    # the refined corners read at least as often as the detector's own on the same codes
    assert reads >= seed_reads, (reads, seed_reads)
