"""YoloDetector on onnxruntime, with ONNX models whose outputs are known constants."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from detectors.yolo import YoloDetector, bundled_model_path, packaged_file
from detectors.yolo_ops import Layout
from edge.errors import ModelError
from edge.types import Detections
from tests.detectors.onnx_builders import build_constant_yolo, build_random_conv_yolo, write_corrupt_model

NAMES = ("tomato", "label", "box")

# Letterbox worked out by hand: source_hw, input_hw, then two objects as
# (class id, score, box in input pixels, the same box in source pixels). Both in pixel edges, as
# a network predicts them; Detections come in pixel centres, half a pixel less (:func:`centres`).
#   (480, 640) -> (320, 320): ratio 0.5, pad (0, 40)
#   (640, 480) -> (320, 320): ratio 0.5, pad (40, 0)
#   (480, 640) -> (256, 320): ratio 0.5, pad (0, 8)
#   (640, 480) -> (256, 320): ratio 0.4, pad (64, 0)
GEOMETRY = [
    ((480, 640), (320, 320), [
        (0, 0.9, (50, 70, 150, 170), (100, 60, 300, 260)),
        (2, 0.8, (200, 190, 300, 270), (400, 300, 600, 460)),
    ]),
    ((640, 480), (320, 320), [
        (0, 0.9, (90, 30, 190, 130), (100, 60, 300, 260)),
        (1, 0.8, (50, 200, 270, 310), (20, 400, 460, 620)),
    ]),
    ((480, 640), (256, 320), [
        (0, 0.9, (50, 38, 150, 138), (100, 60, 300, 260)),
        (2, 0.8, (200, 158, 300, 238), (400, 300, 600, 460)),
    ]),
    ((640, 480), (256, 320), [
        (1, 0.9, (104, 24, 184, 104), (100, 60, 300, 260)),
        (2, 0.8, (72, 160, 248, 248), (20, 400, 460, 620)),
    ]),
]


def centres(edges_xyxy) -> np.ndarray:
    """Source boxes worked out in pixel edges -> the pixel-centre convention of Detections
    (edge.types: pixel i spans [i - 0.5, i + 0.5])."""
    return np.asarray(edges_xyxy, np.float64) - 0.5


def encode(layout: str, objects, nc: int = len(NAMES), n: int = 40) -> np.ndarray:
    """Raw output of a model that 'sees' ``objects`` [(cls, score, xyxy_input)], written from
    the layout descriptions. Rows/anchors not used are zero (score 0)."""
    if layout == "v8":
        raw = np.zeros((1, 4 + nc, n), np.float32)
        for j, (c, s, (x1, y1, x2, y2)) in enumerate(objects):
            raw[0, :4, 3 * j + 1] = [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]
            raw[0, 4 + c, 3 * j + 1] = s
    elif layout == "v5":
        raw = np.zeros((1, n, 5 + nc), np.float32)
        for j, (c, s, (x1, y1, x2, y2)) in enumerate(objects):
            raw[0, 3 * j + 1, :5] = [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1, 1.0]
            raw[0, 3 * j + 1, 5 + c] = s
    else:
        raw = np.zeros((1, n, 6), np.float32)
        for j, (c, s, xyxy) in enumerate(objects):
            raw[0, j] = [*xyxy, s, c]
    return raw


def blank(source_hw) -> np.ndarray:
    return np.zeros(tuple(source_hw) + (3,), np.uint8)


@pytest.mark.parametrize("layout", ["v8", "v5", "end2end"])
@pytest.mark.parametrize("source_hw, input_hw, objects", GEOMETRY)
def test_boxes_come_back_in_source_pixels(tmp_path, layout, source_hw, input_hw, objects):
    # a distractor below the 0.25 threshold must not come out
    raw = encode(layout, [(c, s, xin) for c, s, xin, _ in objects] + [(1, 0.2, (10, 10, 60, 60))])
    path = build_constant_yolo(tmp_path / "m.onnx", layout, raw, input_hw, NAMES)
    det = YoloDetector(path)
    assert det.input_hw == input_hw and det.layout is Layout(layout) and det.names == NAMES
    got = det.detect(blank(source_hw))
    assert isinstance(got, Detections) and got.names == NAMES
    np.testing.assert_allclose(got.xyxy, centres([src for *_, src in objects]), atol=1e-3)
    np.testing.assert_allclose(got.confidence, [s for _, s, *_ in objects], rtol=1e-6)
    assert got.class_id.tolist() == [c for c, *_ in objects]
    assert det.last_letterbox.source_hw == source_hw


@pytest.mark.parametrize("layout", ["v8", "v5"])
def test_nms_removes_same_class_overlap_and_keeps_other_class(tmp_path, layout):
    # [50,70,150,170] vs [55,70,155,170]: IoU 95/105 = 0.905
    objects = [(0, 0.9, (50, 70, 150, 170)), (0, 0.7, (55, 70, 155, 170)), (1, 0.6, (55, 70, 155, 170))]
    path = build_constant_yolo(tmp_path / "m.onnx", layout, encode(layout, objects), (320, 320), NAMES)
    got = YoloDetector(path).detect(blank((480, 640)))
    assert got.class_id.tolist() == [0, 1]
    np.testing.assert_allclose(got.confidence, [0.9, 0.6], rtol=1e-6)
    np.testing.assert_allclose(got.xyxy, centres([[100, 60, 300, 260], [110, 60, 310, 260]]), atol=1e-3)
    # a loose IoU threshold keeps the overlapping pair
    assert len(YoloDetector(path, iou=0.95).detect(blank((480, 640)))) == 3


@pytest.mark.parametrize("layout", ["v8", "v5", "end2end"])
def test_per_class_thresholds_and_max_detections(tmp_path, layout):
    objects = [(0, 0.7, (10, 50, 60, 100)), (1, 0.7, (100, 50, 150, 100)), (2, 0.4, (200, 50, 250, 100))]
    path = build_constant_yolo(tmp_path / "m.onnx", layout, encode(layout, objects), (320, 320), NAMES)
    image = blank((320, 320))
    assert sorted(YoloDetector(path).detect(image).class_id.tolist()) == [0, 1, 2]
    got = YoloDetector(path, class_confidence={"label": 0.8, "box": 0.3}).detect(image)
    assert sorted(got.class_id.tolist()) == [0, 2]
    got = YoloDetector(path, confidence=0.5).detect(image)
    assert sorted(got.class_id.tolist()) == [0, 1]
    got = YoloDetector(path, max_detections=1).detect(image)
    assert len(got) == 1 and got.confidence[0] == pytest.approx(0.7)


def test_unknown_class_in_thresholds_lists_the_model_names(tmp_path):
    path = build_constant_yolo(tmp_path / "m.onnx", "v8", encode("v8", []), (320, 320), NAMES)
    with pytest.raises(ModelError, match="'crate'.*'tomato', 'label', 'box'"):
        YoloDetector(path, class_confidence={"crate": 0.5})


def test_names_override_and_missing_names(tmp_path):
    raw = encode("v8", [(1, 0.9, (50, 70, 150, 170))])
    path = build_constant_yolo(tmp_path / "m.onnx", "v8", raw, (320, 320), NAMES)
    det = YoloDetector(path, names=["a", "b", "c"])
    assert det.names == ("a", "b", "c") and det.meta.names == NAMES
    assert det.detect(blank((320, 320))).class_name(0) == "b"
    with pytest.raises(ModelError, match="fits no YOLO layout for 2 classes.*3 classes"):
        YoloDetector(path, names=["a", "b"])
    bare = build_constant_yolo(tmp_path / "bare.onnx", "v8", raw, (320, 320), NAMES, {"names": None})
    with pytest.raises(ModelError, match="no 'names' metadata"):
        YoloDetector(bare)
    assert YoloDetector(bare, names=NAMES).names == NAMES


def test_end2end_names_must_be_as_many_as_the_metadata_lists(tmp_path):
    # An export with NMS inside ([1, 300, 6]) carries class ids, so its shape says nothing about
    # the number of classes: too few names dropped every detection of the classes past them.
    raw = encode("end2end", [(0, 0.9, (50, 70, 150, 170)), (2, 0.8, (200, 190, 300, 270))])
    path = build_constant_yolo(tmp_path / "m.onnx", "end2end", raw, (320, 320), NAMES)
    with pytest.raises(ModelError, match=r"m\.onnx: detector\.names gives 2 class name\(s\), the model "
                                          r"has 3 classes \('tomato', 'label', 'box'"):
        YoloDetector(path, names=["tomato", "label"])
    det = YoloDetector(path, names=["t", "l", "b"])
    assert det.detect(blank((320, 320))).class_id.tolist() == [0, 2]
    bare = build_constant_yolo(tmp_path / "bare.onnx", "end2end", raw, (320, 320), NAMES, {"names": None})
    assert YoloDetector(bare, names=["tomato", "label", "box"]).names == NAMES


def test_dynamic_input_uses_imgsz_from_metadata_or_argument(tmp_path):
    objects = [(0, 0.9, (50, 38, 150, 138))]
    raw = encode("v8", objects)
    path = build_constant_yolo(tmp_path / "m.onnx", "v8", raw, (256, 320), NAMES,
                               dynamic_input=True, dynamic_output=True)
    det = YoloDetector(path)  # imgsz [256, 320] from metadata; output shape learnt from a run
    assert det.input_hw == (256, 320) and det.layout is Layout.V8
    np.testing.assert_allclose(det.detect(blank((480, 640))).xyxy, centres([[100, 60, 300, 260]]), atol=1e-3)
    # an override changes the letterbox: at 320x320 the pad is (0, 40), so the same raw box
    # (y 38..138 in input pixels) maps to y (38-40)/0.5 .. (138-40)/0.5, clipped at 0
    det = YoloDetector(path, imgsz=320)
    assert det.input_hw == (320, 320)
    np.testing.assert_allclose(det.detect(blank((480, 640))).xyxy, centres([[100, 0, 300, 196]]), atol=1e-3)
    with pytest.raises(ModelError, match="multiple of the model's stride 32"):
        YoloDetector(path, imgsz=(250, 320))
    no_size = build_constant_yolo(tmp_path / "n.onnx", "v8", raw, (256, 320), NAMES, {"imgsz": None},
                                  dynamic_input=True)
    with pytest.raises(ModelError, match="detector.imgsz"):
        YoloDetector(no_size)


def test_static_input_rejects_another_imgsz(tmp_path):
    path = build_constant_yolo(tmp_path / "m.onnx", "v8", encode("v8", []), (256, 320), NAMES)
    assert YoloDetector(path, imgsz=(256, 320)).input_hw == (256, 320)
    with pytest.raises(ModelError, match=r"fixed at 256x320.*320x320"):
        YoloDetector(path, imgsz=320)


def test_one_class_end2end_vs_v5_needs_metadata_or_config(tmp_path):
    raw = encode("end2end", [(0, 0.9, (50, 70, 150, 170))], nc=1)
    names = ("tomato",)
    ambiguous = build_constant_yolo(tmp_path / "a.onnx", "end2end", raw, (320, 320), names, {"end2end": None})
    with pytest.raises(ModelError, match="detector.layout"):
        YoloDetector(ambiguous)
    det = YoloDetector(ambiguous, layout="end2end")
    np.testing.assert_allclose(det.detect(blank((480, 640))).xyxy, centres([[100, 60, 300, 260]]), atol=1e-3)
    tagged = build_constant_yolo(tmp_path / "t.onnx", "end2end", raw, (320, 320), names)
    assert YoloDetector(tagged).layout is Layout.END2END


def test_unsupported_task_and_layout_errors(tmp_path):
    raw = encode("v8", [])
    seg = build_constant_yolo(tmp_path / "s.onnx", "v8", raw, (320, 320), NAMES, {"task": "segment"})
    with pytest.raises(ModelError, match="task 'segment'"):
        YoloDetector(seg)
    odd = build_constant_yolo(tmp_path / "o.onnx", "v8", np.zeros((1, 9, 40), np.float32), (320, 320), NAMES)
    with pytest.raises(ModelError, match=r"o\.onnx.*fits no YOLO layout"):
        YoloDetector(odd)
    with pytest.raises(ModelError, match="does not fit the configured layout 'v5'"):
        YoloDetector(build_constant_yolo(tmp_path / "v.onnx", "v8", raw, (320, 320), NAMES), layout="v5")



def test_a_segmentation_pose_or_obb_export_without_task_metadata_is_named(tmp_path):
    # [1, 4+nc+k, N]: k = 32 mask coefficients (and a second output, the mask prototypes), 51
    # keypoint values, or 1 angle after the class scores
    seg = build_constant_yolo(tmp_path / "seg.onnx", "v8", np.zeros((1, 4 + 3 + 32, 40), np.float32), (320, 320),
                              NAMES, {"task": None}, second_output=np.zeros((1, 32, 80, 80), np.float32))
    with pytest.raises(ModelError, match=r"seg\.onnx: .*or a segmentation model's \(3 classes and 32 mask "
                                          r"coefficients\), which edge does not read.*the model has 2 outputs "
                                          r"\(\[1, 39, 40\], \[1, 32, 80, 80\]\) where a detection model has one"):
        YoloDetector(seg)
    for rows, what in ((51, "a pose model's"), (1, r"an oriented-box \(OBB\) model's")):
        path = build_constant_yolo(tmp_path / f"m{rows}.onnx", "v8", np.zeros((1, 4 + 3 + rows, 2100), np.float32),
                                   (320, 320), NAMES, {"task": None})
        with pytest.raises(ModelError, match=f"YOLOv8 output with {3 + rows} classes, or {what}"):
            YoloDetector(path)
    pose = build_constant_yolo(tmp_path / "p.onnx", "v8", np.zeros((1, 56, 2100), np.float32), (320, 320),
                               ("person",), {"task": "pose"})
    with pytest.raises(ModelError, match=r"task 'pose' is not supported \(only 'detect'\): export a detection model"):
        YoloDetector(pose)


def test_bad_metadata_names_the_file(tmp_path):
    path = build_constant_yolo(tmp_path / "m.onnx", "v8", encode("v8", []), (320, 320), NAMES,
                               {"names": "{0: tomato}"})
    with pytest.raises(ModelError, match=r"m\.onnx: metadata 'names'"):
        YoloDetector(path)


def test_missing_model_says_how_to_get_one(tmp_path):
    missing = tmp_path / "nowhere" / "model.onnx"
    with pytest.raises(ModelError) as info:
        YoloDetector(missing)
    assert str(missing) in str(info.value)
    assert "python -m detectors.training.train" in str(info.value) and "detector.model" in str(info.value)


def test_corrupt_model_names_the_file(tmp_path):
    path = write_corrupt_model(tmp_path / "broken.onnx")
    with pytest.raises(ModelError, match="broken.onnx") as info:
        YoloDetector(path)
    assert info.value.__cause__ is not None


def test_packaged_file_found_and_missing(tmp_path, monkeypatch):
    pkg = tmp_path / "edgerange_fake_pkg"
    (pkg / "models").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "models" / "edgerange-n.onnx").write_bytes(b"x")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "edgerange_fake_pkg", raising=False)
    assert packaged_file("edgerange_fake_pkg", "models/edgerange-n.onnx") == pkg / "models" / "edgerange-n.onnx"
    with pytest.raises(ModelError, match=r"edgerange_fake_pkg/models/other.onnx is missing.*detector.model"):
        packaged_file("edgerange_fake_pkg", "models/other.onnx")


def test_bundled_model_path_exists_or_says_plainly():
    try:
        path = bundled_model_path()
    except ModelError as exc:
        assert "detectors/models/edgerange-n.onnx is missing" in str(exc)
        assert "python -m detectors.training.train" in str(exc)
    else:
        assert path.is_file() and path.name == "edgerange-n.onnx" and path.parent.name == "models"


@pytest.mark.parametrize("input_hw", [(320, 320), (256, 320)])
def test_random_conv_model_runs_end_to_end(tmp_path, input_hw):
    path = build_random_conv_yolo(tmp_path / "r.onnx", input_hw=input_hw, nc=3, seed=0, score_bias=0.0)
    det = YoloDetector(path, threads=1, max_detections=20)
    assert det.layout is Layout.V8 and det.input_hw == input_hw
    image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    got = det.detect(image)
    assert 0 < len(got) <= 20  # scores near sigmoid(0) = 0.5 pass 0.25
    assert (got.xyxy[:, [0, 2]] >= -0.5).all() and (got.xyxy[:, [0, 2]] <= 639.5).all()
    assert (got.xyxy[:, [1, 3]] >= -0.5).all() and (got.xyxy[:, [1, 3]] <= 479.5).all()
    assert (np.diff(got.confidence) <= 0).all()
    t = det.last_timing
    assert t.preprocess_ns > 0 and t.run_ns > 0 and t.postprocess_ns > 0
    grey = det.detect(image[:, :, 1].copy())  # grey frames are accepted
    assert isinstance(grey, Detections)


def test_float16_model(tmp_path):
    raw = encode("v8", [(2, 0.75, (50, 70, 150, 170))])  # all values exact in float16
    path = build_constant_yolo(tmp_path / "h.onnx", "v8", raw, (320, 320), NAMES, half=True)
    got = YoloDetector(path).detect(blank((480, 640)))
    np.testing.assert_allclose(got.xyxy, centres([[100, 60, 300, 260]]), atol=1e-3)
    assert got.class_id.tolist() == [2] and got.confidence.tolist() == [0.75]


def test_detect_does_not_touch_the_image(tmp_path):
    path = build_constant_yolo(tmp_path / "m.onnx", "v8", encode("v8", []), (320, 320), NAMES)
    image = np.random.default_rng(1).integers(0, 255, (320, 320, 3), dtype=np.uint8)
    before = image.copy()
    YoloDetector(path).detect(image)
    np.testing.assert_array_equal(image, before)


def test_the_three_step_api_gives_what_detect_gives_and_keeps_inputs_in_flight(tmp_path):
    """prepare_input -> infer -> decode (the overlapped loop's split) equals detect(), and a
    prepared blob stays intact while INPUT_POOL - 1 more frames are prepared."""
    from detectors.yolo import INPUT_POOL

    path = build_random_conv_yolo(tmp_path / "r.onnx", input_hw=(256, 320), nc=3, seed=1, score_bias=0.0)
    det = YoloDetector(path, threads=1, max_detections=30)
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(INPUT_POOL)]
    prepared = [det.prepare_input(im) for im in images]  # all prepared before any is inferred
    for im, (blob, box) in zip(images, prepared):
        want = det.detect(im)
        got = det.decode(det.infer(blob), box)
        np.testing.assert_array_equal(got.xyxy, want.xyxy)
        np.testing.assert_array_equal(got.confidence, want.confidence)
        np.testing.assert_array_equal(got.class_id, want.class_id)
        assert len(got) > 0
    assert len({id(b) for b, _ in prepared}) == INPUT_POOL  # distinct buffers
