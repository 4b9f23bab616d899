"""The order of a stereo pair's views, on real pairs: the four Middlebury scenes (rectified) and
the 13 OpenCV chessboard pairs (raw, through the example calibration of that rig), each as given,
swapped, and as one image twice; the simulator's rendered pairs; a blank pair. Then the checks of
`edge measure` and `edge run` that rest on it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from edge import cli
from edge.ranging.pair_check import pair_order_problem
from tests.data_paths import REPO, SHARED_DATA

cv2 = pytest.importorskip("cv2")

MIDDLEBURY = SHARED_DATA / "stereo" / "middlebury-2001-2006"
BOARDS = SHARED_DATA / "calibration" / "opencv-stereo-9x6"
CALIB = REPO / "config" / "examples" / "example-calibration" / "stereo_camera.yaml"


def _middlebury_pairs():
    if not MIDDLEBURY.is_dir():
        pytest.skip(f"real stereo data {MIDDLEBURY} is absent")
    pairs = []
    for scene in sorted(p for p in MIDDLEBURY.iterdir() if p.is_dir()):
        left = sorted(scene.glob("im*L*")) + sorted(scene.glob("im2*"))
        right = sorted(scene.glob("im*R*")) + sorted(scene.glob("im6*"))
        if left and right:
            pairs.append((scene.name, cv2.imread(str(left[0])), cv2.imread(str(right[0]))))
    assert len(pairs) == 4
    return pairs


def test_rectified_real_pairs_as_given_swapped_and_doubled():
    for name, left, right in _middlebury_pairs():
        assert pair_order_problem(left, right) == "ok", name
        assert pair_order_problem(right, left) == "swapped", name
        assert pair_order_problem(left, left.copy()) == "same_image", name


def test_raw_real_pairs_through_their_calibration():
    from edge.ranging.rectify import Rectifier

    if not BOARDS.is_dir():
        pytest.skip(f"real stereo data {BOARDS} is absent")
    rect = Rectifier.from_calibration_yaml(CALIB)
    lefts = sorted(BOARDS.glob("left*.jpg"))
    assert len(lefts) == 13
    for path in lefts:
        left, right = cv2.imread(str(path)), cv2.imread(str(path).replace("left", "right"))
        assert pair_order_problem(left, right, rect.rectify) == "ok", path.name
        assert pair_order_problem(right, left, rect.rectify) == "swapped", path.name
        assert pair_order_problem(left, left, rect.rectify) == "same_image", path.name


def test_rendered_pairs_and_a_blank_pair_are_not_refused():
    from drivers.camera import open_source
    from edge.camera_model import CameraModel

    camera = CameraModel.from_yaml(REPO / "config" / "sim_camera.yaml")
    with open_source("sim://greenhouse?stereo=0.083&seed=3", camera=camera) as src:
        for _ in range(3):
            frame = src.read(10.0)
            assert frame is not None and frame.right is not None
            assert pair_order_problem(frame.image, frame.right) == "ok"
            assert pair_order_problem(frame.right, frame.image) == "swapped"
    blank = np.full((480, 640, 3), 90, np.uint8)
    assert pair_order_problem(blank, blank + 1) is None  # nothing to tell by
    dark = np.zeros((480, 640, 3), np.uint8)  # both cameras in the dark at start: not one image twice
    assert pair_order_problem(dark, dark.copy()) is None


def test_the_run_checks_pairs_until_one_tells_then_keeps_the_verdict():
    # dark pairs at start (a lens cap, exposure still ramping) tell nothing and do not use up the
    # checks; the first pair that tells decides: a swapped rig is refused from then on, with its
    # own fault name; a rig found right is not checked again
    from edge.app import RangerCache, StereoOrderError, StereoSetup
    from edge.camera_model import CameraModel, MountPose
    from edge.config import StereoConfig, parse_config
    from edge.ranging import StereoContext
    from edge.types import Frame

    (_, left, right), *_ = _middlebury_pairs()
    h, w = left.shape[:2]
    cfg = parse_config({"ranging": {}}, base_dir=".")
    setup = StereoSetup(StereoContext(StereoConfig(rectified=True, baseline_m=0.16), 0.16))
    cam = CameraModel.from_fov(w, h, 60.0)
    dark = np.zeros_like(left)
    swapped = RangerCache(cfg, cam, MountPose(), setup)
    for i in range(3):
        assert swapped.prepare(Frame(dark, i, i, right=dark)).image is dark
    with pytest.raises(StereoOrderError, match="look swapped") as info:
        swapped.prepare(Frame(right, 3, 3, right=left))
    assert info.value.fault == "stereo_views"
    with pytest.raises(StereoOrderError):  # every pair from then on, the right way round or not
        swapped.prepare(Frame(left, 4, 4, right=right))
    # and its HEARTBEAT says the ranging is not calibrated
    from edge.pipeline import Pipeline
    from edge.protocol.packets import STATUS_RANGING_CALIBRATED
    from tests.fakes import RecordingLink

    beat = lambda rangers: Pipeline(None, None, rangers, MountPose(), None, RecordingLink(), calibrated=True)  # noqa: E731
    assert not beat(swapped).status_bits(0) & STATUS_RANGING_CALIBRATED
    fine = RangerCache(cfg, cam, MountPose(), setup)
    assert fine.prepare(Frame(left, 0, 0, right=right)).image is left
    assert fine.prepare(Frame(right, 1, 1, right=left)).image is right  # decided: not checked again
    assert beat(fine).status_bits(0) & STATUS_RANGING_CALIBRATED


def _rig(tmp_path, **source):
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(yaml.safe_dump({
        **({"source": source} if source else {}),
        "camera": {"intrinsics": str(CALIB), "stereo": {"calibration": str(CALIB), "rectified": False}},
        "link": {"url": "loop://"},
        "ranging": {"box": {"method": "stereo"}}}))
    return cfg


def test_edge_measure_refuses_a_swapped_or_doubled_pair_naming_it(tmp_path, capsys):
    if not BOARDS.is_dir():
        pytest.skip(f"real stereo data {BOARDS} is absent")
    left, right = str(BOARDS / "left06.jpg"), str(BOARDS / "right06.jpg")
    boxes = json.dumps([{"class": "box", "box_xyxy": [250, 100, 500, 400]}])
    cfg = _rig(tmp_path)
    assert cli.main(["measure", left, "--right", right, "--config", str(cfg), "--boxes", boxes, "--json"]) == 0
    (t,) = json.loads(capsys.readouterr().out.splitlines()[-1])["targets"]
    assert t["status"] == "ok"
    assert cli.main(["measure", right, "--right", left, "--config", str(cfg), "--boxes", boxes]) == 2
    err = capsys.readouterr().err
    assert f"{right} + {left}: the stereo views look swapped" in err
    assert cli.main(["measure", left, "--right", left, "--config", str(cfg), "--boxes", boxes]) == 2
    assert "the two stereo views are the same image" in capsys.readouterr().err


def test_edge_run_stops_at_start_on_swapped_stereo_folders(tmp_path, capsys):
    if not BOARDS.is_dir():
        pytest.skip(f"real stereo data {BOARDS} is absent")
    lefts, rights = tmp_path / "L", tmp_path / "R"
    lefts.mkdir()
    rights.mkdir()
    for i in (6, 7):
        (lefts / f"{i:02d}.jpg").symlink_to(BOARDS / f"left{i:02d}.jpg")
        (rights / f"{i:02d}.jpg").symlink_to(BOARDS / f"right{i:02d}.jpg")
    good = _rig(tmp_path, url=str(lefts), right_url=str(rights))
    assert cli.main(["run", "--config", str(good), "--frames", "2"]) == 0
    capsys.readouterr()
    swapped = _rig(tmp_path, url=str(rights), right_url=str(lefts))
    assert cli.main(["run", "--config", str(swapped), "--frames", "2"]) == 2
    assert "the stereo views look swapped" in capsys.readouterr().err
