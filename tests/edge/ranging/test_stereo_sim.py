"""ROI stereo on simulated greenhouse pairs (6 cm baseline, 640x480, 70 degree lens): tomato
centre range against the simulator's truth (sphere centre, like known_size reports)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import default_mount, make_scene
from edge.camera_model import CameraModel
from edge.ranging.outline import ObjectShape
from edge.ranging.stereo import StereoRanger
from edge.types import Frame

BASELINE_M = 0.06
SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def tomato_errors():
    cam = CameraModel.from_fov(640, 480, 70.0)
    ranger = StereoRanger(cam, BASELINE_M, shape=ObjectShape("sphere", width_m=0.075))
    rows = []
    for seed in SEEDS:
        scene = make_scene("greenhouse", seed, cam, default_mount("greenhouse"))
        left, right, _, truths = scene.render_stereo(BASELINE_M)
        frame = Frame(left, 0, seed, right=right)
        for t in truths:
            if t.class_name != "tomato" or t.box_xyxy is None or t.visible_fraction < 0.7:
                continue
            true_range = float(np.linalg.norm(t.centre_cam_m))
            if not 0.3 <= true_range <= 1.5:
                continue
            res = ranger.estimate(np.array(t.box_xyxy), frame)
            rows.append((true_range, res.range_m / true_range - 1.0 if res.ok else np.nan, res.status))
    return rows


def _figures(rows):
    rel = np.array([r[1] for r in rows])
    ok = np.isfinite(rel)
    return rel, ok, float(np.median(np.abs(rel[ok])))


def test_tomato_centre_range_regression_guard(tomato_errors):
    rel, ok, med = _figures(tomato_errors)
    print(f"\n{rel.size} tomatoes at 0.3-1.5 m, {ok.mean():.0%} ranged: median |range error| {med:.2%}, "
          f"signed {np.median(rel[ok]):+.2%}, 90th percentile {np.percentile(np.abs(rel[ok]), 90):.2%}")
    assert rel.size >= 40
    assert ok.mean() >= 0.85
    assert med <= 0.015


@pytest.mark.xfail(strict=True, reason="issue 5 target not met yet: ~1.1 % median with a +0.9 % bias on the sim's smooth tomatoes")
def test_tomato_centre_range_within_one_percent(tomato_errors):
    _, _, med = _figures(tomato_errors)
    assert med <= 0.01


def test_failures_are_border_or_no_disparity(tomato_errors):
    assert {r[2] for r in tomato_errors if not np.isfinite(r[1])} <= {"box_at_border", "no_valid_disparity"}
