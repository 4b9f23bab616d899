"""The per-frame part of sigma (``sigma_frame_m``): the share of a range's uncertainty that is new
in every frame (box-edge pixel noise), apart from what stays with an object (its size against the
class's, the mount's spread), which the track filter must not average away."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.config import parse_config
from edge.ranging import build_ranger
from edge.ranging.fusion import fuse_results
from edge.types import RangeResult

F, CX, CY = 500.0, 320.0, 240.0
CAMERA = CameraModel(np.array([[F, 0, CX], [0, F, CY], [0, 0, 1]]), np.zeros(0), (640, 480))
H = 1.0


def _ranger(entry: dict):
    cfg = parse_config({"source": {"url": "/dev/video0"},
                        "camera": {"intrinsics": "/robot/cam.yaml", "mount": {"z_m": H}},
                        "ranging": {"box": entry}}, source="robot.yaml", base_dir=Path("/robot"), check_files=False)
    return build_ranger(cfg.ranging["box"], CAMERA, cfg.camera.mount.to_pose())


def test_known_size_frame_part_is_the_pixel_term_only():
    z, w = 4.0, 0.3
    half = F * w / z / 2
    box = np.array([CX - half, CY - half, CX + half, CY + half])
    entry = {"method": "known_size", "width_m": w, "height_m": w, "facing": "camera"}
    exact = _ranger({**entry, "size_sigma_rel": 0.0}).estimate(box)
    spread = _ranger({**entry, "size_sigma_rel": 0.1}).estimate(box)
    # without a size spread everything is pixel noise; with one, the pixel part is unchanged and
    # the rest is the size spread times the range
    assert exact.sigma_frame_m == pytest.approx(exact.sigma_m)
    assert spread.sigma_frame_m == pytest.approx(exact.sigma_m)
    assert math.sqrt(spread.sigma_m**2 - spread.sigma_frame_m**2) == pytest.approx(0.1 * spread.range_m, rel=1e-3)


def test_ground_plane_frame_part_leaves_out_the_mount_spread():
    d = 5.0
    v = CY + F * H / d
    box = np.array([CX - 20, v - 40, CX + 20, v])
    quiet = _ranger({"method": "ground_plane", "pitch_sigma_deg": 0.0, "roll_sigma_deg": 0.0,
                     "height_sigma_m": 0.0}).estimate(box)
    moving = _ranger({"method": "ground_plane", "pitch_sigma_deg": 1.0, "height_sigma_m": 0.03}).estimate(box)
    assert quiet.sigma_frame_m == pytest.approx(quiet.sigma_m)
    assert moving.sigma_frame_m == pytest.approx(quiet.sigma_m, rel=1e-6)
    # the pitch term alone at 5 m from 1 m up is about d^2/h * 1 deg = 0.44 m: far above the pixel part
    assert moving.sigma_m > 5 * moving.sigma_frame_m


def test_fusion_frame_part_is_the_weighted_sum_of_the_inputs_frame_parts():
    a = RangeResult("known_size", "ok", (0.0, 0.0, 4.0), 0.2, sigma_frame_m=0.05)
    b = RangeResult("ground_plane", "ok", (0.0, 0.0, 4.1), 0.4, sigma_frame_m=0.1)
    fused = fuse_results([a, b])
    wa, wb = 1 / 0.2**2, 1 / 0.4**2
    wa, wb = wa / (wa + wb), wb / (wa + wb)  # 0.8, 0.2
    assert fused.sigma_m == pytest.approx(1 / math.sqrt(1 / 0.2**2 + 1 / 0.4**2))
    assert fused.sigma_frame_m == pytest.approx(math.sqrt((wa * 0.05) ** 2 + (wb * 0.1) ** 2))
    # an input without a split counts whole as per-frame
    c = RangeResult("ground_plane", "ok", (0.0, 0.0, 4.1), 0.4)
    assert fuse_results([a, c]).sigma_frame_m == pytest.approx(math.sqrt((wa * 0.05) ** 2 + (wb * 0.4) ** 2))
