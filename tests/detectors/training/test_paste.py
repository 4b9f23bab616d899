"""The carton-stack paste: pasted faces are where their boxes say, and what they hide is handled."""

from __future__ import annotations

import numpy as np
import pytest

from detectors.training import augment as A


def _crop(h: int, w: int, value: int) -> np.ndarray:
    crop = np.full((h, w, 3), value, np.uint8)
    crop[0, :] = crop[-1, :] = crop[:, 0] = crop[:, -1] = 255  # a light rim marks its edges
    return crop


def test_every_pasted_face_fills_its_box_and_nothing_else() -> None:
    rng = np.random.default_rng(0)
    crops = [_crop(40, 60, 80), _crop(50, 30, 80)]
    for _ in range(40):
        img = np.zeros((256, 256, 3), np.uint8)
        out, b, c = A.paste_wall(img, np.zeros((0, 4), np.float32), np.zeros(0, np.int64), crops, 2, rng)
        painted = out.max(2) > 0
        boxes = np.zeros_like(painted)
        for (x1, y1, x2, y2), cc in zip(b.astype(int), c):
            assert cc in (2, -3)
            assert 0 <= x1 < x2 <= 256 and 0 <= y1 < y2 <= 256
            assert painted[y1:y2, x1:x2].all()          # the box holds face pixels only
            boxes[y1:y2, x1:x2] = True
        assert not (painted & ~boxes).any()             # and no face pixel lies outside a box


def test_faces_in_a_row_touch_but_do_not_overlap() -> None:
    rng = np.random.default_rng(1)
    for _ in range(40):
        img = np.zeros((300, 300, 3), np.uint8)
        _, b, c = A.paste_wall(img, np.zeros((0, 4), np.float32), np.zeros(0, np.int64), [_crop(30, 30, 90)], 2, rng)
        for i in range(len(b)):
            for j in range(i + 1, len(b)):
                iw = min(b[i, 2], b[j, 2]) - max(b[i, 0], b[j, 0])
                ih = min(b[i, 3], b[j, 3]) - max(b[i, 1], b[j, 1])
                assert iw <= 0 or ih <= 0


def test_hidden_objects_are_dropped_and_half_hidden_ones_ignored() -> None:
    crops = [_crop(40, 40, 100)]
    for seed in range(200):
        rng = np.random.default_rng(seed)
        img = np.zeros((200, 200, 3), np.uint8)
        before = np.array([[0, 0, 200, 200], [10, 10, 30, 30], [150, 150, 190, 190]], np.float32)
        out, b, c = A.paste_wall(img, before, np.array([0, 1, -2]), crops, 2, rng)
        painted = out.max(2) > 0
        if not painted.any():
            continue
        kept = {tuple(x): cc for x, cc in zip(b.astype(int).tolist(), c.tolist())}
        assert kept[(150, 150, 190, 190)] == -2          # an ignore box stays, whatever covers it
        for box, cls in ((before[0], 0), (before[1], 1)):
            x1, y1, x2, y2 = box.astype(int)
            frac = painted[y1:y2, x1:x2].mean()
            got = kept.get((x1, y1, x2, y2))
            if frac > 0.6 + 0.02:
                assert got is None
            elif 0.15 + 0.02 < frac < 0.6 - 0.02:
                assert got == -1 - cls
            elif frac < 0.15 - 0.02:
                assert got == cls
        return
    pytest.fail("no paste landed in 200 draws")


def test_object_crops_skip_small_and_border_boxes() -> None:
    img = np.zeros((100, 100, 3), np.uint8)
    xyxy = np.array([[10, 10, 40, 50], [0, 10, 30, 40], [50, 50, 60, 90], [60, 20, 90, 60]], np.float32)
    crops = A.object_crops(img, xyxy, np.array([2, 2, 2, -3]), 2)
    assert [c.shape[:2] for c in crops] == [(40, 30)]
