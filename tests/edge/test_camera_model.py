import math

import numpy as np
import pytest

from edge.camera_model import CameraModel, MountPose
from edge.errors import CalibrationError


@pytest.mark.parametrize(
    "mount, xyz_cam, expected_robot",
    [
        # Level camera 1 m up: forward, right and down map to +x, -y, -z of the robot.
        (MountPose(z_m=1.0), (0, 0, 2), (2, 0, 1)),
        (MountPose(z_m=1.0), (0.5, 0, 0), (0, -0.5, 1)),
        (MountPose(z_m=1.0), (0, 0.25, 0), (0, 0, 0.75)),
        # Pitched down 30 deg: the optical axis drops by sin(30) per metre.
        (MountPose(z_m=1.0, pitch_deg=30), (0, 0, 2), (2 * math.cos(math.radians(30)), 0, 1 - 2 * 0.5)),
        # Yawed left 90 deg: the optical axis points along robot +y.
        (MountPose(x_m=0.2, yaw_deg=90), (0, 0, 1), (0.2, 1, 0)),
        # Rolled 90 deg (image turned clockwise seen from behind): camera x (right) points down.
        (MountPose(z_m=1.0, roll_deg=90), (1, 0, 0), (0, 0, 0)),
    ],
)
def test_mount_pose_cam_to_robot(mount, xyz_cam, expected_robot):
    got = mount.cam_to_robot(np.array(xyz_cam, float))
    np.testing.assert_allclose(got, expected_robot, atol=1e-12)
    np.testing.assert_allclose(mount.robot_to_cam(got), xyz_cam, atol=1e-12)


def test_floor_plane_in_camera_frame():
    mount = MountPose(z_m=1.3, pitch_deg=20, roll_deg=3)
    n, d = mount.floor_in_cam()
    floor_robot = np.array([[1, 0, 0], [3, 1, -0], [2, -2, 0]], float)
    pc = mount.robot_to_cam(floor_robot)
    np.testing.assert_allclose(pc @ n, d, atol=1e-12)
    assert d == pytest.approx(-1.3)


def test_scaled_to_keeps_rays():
    cam = CameraModel.from_fov(640, 480, 70, [-0.2, 0.05, 0, 0, 0])
    half = cam.scaled_to(320, 240)
    assert half.fx == pytest.approx(cam.fx / 2)
    # A pixel corner maps to the same ray: source pixel x maps to (x + 0.5) * s - 0.5.
    uv = np.array([[100.0, 50.0], [600.0, 400.0]])
    uv_half = (uv + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(cam.pixel_to_ray(uv), half.pixel_to_ray(uv_half), atol=1e-12)
    with pytest.raises(CalibrationError, match="aspect"):
        cam.scaled_to(640, 360)


def test_undistort_inverts_strong_distortion_everywhere():
    cam = CameraModel.from_fov(640, 480, 70, [-0.28, 0.08, 0.001, -0.0015, 0.0])
    u, v = np.meshgrid(np.linspace(0, 639, 17), np.linspace(0, 479, 13))
    uv = np.column_stack([u.ravel(), v.ravel()])
    xy = cam.undistort_normalized(uv)
    np.testing.assert_allclose(cam.distort_normalized(xy), uv, atol=1e-8)


def test_pinhole_ray_by_hand():
    cam = CameraModel(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5), (640, 480))
    ray = cam.pixel_to_ray(np.array([[820.0, 240.0]]))[0]  # one focal length right: 45 degrees
    np.testing.assert_allclose(ray, [math.sqrt(0.5), 0, math.sqrt(0.5)], atol=1e-12)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("image_size_wh: [640, 480]\ncamera_matrix: [[1, 0], [0, 1]]\ndist_coeffs: []\n", "3x3"),
        ("camera_matrix: [[500, 0, 320], [0, 500, 240], [0, 0, 1]]\n", "image_size_wh"),
        ("image_size_wh: [640, 480]\ncamera_matrix: [[500, 0, 320], [0, 500, 240], [0, 0, 1]]\ndist_coeffs: [1, 2, 3]\n", "dist_coeffs"),
        ("[1, 2\n", "YAML"),
    ],
)
def test_bad_calibration_files_name_the_file(tmp_path, text, fragment):
    p = tmp_path / "cam.yaml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=fragment) as exc:
        CameraModel.from_yaml(p)
    assert str(p) in str(exc.value)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        CameraModel.from_yaml(tmp_path / "nope.yaml")


def test_yaml_round_trip(tmp_path):
    import yaml

    cam = CameraModel.from_fov(640, 480, 60, [-0.1, 0.01, 0, 0, 0])
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(cam.to_dict()))
    back = CameraModel.from_yaml(p)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert back.image_size_wh == (640, 480)


def test_undistort_says_unknown_where_the_lens_model_folds_over():
    # With this strong barrel model the radial map peaks below the image corners' radius: those
    # pixels have no preimage, and must come back as NaN, never as a wrong ray.
    cam = CameraModel.from_fov(640, 480, 80, [-0.32, 0.12, 0.0, 0.0, -0.02])
    xy = cam.undistort_normalized(np.array([[0.0, 0.0], [320.0, 240.0]]))
    assert np.all(np.isnan(xy[0]))
    np.testing.assert_allclose(cam.distort_normalized(xy[1:]), [[320.0, 240.0]], atol=1e-8)


def test_an_image_given_as_the_calibration_says_what_is_expected(tmp_path):
    import cv2

    photo = tmp_path / "left01.jpg"
    cv2.imwrite(str(photo), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(CalibrationError, match="not UTF-8 text") as info:
        CameraModel.from_yaml(photo)
    assert str(photo) in str(info.value) and "the YAML file `edge calibrate intrinsics` writes" in str(info.value)
