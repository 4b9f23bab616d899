"""Board parsing, detection with rejection reasons, and coverage advice."""

from __future__ import annotations

import numpy as np
import pytest

from edge.calibration.chessboard import Board, BoardView, RejectedView, corner_coverage, detect_board, detect_views, expand_images
from edge.calibration.intrinsics import calibrate_from_views
from edge.errors import CalibrationError, ConfigError
from tests.edge.calibration.sim_boards import TRUE_CAMERA, rodrigues, render_views

BOARD = Board(9, 6, 0.025)


@pytest.mark.parametrize("spec, cols, rows", [("9x6", 9, 6), ("7X5", 7, 5), (" 12 x 8 ", 12, 8), ("4*3", 4, 3)])
def test_board_parse(spec, cols, rows):
    b = Board.parse(spec, 0.03)
    assert (b.cols, b.rows, b.square_m) == (cols, rows, 0.03)
    assert b.corner_box_m == pytest.approx(((cols - 1) * 0.03, (rows - 1) * 0.03))


@pytest.mark.parametrize("spec, square", [("9by6", 0.025), ("9", 0.025), ("1x6", 0.025), ("9x6", 0.0), ("9x6", -1.0), ("9x6", float("nan"))])
def test_board_parse_rejects(spec, square):
    with pytest.raises(ConfigError):
        Board.parse(spec, square)


def test_object_points_follow_opencv_order():
    pts = Board(3, 2, 0.5).object_points()
    expected = [[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [0, 0.5, 0], [0.5, 0.5, 0], [1.0, 0.5, 0]]
    np.testing.assert_allclose(pts, expected)
    assert pts.dtype == np.float32


@pytest.fixture(scope="module")
def one_view():
    R = rodrigues([0.25, -0.2, 0.1])
    t = np.array([-0.1, -0.06, 0.45])
    images, corners = render_views(TRUE_CAMERA, [(R, t)], BOARD.pattern_size, BOARD.square_m)
    return images[0], corners[0]


def test_detects_the_rendered_board(one_view):
    img, truth = one_view
    before = img.copy()
    v = detect_board(img, BOARD, "view")
    assert isinstance(v, BoardView)
    assert v.image_size_wh == (640, 480)
    d = v.corners_px if np.linalg.norm(v.corners_px[0] - truth[0]) < 5 else v.corners_px[::-1]
    assert np.max(np.abs(d - truth)) < 0.3
    np.testing.assert_array_equal(img, before)  # the caller's image is untouched


def test_rejection_reasons(one_view):
    import cv2

    img, _ = one_view
    blank = np.full_like(img, 128)
    blurred = cv2.GaussianBlur(img, (0, 0), 2.5)
    small = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
    views, rejected = detect_views([img, blank, blurred, small], BOARD, names=["ok", "blank", "blurred", "small"])
    assert isinstance(views[0], BoardView) and views[1:] == [None, None, None]
    reasons = {r.name: r.reason for r in rejected}
    assert "not found" in reasons["blank"]
    assert reasons["blurred"].startswith("blurred")
    assert "different image size 320x240" in reasons["small"]


def test_wrong_board_size_is_not_found(one_view):
    img, _ = one_view
    r = detect_board(img, Board(7, 7, 0.025), "v")
    assert isinstance(r, RejectedView) and "not found" in r.reason


def test_too_few_views_is_a_calibration_error(one_view):
    img, _ = one_view
    v = detect_board(img, BOARD, "v")
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate_from_views([v, v], BOARD, [RejectedView("x.png", "board not found")])


def test_coverage_of_centre_only_names_every_outer_region():
    rng = np.random.default_rng(0)
    centre = [rng.uniform([250, 190], [390, 290], size=(54, 2)) for _ in range(5)]
    cov = corner_coverage(centre, (640, 480))
    assert set(cov.missing) == {
        "top-left corner", "top edge", "top-right corner", "left edge", "right edge",
        "bottom-left corner", "bottom edge", "bottom-right corner",
    }
    assert "move the board to the top-left corner" in cov.advice()


def test_coverage_of_whole_image_has_no_advice():
    xs, ys = np.meshgrid(np.linspace(5, 635, 30), np.linspace(5, 475, 20))
    cov = corner_coverage([np.column_stack([xs.ravel(), ys.ravel()])], (640, 480))
    assert cov.missing == () and cov.advice() is None and cov.fraction == 1.0


def test_coverage_missing_one_corner():
    xs, ys = np.meshgrid(np.linspace(5, 635, 30), np.linspace(5, 475, 20))
    pts = np.column_stack([xs.ravel(), ys.ravel()])
    pts = pts[~((pts[:, 0] > 640 * 2 / 3) & (pts[:, 1] > 480 * 2 / 3))]
    assert corner_coverage([pts], (640, 480)).missing == ("bottom-right corner",)


def test_expand_images(tmp_path):
    for n in ("b.png", "a.png", "c.txt"):
        (tmp_path / n).write_bytes(b"")
    assert [p[-5:] for p in expand_images(str(tmp_path / "*.png"))] == ["a.png", "b.png"]
    assert [p[-5:] for p in expand_images(str(tmp_path))] == ["a.png", "b.png"]
    with pytest.raises(ConfigError, match="no image files"):
        expand_images(str(tmp_path / "*.jpg"))
