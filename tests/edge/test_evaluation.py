"""Tests for edge.evaluation, edge.eval_report and edge.metrics with hand-computed truth.

101-point AP by hand: recall levels are k/100 for k = 0..100. With 3 GT boxes the ranked recall
steps are 1/3, 2/3, 1; level k/100 <= 1/3 for k <= 33 (34 levels), in (1/3, 2/3] for k = 34..66
(33 levels), in (2/3, 1] for k = 67..100 (34 levels).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from edge.errors import ConfigError
from edge.cli_eval import eval_main
from edge.eval_report import DetectionEvaluator, EvalReport, plot_pr
from edge.evaluation import eval_and_print, iter_eval_data, parse_seeds, run_eval
from edge.metrics import IOU_THRESHOLDS_50_95, average_precision_101, box_iou_xyxy, match_detections
from edge.types import TruthObject, truth_to_gt
from tests.fakes import ScriptedDetector
from tests.data_paths import SHARED_DATA

DATA = SHARED_DATA
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# Three separated GT boxes and boxes far from all of them.
GT3 = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]], np.float32)
FAR = np.array([[100, 100, 110, 110], [200, 200, 210, 210], [300, 300, 310, 310]], np.float32)


def _eval_one(pred_xyxy, conf, pred_cls, gt_xyxy, gt_cls, names=("a",), conf_threshold=0.0):
    ev = DetectionEvaluator(names)
    ev.add(pred_xyxy, conf, pred_cls, gt_xyxy, gt_cls)
    return ev.report(conf_threshold)


# ---------------------------------------------------------------------------- IoU and matching

@pytest.mark.parametrize(
    "a, b, iou",
    [
        ([0, 0, 10, 10], [0, 0, 10, 10], 1.0),
        ([0, 0, 10, 10], [0, 0, 10, 20], 100 / 200),
        ([0, 0, 10, 10], [5, 0, 15, 10], 50 / 150),
        ([0, 0, 10, 10], [10, 0, 20, 10], 0.0),  # touching edges
        ([0, 0, 10, 10], [2, 2, 4, 4], 4 / 100),  # contained
    ],
)
def test_box_iou_by_hand(a, b, iou):
    got = box_iou_xyxy(np.array([a], np.float32), np.array([b], np.float32))
    assert got.shape == (1, 1)
    assert got[0, 0] == pytest.approx(iou, abs=1e-12)


@pytest.mark.parametrize(
    "pred_box, matched",
    [
        ([0, 0, 10, 20], True),  # IoU exactly 100/200 = 0.5
        ([0, 0, 10, 20.01], False),  # IoU 100/200.1 just below 0.5
        ([0, 0, 10, 19.99], True),  # IoU 100/199.9 just above
    ],
)
def test_iou_threshold_edge(pred_box, matched):
    m = match_detections([pred_box], [0.9], [0], [[0, 0, 10, 10]], [0], [0.5])
    assert m.tp.tolist() == [[matched]]
    assert m.ignored.tolist() == [[False]]


def test_duplicates_are_false_positives_and_highest_confidence_wins():
    gt = [[0, 0, 10, 10]]
    pred = [[0, 0, 10, 11], [0, 0, 10, 10]]  # the exact box has the LOWER confidence
    m = match_detections(pred, [0.9, 0.8], [0, 0], gt, [0], [0.5])
    assert m.tp[:, 0].tolist() == [True, False]


def test_greedy_takes_best_iou_unmatched_gt():
    gt = [[0, 0, 10, 10], [4, 0, 14, 10]]
    # p0 = [3,0,13,10]: IoU(p0, gt0) = 70/130 = 7/13, IoU(p0, gt1) = 90/110 = 9/11 -> takes gt1.
    # p1 = [0,0,10,10] IoU(p1, gt0) = 1 -> takes gt0 (gt1 already taken).
    pred = [[3, 0, 13, 10], [0, 0, 10, 10]]
    m = match_detections(pred, [0.9, 0.5], [0, 0], gt, [0, 0], [0.5])
    assert m.tp[:, 0].tolist() == [True, True]
    # At 0.85 p0 (9/11 = 0.818) matches nothing, p1 still matches gt0.
    m = match_detections(pred, [0.9, 0.5], [0, 0], gt, [0, 0], [0.85])
    assert m.tp[:, 0].tolist() == [False, True]


def test_matching_respects_classes():
    m = match_detections([[0, 0, 10, 10]], [0.9], [1], [[0, 0, 10, 10]], [0], [0.5])
    assert m.tp.tolist() == [[False]]
    rep = _eval_one([[0, 0, 10, 10]], [0.9], [1], [[0, 0, 10, 10]], [0], names=("a", "b"))
    assert rep.by_name("a").ap50 == 0.0 and rep.by_name("a").recall == 0.0
    b = rep.by_name("b")
    assert b.n_gt == 0 and b.ap50 is None and b.precision is None and b.n_pred == 1


def test_match_does_not_mutate_inputs():
    pred = np.array([[1, 1, 9, 9]], np.float32)
    conf = np.array([0.5], np.float32)
    before = pred.copy(), conf.copy()
    match_detections(pred, conf, np.array([0]), GT3, np.zeros(3, int))
    np.testing.assert_array_equal(pred, before[0])
    np.testing.assert_array_equal(conf, before[1])


def test_match_rejects_bad_shapes():
    with pytest.raises(ValueError, match="pred_conf"):
        match_detections([[0, 0, 1, 1]], [0.5, 0.4], [0], GT3, [0, 0, 0])
    with pytest.raises(ValueError, match="gt_xyxy"):
        match_detections([[0, 0, 1, 1]], [0.5], [0], [[0, 0, 1]], [0])


# ---------------------------------------------------------------------------- AP by hand

def test_average_precision_101_two_gt_three_predictions():
    # 2 GT, ranks TP, FP, TP: recall 1/2, 1/2, 1; precision 1, 1/2, 2/3.
    # Envelope 1, 2/3, 2/3. Levels k <= 50 (51 levels) -> 1; k = 51..100 (50 levels) -> 2/3.
    ap = average_precision_101(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3]))
    assert ap == pytest.approx((51 * 1 + 50 * 2 / 3) / 101, abs=1e-12)


@pytest.mark.parametrize(
    "ranks, expected_ap",
    [
        # TP, FP, TP, FP; third GT missed. Envelope 1, 2/3, 2/3, 1/2.
        # 34 levels -> 1, 33 levels -> 2/3, 34 levels (recall > 2/3 never reached) -> 0.
        ("TFTF", (34 + 33 * 2 / 3) / 101),
        # FP, TP, TP, TP: precision 0, 1/2, 2/3, 3/4 -> envelope 3/4 everywhere up to recall 1.
        ("FTTT", 101 * 0.75 / 101),
        # TP, TP, TP: perfect.
        ("TTT", 1.0),
        # TP, FP, FP, TP, TP: precision 1, 1/2, 1/3, 1/2, 3/5; envelope 1, 3/5, 3/5, 3/5, 3/5.
        ("TFFTT", (34 + 67 * 0.6) / 101),
        # nothing right
        ("FFF", 0.0),
    ],
)
def test_ap50_by_hand_three_gt(ranks, expected_ap):
    gt_iter = iter(GT3)
    far_iter = iter(np.concatenate([FAR, FAR + 1000]))
    boxes = [next(gt_iter) if r == "T" else next(far_iter) for r in ranks]
    conf = np.linspace(0.9, 0.5, len(ranks))
    # Shuffle the input order: ranking must come from the confidences, not the order.
    perm = np.random.default_rng(3).permutation(len(ranks))
    rep = _eval_one(np.array(boxes)[perm], conf[perm], np.zeros(len(ranks), int), GT3, [0, 0, 0])
    a = rep.by_name("a")
    assert a.ap50 == pytest.approx(expected_ap, abs=1e-12)
    assert a.ap50_95 == pytest.approx(expected_ap, abs=1e-12)  # exact boxes: same at every IoU


def test_ranking_spans_images():
    # Image 1: GT0 found at conf 0.9, FP at 0.5. Image 2: GT found at 0.7. 2 GT overall.
    # Ranked: TP(0.9), TP(0.7), FP(0.5) -> AP 1.0; ranking per image would not matter here,
    # but a wrong global sort (by image) would give TP, FP, TP -> (51 + 50*2/3)/101.
    ev = DetectionEvaluator(["a"])
    ev.add([[0, 0, 10, 10], [50, 50, 60, 60]], [0.9, 0.5], [0, 0], [[0, 0, 10, 10]], [0])
    ev.add([[0, 0, 10, 10]], [0.7], [0], [[0, 0, 10, 10]], [0])
    assert ev.report(0.0).by_name("a").ap50 == pytest.approx(1.0)


def test_perfect_and_all_wrong():
    cls = np.array([0, 1, 0])
    perfect = _eval_one(GT3, [0.9, 0.8, 0.7], cls, GT3, cls, names=("a", "b"))
    assert perfect.map50 == 1.0 and perfect.map50_95 == 1.0
    assert perfect.mean_precision == 1.0 and perfect.mean_recall == 1.0
    wrong = _eval_one(FAR, [0.9, 0.8, 0.7], cls, GT3, cls, names=("a", "b"))
    assert wrong.map50 == 0.0 and wrong.map50_95 == 0.0
    assert wrong.mean_precision == 0.0 and wrong.mean_recall == 0.0


@pytest.mark.parametrize(
    "dx, n_thresholds_matched",
    [
        (0, 10),
        (5, 9),  # IoU 95/105 = 0.905: matched up to 0.90
        (10, 7),  # IoU 90/110 = 0.818: up to 0.80
        (20, 4),  # IoU 80/120 = 0.667: up to 0.65
        (30, 1),  # IoU 70/130 = 0.538: only 0.50
        (40, 0),  # IoU 60/140 = 0.429
    ],
)
def test_ap50_95_for_shifted_box(dx, n_thresholds_matched):
    gt = [[0, 0, 100, 100]]
    rep = _eval_one([[dx, 0, 100 + dx, 100]], [0.8], [0], gt, [0])
    a = rep.by_name("a")
    # One GT, one prediction: AP is 1 where it matches, 0 where it does not.
    assert a.ap50_95 == pytest.approx(n_thresholds_matched / 10, abs=1e-12)
    assert a.ap50 == (1.0 if n_thresholds_matched else 0.0)


def test_iou_thresholds_are_coco():
    assert IOU_THRESHOLDS_50_95 == (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)


# ---------------------------------------------------------------------------- P/R and edge cases

@pytest.mark.parametrize(
    "conf_threshold, precision, recall, n_pred",
    [
        (0.5, 1 / 2, 1 / 3, 2),  # TP(0.9), FP(0.6)
        (0.2, 2 / 3, 2 / 3, 3),  # + TP(0.3)
        (0.95, None, 0.0, 0),  # nothing left: precision undefined
    ],
)
def test_precision_recall_at_threshold(conf_threshold, precision, recall, n_pred):
    pred = np.stack([GT3[0], FAR[0], GT3[1]])
    rep = _eval_one(pred, [0.9, 0.6, 0.3], [0, 0, 0], GT3, [0, 0, 0], conf_threshold=conf_threshold)
    a = rep.by_name("a")
    assert a.n_pred == n_pred
    assert a.recall == pytest.approx(recall)
    assert a.precision == (None if precision is None else pytest.approx(precision))
    # AP does not depend on the reporting threshold: TP, FP, TP over 3 GT.
    assert a.ap50 == pytest.approx((34 + 33 * 2 / 3) / 101)


def test_image_without_gt_adds_false_positives():
    ev = DetectionEvaluator(["a"])
    ev.add([[0, 0, 10, 10]], [0.5], [0], [[0, 0, 10, 10]], [0])
    ev.add([[0, 0, 10, 10]], [0.9], [0], np.zeros((0, 4)), np.zeros(0))  # no GT here
    rep = ev.report(0.0)
    a = rep.by_name("a")
    # Ranked FP(0.9), TP(0.5): precision 0, 1/2 -> envelope 1/2 at all levels.
    assert a.ap50 == pytest.approx(0.5)
    assert a.precision == pytest.approx(0.5) and a.recall == 1.0
    assert rep.n_images == 2


def test_class_without_predictions_has_ap_zero_and_counts_in_mean():
    rep = _eval_one([[0, 0, 10, 10]], [0.9], [0], [[0, 0, 10, 10], [50, 50, 60, 60]], [0, 1],
                    names=("a", "b", "c"))
    assert rep.by_name("b").ap50 == 0.0 and rep.by_name("b").n_pred == 0
    assert rep.by_name("c").ap50 is None  # no GT: excluded
    assert rep.map50 == pytest.approx((1.0 + 0.0) / 2)
    table = rep.format_table()
    row_c = next(line for line in table.splitlines() if line.startswith("c "))
    assert "n/a" in row_c


def test_ignore_boxes_are_neither_tp_nor_fp():
    gt = [[0, 0, 10, 10]]
    ignore = [[50, 50, 60, 60]]
    pred = [[50, 50, 60, 60], [0, 0, 10, 10], [100, 100, 110, 110]]
    m = match_detections(pred, [0.9, 0.8, 0.7], [0, 0, 0], gt, [0], [0.5],
                         ignore_xyxy=ignore, ignore_cls=[0])
    assert m.tp[:, 0].tolist() == [False, True, False]
    assert m.ignored[:, 0].tolist() == [True, False, False]
    ev = DetectionEvaluator(["a"])
    ev.add(pred, [0.9, 0.8, 0.7], [0, 0, 0], gt, [0], ignore_xyxy=ignore, ignore_cls=[0])
    a = ev.report(0.75).by_name("a")
    # Without the ignored one the ranking is TP, FP: AP 1; at 0.75 only the TP counts.
    assert a.ap50 == pytest.approx(1.0)
    assert a.precision == 1.0 and a.recall == 1.0 and a.n_gt == 1


def test_ignore_box_absorbs_second_prediction_near_a_taken_gt():
    # A barely visible object right behind a visible one: the second prediction overlaps the
    # (already matched) GT and the ignore box (IoU 110/120) -> ignored, not a false positive.
    m = match_detections([[0, 0, 10, 10], [0, 0, 10, 11]], [0.9, 0.8], [0, 0], [[0, 0, 10, 10]], [0],
                         [0.5], ignore_xyxy=[[0, 0, 10, 12]], ignore_cls=[0])
    assert m.tp[:, 0].tolist() == [True, False]
    assert m.ignored[:, 0].tolist() == [False, True]


def test_ignore_box_of_other_class_does_not_absorb():
    m = match_detections([[50, 50, 60, 60]], [0.9], [0], np.zeros((0, 4)), [], [0.5],
                         ignore_xyxy=[[50, 50, 60, 60]], ignore_cls=[1])
    assert m.ignored.tolist() == [[False]] and m.tp.tolist() == [[False]]


def test_report_to_dict_is_json_and_consistent():
    rep = _eval_one(GT3[:2], [0.9, 0.8], [0, 0], GT3, [0, 0, 0], names=("a", "b"), conf_threshold=0.25)
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["n_images"] == 1 and d["conf_threshold"] == 0.25
    a, b = d["classes"]
    assert a["name"] == "a" and a["n_gt"] == 3 and a["recall"] == pytest.approx(2 / 3)
    assert b["ap50"] is None
    assert d["mean"]["ap50"] == pytest.approx(a["ap50"])  # b has no GT: not in the mean
    assert isinstance(rep, EvalReport)


def test_evaluator_requires_iou_50():
    with pytest.raises(ValueError, match="0.5"):
        DetectionEvaluator(["a"], iou_thresholds=[0.75])


@pytest.mark.parametrize(
    "text, seeds",
    [("5", (5,)), ("1,4,9", (1, 4, 9)), ("1000000-1000003", (1000000, 1000001, 1000002, 1000003)),
     ("1-2,7", (1, 2, 7))],
)
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["", "a", "5-3", "1-x"])
def test_parse_seeds_rejects(text):
    with pytest.raises(ConfigError):
        parse_seeds(text)


# ---------------------------------------------------------------------------- plot

def test_plot_pr_writes_png(tmp_path):
    pred = np.stack([GT3[0], FAR[0], GT3[1]])
    rep = _eval_one(pred, [0.9, 0.6, 0.3], [0, 0, 0], GT3, [0, 0, 0], names=("a", "b"))
    out = plot_pr(rep, tmp_path / "pr.png")
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert len(rep.curves) == 1 and rep.curves[0].name == "a"
    np.testing.assert_allclose(rep.curves[0].recall, [1 / 3, 1 / 3, 2 / 3])
    np.testing.assert_allclose(rep.curves[0].precision, [1, 1 / 2, 2 / 3])


# ---------------------------------------------------------------------------- data sets

def _write_voc(folder: Path, items: dict[str, list[tuple[str, tuple[int, int, int, int]]]]) -> None:
    import cv2

    (folder / "images").mkdir(parents=True)
    (folder / "annotations").mkdir()
    for stem, objects in items.items():
        img = np.full((60, 80, 3), 40, np.uint8)
        cv2.imwrite(str(folder / "images" / f"{stem}.png"), img)
        objs = "".join(
            f"<object><name>{n}</name><bndbox><xmin>{b[0]}</xmin><ymin>{b[1]}</ymin>"
            f"<xmax>{b[2]}</xmax><ymax>{b[3]}</ymax></bndbox></object>"
            for n, b in objects
        )
        (folder / "annotations" / f"{stem}.xml").write_text(
            f"<annotation><filename>{stem}.png</filename><size><width>80</width>"
            f"<height>60</height><depth>3</depth></size>{objs}</annotation>")


@pytest.fixture
def voc_folder(tmp_path):
    folder = tmp_path / "voc"
    _write_voc(folder, {
        "a0": [("tomato", (10, 10, 30, 30)), ("box", (40, 20, 70, 50))],
        "a1": [],
        "a2": [("tomato", (5, 5, 25, 35))],
    })
    return folder


def test_iter_eval_data_voc(voc_folder):
    names = ("tomato", "label", "box")
    samples = list(iter_eval_data(str(voc_folder), names))
    assert [Path(s.source).stem for s in samples] == ["a0", "a1", "a2"]
    s0 = samples[0]
    assert s0.image_bgr.shape == (60, 80, 3) and s0.image_bgr.dtype == np.uint8
    # the file's pixel edges, in the pixel centres of Detections
    np.testing.assert_array_equal(s0.gt_xyxy, [[9.5, 9.5, 29.5, 29.5], [39.5, 19.5, 69.5, 49.5]])
    assert s0.gt_cls.tolist() == [0, 2]
    assert samples[1].gt_xyxy.shape == (0, 4)
    assert len(list(iter_eval_data(str(voc_folder), names, limit=2))) == 2


def test_iter_eval_data_rejects_unknown_specs(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        list(iter_eval_data(str(tmp_path / "nope"), ("a",)))
    with pytest.raises(ConfigError, match="scheme"):
        list(iter_eval_data("http://x/y", ("a",)))
    with pytest.raises(ConfigError, match="unknown option"):
        list(iter_eval_data("sim://greenhouse?seed=3", ("a",)))


def test_run_eval_and_eval_main_on_voc(voc_folder, tmp_path):
    names = ("tomato", "label", "box")
    outputs = [
        ([[10, 10, 30, 30], [40, 20, 70, 50], [0, 0, 5, 5]], [0.9, 0.8, 0.1], [0, 2, 0]),
        ([[1, 1, 9, 9]], [0.05], [1]),
        ([[5, 5, 25, 35]], [0.7], [0]),
    ]
    rep = run_eval(str(voc_folder), ScriptedDetector.from_outputs(outputs, names, shift=0.5), conf_threshold=0.25)
    assert rep.n_images == 3
    t = rep.by_name("tomato")
    assert t.n_gt == 2 and t.n_pred == 2 and t.ap50 == 1.0  # FP at 0.1 ranks below both TPs
    assert t.precision == 1.0 and t.recall == 1.0
    assert rep.by_name("label").ap50 is None and rep.by_name("label").n_pred == 0
    assert rep.by_name("box").ap50 == 1.0

    out, err = io.StringIO(), io.StringIO()
    png = tmp_path / "pr.png"
    rc = eval_and_print(str(voc_folder), ScriptedDetector.from_outputs(outputs, names, shift=0.5), conf_threshold=0.25,
                        out_png=png, as_json=True, stdout=out, stderr=err)
    assert rc == 0 and err.getvalue() == ""
    assert json.loads(out.getvalue())["mean"]["ap50"] == pytest.approx(1.0)
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_eval_main_reads_the_configured_threshold(voc_folder, tmp_path):
    # The config's detector.confidence (0.75) is the operating point: the tomato TP at 0.7 in
    # image a2 falls below it, so recall is 1/2 while AP50 (all confidences) stays 1.
    names = ("tomato", "label", "box")
    outputs = [
        ([[10, 10, 30, 30], [40, 20, 70, 50]], [0.9, 0.8], [0, 2]),
        (np.zeros((0, 4)), [], []),
        ([[5, 5, 25, 35]], [0.7], [0]),
    ]
    config = tmp_path / "edge.yaml"
    config.write_text("detector:\n  confidence: 0.75\n")
    args = argparse.Namespace(data=str(voc_folder), model=None, config=str(config), json=False,
                              plot=str(tmp_path / "pr.png"), limit=None)
    out = io.StringIO()
    rc = eval_main(args, detector=ScriptedDetector.from_outputs(outputs, names, shift=0.5), stdout=out, stderr=io.StringIO())
    assert rc == 0
    text = out.getvalue()
    assert "confidence >= 0.75" in text and "pr.png" in text
    tomato_row = next(line for line in text.splitlines() if line.startswith("tomato"))
    assert tomato_row.split()[1:] == ["2", "1", "1.000", "1.000", "1.000", "0.500"]
    assert (tmp_path / "pr.png").read_bytes()[:8] == PNG_MAGIC


def test_missing_matplotlib_still_prints_metrics(voc_folder, tmp_path, monkeypatch):
    # Simulate an install without the [dev]/[train] extra: importing matplotlib fails.
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    names = ("tomato", "label", "box")
    outputs = [([[10, 10, 30, 30]], [0.9], [0]), (np.zeros((0, 4)), [], []), ([[5, 5, 25, 35]], [0.8], [0])]
    out, err = io.StringIO(), io.StringIO()
    rc = eval_and_print(str(voc_folder), ScriptedDetector.from_outputs(outputs, names, shift=0.5), conf_threshold=0.25,
                        out_png=tmp_path / "pr.png", stdout=out, stderr=err)
    assert rc == 0  # the metrics are the answer; a missing optional package is a warning
    assert "tomato" in out.getvalue() and "AP50" in out.getvalue()
    (warning,) = err.getvalue().splitlines()
    assert warning.startswith("edge eval: warning:") and "matplotlib is not installed" in warning
    assert not (tmp_path / "pr.png").exists()


def test_the_plot_is_opt_in():
    from edge.cli import build_parser

    assert build_parser().parse_args(["eval", "data"]).plot is None
    assert build_parser().parse_args(["eval", "data", "--plot"]).plot == "pr_curve.png"
    assert build_parser().parse_args(["eval", "data", "--plot", "pr.png"]).plot == "pr.png"


def test_eval_reports_progress_on_stderr_and_writes_no_plot_unasked(voc_folder, tmp_path, monkeypatch):
    from edge import progress

    monkeypatch.chdir(tmp_path)
    names = ("tomato", "label", "box")
    outputs = [([[10, 10, 30, 30]], [0.9], [0]), (np.zeros((0, 4)), [], []), ([[5, 5, 25, 35]], [0.8], [0])]
    args = argparse.Namespace(data=str(voc_folder), model=None, config=None, json=False, plot=None, limit=None)
    err = io.StringIO()
    progress.enable(err)
    try:
        rc = eval_main(args, detector=ScriptedDetector.from_outputs(outputs, names, shift=0.5),
                       stdout=io.StringIO(), stderr=io.StringIO())
    finally:
        progress.enable(None)
    assert rc == 0
    assert err.getvalue().splitlines()[-1] == "edge eval: images: 3"
    assert list(tmp_path.glob("*.png")) == []


def _truth(name, cid, box, visible):
    return TruthObject(class_name=name, class_id=cid, shape="plate", size_m=(0.1, 0.1, 0.0),
                       centre_cam_m=(0.0, 0.0, 1.0), centre_robot_m=(1.0, 0.0, 0.0),
                       box_xyxy=box, visible_fraction=visible)


def test_truth_to_gt_splits_by_visibility_size_and_maps_names():
    truths = (
        _truth("box", 7, (0.0, 0.0, 10.0, 10.0), 0.9),
        _truth("label", 7, (20.0, 20.0, 30.0, 30.0), 0.1),  # barely visible -> ignore
        _truth("box", 7, None, 1.0),  # out of view
        _truth("pallet", 3, (40.0, 40.0, 50.0, 50.0), 1.0),  # class the model does not know
        _truth("label", 7, (60.0, 60.0, 70.0, 70.0), 0.3),  # exactly at the threshold -> GT
        _truth("tomato", 7, (80.0, 80.0, 85.0, 85.0), 1.0),  # 25 px^2 < 30 -> ignore
        _truth("tomato", 7, (90.0, 90.0, 92.0, 130.0), 1.0),  # 2 px wide < 3 -> ignore
        _truth("tomato", 7, (0.0, 100.0, 6.0, 105.0), 1.0),  # 30 px^2, sides 6 and 5 -> GT
    )
    gt, gc, ig, ic = truth_to_gt(truths, ("tomato", "label", "box"))
    np.testing.assert_array_equal(gt, [[0, 0, 10, 10], [60, 60, 70, 70], [0, 100, 6, 105]])
    assert gc.tolist() == [2, 1, 0]
    np.testing.assert_array_equal(ig, [[20, 20, 30, 30], [80, 80, 85, 85], [90, 90, 92, 130]])
    assert ic.tolist() == [1, 0, 0]


SIM_SPEC = "sim://greenhouse?seeds=1000000-1000001"


@pytest.fixture(scope="module")
def sim_samples():
    from edge.camera_model import CameraModel

    cam = CameraModel.from_fov(160, 120, 70.0)
    return cam, list(iter_eval_data(SIM_SPEC, ("tomato", "label", "box"), camera=cam))


def test_iter_eval_data_sim(sim_samples):
    import sim

    cam, samples = sim_samples
    assert [s.source for s in samples] == ["sim://greenhouse?seeds=1000000", "sim://greenhouse?seeds=1000001"]
    # Independent of the iterator: render the first scene directly and split it here.
    image, truths = sim.make_scene("greenhouse", 1000000, cam, sim.default_mount("greenhouse")).render()
    np.testing.assert_array_equal(samples[0].image_bgr, image)
    n_in_view = sum(t.box_xyxy is not None for t in truths)
    s0 = samples[0]
    assert s0.gt_xyxy.shape[0] + s0.ignore_xyxy.shape[0] == n_in_view
    assert s0.gt_xyxy.shape[0] > 0
    assert all(t.visible_fraction >= 0.3 for t in truths
               if t.box_xyxy is not None and any(np.allclose(t.box_xyxy, g) for g in s0.gt_xyxy))


def test_run_eval_on_sim_with_oracle_is_perfect(sim_samples):
    # An oracle that reports every truth box, ignored ones included: AP 1, precision 1, recall 1.
    cam, samples = sim_samples
    names = ("tomato", "label", "box")
    outputs = []
    for s in samples:
        xyxy = np.concatenate([s.gt_xyxy, s.ignore_xyxy])
        cls = np.concatenate([s.gt_cls, s.ignore_cls])
        outputs.append((xyxy, np.full(len(cls), 0.9), cls))
    rep = run_eval(SIM_SPEC, ScriptedDetector.from_outputs(outputs, names), conf_threshold=0.5, camera=cam)
    t = rep.by_name("tomato")
    assert t.n_gt == sum(int(np.sum(s.gt_cls == 0)) for s in samples)
    assert t.ap50 == 1.0 and t.ap50_95 == 1.0 and t.precision == 1.0 and t.recall == 1.0


def test_iter_eval_data_rejects_unknown_scene():
    with pytest.raises(ConfigError, match="unknown scene"):
        list(iter_eval_data("sim://moon?seeds=1", ("a",)))


def test_tomato_val_folder_loads():
    folder = DATA / "tomato" / "val"
    if not folder.is_dir():
        pytest.skip(f"real data not found at {folder} (../shared/data is absent)")
    samples = list(iter_eval_data(str(folder), ("tomato", "label", "box"), limit=3))
    assert len(samples) == 3
    for s in samples:
        assert s.image_bgr.ndim == 3 and s.gt_xyxy.shape[0] == s.gt_cls.shape[0] > 0
        assert set(s.gt_cls.tolist()) == {0}
        h, w = s.image_bgr.shape[:2]
        assert np.all(s.gt_xyxy[:, 2] <= w) and np.all(s.gt_xyxy[:, 3] <= h)


def test_min_size_leaves_small_objects_out_as_coco_area_ranges_do():
    # gt: one 20x20 (size 20) and one 6x6 (size 6); predictions: a hit on each, a 5x5 FP far
    # away and a 30x30 FP. With min_size 10 the small gt is ignored (its hit neither TP nor FP),
    # the small FP is ignored, the large FP stays.
    gt = [[0, 0, 20, 20], [100, 100, 106, 106]]
    pred = [[0, 0, 20, 20], [100, 100, 106, 106], [200, 200, 205, 205], [300, 300, 330, 330]]
    conf = [0.9, 0.8, 0.7, 0.6]
    ev = DetectionEvaluator(["a"], min_size_px=10)
    m = ev.add(pred, conf, [0] * 4, gt, [0, 0])
    assert m.tp[:, 0].tolist() == [True, False, False, False]
    assert m.ignored[:, 0].tolist() == [False, True, True, False]
    a = ev.report(0.65).by_name("a")
    assert a.n_gt == 1 and a.recall == 1.0 and a.precision == 1.0 and a.ap50 == pytest.approx(1.0)
    assert ev.report(0.5).by_name("a").precision == 0.5  # the 30x30 FP counts
    assert ev.report(0.5).to_dict()["min_size_px"] == 10
    # without the size rule both gt count and the two FPs count
    full = DetectionEvaluator(["a"])
    full.add(pred, conf, [0] * 4, gt, [0, 0])
    f = full.report(0.5).by_name("a")
    assert f.n_gt == 2 and f.precision == 0.5 and f.recall == 1.0
    with pytest.raises(ValueError, match="min_size_px"):
        DetectionEvaluator(["a"], min_size_px=-1)


def test_eval_main_min_size_option(voc_folder, tmp_path):
    # --min-size 25: the 20x20 tomato (size 20) of a0 is left out, the 20x30 one of a2 (24.5)
    # too, so only the 30x30 box counts; a bad value is a usage error.
    names = ("tomato", "label", "box")
    outputs = [([[10, 10, 30, 30], [40, 20, 70, 50]], [0.9, 0.8], [0, 2]), (np.zeros((0, 4)), [], []),
               ([[5, 5, 25, 35]], [0.7], [0])]
    args = argparse.Namespace(data=str(voc_folder), model=None, config=None, json=True, plot=None,
                              limit=None, min_size=25.0)
    out = io.StringIO()
    assert eval_main(args, detector=ScriptedDetector.from_outputs(outputs, names, shift=0.5), stdout=out, stderr=io.StringIO()) == 0
    d = json.loads(out.getvalue())
    by = {c["name"]: c for c in d["classes"]}
    assert d["min_size_px"] == 25.0 and by["tomato"]["n_gt"] == 0 and by["tomato"]["ap50"] is None
    assert by["box"]["n_gt"] == 1 and by["box"]["ap50"] == 1.0
    args.min_size = -3.0
    with pytest.raises(ConfigError, match="--min-size"):
        eval_main(args, detector=ScriptedDetector.from_outputs(outputs, names, shift=0.5), stdout=io.StringIO(), stderr=io.StringIO())


def test_yolo_folder_ignore_boxes_are_neither_missed_nor_false(tmp_path):
    import cv2

    from detectors.datasets import write_yolo_txt

    folder = tmp_path / "yolo"
    for sub in ("images", "labels", "ignore"):
        (folder / sub).mkdir(parents=True)
    cv2.imwrite(str(folder / "images" / "s0.png"), np.full((60, 80, 3), 40, np.uint8))
    write_yolo_txt(folder / "labels" / "s0.txt", np.array([[10, 10, 30, 30]], np.float32), np.array([2]), (80, 60))
    # a barely seen box, and a tiny label: present, not labelled
    write_yolo_txt(folder / "ignore" / "s0.txt", np.array([[40, 20, 70, 50], [2, 40, 6, 44]], np.float32),
                   np.array([2, 1]), (80, 60))
    names = ("tomato", "label", "box")
    (sample,) = iter_eval_data(str(folder), names)
    np.testing.assert_allclose(sample.ignore_xyxy, np.array([[40, 20, 70, 50], [2, 40, 6, 44]]) - 0.5, atol=1e-3)
    assert sample.ignore_cls.tolist() == [2, 1]
    # the detector finds the labelled box and the barely seen one (above the labelled one's score)
    outputs = [([[41, 20, 70, 50], [10, 10, 30, 30]], [0.9, 0.8], [2, 2])]
    box = run_eval(str(folder), ScriptedDetector.from_outputs(outputs, names, shift=0.5), conf_threshold=0.25).by_name("box")
    assert box.n_gt == 1 and box.ap50 == 1.0 and box.precision == 1.0 and box.recall == 1.0
    # without the ignore file the same detection is a false positive ranked first
    (folder / "ignore" / "s0.txt").unlink()
    box = run_eval(str(folder), ScriptedDetector.from_outputs(outputs, names, shift=0.5), conf_threshold=0.25).by_name("box")
    assert box.precision == 0.5 and box.ap50 < 1.0
