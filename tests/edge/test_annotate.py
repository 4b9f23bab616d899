"""edge.annotate: boxes in their class's colour where the targets are, labels with range +- sigma,
the input never written to; checked by pixels on a plain grey image."""

from __future__ import annotations

import numpy as np
import pytest

from edge.annotate import PALETTE_BGR, UNRANGED_BGR, annotate, class_colour, footer_text, label_text
from edge.types import FLAG_PREDICTED, Target

GREY = 90


def _img(h=240, w=320):
    return np.full((h, w, 3), GREY, np.uint8)


def _ranged(box=(40.0, 60.0, 140.0, 180.0), cid=1, track=3):
    return Target("box", cid, 0.9, box, xyz_cam_m=(0.0, 0.0, 2.5), range_m=2.5, sigma_m=0.05,
                  method="known_size", track_id=track)


def _is(px, bgr):
    return tuple(int(v) for v in px) == tuple(bgr)


def test_label_text_range_sigma_method_and_track():
    assert label_text(_ranged()) == "#3 box 2.50+-0.05m known_size"
    untracked = Target("tomato", 0, 0.5, (0, 0, 1, 1), range_m=1.234, method="stereo")
    assert label_text(untracked) == "tomato 1.23m stereo"  # no sigma, no track: left out
    failed = Target("box", 1, 0.5, (0, 0, 1, 1), method="none", status="no_ranging_configured", track_id=7)
    assert label_text(failed) == "#7 box no_ranging_configured"


def test_box_edges_in_class_colour_inside_untouched():
    img = _img()
    out = annotate(img, [_ranged()])
    c = class_colour(1)
    assert c == PALETTE_BGR[1]
    # left and right edges (x=40, x=140) at mid-height, bottom edge (y=180) at mid-width
    assert _is(out[120, 40], c) and _is(out[120, 140], c) and _is(out[180, 90], c)
    assert _is(out[120, 90], (GREY,) * 3)  # inside the box: the image
    assert _is(out[230, 300], (GREY,) * 3)  # far from it
    assert (img == GREY).all()  # the input is a copy's source, never drawn on


def test_label_band_above_the_box_holds_text():
    out = annotate(_img(), [_ranged()])
    band = out[30:60, 40:200]  # just above the top edge (y=60), from the left edge
    c = np.array(class_colour(1))
    filled = (band == c).all(axis=2)
    assert filled.mean() > 0.3  # the label's band in the class colour
    ink = (np.abs(band.astype(int) - c).sum(axis=2) > 100)
    assert ink.sum() > 50  # and text drawn on it


def test_unranged_grey_predicted_thin():
    failed = Target("box", 2, 0.5, (200.0, 50.0, 300.0, 150.0), status="behind_camera")
    coasted = Target("box", 0, 0.5, (20.0, 20.0, 100.0, 100.0), range_m=3.0, flags=FLAG_PREDICTED)
    out = annotate(_img(), [failed, coasted])
    assert _is(out[100, 200], UNRANGED_BGR) and _is(out[100, 300], UNRANGED_BGR)
    c0 = class_colour(0)
    assert _is(out[60, 20], c0) and not _is(out[60, 21], c0)  # one pixel wide
    assert _is(out[60, 22], (GREY,) * 3)


def test_box_outside_image_is_clipped_and_nan_box_skipped():
    outside = _ranged(box=(-50.0, -20.0, 5000.0, 100.0))
    nan_box = _ranged(box=(float("nan"), 0.0, 10.0, 10.0))
    out = annotate(_img(), [outside, nan_box])
    assert _is(out[99, 160], class_colour(1)) or _is(out[100, 160], class_colour(1))
    assert out.shape == (240, 320, 3)


def test_footer_and_grey_input():
    assert footer_text(9.84, "camera ok") == "9.8 fps  camera ok"
    assert footer_text(None, None) == "" and footer_text(float("nan"), "x") == "x"
    gray = np.full((240, 320), GREY, np.uint8)
    out = annotate(gray, [], fps=10.0, status="link ok")
    assert out.shape == (240, 320, 3)
    foot = out[228:240, 0:60]  # the bottom left corner
    assert ((foot == 32).all(axis=2)).mean() > 0.3  # the footer's dark band
    assert (foot > 200).all(axis=2).any()  # with light text on it
    assert (annotate(gray, []) == GREY).all()  # nothing to draw: the image as is


@pytest.mark.parametrize("h", [120, 480, 2160])
def test_label_fits_any_size(h):
    w = h * 4 // 3
    t = _ranged(box=(w * 0.8, 2.0, w - 1.0, h * 0.3))  # at the top right corner
    out = annotate(np.zeros((h, w, 3), np.uint8), [t])
    assert out.shape == (h, w, 3)
    assert (out[: h // 3] == class_colour(1)).all(axis=2).any()
