"""edge.exif: the focal length of a photo from hand-built EXIF blocks (both byte orders)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge.exif import read_exif_focal
from tests.edge.exif_builder import LONG, RATIONAL, SHORT, with_exif

FOCAL, F35, PLANE_X, PLANE_UNIT, PIXEL_X, PIXEL_Y = 0x920A, 0xA405, 0xA20E, 0xA210, 0xA002, 0xA003


@pytest.fixture(scope="module")
def jpeg():
    ok, buf = cv2.imencode(".jpg", np.full((48, 64, 3), 90, np.uint8))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("order", ["<", ">"])
def test_35mm_equivalent_gives_fx_on_the_diagonal(jpeg, order):
    data = with_exif(jpeg, {F35: (SHORT, 28)}, order)
    exif = read_exif_focal(data)
    fx, how = exif.fx_px(4000, 3000)
    # 28 mm on the 43.267 mm diagonal of 36x24, the image's diagonal 5000 px
    assert fx == pytest.approx(28 * 5000 / math.hypot(36, 24))
    assert "FocalLengthIn35mmFilm 28" in how
    # the decoded image is still a JPEG OpenCV reads
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)


@pytest.mark.parametrize("order", ["<", ">"])
def test_focal_length_with_the_sensor_pixel_pitch_wins_and_follows_a_resize(jpeg, order):
    # 4.25 mm lens, 1.4 um pixels (714.2857 px/mm given as 7142857/10000 per mm: unit 4),
    # recorded at 4032x3024 and resized to 1008x756 (a quarter)
    tags = {FOCAL: (RATIONAL, (425, 100)), F35: (SHORT, 26), PLANE_X: (RATIONAL, (7142857, 1000)),
            PLANE_UNIT: (SHORT, 3), PIXEL_X: (LONG, 4032), PIXEL_Y: (LONG, 3024)}
    exif = read_exif_focal(with_exif(jpeg, tags, order))
    fx, how = exif.fx_px(1008, 756)
    # unit 3 = centimetre: 7142.857 px/cm = 714.2857 px/mm
    assert fx == pytest.approx(4.25 * 714.2857 / 4, rel=1e-6)
    assert how.startswith("EXIF FocalLength 4.25 mm")


def test_no_exif_or_garbage_gives_none(jpeg, tmp_path):
    assert read_exif_focal(jpeg) is None
    assert read_exif_focal(b"not a jpeg") is None
    truncated = with_exif(jpeg, {F35: (SHORT, 28)})[:40]
    assert read_exif_focal(truncated) is None
    assert read_exif_focal(tmp_path / "missing.jpg") is None
    # a focal length of 0 (unknown, as some cameras write) is no focal length
    assert read_exif_focal(with_exif(jpeg, {F35: (SHORT, 0)})) is None

