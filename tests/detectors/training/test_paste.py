"""The carton-stack paste: pasted faces are where their boxes say, what they hide is handled,
and what their source left unannotated stays ignored where they go."""

from __future__ import annotations

import numpy as np
import pytest

from detectors.training import augment as A


def _crop(h: int, w: int, value: int, ignore_rel=(), ignore_cls=()) -> A.Crop:
    pixels = np.full((h, w, 3), value, np.uint8)
    pixels[0, :] = pixels[-1, :] = pixels[:, 0] = pixels[:, -1] = 255  # a light rim marks its edges
    return A.Crop(pixels, np.asarray(ignore_rel, np.float64).reshape(-1, 4), np.asarray(ignore_cls, np.int64))


def _paste(seed, size_hw=(256, 320), crops=None, before=None, before_cls=None):
    rng = np.random.default_rng(seed)
    img = np.zeros((*size_hw, 3), np.uint8)
    before = np.zeros((0, 4), np.float32) if before is None else np.asarray(before, np.float32)
    before_cls = np.zeros(0, np.int64) if before_cls is None else np.asarray(before_cls, np.int64)
    crops = crops or [_crop(40, 60, 80), _crop(50, 30, 80)]
    return A.paste_wall(img, before, before_cls, crops, 2, rng)


def test_every_pasted_face_fills_its_box_and_nothing_else():
    whole = outside = 0
    for seed in range(200):
        out, b, c = _paste(seed)
        h, w = out.shape[:2]
        painted = out.max(2) > 0
        boxes = np.zeros_like(painted)
        for (x1, y1, x2, y2), cc in zip(b.astype(int), c):
            assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
            assert painted[y1:y2, x1:x2].all()          # the box holds face pixels only
            boxes[y1:y2, x1:x2] = True
            # a face cut by the border keeps its class only while 40 % of it is in the image:
            # the crops' rim is light, so a face whose 4 sides are all in view shows 4 rims
            rims = [(out[y1, x1:x2] == 255).all(), (out[y2 - 1, x1:x2] == 255).all(),
                    (out[y1:y2, x1] == 255).all(), (out[y1:y2, x2 - 1] == 255).all()]
            if all(rims):
                assert cc == 2
                whole += 1
            elif cc == -3:
                outside += 1
        assert not (painted & ~boxes).any()             # and no face pixel lies outside a box
    assert whole > 50 and outside > 5


def test_faces_in_a_row_touch_but_do_not_overlap():
    for seed in range(60):
        _, b, _ = _paste(seed, crops=[_crop(30, 30, 90)])
        for i in range(len(b)):
            for j in range(i + 1, len(b)):
                iw = min(b[i, 2], b[j, 2]) - max(b[i, 0], b[j, 0])
                ih = min(b[i, 3], b[j, 3]) - max(b[i, 1], b[j, 1])
                assert iw <= 0 or ih <= 0


def test_hidden_objects_are_dropped_half_hidden_ones_ignored_and_ignore_boxes_kept():
    # non-square earlier boxes, so that swapped x and y would show; one of them an ignore box
    before = np.array([[10, 20, 150, 60], [40, 100, 70, 220], [150, 150, 310, 190]], np.float32)
    before_cls = np.array([0, 1, -2])
    seen = {"kept": 0, "ignored": 0, "dropped": 0}
    for seed in range(300):
        out, b, c = _paste(seed, crops=[_crop(40, 40, 100)], before=before, before_cls=before_cls)
        painted = out.max(2) > 0
        kept = {tuple(x): cc for x, cc in zip(b.astype(int).tolist(), c.tolist())}
        assert kept[(150, 150, 310, 190)] == -2          # an ignore box stays, however covered
        for box, cls in zip(before[:2], before_cls[:2]):
            x1, y1, x2, y2 = box.astype(int)
            frac = painted[y1:y2, x1:x2].mean()
            got = kept.get((x1, y1, x2, y2))
            if frac > 0.62:
                assert got is None
                seen["dropped"] += 1
            elif 0.17 < frac < 0.58:
                assert got == -1 - cls
                seen["ignored"] += 1
            elif frac < 0.13:
                assert got == cls
                seen["kept"] += 1
    assert min(seen.values()) >= 5, seen


def test_what_the_source_left_unannotated_goes_along_as_ignore_boxes():
    # a carton face whose source annotates no labels (a whole-image ignore box of class label)
    # and a local ignore region in its top-left quarter
    crop = _crop(40, 40, 100, ignore_rel=[(0, 0, 1, 1), (0, 0, 0.5, 0.5)], ignore_cls=[-2, -1])
    n = 0
    for seed in range(100):
        out, b, c = _paste(seed, crops=[crop])
        faces = [tuple(x) for x, cc in zip(b.tolist(), c.tolist()) if cc in (2, -3)]
        labels = {tuple(x) for x, cc in zip(b.tolist(), c.tolist()) if cc == -2}
        quarters = [x for x, cc in zip(b.tolist(), c.tolist()) if cc == -1]
        assert set(faces) == labels                      # every face carries the label ignore box
        assert len(quarters) <= len(faces)
        for q in quarters:                               # and the local one, inside a face
            assert any(f[0] <= q[0] and f[1] <= q[1] and q[2] <= f[2] and q[3] <= f[3] for f in faces)
        n += len(faces)
    assert n > 50


def test_object_crops_take_whole_faces_with_what_reaches_into_them():
    img = np.zeros((100, 120, 3), np.uint8)
    xyxy = np.array([[10, 10, 40, 50],     # a face
                     [0, 10, 30, 40],      # at the left border
                     [70, 50, 100, 99],    # at the bottom border
                     [90, 10, 119, 40],    # at the right border
                     [50, 50, 60, 90],     # too narrow
                     [60, 20, 90, 60],     # an ignore box, no face
                     [30, 40, 60, 70],     # another class reaching into the face
                     [0, 0, 120, 100]], np.float32)  # the whole image, a class not annotated
    cls = np.array([2, 2, 2, 2, 2, -3, 0, -2])
    crops = A.object_crops(img, xyxy, cls, 2)
    assert [c.pixels.shape[:2] for c in crops] == [(40, 30)]
    (crop,) = crops
    assert crop.ignore_cls.tolist() == [-1, -2]
    assert np.allclose(crop.ignore_rel, [[20 / 30, 30 / 40, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]])
