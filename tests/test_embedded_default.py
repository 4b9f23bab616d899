"""The embedded default end to end: the bundled model finds the simulated scene's objects.

Issue 3 asks for a recall of at least 0.9 at IoU 0.5 against the simulator's ground-truth boxes
on the scene `edge run` runs by default. Ground truth follows the synthetic labelling rule
(`TruthObject.is_labelled`: at least 30 % of the object seen -- not hidden by nearer objects, not
outside the image --, box area >= 30 px², sides >= 3 px; smaller, hidden or mostly out-of-frame
objects are ignored: finding them is neither a hit nor a miss)."""

from __future__ import annotations

import numpy as np
import pytest

from edge.app import build_detector, camera_from_config, mount_from_config
from edge.config import default_config_path, load_config
from edge.errors import ModelError
from edge.metrics import box_iou_xyxy
from edge.types import truth_to_gt

FRAMES = 12


def _recall_on(url: str) -> dict[str, tuple[int, int]]:
    from drivers.camera import open_source

    cfg = load_config(default_config_path())
    try:
        det = build_detector(cfg)
    except ModelError as exc:
        pytest.skip(f"no bundled model: {exc}")
    src = open_source(url + ("&" if "?" in url else "?") + "fps=0", camera=camera_from_config(cfg),
                      mount=mount_from_config(cfg))
    per: dict[str, list[int]] = {}
    with src:
        for _ in range(FRAMES):
            frame = src.read(30.0)
            assert frame is not None and frame.truth is not None
            d = det.detect(frame.image)
            gt_xyxy, gt_cls = truth_to_gt(frame.truth, det.names)[:2]
            for box, c in zip(gt_xyxy, gt_cls):
                m = d.class_id == c
                hit = bool(m.any() and (box_iou_xyxy(np.asarray(box, np.float64)[None], d.xyxy[m].astype(np.float64)) >= 0.5).any())
                counts = per.setdefault(det.names[int(c)], [0, 0])
                counts[0] += hit
                counts[1] += 1
    return {k: (v[0], v[1]) for k, v in per.items()}


@pytest.fixture(scope="module")
def default_recall():
    url = load_config(default_config_path()).source.url
    per = _recall_on(url)
    hit = sum(h for h, _ in per.values())
    total = sum(n for _, n in per.values())
    assert total >= 50, f"test set-up: too few objects in view ({per})"
    return hit / total, f"recall {hit}/{total} on {url}: {per}"


def test_the_bundled_model_finds_the_embedded_default_scenes_objects(default_recall):
    # issue 3's target; the shipped model measured 0.926 (214/231) when it was committed
    recall, what = default_recall
    assert recall >= 0.9, what
