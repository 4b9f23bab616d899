"""image_shift_px: the common image shift (camera shake) voted by track/detection boxes."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from edge.image_shift import image_shift_px


def test_image_shift_is_the_displacement_most_tracks_agree_on():
    tracks = np.array([[100, 100, 120, 112], [100, 112, 120, 124], [200, 50, 230, 70], [400, 300, 440, 330]], float)
    classes = np.zeros(4, np.int64)
    dets = tracks + np.array([3.0, -7.0, 3.0, -7.0])
    extra = np.array([[120, 100, 140, 112]], float)  # a new object beside the first
    d, measured = image_shift_px(tracks, classes, np.vstack([dets, extra]), np.zeros(5, np.int64))
    assert measured and d == pytest.approx([3.0, -7.0])
    # another class does not vote; one track alone is not enough to tell shake from motion
    for args in ((tracks, classes, dets, np.ones(4, np.int64)), (tracks[:1], classes[:1], dets[:1], classes[:1])):
        d, measured = image_shift_px(*args)
        assert not measured and d == pytest.approx([0.0, 0.0])



def test_a_crowd_of_large_overlapping_boxes_is_cheap_and_still_gives_the_shift():
    # What a model at a low confidence gives: 60 large boxes of one class, 6 px apart, each
    # within voting distance of all the others. Every track/detection pair voting, and every vote
    # compared with every other, took seconds and hundreds of MB a frame (the watchdog's stall).
    gx, gy = np.meshgrid(np.arange(10) * 6.0, np.arange(6) * 6.0)
    corner = np.stack([gx.ravel() + 100, gy.ravel() + 80], axis=1)
    tracks = np.hstack([corner, corner + [400.0, 300.0]])
    dets = tracks + np.array([4.0, -3.0, 4.0, -3.0])
    classes = np.zeros(len(tracks), np.int64)
    tracemalloc.start()
    try:
        d, measured = image_shift_px(tracks, classes, dets, classes)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert measured and d == pytest.approx([4.0, -3.0])
    assert peak < 16 * 2**20, f"peak {peak / 2**20:.0f} MiB"
