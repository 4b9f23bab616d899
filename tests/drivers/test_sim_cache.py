"""sim:// with cache=1: the second loop replays the first loop's frames and truths."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.sim import SimSource
from edge.camera_model import CameraModel

REPO = Path(__file__).resolve().parents[2]


def _frames(url, n):
    cam = CameraModel.from_yaml(REPO / "config" / "sim_camera.yaml").scaled_to(160, 120)
    src = SimSource(url, cam)
    with src:
        return [src.read(5.0) for _ in range(n)]


def test_cache_replays_the_first_period_exactly():
    frames = _frames("sim://warehouse?fps=0&period=0.2&cache=1", 6)  # 3 frames a period at 15 fps clock
    assert all(f is not None for f in frames)
    for a, b in zip(frames[:3], frames[3:]):
        assert b.image is a.image and b.truth == a.truth  # replayed, not re-rendered
    assert not np.array_equal(frames[0].image, frames[1].image) or frames[0].truth != frames[1].truth
    assert not frames[3].image.flags.writeable


def test_without_cache_each_loop_renders_again():
    frames = _frames("sim://warehouse?fps=0&period=0.2", 4)
    assert frames[3].image is not frames[0].image
    np.testing.assert_array_equal(frames[3].image, frames[0].image)  # same time on the scene clock, same seed
