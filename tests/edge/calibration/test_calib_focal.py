"""The one-shot focal length f = R·w_px/W of "Distance Estimation System by using Mono Camera
for Warehouse Mobile Robot"."""

from __future__ import annotations

import numpy as np
import pytest

from edge.calibration.focal import WARNING, one_shot_focal, parse_box
from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError
from edge.types import Detections

IMG = np.zeros((480, 640, 3), np.uint8)


@pytest.mark.parametrize(
    "box, R, W, H, fx, fy",
    [
        ((220, 200, 420, 260), 2.0, 0.5, None, 800.0, 800.0),
        ((300, 220, 340, 250), 5.0, 0.25, None, 800.0, 800.0),
        ((220, 200, 420, 300), 1.5, 0.3, 0.2, 1000.0, 750.0),
    ],
)
def test_focal_from_a_given_box(box, R, W, H, fx, fy):
    res = one_shot_focal(IMG, R, W, box, height_m=H)
    assert (res.fx_px, res.fy_px) == pytest.approx((fx, fy))
    cam = CameraModel.from_dict(res.to_dict())
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((fx, fy, 319.5, 239.5))
    assert not cam.has_distortion
    d = res.to_dict()
    assert d["source"] == "one_shot_focal" and WARNING in d["warnings"]


def test_box_from_the_detector_takes_the_most_confident_of_the_class():
    calls = []

    def detector(image):
        calls.append(image.shape)
        return Detections(
            np.array([[10, 10, 60, 60], [200, 200, 400, 280], [250, 210, 350, 260]], np.float32),
            np.array([0.95, 0.7, 0.9], np.float32),
            np.array([0, 1, 1], np.int32),
            ("tomato", "label"),
        )

    res = one_shot_focal(IMG, 2.0, 0.5, detector=detector, class_name="label")
    assert res.box_xyxy == (250.0, 210.0, 350.0, 260.0)
    assert res.fx_px == pytest.approx(2.0 * 100 / 0.5)
    assert "label 0.90" in res.box_source and calls == [(480, 640, 3)]
    res = one_shot_focal(IMG, 2.0, 0.5, detector=detector)
    assert res.box_xyxy == (10.0, 10.0, 60.0, 60.0)


def test_no_detection_says_to_give_a_box():
    empty = lambda image: Detections.empty(("label",))  # noqa: E731
    with pytest.raises(CalibrationError, match="--box"):
        one_shot_focal(IMG, 2.0, 0.5, detector=empty)
    with pytest.raises(ConfigError, match="--box"):
        one_shot_focal(IMG, 2.0, 0.5)


@pytest.mark.parametrize("kwargs", [dict(distance_m=0.0), dict(width_m=-1.0), dict(box_xyxy=(10, 10, 5, 20)), dict(height_m=0.0)])
def test_bad_values(kwargs):
    args = dict(image=IMG, distance_m=2.0, width_m=0.5, box_xyxy=(100, 100, 200, 150))
    args.update(kwargs)
    with pytest.raises(ConfigError):
        one_shot_focal(**args)


@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d", "10,10,5,20"])
def test_parse_box_rejects(text):
    with pytest.raises(ConfigError):
        parse_box(text)


def test_border_and_off_centre_boxes_are_warned_about():
    res = one_shot_focal(IMG, 2.0, 0.5, (0, 100, 100, 200))
    assert any("border" in w for w in res.warnings)
    assert any("far from the image centre" in w for w in res.warnings)


def test_recovers_the_focal_of_a_rendered_pinhole_camera():
    """A board facing the camera at a known depth: the tight box of its corner rectangle gives
    the true fx (no distortion, so the formula is exact up to corner detection)."""
    from sim import render_chessboard
    from edge.calibration.chessboard import Board, detect_board

    cam = CameraModel(np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]]), np.zeros(5), (640, 480))
    board = Board(9, 6, 0.03)
    w, h = board.corner_box_m
    Z = 1.2
    t = np.array([-w / 2, -h / 2, Z])
    img, _ = render_chessboard(cam, (np.eye(3), t), board.pattern_size, board.square_m)
    v = detect_board(img, board)
    box = (*v.corners_px.min(axis=0), *v.corners_px.max(axis=0))
    res = one_shot_focal(img, Z, w, box, height_m=h)
    assert res.fx_px == pytest.approx(600.0, rel=0.005)
    assert res.fy_px == pytest.approx(600.0, rel=0.005)
