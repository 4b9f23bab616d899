"""Stereo assembled from a config: a sim:// stereo source, the stereo method picked per class,
rangers on the rectified (distortion-free) camera; checked against the simulator's truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.app import RangerCache, build_source, camera_from_config, mount_from_config, ranging_camera, stereo_from_config
from edge.config import parse_config
from edge.pipeline import Pipeline
from edge.types import Detections
from tests.fakes import NAMES, RecordingLink, ScriptedDetector, dets

REPO = Path(__file__).resolve().parents[2]


class NullEncoder:
    def targets(self, *a):
        return b""

    def heartbeat(self, *a):
        return b""


def _config(extra_camera=None):
    data = {
        "source": {"url": "sim://greenhouse?stereo=0.06&fps=0&seed=2"},
        "camera": {"intrinsics": str(REPO / "config" / "sim_camera.yaml"), "mount": {"z_m": 1.0, "pitch_deg": 0}},
        "ranging": {"tomato": {"method": "stereo", "shape": "sphere", "width_m": 0.07}},
    }
    if extra_camera:
        data["camera"].update(extra_camera)
    return parse_config(data, source="stereo.yaml", base_dir=REPO)


def test_sim_stereo_source_is_ranged_by_the_stereo_method_against_truth():
    cfg = _config()
    stereo = stereo_from_config(cfg)
    assert stereo is not None and stereo.context.baseline_m == pytest.approx(0.06) and stereo.rectifier is None
    camera = camera_from_config(cfg)
    rcam = ranging_camera(camera, stereo)
    assert not rcam.has_distortion and np.array_equal(rcam.K, camera.K)  # rectified: no distortion left
    mount = mount_from_config(cfg)
    source = build_source(cfg, camera, mount)
    det = ScriptedDetector(then=Detections.empty(NAMES))  # handed the simulator's truth below
    pipe = Pipeline(source, det, RangerCache(cfg, rcam, mount, stereo), mount, NullEncoder(), RecordingLink(), heartbeat_hz=0)
    errors = []
    with source:
        for _ in range(3):
            frame = source.read(5.0)
            assert frame is not None and frame.right is not None
            truths = [t for t in frame.truth if t.class_name == "tomato" and t.box_xyxy is not None
                      and t.visible_fraction > 0.9 and 0.3 < t.centre_cam_m[2] < 1.5]
            if not truths:
                continue
            det.then = dets([t.box_xyxy for t in truths], [0] * len(truths), conf=1.0)
            res = pipe.process(frame)
            for t in res.targets:
                if t.method == "stereo" and t.status == "ok":
                    truth = min(truths, key=lambda u: abs(u.box_xyxy[0] - t.box_xyxy[0]))
                    errors.append(abs(t.range_m - np.linalg.norm(truth.centre_cam_m)) / np.linalg.norm(truth.centre_cam_m))
    assert len(errors) >= 5
    assert np.median(errors) < 0.02


def test_mono_config_has_no_stereo_and_keeps_the_lens_model():
    data = {"source": {"url": "sim://greenhouse"}, "camera": {"intrinsics": str(REPO / "config" / "sim_camera.yaml")}}
    cfg = parse_config(data, source="mono.yaml", base_dir=REPO)
    assert stereo_from_config(cfg) is None
    cam = camera_from_config(cfg)
    assert ranging_camera(cam, None) is cam and cam.has_distortion


def test_rectified_stereo_config_uses_the_given_baseline():
    cfg = _config({"stereo": {"rectified": True, "baseline_m": 0.12}})
    stereo = stereo_from_config(cfg)
    assert stereo.context.baseline_m == pytest.approx(0.12) and stereo.rectifier is None
