"""Pre-rendering simulator images into a YOLO folder (labels, ignore boxes, sizes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from detectors.datasets import load_yolo_folder
from detectors.training.render_synth import HELDOUT_SEED_START, main, render
from sim import training_sample_with_ignore

SIZE_WH = (320, 240)


def test_render_writes_what_training_sample_gives(tmp_path: Path) -> None:
    out = tmp_path / "synth"
    assert render(out, 3, 5, size_wh=SIZE_WH) == 2
    items = load_yolo_folder(out, num_classes=3)
    assert [it.path.name for it in items] == ["0000003.jpg", "0000004.jpg"]
    assert (out / "sizes.txt").read_text().split() == ["0000003", "320", "240", "0000004", "320", "240"]
    for seed, it in zip((3, 4), items):
        _, xyxy, cls, ig_xyxy, ig_cls = training_sample_with_ignore(seed, size_wh=SIZE_WH)
        # the simulator's boxes are in pixel centres (clipped to -0.5 .. size - 0.5), the file's
        # in pixel edges: half a pixel more, inside 0 .. size
        xyxy, ig_xyxy = xyxy + 0.5, ig_xyxy + 0.5
        assert (xyxy >= 0).all() and (xyxy <= np.array(SIZE_WH * 2)).all()
        np.testing.assert_allclose(it.xyxy, xyxy, atol=1e-3)  # 6 decimals of a normalised coordinate
        assert it.class_id.tolist() == cls.tolist()
        np.testing.assert_allclose(it.ignore_xyxy, ig_xyxy, atol=1e-3)
        assert it.ignore_class_id.tolist() == ig_cls.tolist()
    # resumable: nothing to do, and a folder without an ignore file gets its image re-rendered
    assert render(out, 3, 5, size_wh=SIZE_WH) == 0
    (out / "ignore" / "0000004.txt").unlink()
    assert render(out, 3, 5, size_wh=SIZE_WH) == 1
    assert (out / "ignore" / "0000004.txt").is_file()
    assert len((out / "sizes.txt").read_text().splitlines()) == 2


def test_heldout_seeds_need_the_flag(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="held out"):
        render(tmp_path / "x", HELDOUT_SEED_START, HELDOUT_SEED_START + 1, size_wh=SIZE_WH)
    assert main(["--out", str(tmp_path / "h"), "--seeds", str(HELDOUT_SEED_START), str(HELDOUT_SEED_START + 1),
                 "--heldout"]) == 0
    assert (tmp_path / "h" / "ignore" / f"{HELDOUT_SEED_START:07d}.txt").is_file()
