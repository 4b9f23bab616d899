"""The shipped default model: file, metadata, output layout, and recall on held-out data.

Skips when the model file is absent (before the first training run has exported it)."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from tests.data_paths import SHARED_DATA

ort = pytest.importorskip("onnxruntime")

REPO = Path(__file__).resolve().parents[3]
MODEL = REPO / "detectors" / "models" / "edgerange-n.onnx"
REAL_VAL = SHARED_DATA / "tomato" / "val"
HELDOUT_SEEDS = range(1_000_000, 1_000_006)  # never used in training (see MODEL.md)


@pytest.fixture(scope="module")
def session():
    if not MODEL.is_file():
        pytest.skip(f"{MODEL} not exported yet (python -m detectors.training.export ...)")
    return ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])


def test_file_size_and_metadata(session) -> None:
    assert MODEL.stat().st_size < 8_000_000
    meta = session.get_modelmeta().custom_metadata_map
    assert ast.literal_eval(meta["names"]) == {0: "tomato", 1: "label", 2: "box"}
    h, w = ast.literal_eval(meta["imgsz"])
    assert ast.literal_eval(meta["stride"]) == 32 and h % 32 == 0 and w % 32 == 0
    assert meta["task"] == "detect"
    for key in ("version", "license", "description", "date"):
        assert meta.get(key)


def test_imports_only_the_opsets_it_uses(session) -> None:
    """Older onnxruntime releases (1.16 is the oldest we support) refuse a file importing an
    opset they do not know, even one no node uses; the default domain stays at opset 17."""
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(MODEL))
    used = {n.domain for n in m.graph.node} | {""}
    assert {o.domain for o in m.opset_import} <= used
    assert {o.domain: o.version for o in m.opset_import}[""] <= 17


def test_layout_v8(session) -> None:
    h, w = ast.literal_eval(session.get_modelmeta().custom_metadata_map["imgsz"])
    inp = session.get_inputs()[0]
    assert inp.shape == [1, 3, h, w]
    strides = ast.literal_eval(session.get_modelmeta().custom_metadata_map.get("strides", "[8, 16, 32]"))
    assert strides[-3:] == [8, 16, 32] and set(strides) <= {4, 8, 16, 32}
    n = sum((h // s) * (w // s) for s in strides)
    x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
    (y,) = session.run(None, {inp.name: x})
    assert y.shape == (1, 7, n)
    assert (y[0, 2:4] >= 0).all() and ((y[0, 4:] >= 0) & (y[0, 4:] <= 1)).all()


def _recall(dets, gt_xyxy: np.ndarray, gt_cls: np.ndarray) -> tuple[int, int]:
    """(matched, total) ground truths at IoU >= 0.5 with a same-class detection."""
    hit = 0
    for box, c in zip(gt_xyxy, gt_cls):
        m = dets.class_id == c
        if not m.any():
            continue
        d = dets.xyxy[m]
        iw = (np.minimum(d[:, 2], box[2]) - np.maximum(d[:, 0], box[0])).clip(0)
        ih = (np.minimum(d[:, 3], box[3]) - np.maximum(d[:, 1], box[1])).clip(0)
        inter = iw * ih
        union = np.prod(d[:, 2:] - d[:, :2], 1) + np.prod(box[2:] - box[:2]) - inter
        hit += bool((inter / union >= 0.5).any())
    return hit, len(gt_cls)


def test_recall_on_heldout_sim_scenes(session) -> None:
    sim = pytest.importorskip("sim")
    from detectors.yolo import YoloDetector

    det = YoloDetector(MODEL, confidence=0.25)
    hit = total = 0
    for seed in HELDOUT_SEEDS:
        image, xyxy, cls = sim.training_sample(seed)
        h, t = _recall(det.detect(image), np.asarray(xyxy), np.asarray(cls))
        hit, total = hit + h, total + t
    assert total > 0
    assert hit / total >= 0.8, f"recall {hit}/{total} on held-out sim seeds"


def test_recall_on_real_tomato_val(session) -> None:
    if not REAL_VAL.is_dir():
        pytest.skip(f"real data not present at {REAL_VAL}")
    import cv2

    from detectors.datasets import load_voc_folder
    from detectors.yolo import YoloDetector
    from edge.types import edges_to_centres

    det = YoloDetector(MODEL, confidence=0.25)
    hit = total = 0
    for it in load_voc_folder(REAL_VAL, ["tomato", "label", "box"])[:20]:
        # the file's boxes are pixel edges, detections pixel centres
        h, t = _recall(det.detect(cv2.imread(str(it.path))), edges_to_centres(it.xyxy), it.class_id)
        hit, total = hit + h, total + t
    assert hit / total >= 0.7, f"tomato recall {hit}/{total} on 20 val images"


REAL_OBJECTS = SHARED_DATA / "realobjects" / "train"
# VOC AP50 floors on the held-out real photos (MODEL.md has the measured figures)
LABEL_AP50_MIN = 0.84
BOX_AP50_MIN = 0.50
TOMATO_AP50_MIN = 0.86


@pytest.fixture(scope="module")
def real_objects_val(tmp_path_factory) -> Path:
    if not (REAL_OBJECTS / "sources.json").is_file():
        pytest.skip(f"real photos of labels and boxes not present at {REAL_OBJECTS}")
    from detectors.training.split_real import split

    out = tmp_path_factory.mktemp("realobjects_split")
    split(REAL_OBJECTS, out)
    return out / "val"


def test_labels_and_boxes_on_held_out_real_photos(session, real_objects_val) -> None:
    """VOC AP50 on the capture runs and sources the training never saw (split_real), with the
    classes each source does not annotate ignored; tomatoes are in none of these photos."""
    from detectors.yolo import YoloDetector
    from edge.evaluation import AP_DETECT_CONF, run_eval

    det = YoloDetector(MODEL, confidence=AP_DETECT_CONF, iou=0.6)
    rep = run_eval(str(real_objects_val), det, conf_threshold=0.25, interpolation="voc", absent=("tomato",))
    label, box = rep.by_name("label"), rep.by_name("box")
    assert label.n_gt > 50 and box.n_gt > 500
    assert label.ap50 >= LABEL_AP50_MIN and box.ap50 >= BOX_AP50_MIN, rep.format_table()
    tomato_fp = {e.name: e for e in rep.empty_fp}["tomato"]
    assert tomato_fp.n_images == rep.n_images and tomato_fp.per_image <= 0.12, rep.format_table()


def test_tomato_photos_give_no_labels_or_boxes(session) -> None:
    """The greenhouse photos hold no labels and no boxes: at the operating threshold the model
    reports at most one in twenty photos of either, and tomato AP50 holds."""
    if not REAL_VAL.is_dir():
        pytest.skip(f"real data not present at {REAL_VAL}")
    from detectors.yolo import YoloDetector
    from edge.evaluation import AP_DETECT_CONF, run_eval

    rep = run_eval(str(REAL_VAL), YoloDetector(MODEL, confidence=AP_DETECT_CONF), conf_threshold=0.25,
                   interpolation="voc")
    fp = {e.name: e for e in rep.empty_fp}
    assert fp["label"].n_images == fp["box"].n_images == rep.n_images == 134
    assert fp["label"].per_image <= 0.05 and fp["box"].per_image <= 0.05, rep.format_table()
    assert rep.by_name("tomato").ap50 >= TOMATO_AP50_MIN, rep.format_table()
