"""Loaders for VOC XML and YOLO txt folders: values, layouts, and errors that name file and line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from detectors.datasets import (DatasetError, load_folder, load_voc_folder, load_yolo_folder,
                                read_voc_xml, read_yolo_txt, write_yolo_txt)
from tests.data_paths import SHARED_DATA

REAL_TRAIN = SHARED_DATA / "tomato" / "train"


def _voc_xml(objects: list[tuple[str, tuple]], size_wh=(200, 100)) -> str:
    objs = "".join(
        f"<object><name>{n}</name><bndbox><xmin>{b[0]}</xmin><ymin>{b[1]}</ymin>"
        f"<xmax>{b[2]}</xmax><ymax>{b[3]}</ymax></bndbox></object>" for n, b in objects)
    return (f"<annotation><size><width>{size_wh[0]}</width><height>{size_wh[1]}</height>"
            f"<depth>3</depth></size>{objs}</annotation>")


def _image(path: Path, size_wh=(200, 100)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.zeros((size_wh[1], size_wh[0], 3), np.uint8))


def test_voc_folder_values(tmp_path: Path) -> None:
    (tmp_path / "annotations").mkdir()
    _image(tmp_path / "images" / "a.jpg")
    _image(tmp_path / "images" / "b.png")
    (tmp_path / "annotations" / "a.xml").write_text(
        _voc_xml([("box", (10, 20, 50, 60)), ("tomato", (0, 0, 200, 100))]))
    (tmp_path / "annotations" / "b.xml").write_text(_voc_xml([]))
    items = load_voc_folder(tmp_path, ["tomato", "label", "box"])
    assert [it.path.name for it in items] == ["a.jpg", "b.png"]
    path, xyxy, cls = items[0]
    assert xyxy.dtype == np.float32 and xyxy.shape == (2, 4)
    np.testing.assert_array_equal(xyxy, [[10, 20, 50, 60], [0, 0, 200, 100]])
    np.testing.assert_array_equal(cls, [2, 0])
    assert items[1].xyxy.shape == (0, 4) and items[1].class_id.shape == (0,)


def test_voc_class_mapping_dict(tmp_path: Path) -> None:
    p = tmp_path / "x.xml"
    p.write_text(_voc_xml([("ripe", (1, 2, 3, 4)), ("green", (5, 6, 7, 8))]))
    _, cls = read_voc_xml(p, {"ripe": 0, "green": 5})
    np.testing.assert_array_equal(cls, [0, 5])


@pytest.mark.parametrize("body, message", [
    ("<annotation><object>", "not valid XML"),
    (_voc_xml([("tomato", (10, 20, 5, 60))]), "<object> #1 <bndbox>: empty box"),
    (_voc_xml([("tomato", (1, 2, 3, 4)), ("pear", (1, 2, 3, 4))]), "<object> #2: class 'pear'"),
    (_voc_xml([("tomato", (1, 2, "x", 4))]), "<xmax> is 'x', not a number"),
    (_voc_xml([("tomato", (1, 2, 300, 4))]), "outside the 200x100 image"),
    ("<annotation><object><name>tomato</name></object></annotation>", "<object> #1 (tomato): missing <bndbox>"),
    ("<annotation><object><bndbox/></object></annotation>", "<object> #1: missing <name>"),
    ("<annotation><object><name>tomato</name><bndbox><xmin>1</xmin><ymin>1</ymin><xmax>3</xmax>"
     "</bndbox></object></annotation>", "missing <ymax>"),
])
def test_voc_errors_name_file_and_element(tmp_path: Path, body: str, message: str) -> None:
    p = tmp_path / "bad.xml"
    p.write_text(body)
    with pytest.raises(DatasetError) as err:
        read_voc_xml(p, ["tomato"])
    assert str(p) in str(err.value) and message in str(err.value)


def test_voc_image_without_annotation(tmp_path: Path) -> None:
    (tmp_path / "annotations").mkdir()
    _image(tmp_path / "images" / "lonely.jpg")
    with pytest.raises(DatasetError, match="lonely.jpg: no annotation file"):
        load_voc_folder(tmp_path, ["tomato"])


def test_yolo_folder_values(tmp_path: Path) -> None:
    _image(tmp_path / "images" / "a.jpg", (200, 100))
    _image(tmp_path / "images" / "b.jpg", (200, 100))
    (tmp_path / "labels").mkdir()
    # box centred at (100, 50) px, 40 x 20 px; and a class-2 box in the top-left corner
    (tmp_path / "labels" / "a.txt").write_text("1 0.5 0.5 0.2 0.2\n\n2 0.05 0.1 0.1 0.2\n")
    items = load_yolo_folder(tmp_path, num_classes=3)
    np.testing.assert_allclose(items[0].xyxy, [[80, 40, 120, 60], [0, 0, 20, 20]], atol=1e-4)
    np.testing.assert_array_equal(items[0].class_id, [1, 2])
    assert items[1].xyxy.shape == (0, 4)  # no label file: no objects
    assert [it.path.name for it in load_folder(tmp_path, ["a", "b", "c"])] == ["a.jpg", "b.jpg"]


def test_yolo_folder_ignore_boxes(tmp_path: Path) -> None:
    for stem in "abc":
        _image(tmp_path / "images" / f"{stem}.jpg", (200, 100))
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text("1 0.5 0.5 0.2 0.2\n")
    items = load_yolo_folder(tmp_path, num_classes=3)
    assert all(it.ignore_xyxy.shape == (0, 4) and it.ignore_class_id.shape == (0,) for it in items)
    (tmp_path / "ignore").mkdir()
    (tmp_path / "ignore" / "a.txt").write_text("2 0.05 0.1 0.1 0.2\n")
    (tmp_path / "ignore" / "c.txt").write_text("0 0.5 0.5 0.1 0.1\n")  # c: nothing labelled, one ignored
    a, b, c = load_yolo_folder(tmp_path, num_classes=3)
    np.testing.assert_allclose(a.xyxy, [[80, 40, 120, 60]], atol=1e-4)
    np.testing.assert_allclose(a.ignore_xyxy, [[0, 0, 20, 20]], atol=1e-4)
    assert a.ignore_class_id.tolist() == [2]
    assert b.xyxy.shape == (0, 4) and b.ignore_xyxy.shape == (0, 4)
    assert c.xyxy.shape == (0, 4)
    np.testing.assert_allclose(c.ignore_xyxy, [[90, 45, 110, 55]], atol=1e-4)
    path, xyxy, cls = a  # still unpacks as (path, boxes, classes)
    assert path.name == "a.jpg" and len(cls) == 1
    (tmp_path / "ignore" / "c.txt").write_text("0 0.5 0.5 0.1\n")
    with pytest.raises(DatasetError, match=r"ignore[/\\]c.txt:1: .*expected 5 fields"):
        load_yolo_folder(tmp_path, num_classes=3)


@pytest.mark.parametrize("lines, line_no, message", [
    ("0 0.5 0.5 0.1\n", 1, "expected 5 fields"),
    ("0 0.5 0.5 0.1 0.1\nx 0.5 0.5 0.1 0.1\n", 2, "class id 'x' is not an integer"),
    ("0 0.5 0.5 0.1 0.1\n\n0 0.5 a 0.1 0.1\n", 3, "not all numbers"),
    ("7 0.5 0.5 0.1 0.1\n", 1, "class id 7 outside 0..2"),
    ("0 0.5 0.5 0 0.1\n", 1, "w/h must be > 0"),
    ("0 50 40 10 10\n", 1, "outside 0..1"),
])
def test_yolo_errors_name_file_and_line(tmp_path: Path, lines: str, line_no: int, message: str) -> None:
    p = tmp_path / "bad.txt"
    p.write_text(lines)
    with pytest.raises(DatasetError) as err:
        read_yolo_txt(p, (640, 480), num_classes=3)
    assert f"{p}:{line_no}:" in str(err.value) and message in str(err.value)


def test_every_bad_label_file_of_a_yolo_folder_is_reported_at_once(tmp_path: Path) -> None:
    (tmp_path / "labels").mkdir()
    for i in range(25):
        _image(tmp_path / "images" / f"im{i:02d}.jpg", (64, 48))
        (tmp_path / "labels" / f"im{i:02d}.txt").write_text("1 0.5 0.5 0.2 0.2\n" if i % 5 else "7 0.5 0.5 0.1 0.1\n")
    with pytest.raises(DatasetError) as err:
        load_yolo_folder(tmp_path, num_classes=3)
    lines = str(err.value).splitlines()
    assert [ln.split(":")[0].rsplit("/", 1)[-1] for ln in lines] == [f"im{i:02d}.txt" for i in range(0, 25, 5)]
    assert all("class id 7 outside 0..2" in ln for ln in lines)
    for i in range(25):  # more than 20: the first 20, then a count
        (tmp_path / "labels" / f"im{i:02d}.txt").write_text("0 0.5 0.5 0.1\n")
    lines = str(pytest.raises(DatasetError, load_yolo_folder, tmp_path, num_classes=3).value).splitlines()
    assert len(lines) == 21 and lines[-1] == "... and 5 more"


def test_yolo_write_read_round_trip(tmp_path: Path) -> None:
    xyxy = np.array([[10.5, 20.25, 110.0, 70.0], [0, 0, 640, 480]], np.float32)
    before = xyxy.copy()
    write_yolo_txt(tmp_path / "r.txt", xyxy, np.array([2, 0]), (640, 480))
    back, cls = read_yolo_txt(tmp_path / "r.txt", (640, 480), 3)
    np.testing.assert_allclose(back, xyxy, atol=1e-3)
    np.testing.assert_array_equal(cls, [2, 0])
    np.testing.assert_array_equal(xyxy, before)


def test_unknown_layout(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="neither annotations/"):
        load_folder(tmp_path)


def test_real_tomato_train_folder() -> None:
    if not REAL_TRAIN.is_dir():
        pytest.skip(f"real data not present at {REAL_TRAIN}")
    items = load_voc_folder(REAL_TRAIN, ["tomato"])
    assert len(items) == 627
    n_boxes = 0
    for it in items[::25]:  # decode a sample of images to check boxes lie inside them
        img = cv2.imread(str(it.path))
        h, w = img.shape[:2]
        assert (it.xyxy[:, [0, 2]] <= w).all() and (it.xyxy[:, [1, 3]] <= h).all()
    for it in items:
        assert (it.xyxy >= 0).all() and (it.xyxy[:, 2:] > it.xyxy[:, :2]).all()
        assert (it.class_id == 0).all()
        n_boxes += len(it.xyxy)
    assert n_boxes > 627


def test_yolo_images_without_a_label_file_are_counted_and_named(tmp_path: Path, caplog) -> None:
    for stem in ("a", "b", "c"):
        _image(tmp_path / "images" / f"{stem}.jpg")
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "b.txt").write_text("2 0.5 0.5 0.2 0.2\n")
    with caplog.at_level("WARNING", logger="detectors.datasets"):
        items = load_yolo_folder(tmp_path, 3)
    assert [len(it.class_id) for it in items] == [0, 1, 0]  # missing: no objects, the YOLO convention
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "2 of 3 images have no label file" in msg and str(tmp_path / "labels" / "a.txt") in msg


def test_a_yolo_folder_whose_label_files_match_no_image_says_so(tmp_path: Path, caplog) -> None:
    _image(tmp_path / "images" / "a.jpg")
    _image(tmp_path / "images" / "b.jpg")
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "img_a.txt").write_text("2 0.5 0.5 0.2 0.2\n")  # named after something else
    with caplog.at_level("WARNING", logger="detectors.datasets"):
        load_yolo_folder(tmp_path, 3)
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "none of its 2 images has a label file" in msg
    caplog.clear()
    (tmp_path / "labels" / "a.txt").write_text("")  # an empty file: an image without objects, said so
    (tmp_path / "labels" / "b.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    with caplog.at_level("WARNING", logger="detectors.datasets"):
        load_yolo_folder(tmp_path, 3)
    assert caplog.records == []
