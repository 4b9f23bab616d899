"""Training on real photos whose sources annotate one class each: the ignore rule, the split by
capture run, class-balanced repeats and the camera augmentations."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from detectors.datasets import LabelledImage
from detectors.training import augment as A
from detectors.training.data import cache_images, unannotated_classes
from detectors.training.split_real import capture_group, is_val, split
from tests.data_paths import SHARED_DATA

DATA = SHARED_DATA
REAL = DATA / "realobjects" / "train"


def test_a_class_the_source_does_not_annotate_becomes_a_whole_image_ignore_box(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), np.full((100, 200, 3), 90, np.uint8))
    item = LabelledImage(tmp_path / "a.png", np.array([[10, 10, 50, 50]], np.float32), np.array([2]),
                         annotated=frozenset({2}), source="wh_")
    assert unannotated_classes(item, 3) == [0, 1]
    (c,) = cache_images([item], 100, "real", with_ignore=False)  # 200 -> 100: everything halves
    assert c.cls.tolist() == [2, -1, -2]
    np.testing.assert_allclose(c.xyxy, [[5, 5, 25, 25], [0, 0, 100, 50], [0, 0, 100, 50]])
    plain = LabelledImage(tmp_path / "a.png", item.xyxy, item.class_id)
    (c,) = cache_images([plain], 100, "real")
    assert c.cls.tolist() == [2]


def test_cropping_keeps_an_ignore_box_while_any_of_it_is_left() -> None:
    cfg = A.AugmentConfig()
    # both boxes keep 10 % of their area after the crop to 0..100: the object is dropped (too
    # little of it is left to learn from), the ignore region stays (its corner is still unlabelled)
    b = np.array([[90, 0, 190, 100], [90, 0, 190, 100]], np.float64)
    kept, cls = A.filter_boxes(b, b.copy(), np.array([2, -2]), 100, 100, cfg)
    assert cls.tolist() == [-2]
    np.testing.assert_allclose(kept, [[90, 0, 100, 100]])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_perspective_rotation_and_shear_move_boxes_with_their_pixels(seed: int) -> None:
    """Independent truth: the white rectangle's own extent in the warped image lies within the
    mapped box, and the box is no more than the bounding box of the warped corners (<= 1.5 px
    slack for interpolation at the edges)."""
    img = np.full((120, 160, 3), A.PAD_VALUE, np.uint8)
    img[30:80, 40:110] = 255
    box = np.array([[40, 30, 110, 80]], np.float32)
    cfg = A.AugmentConfig(scale=0.3, degrees=20, shear=5, perspective=0.001)
    out, b, c = A.random_affine(img, box, np.array([1]), 192, cfg, np.random.default_rng(seed))
    assert out.shape == (192, 192, 3) and c.tolist() == [1]
    ys, xs = np.nonzero(out[:, :, 0] > (255 + A.PAD_VALUE) / 2)
    white = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)
    np.testing.assert_allclose(b[0], white, atol=1.5)


@pytest.mark.parametrize("seed", [5, 6])
def test_the_homography_path_places_boxes_to_a_tenth_of_a_pixel(seed: int) -> None:
    """With rotation, shear and perspective drawn as zero the homography path is a scale and a
    shift: the box must match the drawn rectangle's sub-pixel extent (area over fullest row and
    column, brightness centroid) in the warped image."""
    img = np.full((120, 160, 3), A.PAD_VALUE, np.uint8)
    img[30:80, 40:110] = 255
    box = np.array([[40, 30, 110, 80]], np.float32)
    cfg = A.AugmentConfig(scale=0.3, translate=0.0)
    rng = np.random.default_rng(seed)
    scale = rng.uniform(1 - cfg.scale, 1 + cfg.scale)
    out, b, _ = A._random_homography(img, box, np.array([1]), 192, cfg, np.random.default_rng(0),
                                     scale, 96.0, 96.0)
    v = (out[:, :, 0].astype(np.float64) - A.PAD_VALUE) / (255.0 - A.PAD_VALUE)
    cols, rows, area = v.sum(0), v.sum(1), v.sum()
    w, h = area / cols.max(), area / rows.max()
    cx = (cols * (np.arange(cols.size) + 0.5)).sum() / area
    cy = (rows * (np.arange(rows.size) + 0.5)).sum() / area
    np.testing.assert_allclose([(b[0, 0] + b[0, 2]) / 2, (b[0, 1] + b[0, 3]) / 2], [cx, cy], atol=0.06)
    np.testing.assert_allclose([b[0, 2] - b[0, 0], b[0, 3] - b[0, 1]], [w, h], atol=0.2)


def test_camera_effects_change_the_picture_not_its_shape() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    assert A.camera_effects(img, 0.0, rng) is img
    out = A.camera_effects(img, 1.0, rng)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img.astype(int)).mean() > 5


@pytest.mark.parametrize("stem, prefix, group", [
    ("wbox_IMG_0267_mp4-82", "wbox_", "IMG_0267"),
    ("wbox_imo-4-", "wbox_", "imo"),
    ("wbox_0012_20211113_124454_0222_0193", "wbox_", "20211113"),
    ("wbox_1711545695", "wbox_", "1711545"),
    ("off_0011210009585_1", "off_", "0011210009585"),
    ("boofqr_curved043", "boofqr_", "curved"),
    ("boofqr_bright_spots012", "boofqr_", "bright_spots"),
    ("fyown_IMG_20220617_185930", "fyown_", "IMG"),
    ("mqr_img176", "mqr_", "img"),
])
def test_capture_groups(stem: str, prefix: str, group: str) -> None:
    assert capture_group(stem, prefix) == group


def test_validation_holds_whole_groups_and_sources() -> None:
    assert is_val("fyown_", "anything") and is_val("wbox_", "IMG_0267") and not is_val("wbox_", "IMG_0261")
    assert not is_val("mqr_", "img")


@pytest.mark.skipif(not (REAL / "sources.json").is_file(), reason="../shared/data/realobjects not present")
def test_split_of_the_shared_real_photos_shares_no_capture_group(tmp_path: Path) -> None:
    counts = split(REAL, tmp_path)
    assert sum(sum(v.values()) for v in counts.values()) == 1248
    groups = {side: set(json.loads((tmp_path / side / "split.json").read_text())["groups"]) for side in counts}
    assert groups["train"] and groups["val"] and not (groups["train"] & groups["val"])
    stems = {side: {p.stem for p in (tmp_path / side / "images").iterdir()} for side in counts}
    assert not (stems["train"] & stems["val"])
    assert (tmp_path / "val" / "sources.json").read_text() == (REAL / "sources.json").read_text()
    # both classes are measured on the validation side
    val_labels = [line.split()[0] for p in (tmp_path / "val" / "labels").iterdir() for line in p.read_text().splitlines()]
    assert {"1", "2"} <= set(val_labels)
    split(REAL, tmp_path)  # again over the same folder: the links are made anew
    assert {p.stem for p in (tmp_path / "val" / "images").iterdir()} == stems["val"]


def test_real_object_images_repeat_by_class_and_learn_absent_classes(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from detectors.training.train import real_object_images

    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    (tmp_path / "sources.json").write_text(json.dumps({"bc_": ["label"], "wh_": ["box"]}))
    for stem, line in [("bc_1", "1 0.5 0.5 0.2 0.2\n"), ("wh_1", "2 0.5 0.5 0.4 0.4\n")]:
        cv2.imwrite(str(tmp_path / "images" / f"{stem}.png"), np.full((50, 50, 3), 90, np.uint8))
        (tmp_path / "labels" / f"{stem}.txt").write_text(line)
    names = ["tomato", "label", "box"]
    got = real_object_images(tmp_path, names, 50, (3, 1), absent=["tomato"])
    assert len(got) == 4
    label_img = [g for g in got if 1 in g.cls.tolist()]
    assert len(label_img) == 3 and label_img[0] is label_img[1]
    # the label photo: boxes ignored there, tomatoes learnt as absent
    assert sorted(label_img[0].cls.tolist()) == [-3, 1]
    got = real_object_images(tmp_path, names, 50, (1, 0), absent=[])
    assert len(got) == 1 and sorted(got[0].cls.tolist()) == [-3, -1, 1]
    with pytest.raises(SystemExit, match="pear"):
        real_object_images(tmp_path, names, 50, (1, 1), absent=["pear"])
