"""The error-model settings of a ranging entry (``size_sigma_rel``, ``pitch_sigma_deg``,
``height_sigma_m``, ``max_range_m``) reach the rangers: setting one in a config changes the result
as the geometry of a level pinhole camera says."""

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
    base = _ranger(entry).estimate(box)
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


def test_pitch_and_height_sigma_add_the_mount_uncertainty():
    d = 6.0
    box = _floor_box(d)
    phi = math.atan2(H, d)  # the contact ray's angle below the horizon
    r = H / math.sin(phi)
    quiet = _ranger({"method": "ground_plane", "pitch_sigma_deg": 0.0}).estimate(box)
    pitch = _ranger({"method": "ground_plane", "pitch_sigma_deg": 0.5}).estimate(box)
    height = _ranger({"method": "ground_plane", "pitch_sigma_deg": 0.0, "height_sigma_m": 0.02}).estimate(box)
    # dR/dphi = h·cos(phi)/sin²(phi); dR/dh = 1/sin(phi)
    want_pitch = H * math.cos(phi) / math.sin(phi) ** 2 * math.radians(0.5)
    want_height = 0.02 / math.sin(phi)
    assert quiet.range_m == pytest.approx(r, rel=1e-3)
    assert math.sqrt(pitch.sigma_m ** 2 - quiet.sigma_m ** 2) == pytest.approx(want_pitch, rel=0.05)
    assert math.sqrt(height.sigma_m ** 2 - quiet.sigma_m ** 2) == pytest.approx(want_height, rel=0.05)


@pytest.mark.parametrize("key, value", [("size_sigma_rel", -0.1), ("pitch_sigma_deg", -1.0),
                                        ("height_sigma_m", -0.01), ("max_range_m", 0.0)])
def test_the_settings_are_validated(key, value):
    with pytest.raises(ConfigError, match=f"ranging.box.{key}: "):
        _ranger({"method": "ground_plane", key: value})
