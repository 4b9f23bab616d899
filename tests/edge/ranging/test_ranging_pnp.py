"""pnp: labels rendered here (label_images: each pixel's ray cast onto the plate through the
camera model of config/sim_camera.yaml, distortion included) at known poses, 0-60 deg turned;
the range from the corners' pose against the truth, against known_size on the same boxes, and
the fallback to known_size where no quad is found."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from label_images import BACKGROUND, PAPER, render_label

from edge.camera_model import CameraModel, MountPose
from edge.ranging import KnownSizeRanger, ObjectShape, build_ranger
from edge.ranging.pnp import BLANK, BOX_MISMATCH, NO_IMAGE, OUTSIDE, PnPRanger
from edge.types import Frame

REPO = Path(__file__).resolve().parents[3]
CAMERA = CameraModel.from_yaml(REPO / "config" / "sim_camera.yaml")
LEVEL = MountPose(z_m=0.8)  # level: a plate facing the robot faces the camera's axis
SIZES = {"solid": (0.10, 0.06), "bars": (0.10, 0.06), "qr": (0.08, 0.08)}
YAWS = (0, 15, 30, 45, 60)


def _centre(z_m: float) -> np.ndarray:
    return np.array([0.15 * z_m, -0.05 * z_m, z_m])  # right of and above the axis, in the distorted zone


def _case(kind: str, z_m: float, yaw: float):
    w, h = SIZES[kind]
    scene = render_label(CAMERA, _centre(z_m), yaw, w, h, kind, seed=int(yaw))
    pnp = PnPRanger(CAMERA, w, h, LEVEL).solve(scene.box_xyxy, scene.frame)
    known = KnownSizeRanger(CAMERA, ObjectShape("plate", w, h), LEVEL).estimate(scene.box_xyxy)
    return scene, pnp, known


# (kind, distance, allowed relative range error): 76 px wide at 0.6 m, 38 px at 1.2 m; an EAN's
# guard bars are under half a pixel wide at 1.2 m, so its outer edges are only faintly seen
TOLERANCE = [("solid", 0.6, 0.005), ("solid", 1.2, 0.01), ("qr", 0.6, 0.005), ("qr", 1.2, 0.01),
             ("bars", 0.6, 0.01), ("bars", 1.2, 0.04)]


@pytest.mark.parametrize("kind, z_m, rel", TOLERANCE)
def test_pnp_ranges_turned_labels_and_beats_known_size(kind, z_m, rel):
    errs_pnp, errs_known, within_2sigma = [], [], 0
    for yaw in YAWS:
        scene, out, known = _case(kind, z_m, yaw)
        truth = float(np.linalg.norm(scene.centre_cam_m))
        assert out.fallback is None and out.result.method == "pnp" and out.result.ok, (yaw, out.fallback)
        err = out.result.range_m - truth
        assert abs(err) <= rel * truth, (yaw, err)
        errs_pnp.append(abs(err))
        errs_known.append(abs(known.range_m - truth))
        within_2sigma += abs(err) <= 2 * out.result.sigma_m
        assert abs(err) <= 4 * out.result.sigma_m, (yaw, err, out.result.sigma_m)
        if yaw >= 45:  # turned: known_size's plate model is off, the corners are not
            assert abs(err) <= 0.5 * errs_known[-1], (yaw, err, errs_known[-1])
    # the bar: PnP's error at most half of known_size's on labels turned 0-60 deg
    assert np.mean(errs_pnp) <= 0.5 * np.mean(errs_known), (errs_pnp, errs_known)
    assert within_2sigma >= 4


def test_the_pose_gives_the_label_centre_and_its_turn():
    for yaw in (20, 40, 60):
        scene, out, _ = _case("qr", 0.6, yaw)
        np.testing.assert_allclose(out.pose.tvec, scene.centre_cam_m, atol=0.003)
        cos = float(np.dot(out.pose.normal_cam, scene.normal_cam))
        assert math.degrees(math.acos(min(1.0, cos))) < 3.0, yaw
        assert out.pose.reproj_rms_px < 0.5


def test_a_pinhole_frontal_label_hand_case():
    # f = 500 px: a 0.10 x 0.06 m label 1 m ahead on the axis is 50 x 30 px; its centre is (0, 0, 1)
    cam = CameraModel(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5), (640, 480))
    scene = render_label(cam, (0.0, 0.0, 1.0), 0.0, 0.10, 0.06, "solid", noise=0.0)
    np.testing.assert_allclose(scene.box_xyxy, (294.5, 224.5, 344.5, 254.5), atol=1e-6)
    out = PnPRanger(cam, 0.10, 0.06).solve(scene.box_xyxy, scene.frame)
    np.testing.assert_allclose(out.result.xyz_cam_m, (0.0, 0.0, 1.0), atol=0.003)
    np.testing.assert_allclose(out.pose.corners_px, [[294.5, 224.5], [344.5, 224.5], [344.5, 254.5], [294.5, 254.5]],
                               atol=0.15)


def test_a_blank_box_falls_back_to_known_size_and_says_so():
    frame = Frame(np.full((480, 640, 3), PAPER, np.uint8), 0, 0)
    box = np.array([300.0, 200.0, 350.0, 230.0])
    ranger = PnPRanger(CAMERA, 0.10, 0.06, LEVEL)
    out = ranger.solve(box, frame)
    expected = KnownSizeRanger(CAMERA, ObjectShape("plate", 0.10, 0.06), LEVEL).estimate(box)
    assert out.fallback == BLANK and out.pose is None
    assert out.result.method == "known_size" and out.result == expected
    # without an image there are no corners to find
    assert ranger.solve(box).fallback == NO_IMAGE and ranger.estimate(box).method == "known_size"


@pytest.mark.parametrize("yaw", [30, 45, 60, -50])
def test_without_corners_a_turned_label_is_ranged_as_a_turned_plate(yaw):
    # No image, so no corners: the box alone is narrower than the facing plate's, so the fallback
    # fits the plate turned about its vertical (4 box edges, 4 unknowns); known_size's facing
    # plate takes the narrow box for a far label. The box comes from the densely sampled outline
    # through the lens (label_images), not from the ranger's model.
    w, h = SIZES["solid"]
    for z_m in (0.6, 1.2):
        scene = render_label(CAMERA, _centre(z_m), yaw, w, h, "solid", noise=0.0)
        truth = float(np.linalg.norm(scene.centre_cam_m))
        out = PnPRanger(CAMERA, w, h, LEVEL, sigma_px=0.5, size_sigma_rel=0.0).solve(scene.box_xyxy)
        known = KnownSizeRanger(CAMERA, ObjectShape("plate", w, h), LEVEL, sigma_px=0.5).estimate(scene.box_xyxy)
        assert out.fallback == NO_IMAGE and out.result.method == "known_size" and out.result.ok
        err = out.result.range_m - truth
        assert abs(err) <= 0.01 * truth, (yaw, z_m, err)
        assert abs(known.range_m - truth) >= 0.03 * truth, (yaw, z_m, known.range_m - truth)
        assert abs(err) <= 2 * out.result.sigma_m, (yaw, z_m, err, out.result.sigma_m)
        assert out.result.sigma_frame_m <= out.result.sigma_m


@pytest.mark.parametrize("centre, yaw", [((-0.30, 0.15, 0.5), 45), ((-0.20, 0.0, 0.5), -45), ((0.25, -0.1, 0.7), 60)])
def test_a_turned_label_off_the_axis_keeps_each_pose_its_box_allows_in_its_sigma(centre, yaw):
    # Far from the optical axis one box fits the plate at two turns that are not mirror images:
    # the range is their mean and the sigma (with no size spread) covers the true one
    w, h = SIZES["solid"]
    scene = render_label(CAMERA, centre, yaw, w, h, "solid", noise=0.0)
    truth = float(np.linalg.norm(scene.centre_cam_m))
    out = PnPRanger(CAMERA, w, h, LEVEL, sigma_px=0.5, size_sigma_rel=0.0).solve(scene.box_xyxy).result
    assert out.ok and abs(out.range_m - truth) <= 0.05 * truth
    assert abs(out.range_m - truth) <= 1.2 * out.sigma_m, (out.range_m, truth, out.sigma_m)


def test_a_label_cut_by_the_image_border_is_not_fitted_turned():
    # a facing label a third outside the left border: its box is narrow because it is cut, not
    # turned; four unknowns need four edges, so the fallback's own plan (the cut edge left out)
    # stands, and it ranges the label exactly
    w, h = SIZES["solid"]
    scene = render_label(CAMERA, (-0.21, 0.0, 0.3), 0.0, w, h, "solid", noise=0.0)
    box = np.array(scene.box_xyxy)
    assert box[0] < -10.0  # a third of it lies outside the image
    box[0] = -0.5  # the border cuts it
    truth = float(np.linalg.norm(scene.centre_cam_m))
    out = PnPRanger(CAMERA, w, h, LEVEL, sigma_px=0.5).solve(box).result
    known = KnownSizeRanger(CAMERA, ObjectShape("plate", w, h), LEVEL, sigma_px=0.5).estimate(box)
    assert out == known and abs(out.range_m - truth) <= 0.002 * truth


def test_a_box_narrower_than_the_facing_plate_only_by_noise_keeps_the_facing_fit():
    # 30 deg at 1.2 m: the box is 9 % narrower than the facing plate's, within 2 sigma of edges
    # 2 px noisy on a 35 x 24 px box, so the facing plate's range stands; 0.5 px edges tell the turn
    w, h = SIZES["solid"]
    scene = render_label(CAMERA, _centre(1.2), 30, w, h, "solid", noise=0.0)
    truth = float(np.linalg.norm(scene.centre_cam_m))
    for sigma_px, turned in ((2.0, False), (0.5, True)):
        out = PnPRanger(CAMERA, w, h, LEVEL, sigma_px=sigma_px).solve(scene.box_xyxy).result
        known = KnownSizeRanger(CAMERA, ObjectShape("plate", w, h), LEVEL, sigma_px=sigma_px).estimate(scene.box_xyxy)
        assert (out != known) == turned
        assert (abs(out.range_m - truth) <= 0.01 * truth) == turned, (sigma_px, out.range_m, truth)


def test_a_box_outside_the_image_falls_back_without_an_error():
    frame = Frame(np.full((480, 640, 3), PAPER, np.uint8), 0, 0)
    ranger = PnPRanger(CAMERA, 0.10, 0.06, LEVEL)
    boxes = np.array([[700.0, 100.0, 760.0, 140.0], [-100.0, -80.0, -40.0, -40.0], [100.0, 500.0, 160.0, 560.0]])
    for box in boxes:
        out = ranger.solve(box, frame)
        assert out.fallback == OUTSIDE and out.result.method == "known_size"
    assert [r.method for r in ranger.estimate_many(boxes, frame)] == ["known_size"] * 3


def test_estimate_many_is_estimate_box_by_box():
    w, h = SIZES["solid"]
    a = render_label(CAMERA, (-0.3, 0.0, 1.0), 30, w, h, "solid", noise=0.0)
    b = render_label(CAMERA, (0.25, 0.05, 0.8), -40, w, h, "solid", noise=0.0)
    img = np.where(a.frame.image != BACKGROUND, a.frame.image, b.frame.image)
    frame = Frame(img, 0, 0)
    boxes = np.array([a.box_xyxy, b.box_xyxy, [500.0, 400.0, 540.0, 430.0]])
    ranger = PnPRanger(CAMERA, w, h, LEVEL)
    many = ranger.estimate_many(boxes, frame)
    assert [r.method for r in many] == ["pnp", "pnp", "known_size"]
    assert many == [ranger.estimate(bx, frame) for bx in boxes]
    for r, s in zip(many, (a, b)):
        assert r.range_m == pytest.approx(np.linalg.norm(s.centre_cam_m), rel=0.005)


def test_the_config_entry_builds_the_ranger():
    from edge.config import parse_config

    cfg = parse_config({"source": {"url": "/dev/video0"}, "camera": {"intrinsics": "/robot/cam.yaml"},
                        "ranging": {"label": {"method": "pnp", "width_m": 0.1, "height_m": 0.06, "size_sigma_rel": 0.01}}},
                       source="robot.yaml", base_dir=Path("/robot"), check_files=False)
    ranger = build_ranger(cfg.ranging["label"], CAMERA, LEVEL)
    assert isinstance(ranger, PnPRanger) and (ranger.width_m, ranger.height_m, ranger.size_sigma_rel) == (0.1, 0.06, 0.01)


def test_a_label_turned_a_quarter_in_its_plane_is_still_ranged():
    # a 0.10 x 0.06 label stuck on sideways: its image is a 0.06 wide, 0.10 tall rectangle
    scene = render_label(CAMERA, _centre(0.6), 30, 0.06, 0.10, "solid", seed=3)
    out = PnPRanger(CAMERA, 0.10, 0.06, LEVEL).solve(scene.box_xyxy, scene.frame)
    assert out.fallback is None
    assert out.result.range_m == pytest.approx(np.linalg.norm(scene.centre_cam_m), rel=0.005)


def test_a_box_much_larger_than_the_printed_quad_falls_back():
    # a detection box 25 % wider than the code region: the quad found does not fill it
    scene = render_label(CAMERA, _centre(0.6), 0, 0.10, 0.06, "solid", seed=4)
    x1, y1, x2, y2 = scene.box_xyxy
    loose = np.array([x1 - 0.125 * (x2 - x1), y1, x2 + 0.125 * (x2 - x1), y2])
    out = PnPRanger(CAMERA, 0.10, 0.06, LEVEL).solve(loose, scene.frame)
    assert out.fallback == BOX_MISMATCH and out.result.method == "known_size"


def _qr_scene(roll: float, yaw: float, z_m: float = 0.6):
    # a real QR symbol (OpenCV's encoder) with a narrow quiet zone, over a dark background: turned
    # in the image, the corners of its upright box hold the background, which the ink blob joins
    return render_label(CAMERA, _centre(z_m), yaw, 0.08, 0.08, "qr_code", sticker=0.12, roll_deg=roll,
                        background=45.0, seed=int(roll + yaw))


@pytest.mark.parametrize("roll", [30, 40, 45])  # from 25 deg on the ink blob's quad gives no pose here
def test_a_qr_code_turned_in_the_image_over_a_dark_background_is_found_by_its_symbol(roll):
    for yaw in (0, 30, 50):
        scene = _qr_scene(roll, yaw)
        truth = float(np.linalg.norm(scene.centre_cam_m))
        out = PnPRanger(CAMERA, 0.08, 0.08, LEVEL).solve(scene.box_xyxy, scene.frame)
        known = KnownSizeRanger(CAMERA, ObjectShape("plate", 0.08, 0.08), LEVEL).estimate(scene.box_xyxy)
        assert out.fallback is None and out.result.method == "pnp", (roll, yaw, out.fallback)
        err = out.result.range_m - truth
        assert abs(err) <= 0.006 * truth, (roll, yaw, err)
        assert abs(err) <= 2 * out.result.sigma_m
        if yaw == 0:  # the rolled plate's upright box is larger than the facing plate's: known_size ranges it short
            assert known.range_m < 0.9 * truth, (roll, known.range_m, truth)


def test_a_qr_code_in_a_box_padded_by_its_quiet_zone_is_still_ranged_by_its_corners():
    # a detector trained on boxes drawn around the quiet zone gives a box larger than the symbol;
    # the symbol's three finder patterns make its quad whole, so the padding is not a missing part
    scene = _qr_scene(0, 30)
    truth = float(np.linalg.norm(scene.centre_cam_m))
    x1, y1, x2, y2 = scene.box_xyxy
    pad = 0.12 * np.array([-(x2 - x1), -(y2 - y1), x2 - x1, y2 - y1])
    out = PnPRanger(CAMERA, 0.08, 0.08, LEVEL).solve(scene.box_xyxy + pad, scene.frame)
    assert out.fallback is None and out.result.range_m == pytest.approx(truth, rel=0.006)
    # a box two and a half times the symbol's is another object's: the corners are not taken
    far = 0.75 * np.array([-(x2 - x1), -(y2 - y1), x2 - x1, y2 - y1])
    out = PnPRanger(CAMERA, 0.08, 0.08, LEVEL).solve(scene.box_xyxy + far, scene.frame)
    assert out.fallback == BOX_MISMATCH and out.result.method == "known_size"
