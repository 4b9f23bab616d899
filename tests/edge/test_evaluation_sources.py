"""edge eval on folders whose sources annotate only some classes (``sources.json``), VOC's
all-point AP and false positives on images without a class; truth computed by hand."""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from detectors.datasets import DatasetError, load_yolo_folder, read_sources_json
from edge.errors import ConfigError
from edge.cli_eval import eval_main
from edge.eval_report import DetectionEvaluator
from edge.evaluation import run_eval
from edge.metrics import average_precision_voc
from tests.fakes import ScriptedDetector
from tests.data_paths import SHARED_DATA

NAMES = ("tomato", "label", "box")
DATA = SHARED_DATA


def test_voc_all_point_ap_by_hand() -> None:
    # ranks TP, FP, TP with 2 objects: recall .5 .5 1, precision 1 .5 .667; envelope 1 .667 .667
    rec, prec = np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])
    assert average_precision_voc(rec, prec) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert average_precision_voc(np.array([]), np.array([])) == 0.0
    # a single FP ahead of one TP: recall 0 then 1, precision 0 then .5
    assert average_precision_voc(np.array([0.0, 1.0]), np.array([0.0, 0.5])) == pytest.approx(0.5)


def test_unannotated_class_detections_are_neither_true_nor_false() -> None:
    """Image A (a label source) has one label; image B (a box source) has one box and an
    unlabelled sticker the detector calls a label at 0.9. With B's annotation known, the
    sticker is ignored: label AP 1; without it, it ranks first as a false positive: AP 0.5."""
    label, box, sticker = [10, 10, 50, 30], [100, 100, 200, 180], [120, 120, 140, 130]
    runs = {}
    for known in (True, False):
        ev = DetectionEvaluator(NAMES, interpolation="voc")
        ev.add([label], [0.8], [1], [label], [1], annotated={1} if known else None)
        ev.add([box, sticker], [0.7, 0.9], [2, 1], [box], [2], annotated={2} if known else None)
        runs[known] = ev.report(0.25)
    assert runs[True].by_name("label").ap50 == pytest.approx(1.0)
    assert runs[False].by_name("label").ap50 == pytest.approx(0.5)
    assert runs[True].by_name("box").ap50 == pytest.approx(1.0)
    # images that annotate a class and hold none of it: with the annotation known, none (each
    # source annotates the one class it has); taken as fully annotated, both images are empty of
    # tomatoes, A of boxes and B of labels, where the sticker is a false positive
    fp = {e.name: (e.n_images, e.n_det) for e in runs[True].empty_fp}
    assert fp == {"tomato": (0, 0), "label": (0, 0), "box": (0, 0)}
    fp = {e.name: (e.n_images, e.n_det) for e in runs[False].empty_fp}
    assert fp == {"tomato": (2, 0), "label": (1, 1), "box": (1, 0)}


def test_false_positives_per_image_count_at_the_threshold_only() -> None:
    ev = DetectionEvaluator(NAMES)
    ev.add([[0, 0, 10, 10], [20, 20, 30, 30]], [0.3, 0.1], [0, 0], np.zeros((0, 4)), [])
    ev.add([[0, 0, 10, 10]], [0.6], [2], [[0, 0, 10, 10]], [2])  # a box image: its box is a hit
    ev.add(np.zeros((0, 4)), [], [], np.zeros((0, 4)), [], ignore_xyxy=[[0, 0, 5, 5]], ignore_cls=[0])
    fp = {e.name: e for e in ev.report(0.25).empty_fp}
    # tomato: three images annotate it, the third holds an ignore box of it: 2 empty images, one
    # detection at >= 0.25
    assert (fp["tomato"].n_images, fp["tomato"].n_det) == (2, 1) and fp["tomato"].per_image == 0.5
    assert (fp["box"].n_images, fp["box"].n_det) == (2, 0)


def _yolo_folder(root: Path, sources: dict, files: dict) -> Path:
    """files: stem -> list of (cls, x1, y1, x2, y2) in pixels of a 200x100 image."""
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    (root / "sources.json").write_text(json.dumps(sources))
    for stem, boxes in files.items():
        cv2.imwrite(str(root / "images" / f"{stem}.png"), np.full((100, 200, 3), 90, np.uint8))
        (root / "labels" / f"{stem}.txt").write_text("".join(
            f"{c} {(x1 + x2) / 400:.6f} {(y1 + y2) / 200:.6f} {(x2 - x1) / 200:.6f} {(y2 - y1) / 100:.6f}\n"
            for c, x1, y1, x2, y2 in boxes))
    return root


def test_run_eval_honours_sources_json_reports_per_source_and_absent_classes(tmp_path: Path) -> None:
    folder = _yolo_folder(tmp_path / "d", {"bc_": ["label"], "wh_": ["box"]}, {
        "bc_1": [(1, 20, 20, 60, 40)],
        "wh_1": [(2, 100, 10, 180, 90)],
    })
    items = load_yolo_folder(folder, num_classes=3, class_names=NAMES)
    assert [(it.source, sorted(it.annotated)) for it in items] == [("bc_", [1]), ("wh_", [2])]
    outputs = [
        ([[20, 20, 60, 40], [100, 10, 180, 90]], [0.9, 0.8], [1, 2]),   # bc_1: a box nobody annotated
        ([[100, 10, 180, 90], [110, 20, 130, 30], [0, 0, 30, 30]], [0.9, 0.95, 0.5], [2, 1, 0]),
    ]
    rep = run_eval(str(folder), ScriptedDetector.from_outputs(outputs, NAMES, shift=0.5), conf_threshold=0.25, interpolation="voc")
    assert rep.by_name("label").ap50 == pytest.approx(1.0) and rep.by_name("box").ap50 == pytest.approx(1.0)
    assert [name for name, _ in rep.per_source] == ["bc_", "wh_"]
    per = dict(rep.per_source)
    assert per["bc_"].by_name("label").n_gt == 1 and per["bc_"].by_name("box").n_gt == 0
    assert {e.name: e.n_images for e in rep.empty_fp}["tomato"] == 0  # nobody annotates tomato
    # --absent tomato: the tomato at 0.5 on the warehouse photo is a false positive
    rep = run_eval(str(folder), ScriptedDetector.from_outputs(outputs, NAMES, shift=0.5), conf_threshold=0.25, interpolation="voc", absent=("tomato",))
    fp = {e.name: e for e in rep.empty_fp}["tomato"]
    assert (fp.n_images, fp.n_det) == (2, 1)
    table = rep.format_table()
    assert "per source" in table and "wh_" in table and "tomato 1.000" in table  # per source: one wh_ image, one tomato
    assert "1 detections on     2 images: 0.500 per image" in table
    d = rep.to_dict()
    json.dumps(d)
    assert d["per_source"]["bc_"]["classes"]["label"]["ap50"] == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="pear"):
        run_eval(str(folder), ScriptedDetector.from_outputs(outputs, NAMES, shift=0.5), conf_threshold=0.25, absent=("pear",))
    with pytest.raises(ConfigError, match="source 'bc_' .* annotates 'label'"):
        run_eval(str(folder), ScriptedDetector.from_outputs(outputs, NAMES, shift=0.5), conf_threshold=0.25, absent=("label",))
    assert d["per_source"]["wh_"]["fp_on_empty_images"]["tomato"]["per_image"] == pytest.approx(1.0)


def test_sources_json_errors_name_the_file_and_the_entry(tmp_path: Path) -> None:
    p = tmp_path / "sources.json"
    for text, msg in [("[1]", "expected an object"), ('{"a_": ["pear"]}', "'pear' is not one of"),
                      ("{}", "no prefixes"), ('{"a_": []}', "lists no classes"),
                      ('{"": ["box"]}', "empty prefix"), ('{"a_": "box"}', "expected a list"),
                      ("{", "cannot read as JSON")]:
        p.write_text(text)
        with pytest.raises(DatasetError, match=msg) as e:
            read_sources_json(p)
        assert str(p) in str(e.value)
    p.write_text('{"a_": ["box", "label"]}')
    assert read_sources_json(p) == {"a_": frozenset({1, 2})}
    folder = _yolo_folder(tmp_path / "d", {"bc_": ["label"]}, {"bc_1": [(1, 20, 20, 60, 40)], "zz_1": []})
    with pytest.raises(DatasetError, match="zz_1.png: its name starts with none of the prefixes"):
        load_yolo_folder(folder, 3)
    folder = _yolo_folder(tmp_path / "e", {"bc_": ["label"]}, {"bc_1": [(2, 20, 20, 60, 40)]})
    with pytest.raises(DatasetError, match="class id 2 is not one that source 'bc_' annotates"):
        load_yolo_folder(folder, 3)
    # read in another class order (a model's: box, tomato, label), the ids are said by name
    with pytest.raises(DatasetError, match=r"class id 1 is not one that source 'bc_' annotates in .*sources\.json: "
                                           r"in the class order box, tomato, label it is 'tomato', and the source "
                                           r"annotates 'label' \(2\)"):
        load_yolo_folder(_yolo_folder(tmp_path / "o", {"bc_": ["label"]}, {"bc_1": [(1, 20, 20, 60, 40)]}), 3,
                         class_names=["box", "tomato", "label"])
    (folder / "sources.json").unlink()
    (folder / "sources.json").mkdir()  # a folder where the file should be: said, not skipped
    with pytest.raises(DatasetError, match="cannot read as JSON"):
        load_yolo_folder(folder, 3)


def test_eval_main_options_reach_the_evaluation(tmp_path: Path) -> None:
    folder = _yolo_folder(tmp_path / "d", {"bc_": ["label"]}, {"bc_1": [(1, 20, 20, 60, 40)]})
    out = io.StringIO()
    args = argparse.Namespace(data=str(folder), model=None, config=None, json=True, plot=None, limit=None,
                              min_size=None, ap="voc", nms_iou=None, absent=["tomato"])
    det = ScriptedDetector.from_outputs([([[20, 20, 60, 40], [0, 0, 20, 20]], [0.9, 0.4], [1, 0])], NAMES, shift=0.5)
    assert eval_main(args, detector=det, stdout=out) == 0
    d = json.loads(out.getvalue())
    assert d["interpolation"] == "voc"
    assert {e["name"]: e["n_det"] for e in d["fp_on_empty_images"]}["tomato"] == 1
    args.nms_iou = 1.5
    with pytest.raises(ConfigError, match="--nms-iou"):
        eval_main(args, stdout=io.StringIO())


@pytest.mark.skipif(not (DATA / "realobjects" / "train" / "sources.json").is_file(),
                    reason="../shared/data/realobjects not present")
def test_real_objects_folder_loads_with_one_class_per_source() -> None:
    items = load_yolo_folder(DATA / "realobjects" / "train", num_classes=3, class_names=NAMES)
    assert len(items) == 1248
    assert all(len(it.annotated) == 1 for it in items)
    n = {c: sum(int(np.sum(it.class_id == c)) for it in items) for c in (1, 2)}
    assert n == {1: 1425, 2: 4605}  # the README's totals
