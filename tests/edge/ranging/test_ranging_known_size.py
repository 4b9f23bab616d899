"""known_size: hand-computed pinhole cases, and exactness for perfect boxes through a strongly
distorted lens at many image positions (the boxes built here from dense outlines)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import ranging_truth as rt

from edge.camera_model import MountPose
from edge.errors import CalibrationError
from edge.ranging import KnownSizeRanger, ObjectShape
from edge.types import Frame

LEVEL = MountPose(z_m=0.8)


# ----- hand-computed pinhole cases ---------------------------------------------------------------
# f = 500 px, principal point (319.5, 239.5). A 0.4 x 0.3 m plate facing a level camera at
# Z = 2 m is 500·0.4/2 = 100 px wide and 75 px tall; 0.4 m to the right puts its centre 100 px
# right of the principal point.
@pytest.mark.parametrize(
    "box, width_m, height_m, expected_xyz",
    [
        ((269.5, 202.0, 369.5, 277.0), 0.4, 0.3, (0.0, 0.0, 2.0)),
        ((369.5, 202.0, 469.5, 277.0), 0.4, 0.3, (0.4, 0.0, 2.0)),
        # width only; centre row 139.5 is 100 px above the principal point -> Y = -0.4 m
        ((369.5, 102.0, 469.5, 177.0), 0.4, None, (0.4, -0.4, 2.0)),
        # height only: 0.1 m and 50 px -> Z = 500·0.1/50 = 1 m; centre 25 px left -> X = -0.05 m
        ((269.5, 214.5, 319.5, 264.5), None, 0.1, (-0.05, 0.0, 1.0)),
    ],
)
def test_pinhole_plate_hand_cases(box, width_m, height_m, expected_xyz):
    r = KnownSizeRanger(rt.pinhole(), ObjectShape("plate", width_m, height_m), LEVEL, sigma_px=1.0)
    res = r.estimate(np.array(box))
    assert res.ok, res.status
    np.testing.assert_allclose(res.xyz_cam_m, expected_xyz, atol=1e-9)
    assert res.range_m == pytest.approx(math.dist((0, 0, 0), expected_xyz), abs=1e-9)


def test_pinhole_sphere_on_axis_hand_case():
    # A 0.2 m ball 2 m ahead: the tangent cone's half-angle is asin(0.1/2); its silhouette spans
    # ±f·tan(asin(0.05)) = ±25.0313 px about the principal point. The centre is 2 m away (not the
    # near surface).
    half = 500.0 * math.tan(math.asin(0.05))
    box = np.array([rt.CX - half, rt.CY - half, rt.CX + half, rt.CY + half])
    res = KnownSizeRanger(rt.pinhole(), ObjectShape("sphere", 0.2)).estimate(box)
    assert res.ok
    np.testing.assert_allclose(res.xyz_cam_m, (0.0, 0.0, 2.0), atol=1e-9)


@pytest.mark.parametrize("side", ["x1", "x2", "y1", "y2"])
@pytest.mark.parametrize("cut", [0.2, 0.45])
def test_a_sphere_cut_by_an_occluder_ranges_from_its_whole_side(side, cut):
    # The 0.2 m ball 2 m ahead (50.06 px across) with one side cut back by a leaf: fitting the
    # four edges as one sphere would range it by about half the cut share too far; its
    # whole side gives the range (to 0.1 %: the widened box is centred on the cut one's centre,
    # a little off the ball's, where its silhouette is a little longer).
    half = 500.0 * math.tan(math.asin(0.05))
    box = np.array([rt.CX - half, rt.CY - half, rt.CX + half, rt.CY + half])
    k = ["x1", "y1", "x2", "y2"].index(side)
    box[k] += (1 if k < 2 else -1) * cut * 2 * half
    r = KnownSizeRanger(rt.pinhole(), ObjectShape("sphere", 0.2), sigma_px=1.0, size_sigma_rel=0.0)
    res = r.estimate(box)
    assert res.ok
    assert res.range_m == pytest.approx(2.0, rel=1e-3)
    # The scale rests on two edges, sigma_Z = Z·sqrt(2)·sigma_px/d = 2·sqrt(2)/50.06, and half of
    # what the widening moved the range stays in the sigma (the box might be two balls in one):
    # the four-edge fit of the box as seen ranges it about half the cut share too far.
    seen = KnownSizeRanger(rt.pinhole(), ObjectShape("sphere", 0.2), sigma_px=1.0, size_sigma_rel=0.0)
    seen._square_cut_spheres = lambda b, sel: (b, np.zeros(len(b), dtype=bool))
    r_seen = seen.estimate(box).range_m
    assert r_seen == pytest.approx(2.0 * (1 + cut / 2), rel=0.25 * cut)
    assert res.sigma_frame_m == pytest.approx(math.hypot(2.0 * math.sqrt(2) / (2 * half), (r_seen - res.range_m) / 2),
                                              rel=0.02)
    assert res.sigma_m == pytest.approx(res.sigma_frame_m, rel=1e-9)  # no size spread here
    # an uncut ball with the edges' noise is not widened: a 1 px narrower box (within 3 sigma)
    noisy = np.array([rt.CX - half + 1.0, rt.CY - half, rt.CX + half, rt.CY + half])
    assert r.estimate(noisy).range_m == pytest.approx(2.0 * 2 * half / (2 * half - 0.5), rel=0.01)


@pytest.mark.parametrize("width_m, height_m, expected_sigma", [
    # width only: sigma_Z = Z·sigma_w/w with sigma_w = sqrt(2)·sigma_px (two edges): 2·sqrt(2)·2/100
    (0.4, None, 2.0 * math.sqrt(2) * 2.0 / 100.0),
    # width and height (4 edges, 3 unknowns): sigma_Z = Z·sqrt(2)·sigma_px / sqrt(w² + h²)
    (0.4, 0.3, 2.0 * math.sqrt(2) * 2.0 / math.hypot(100.0, 75.0)),
])
def test_pinhole_sigma_hand_cases(width_m, height_m, expected_sigma):
    r = KnownSizeRanger(rt.pinhole(), ObjectShape("plate", width_m, height_m), LEVEL, sigma_px=2.0, size_sigma_rel=0.0)
    res = r.estimate(np.array([269.5, 202.0, 369.5, 277.0]))
    assert res.sigma_m == pytest.approx(expected_sigma, rel=1e-3)


def test_sigma_matches_monte_carlo():
    camera = rt.distorted()
    ranger = KnownSizeRanger(camera, ObjectShape("sphere", 0.25), sigma_px=1.5, size_sigma_rel=0.0)
    centre = camera.pixel_to_ray(np.array([[450.0, 150.0]]))[0] * 2.5
    box = rt.box_of(camera, rt.sphere_outline(centre, 0.125, 4000))
    predicted = ranger.estimate(box).sigma_m
    rng = np.random.default_rng(7)
    ranges = [ranger.estimate(box + rng.normal(0.0, 1.5, 4)).range_m for _ in range(150)]
    assert np.std(ranges) == pytest.approx(predicted, rel=0.2)


def test_size_sigma_adds_in_quadrature():
    box = np.array([269.5, 202.0, 369.5, 277.0])
    shape = ObjectShape("plate", 0.4, 0.3)
    base = KnownSizeRanger(rt.pinhole(), shape, LEVEL, size_sigma_rel=0.0).estimate(box)
    varied = KnownSizeRanger(rt.pinhole(), shape, LEVEL, size_sigma_rel=0.05).estimate(box)
    assert varied.sigma_m == pytest.approx(math.hypot(base.sigma_m, 0.05 * 2.0), rel=1e-9)


# ----- exactness under strong distortion ----------------------------------------------------------
PIXELS = [(320, 240), (60, 240), (580, 240), (320, 50), (320, 430),
          (45, 45), (595, 45), (45, 435), (595, 435), (150, 380), (500, 120)]


def _truth_box(kind: str, camera, mount, centre_cam: np.ndarray) -> np.ndarray:
    if kind == "sphere":
        return rt.box_of(camera, rt.sphere_outline(centre_cam, 0.06))
    centre_robot = mount.cam_to_robot(centre_cam)
    if kind == "plate":
        pts = rt.upright_box_points_robot(centre_robot, 0.16, 0.10)
    elif kind == "cuboid":
        pts = rt.upright_box_points_robot(centre_robot, 0.16, 0.10, depth_m=0.12)
    else:  # plate facing the camera
        return rt.box_of(camera, rt.facing_camera_plate_points(centre_cam, 0.16, 0.10))
    return rt.box_of(camera, mount.robot_to_cam(pts))


SHAPES = {
    "sphere": ObjectShape("sphere", 0.12),
    "plate": ObjectShape("plate", 0.16, 0.10),
    "cuboid": ObjectShape("cuboid", 0.16, 0.10, 0.12),
    "plate_facing_camera": ObjectShape("plate", 0.16, 0.10, facing="camera"),
    "plate_width_only": ObjectShape("plate", 0.16, None),
}


@pytest.mark.parametrize("kind", list(SHAPES))
def test_perfect_box_adds_no_error_under_strong_distortion(kind):
    camera = rt.distorted()
    mount = rt.TILTED_MOUNT
    ranger = KnownSizeRanger(camera, SHAPES[kind], mount)
    truth_kind = {"plate_facing_camera": "facing", "plate_width_only": "plate"}.get(kind, kind)
    worst = 0.0
    for u, v in PIXELS:
        centre = camera.pixel_to_ray(np.array([[u, v]], dtype=float))[0] * 1.6
        box = _truth_box(truth_kind, camera, mount, centre)
        assert rt.inside(box), f"test set-up: {kind} at {(u, v)} must be fully in view, box {box}"
        res = ranger.estimate(box)
        assert res.ok, f"{kind} at {(u, v)}: {res.status}"
        err = np.linalg.norm(np.array(res.xyz_cam_m) - centre) / np.linalg.norm(centre)
        worst = max(worst, err)
    assert worst < 1e-4


def test_undistorting_corners_alone_is_not_exact():
    # The point of the outline fit: at a corner of a k1 = -0.3 frame, the closed form on
    # undistorted box edges misses by far more than the fit's 1e-4.
    camera = rt.distorted()
    centre = camera.pixel_to_ray(np.array([[45.0, 45.0]]))[0] * 1.6
    box = rt.box_of(camera, rt.sphere_outline(centre, 0.06))
    xy = camera.undistort_normalized(np.array([[box[0], (box[1] + box[3]) / 2], [box[2], (box[1] + box[3]) / 2]]))
    naive_z = 0.12 / (xy[1, 0] - xy[0, 0])
    assert abs(naive_z - centre[2]) / centre[2] > 1e-2


# ----- border, size and bad boxes -----------------------------------------------------------------
def _plate_box_at_left_border(camera, mount):
    centre = camera.pixel_to_ray(np.array([[20.0, 240.0]]))[0] * 1.6
    box = _truth_box("plate", camera, mount, centre)
    assert box[0] < -0.5, "test set-up: the plate must stick out of the left border"
    return centre, np.array([-0.5, box[1], box[2], box[3]])


def test_cut_width_ranges_exactly_from_the_height():
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    centre, box = _plate_box_at_left_border(camera, mount)
    res = KnownSizeRanger(camera, ObjectShape("plate", 0.16, 0.10), mount).estimate(box)
    assert res.ok
    assert np.linalg.norm(np.array(res.xyz_cam_m) - centre) / np.linalg.norm(centre) < 1e-4


def test_cut_width_without_height_fails_at_border():
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    _, box = _plate_box_at_left_border(camera, mount)
    res = KnownSizeRanger(camera, ObjectShape("plate", 0.16, None), mount).estimate(box)
    assert (res.ok, res.status, res.xyz_cam_m) == (False, "box_at_border", None)


@pytest.mark.parametrize("box, status", [
    ((0.0, 0.0, 100.0, 100.0), "box_at_border"),  # sphere cut left and top: no diameter seen whole
    ((300.0, 200.0, 301.0, 260.0), "box_too_small"),
    ((300.0, 200.0, 290.0, 260.0), "degenerate"),
    ((np.nan, 200.0, 290.0, 260.0), "degenerate"),
])
def test_failures(box, status):
    res = KnownSizeRanger(rt.pinhole(), ObjectShape("sphere", 0.2)).estimate(np.array(box))
    assert (res.status, res.xyz_cam_m, res.method) == (status, None, "known_size")


def test_no_size():
    res = KnownSizeRanger(rt.pinhole(), ObjectShape("plate")).estimate(np.array([100.0, 100, 200, 200]))
    assert res.status == "no_size"


def test_frame_of_another_resolution_is_an_error():
    frame = Frame(np.zeros((240, 320, 3), np.uint8), 0, 0)
    with pytest.raises(CalibrationError, match="320x240"):
        KnownSizeRanger(rt.pinhole(), ObjectShape("sphere", 0.2)).estimate(np.array([100.0, 100, 200, 200]), frame)


def test_does_not_modify_the_box():
    box = np.array([269.5, 202.0, 369.5, 277.0])
    box.flags.writeable = False
    KnownSizeRanger(rt.pinhole(), ObjectShape("plate", 0.4, 0.3), LEVEL).estimate(box)
    assert box.tolist() == [269.5, 202.0, 369.5, 277.0]
