"""The error-model settings of a ranging entry (``size_sigma_rel``, ``pitch_sigma_deg``,
``roll_sigma_deg``, ``height_sigma_m``, ``max_range_m``, and ``camera.stereo.calibration_sigma_rel``)
reach the rangers: setting one in a config changes the result as the geometry of a level pinhole
camera says."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.config import parse_config
from edge.errors import ConfigError
from edge.ranging import build_ranger

F, CX, CY = 500.0, 320.0, 240.0
CAMERA = CameraModel(np.array([[F, 0, CX], [0, F, CY], [0, 0, 1]]), np.zeros(0), (640, 480))
H = 1.0  # camera height above the floor, level (pitch 0)


def _ranger(entry: dict):
    cfg = parse_config({"source": {"url": "/dev/video0"},
                        "camera": {"intrinsics": "/robot/cam.yaml", "mount": {"z_m": H}},
                        "ranging": {"box": entry}}, source="robot.yaml", base_dir=Path("/robot"), check_files=False)
    return build_ranger(cfg.ranging["box"], CAMERA, cfg.camera.mount.to_pose())


def _floor_box(d_m: float) -> np.ndarray:
    """A box whose bottom-centre pixel is the floor point d_m ahead (on the optical axis' column)."""
    v = CY + F * H / d_m
    return np.array([CX - 20, v - 40, CX + 20, v])


def test_size_sigma_rel_adds_the_relative_size_spread_in_quadrature():
    z, w = 4.0, 0.3  # a plate 0.3 m wide, square to the line of sight, 4 m ahead
    half = F * w / z / 2
    box = np.array([CX - half, CY - half, CX + half, CY + half])
    entry = {"method": "known_size", "width_m": w, "height_m": w, "facing": "camera"}
    base = _ranger({**entry, "size_sigma_rel": 0.0}).estimate(box)
    spread = _ranger({**entry, "size_sigma_rel": 0.05}).estimate(box)
    assert base.ok and spread.ok and base.range_m == pytest.approx(z, rel=1e-3)
    assert spread.range_m == pytest.approx(base.range_m)
    assert spread.sigma_m == pytest.approx(math.hypot(base.sigma_m, 0.05 * base.range_m), rel=1e-3)


def test_max_range_m_bounds_the_floor_contact():
    box = _floor_box(10.0)
    near_enough = _ranger({"method": "ground_plane"}).estimate(box)
    assert near_enough.ok and near_enough.range_m == pytest.approx(math.hypot(10.0, H), rel=1e-3)
    too_far = _ranger({"method": "ground_plane", "max_range_m": 8.0}).estimate(box)
    assert too_far.status == "above_horizon" and too_far.xyz_cam_m is None


QUIET = {"method": "ground_plane", "pitch_sigma_deg": 0.0, "roll_sigma_deg": 0.0, "height_sigma_m": 0.0}


def test_pitch_and_height_sigma_add_the_mount_uncertainty():
    d = 6.0
    box = _floor_box(d)
    phi = math.atan2(H, d)  # the contact ray's angle below the horizon
    r = H / math.sin(phi)
    quiet = _ranger(QUIET).estimate(box)
    pitch = _ranger({**QUIET, "pitch_sigma_deg": 0.5}).estimate(box)
    height = _ranger({**QUIET, "height_sigma_m": 0.02}).estimate(box)
    # the range evaluated at pitch +-0.5 deg (R = h/sin(phi)) and at height +-2 cm (R ∝ h)
    s = math.radians(0.5)
    want_pitch = (H / math.sin(phi - s) - H / math.sin(phi + s)) / 2
    want_height = 0.02 / math.sin(phi)
    assert quiet.range_m == pytest.approx(r, rel=1e-3)
    assert math.sqrt(pitch.sigma_m ** 2 - quiet.sigma_m ** 2) == pytest.approx(want_pitch, rel=1e-3)
    assert math.sqrt(height.sigma_m ** 2 - quiet.sigma_m ** 2) == pytest.approx(want_height, rel=1e-3)


def test_roll_sigma_adds_the_roll_spread_off_the_image_centre():
    # a floor point 1.5 m to the right, 5 m ahead: its ray r = (1.5, H, 5)/5. Rolled by rho about
    # the optical axis the floor's up normal in the camera is (±sin rho, -cos rho, 0), and the ray
    # meets it at t = H/(-n·r): R(rho) = |r|·H/(cos(rho)·r_y ∓ sin(rho)·r_x).
    x, d, rho = 1.5, 5.0, math.radians(1.0)
    u, v = CX + F * x / d, CY + F * H / d
    box = np.array([u - 20, v - 40, u + 20, v])
    ray = np.array([x / d, H / d, 1.0])
    r_pm = [np.linalg.norm(ray) * H / (math.cos(rho) * ray[1] + sgn * math.sin(rho) * ray[0]) for sgn in (1, -1)]
    quiet = _ranger(QUIET).estimate(box)
    roll = _ranger({**QUIET, "roll_sigma_deg": 1.0}).estimate(box)
    assert quiet.range_m == pytest.approx(np.linalg.norm(ray) * H / ray[1], rel=1e-6)
    assert math.sqrt(roll.sigma_m ** 2 - quiet.sigma_m ** 2) == pytest.approx(abs(r_pm[0] - r_pm[1]) / 2, rel=1e-3)
    # on the image's centre column roll moves the range only to second order: (R(+) - R(-))/2 = 0
    centre = _ranger({**QUIET, "roll_sigma_deg": 1.0}).estimate(_floor_box(d))
    assert centre.sigma_m == pytest.approx(_ranger(QUIET).estimate(_floor_box(d)).sigma_m, rel=1e-9)


def test_the_defaults_are_a_moving_robots():
    entry = parse_config({"source": {"url": "/dev/video0"}, "camera": {"intrinsics": "/robot/cam.yaml", "mount": {"z_m": H}},
                          "ranging": {"box": {"method": "ground_plane"}}}, source="robot.yaml", base_dir=Path("/robot"),
                         check_files=False).ranging["box"]
    assert (entry.pitch_sigma_deg, entry.roll_sigma_deg, entry.height_sigma_m, entry.size_sigma_rel) == (1.0, 1.0, 0.03, 0.05)


@pytest.mark.parametrize("key, value", [("size_sigma_rel", -0.1), ("pitch_sigma_deg", -1.0), ("roll_sigma_deg", -0.5),
                                        ("height_sigma_m", -0.01), ("max_range_m", 0.0)])
def test_the_settings_are_validated(key, value):
    with pytest.raises(ConfigError, match=f"ranging.box.{key}: "):
        _ranger({"method": "ground_plane", key: value})


def test_the_stereo_calibration_spread_is_validated_and_reaches_the_ranger():
    from edge.ranging.stereo import build_stereo_ranger

    def stereo(cal):
        return parse_config({"source": {"url": "/dev/video0"},
                             "camera": {"intrinsics": "/robot/cam.yaml", "mount": {"z_m": H},
                                        "stereo": {"rectified": True, "baseline_m": 0.06, "calibration_sigma_rel": cal}},
                             "ranging": {"box": {"method": "stereo"}}}, source="robot.yaml", base_dir=Path("/robot"),
                            check_files=False)

    cfg = stereo(0.01)
    ranger = build_stereo_ranger(cfg.ranging["box"], CAMERA, None, cfg.camera.stereo)
    assert ranger.calibration_sigma_rel == 0.01
    with pytest.raises(ConfigError, match="camera.stereo.calibration_sigma_rel: "):
        stereo(-0.01)
