"""Pure YOLO ops: letterbox geometry, blob, layout detection, decoders, NMS, metadata."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from detectors.model_meta import parse_metadata
from detectors.yolo_ops import (
    Candidates,
    Layout,
    Letterbox,
    LetterboxBlob,
    check_names,
    class_thresholds,
    decode_end2end,
    decode_v5,
    decode_v8,
    detect_layout,
    letterbox,
    make_blob,
    nms_xyxy,
    postprocess,
    v5_anchor_count,
    xcycwh_to_xyxy,
)
from edge.errors import ModelError

# --------------------------------------------------------------------------------------------
# Letterbox
# --------------------------------------------------------------------------------------------

# source_hw, input_hw -> ratio, resized_hw, pad_xy (left, top): worked out by hand.
LETTERBOX_CASES = [
    ((480, 640), (320, 320), 0.5, (240, 320), (0, 40)),
    ((640, 480), (320, 320), 0.5, (320, 240), (40, 0)),
    ((480, 640), (256, 320), 0.5, (240, 320), (0, 8)),  # min(256/480, 320/640) = 0.5
    ((640, 480), (256, 320), 0.4, (256, 192), (64, 0)),  # min(256/640, 320/480) = 0.4
    ((720, 1280), (320, 320), 0.25, (180, 320), (0, 70)),
    ((100, 100), (320, 320), 3.2, (320, 320), (0, 0)),  # upscaled
    ((333, 500), (320, 320), 0.64, (213, 320), (0, 53)),  # 333*0.64 = 213.12; pad 107 = 53 + 54
]


@pytest.mark.parametrize("source_hw, input_hw, ratio, resized_hw, pad_xy", LETTERBOX_CASES)
def test_letterbox_geometry(source_hw, input_hw, ratio, resized_hw, pad_xy):
    image = np.full(source_hw + (3,), 7, np.uint8)
    out, box = letterbox(image, input_hw)
    assert out.shape == input_hw + (3,)
    assert box.ratio == pytest.approx(ratio)
    assert box.pad_xy == pad_xy
    assert box.resized_hw == resized_hw
    assert box.input_hw == input_hw and box.source_hw == source_hw
    left, top = pad_xy
    rh, rw = resized_hw
    content = np.zeros(input_hw, bool)
    content[top:top + rh, left:left + rw] = True
    assert (out[content] == 7).all()
    assert (out[~content] == 114).all()


def test_letterbox_content_is_linear_resize_and_input_untouched():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    before = image.copy()
    out, box = letterbox(image, (256, 320))
    np.testing.assert_array_equal(image, before)
    expected = cv2.resize(before, (320, 240), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(out[8:248], expected)


def test_letterbox_same_size_is_a_no_op():
    image = np.zeros((320, 320, 3), np.uint8)
    out, box = letterbox(image, (320, 320))
    assert out is image
    assert box.pad_xy == (0.0, 0.0) and box.ratio == 1.0


@pytest.mark.parametrize(
    "source_hw, input_hw, out_hw, pad_xy",
    [
        ((480, 640), (640, 640), (480, 640), (0, 0)),  # 160 % 32 == 0: no padding
        ((500, 640), (640, 640), (512, 640), (0, 6)),  # 140 % 32 == 12 = 6 + 6
    ],
)
def test_letterbox_auto_pads_to_stride_only(source_hw, input_hw, out_hw, pad_xy):
    out, box = letterbox(np.zeros(source_hw + (3,), np.uint8), input_hw, stride=32, auto=True)
    assert out.shape[:2] == out_hw and box.input_hw == out_hw and box.pad_xy == pad_xy


@pytest.mark.parametrize("bad", [np.zeros((10, 10), np.uint8), np.zeros((10, 10, 4), np.uint8),
                                 np.zeros((10, 10, 3), np.float32), np.zeros((0, 10, 3), np.uint8)])
def test_letterbox_rejects_non_bgr(bad):
    with pytest.raises(ValueError):
        letterbox(bad, (320, 320))


def test_to_input_by_hand_and_round_trip():
    box = Letterbox(ratio=0.4, pad_xy=(64.0, 0.0), input_hw=(256, 320), source_hw=(640, 480))
    # 480 * 0.4 = 192 and 640 * 0.4 = 256 exactly, so the scale is 0.4 on both axes. Source
    # boxes are in pixel centres (x = 99.5 is pixel 100's left edge), input ones in pixel edges.
    np.testing.assert_allclose(box.to_input(np.array([[99.5, 49.5, 299.5, 249.5]])), [[104, 20, 184, 100]])
    rng = np.random.default_rng(0)
    for source_hw, input_hw, *_ in LETTERBOX_CASES:
        _, lb = letterbox(np.zeros(source_hw + (3,), np.uint8), input_hw)
        h, w = source_hw
        pts = rng.uniform(0, 1, (50, 4)) * [w, h, w, h] - 0.5  # the image: -0.5 .. size - 0.5
        xyxy = np.concatenate([np.minimum(pts[:, :2], pts[:, 2:]), np.maximum(pts[:, :2], pts[:, 2:])], 1)
        np.testing.assert_allclose(lb.to_source(lb.to_input(xyxy)), xyxy, atol=2e-3)


def test_to_source_clips_to_the_image():
    box = Letterbox(ratio=0.5, pad_xy=(0.0, 40.0), input_hw=(320, 320), source_hw=(480, 640))
    got = box.to_source(np.array([[-10, 0, 330, 100]], np.float32))
    # edges 0..640 x 0..120 of the source, in pixel centres
    np.testing.assert_allclose(got, [[-0.5, -0.5, 639.5, 119.5]])


@pytest.mark.parametrize(
    "source_hw, input_hw, atol_px",
    [((480, 640), (256, 320), 0.02), ((640, 480), (320, 320), 0.02), ((333, 500), (320, 320), 0.3)],
)
def test_to_source_recovers_a_drawn_rectangle(source_hw, input_hw, atol_px):
    """Independent truth: draw a box, letterbox the image, measure the box in the letterboxed
    image and map it back; it must land on the drawn box (0.3 px where the scale is inexact),
    in the pixel-centre convention: the white pixels x1..x2-1 span x1 - 0.5 .. x2 - 0.5."""
    image = np.zeros(source_hw + (3,), np.uint8)
    x1, y1, x2, y2 = 101, 57, 301, 203  # pixels x1..x2-1, y1..y2-1 are white
    image[y1:y2, x1:x2] = 255
    out, box = letterbox(image, input_hw)
    left, top = (int(v) for v in box.pad_xy)
    rh, rw = box.resized_hw
    bright = out[top:top + rh, left:left + rw, 0].astype(np.float64) / 255.0
    # Sub-pixel extent: area, and centroid of the white pixels (partial ones at the edges).
    cols, rows = bright.sum(axis=0), bright.sum(axis=1)
    area = bright.sum()
    width_in, height_in = area / cols.max(), area / rows.max()
    cx_in = left + (cols * (np.arange(cols.size) + 0.5)).sum() / area
    cy_in = top + (rows * (np.arange(rows.size) + 0.5)).sum() / area
    measured = np.array([[cx_in - width_in / 2, cy_in - height_in / 2,
                          cx_in + width_in / 2, cy_in + height_in / 2]])
    np.testing.assert_allclose(box.to_source(measured), [[x1 - 0.5, y1 - 0.5, x2 - 0.5, y2 - 0.5]], atol=atol_px)


def test_make_blob_layout_order_and_scale():
    image = np.zeros((4, 6, 3), np.uint8)
    image[1, 2] = (10, 20, 30)  # B, G, R
    blob = make_blob(image)
    assert blob.shape == (1, 3, 4, 6) and blob.dtype == np.float32
    np.testing.assert_allclose(blob[0, :, 1, 2], np.array([30, 20, 10]) / 255.0, rtol=1e-6)
    assert blob[0, :, 0, 0].tolist() == [0, 0, 0]


def test_letterbox_blob_equals_letterbox_then_make_blob_across_changing_sizes():
    """The reusable buffers must give what the plain functions give, also when the frame size
    changes between calls (the padding must be repainted) and the blob is reused."""
    rng = np.random.default_rng(3)
    prep = LetterboxBlob((256, 320))
    for source_hw in [(480, 640), (640, 480), (256, 320), (480, 640), (100, 100), (640, 480)]:
        image = rng.integers(0, 255, source_hw + (3,), dtype=np.uint8)
        before = image.copy()
        blob, box = prep(image)
        padded, expected_box = letterbox(image, (256, 320))
        np.testing.assert_allclose(blob, make_blob(padded), rtol=1e-6, atol=1e-7)
        assert box == expected_box
        np.testing.assert_array_equal(image, before)


# --------------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------------


def test_v5_anchor_count():
    assert v5_anchor_count((640, 640)) == 25200  # the classic YOLOv5s output
    assert v5_anchor_count((320, 320)) == 6300
    assert v5_anchor_count((256, 320)) == 3 * (32 * 40 + 16 * 20 + 8 * 10)


LAYOUT_CASES = [
    # shape, nc, kwargs, expected
    ([1, 84, 8400], 80, {}, Layout.V8),
    ([1, 7, 2100], 3, {}, Layout.V8),
    ([None, 7, 2100], 3, {}, Layout.V8),
    ([1, 7, None], 3, {}, Layout.V8),
    ([1, 25200, 85], 80, {}, Layout.V5),
    ([1, 6300, 8], 3, {}, Layout.V5),
    ([1, None, 8], 3, {}, Layout.V5),
    ([1, 300, 6], 80, {}, Layout.END2END),
    ([1, 300, 6], 3, {}, Layout.END2END),
    ([1, None, 6], 3, {}, Layout.END2END),
    ([1, 5, 2100], 1, {}, Layout.V8),
    ([1, 6, 2100], 2, {}, Layout.V8),
    ([1, 2100, 7], 2, {}, Layout.V5),
    ([1, 300, 6], 2, {}, Layout.END2END),
    # nc = 1: [1, N, 6] is YOLOv5 or end-to-end; metadata, config or the anchor count decide.
    ([1, 300, 6], 1, {"end2end": True}, Layout.END2END),
    ([1, 6300, 6], 1, {"end2end": False}, Layout.V5),
    ([1, 6300, 6], 1, {"input_hw": (320, 320)}, Layout.V5),
    ([1, 300, 6], 1, {"hint": "end2end"}, Layout.END2END),
    ([1, 300, 6], 1, {"hint": Layout.V5}, Layout.V5),
]


@pytest.mark.parametrize("shape, nc, kwargs, expected", LAYOUT_CASES)
def test_detect_layout(shape, nc, kwargs, expected):
    assert detect_layout(shape, nc, **kwargs) is expected


LAYOUT_ERRORS = [
    ([1, 84, 8400], 3, {}, "80 classes"),
    ([1, 8400, 85], 3, {}, "80 classes"),
    ([84, 8400], 80, {}, "not a YOLO detection output"),
    ([2, 84, 8400], 80, {}, "not a YOLO detection output"),
    ([1, 300, 6], 1, {}, "detector.layout"),
    ([1, 300, 6], 1, {"input_hw": (320, 320)}, "detector.layout"),
    ([1, 84, 8400], 80, {"hint": "v5"}, "does not fit"),
    ([1, 84, 8400], 80, {"hint": "yolox"}, "unknown output layout"),
    ([1, 4, 8400], 0, {}, "at least one class"),
]


@pytest.mark.parametrize("shape, nc, kwargs, message", LAYOUT_ERRORS)
def test_detect_layout_errors(shape, nc, kwargs, message):
    with pytest.raises(ModelError, match=message):
        detect_layout(shape, nc, **kwargs)


# --------------------------------------------------------------------------------------------
# Decoders, checked against per-row loops written from the layout descriptions
# --------------------------------------------------------------------------------------------


def _naive_v8(raw, thr):
    out = []
    for j in range(raw.shape[1]):
        xc, yc, w, h = raw[:4, j]
        scores = raw[4:, j]
        c = int(np.argmax(scores))
        if scores[c] > thr[c]:
            out.append(((xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2), scores[c], c))
    return out


def _naive_v5(raw, thr):
    out = []
    for row in raw:
        xc, yc, w, h, obj = row[:5]
        scores = obj * row[5:]
        c = int(np.argmax(scores))
        if scores[c] > thr[c]:
            out.append(((xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2), scores[c], c))
    return out


def _naive_e2e(raw, thr):
    out = []
    for x1, y1, x2, y2, s, c in raw:
        c = int(round(c))
        if 0 <= c < len(thr) and s > thr[c]:
            out.append(((x1, y1, x2, y2), s, c))
    return out


def _check_same(cand: Candidates, naive):
    assert len(cand.score) == len(naive)
    if naive:
        np.testing.assert_allclose(cand.xyxy, [n[0] for n in naive], rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(cand.score, [n[1] for n in naive], rtol=1e-6)
        assert cand.class_id.tolist() == [n[2] for n in naive]
    assert cand.xyxy.dtype == np.float32 and cand.class_id.dtype == np.int32


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("nc", [1, 3])
def test_decoders_match_per_row_loops(seed, nc):
    rng = np.random.default_rng(seed)
    n = 200
    thr = rng.uniform(0.3, 0.7, nc).astype(np.float32)
    boxes = np.column_stack([rng.uniform(0, 320, (n, 2)), rng.uniform(1, 80, (n, 2))])

    v8 = np.concatenate([boxes.T, rng.uniform(0, 1, (nc, n))]).astype(np.float32)[None]
    _check_same(decode_v8(v8, thr), _naive_v8(v8[0], thr))

    v5 = np.column_stack([boxes, rng.uniform(0, 1, (n, 1 + nc))]).astype(np.float32)[None]
    _check_same(decode_v5(v5, thr), _naive_v5(v5[0], thr))

    e2e = np.column_stack([boxes[:, :2], boxes[:, :2] + boxes[:, 2:], rng.uniform(0, 1, n),
                           rng.integers(-1, nc + 1, n)]).astype(np.float32)[None]
    _check_same(decode_end2end(e2e, thr), _naive_e2e(e2e[0], thr))


def test_decode_v8_by_hand():
    # two anchors, two classes: anchor 0 is class 1 at 0.8, anchor 1 is class 0 at 0.3.
    raw = np.array([[[100, 50], [60, 20], [40, 10], [20, 30], [0.1, 0.3], [0.8, 0.2]]], np.float32)
    got = decode_v8(raw, np.array([0.25, 0.25]))
    np.testing.assert_allclose(got.xyxy, [[80, 50, 120, 70], [45, 5, 55, 35]])
    assert got.class_id.tolist() == [1, 0]
    # a per-class threshold of 0.5 for class 0 drops anchor 1, not anchor 0.
    got = decode_v8(raw, np.array([0.5, 0.25]))
    assert got.class_id.tolist() == [1]


def test_decode_v5_multiplies_objectness_by_class_score():
    raw = np.array([[[100, 60, 40, 20, 0.9, 0.5, 0.1]]], np.float32)  # score 0.45, class 0
    assert decode_v5(raw, np.array([0.4, 0.4])).score.tolist() == pytest.approx([0.45])
    assert decode_v5(raw, np.array([0.5, 0.4])).score.size == 0


def test_decode_rejects_wrong_threshold_count():
    with pytest.raises(ValueError, match="3 class thresholds"):
        decode_v8(np.zeros((1, 7, 10), np.float32), np.array([0.5]))


def test_xcycwh_to_xyxy():
    np.testing.assert_allclose(xcycwh_to_xyxy(np.array([[10, 20, 4, 6]])), [[8, 17, 12, 23]])


# --------------------------------------------------------------------------------------------
# NMS
# --------------------------------------------------------------------------------------------


def _cand(rows):
    a = np.array(rows, np.float32)
    return Candidates(a[:, :4].copy(), a[:, 4].copy(), a[:, 5].astype(np.int32))


@pytest.mark.parametrize(
    "iou, classes, kept",
    [
        (0.45, (0, 0), [0]),  # IoU 0.5 > 0.45: the weaker box of the same class goes
        (0.55, (0, 0), [0, 1]),  # IoU 0.5 <= 0.55: both stay
        (0.45, (0, 1), [0, 1]),  # other class: never suppressed
    ],
)
def test_nms_by_hand(iou, classes, kept):
    # [0,0,10,10] and [0,0,10,20]: overlap 100, union 200, IoU 0.5
    cand = _cand([[0, 0, 10, 20, 0.8, classes[1]], [0, 0, 10, 10, 0.9, classes[0]]])
    got = nms_xyxy(cand, iou, 100)
    assert sorted(cand.score[got].tolist(), reverse=True) == pytest.approx(
        [[0.9, 0.8][k] for k in kept])


def _naive_nms(xyxy, score, cls, iou_thr):
    order = np.argsort(-score, kind="stable")
    keep = []
    for i in order:
        ok = True
        for j in keep:
            if cls[i] != cls[j]:
                continue
            ix = max(0.0, min(xyxy[i, 2], xyxy[j, 2]) - max(xyxy[i, 0], xyxy[j, 0]))
            iy = max(0.0, min(xyxy[i, 3], xyxy[j, 3]) - max(xyxy[i, 1], xyxy[j, 1]))
            inter = ix * iy
            area = lambda k: (xyxy[k, 2] - xyxy[k, 0]) * (xyxy[k, 3] - xyxy[k, 1])  # noqa: E731
            if inter / (area(i) + area(j) - inter) > iou_thr:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


@pytest.mark.parametrize("seed", [0, 1])
def test_nms_matches_a_plain_loop(seed):
    rng = np.random.default_rng(seed)
    n = 150
    xy = rng.uniform(0, 200, (n, 2))
    xyxy = np.column_stack([xy, xy + rng.uniform(5, 60, (n, 2))]).astype(np.float32)
    score = rng.permutation(np.linspace(0.3, 0.99, n)).astype(np.float32)  # distinct scores
    cls = rng.integers(0, 3, n).astype(np.int32)
    got = nms_xyxy(Candidates(xyxy, score, cls), 0.45, 1000)
    assert got.tolist() == _naive_nms(xyxy, score, cls, 0.45)
    assert nms_xyxy(Candidates(xyxy, score, cls), 0.45, 5).tolist() == got[:5].tolist()


def test_nms_keeps_only_the_best_candidates_when_flooded(monkeypatch):
    import detectors.yolo_ops as ops

    monkeypatch.setattr(ops, "MAX_NMS_CANDIDATES", 4)
    # 6 disjoint boxes: without the cap all 6 survive; with it the best 4, best first.
    xyxy = np.array([[20 * i, 0, 20 * i + 10, 10] for i in range(6)], np.float32)
    score = np.array([0.3, 0.9, 0.5, 0.8, 0.4, 0.7], np.float32)
    got = nms_xyxy(Candidates(xyxy, score, np.zeros(6, np.int32)), 0.45, 100)
    assert got.tolist() == [1, 3, 5, 2]


def test_nms_empty():
    assert nms_xyxy(Candidates.empty(), 0.45, 10).size == 0


def test_postprocess_end2end_sorts_caps_and_drops_padding_boxes():
    box = Letterbox(ratio=0.5, pad_xy=(0.0, 40.0), input_hw=(320, 320), source_hw=(480, 640))
    raw = np.array([[
        [10, 50, 30, 70, 0.5, 0],
        [10, 0, 30, 30, 0.9, 1],  # wholly in the top padding (y < 40): dropped
        [100, 100, 140, 120, 0.7, 1],
        [200, 100, 240, 120, 0.6, 0],
    ]], np.float32)
    got = postprocess(raw, Layout.END2END, np.array([0.25, 0.25]), 0.45, 2, box)
    assert got.score.tolist() == pytest.approx([0.7, 0.6])  # the best two that are in the image
    got = postprocess(raw, Layout.END2END, np.array([0.25, 0.25]), 0.45, 10, box)
    assert got.score.tolist() == pytest.approx([0.7, 0.6, 0.5])
    np.testing.assert_allclose(got.xyxy[0], [199.5, 119.5, 279.5, 159.5])  # (edges - pad) / 0.5 - 0.5


# --------------------------------------------------------------------------------------------
# Names and thresholds
# --------------------------------------------------------------------------------------------


def test_class_thresholds():
    thr = class_thresholds(("tomato", "label", "box"), 0.25, {"label": 0.6})
    assert thr.tolist() == pytest.approx([0.25, 0.6, 0.25])
    with pytest.raises(ModelError, match="'crate'.*'tomato', 'label', 'box'"):
        class_thresholds(("tomato", "label", "box"), 0.25, {"crate": 0.5})
    with pytest.raises(ValueError, match="between 0 and 1"):
        class_thresholds(("tomato",), 1.5)
    with pytest.raises(ValueError, match="tomato"):
        class_thresholds(("tomato",), 0.5, {"tomato": -0.1})


def test_check_names():
    check_names(("tomato", "label"), ["label"], "ranging")
    with pytest.raises(ModelError, match=r"^robot.yaml: ranging: class\(es\) 'box' not in the model"):
        check_names(("tomato", "label"), ["label", "box"], "robot.yaml: ranging")


# --------------------------------------------------------------------------------------------
# Metadata
# --------------------------------------------------------------------------------------------

META_CASES = [
    ({"names": "{0: 'tomato', 1: 'label'}"}, "names", ("tomato", "label")),
    ({"names": "{1: 'label', 0: 'tomato'}"}, "names", ("tomato", "label")),
    ({"names": "['a', 'b', 'c']"}, "names", ("a", "b", "c")),
    ({"imgsz": "[256, 320]"}, "imgsz", (256, 320)),
    ({"imgsz": "320"}, "imgsz", (320, 320)),
    ({"imgsz": "(640, 480)"}, "imgsz", (640, 480)),
    ({"stride": "32"}, "stride", 32),
    ({"stride": "[8, 16, 32]"}, "stride", 32),
    ({"end2end": "True"}, "end2end", True),
    ({"end2end": "False"}, "end2end", False),
    ({"args": "{'batch': 1, 'nms': True}"}, "end2end", True),
    ({"args": "{'batch': 1, 'half': False}"}, "end2end", None),
    ({"task": "detect", "version": "8.3.0"}, "task", "detect"),
    ({}, "names", None),
    ({}, "imgsz", None),
]


@pytest.mark.parametrize("meta, field, expected", META_CASES)
def test_parse_metadata(meta, field, expected):
    got = parse_metadata(meta)
    assert getattr(got, field) == expected
    assert dict(got.raw) == meta


META_ERRORS = [
    ({"names": "{0: tomato}"}, "'names'"),
    ({"names": "__import__('os').getcwd()"}, "'names'"),
    ({"names": "{0: 'a', 2: 'b'}"}, "without gaps"),
    ({"names": "42"}, "'names'"),
    ({"names": "[]"}, "no classes"),
    ({"imgsz": "[0, 320]"}, "'imgsz'"),
    ({"imgsz": "[1, 2, 3]"}, "'imgsz'"),
    ({"imgsz": "big"}, "'imgsz'"),
    ({"stride": "abc"}, "'stride'"),
    ({"stride": "-32"}, "'stride'"),
]


@pytest.mark.parametrize("meta, message", META_ERRORS)
def test_parse_metadata_errors(meta, message):
    with pytest.raises(ModelError, match=message):
        parse_metadata(meta)


def test_parse_metadata_tolerates_odd_args():
    assert parse_metadata({"args": "{'data': PosixPath('x')}"}).end2end is None
