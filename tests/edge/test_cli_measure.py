"""`edge measure` end to end through the CLI: simulated photos written to disk, boxes from the
simulator's truth, ranges compared with the truth's 3D positions."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from edge import cli
from edge.camera_model import CameraModel, MountPose
from sim import make_scene

REPO = Path(__file__).resolve().parents[2]
MOUNT = MountPose(z_m=0.9, pitch_deg=5.0)


@pytest.fixture(scope="module")
def camera():
    return CameraModel.from_yaml(REPO / "config" / "sim_camera.yaml")


def _write_config(tmp_path, ranging, extra_camera=None, names=("tomato", "label", "box")):
    cam = {"intrinsics": str(REPO / "config" / "sim_camera.yaml"),
           "mount": {"z_m": MOUNT.z_m, "pitch_deg": MOUNT.pitch_deg}}
    cam.update(extra_camera or {})
    cfg = {"source": {"url": "sim://greenhouse"}, "camera": cam, "detector": {"names": list(names)}, "ranging": ranging}
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _whole_tomatoes(truths, lo=0.3, hi=1.5):
    return [t for t in truths if t.class_name == "tomato" and t.box_xyxy is not None and t.visible_fraction > 0.99
            and lo < np.linalg.norm(t.centre_cam_m) < hi]


def _run(argv, capsys):
    rc = cli.main(argv)
    out = capsys.readouterr().out
    assert rc == 0, out
    return [json.loads(line) for line in out.splitlines()]


@pytest.mark.parametrize("inline", [False, True])
def test_measure_known_size_with_given_boxes_matches_the_truth(tmp_path, capsys, camera, inline):
    image, truths = make_scene("greenhouse", 5, camera, MOUNT).render()
    tomato = _whole_tomatoes(truths)[0]
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), image)
    listed = json.dumps([{"class": "tomato", "box_xyxy": list(tomato.box_xyxy)}])
    boxes = tmp_path / "boxes.json"
    boxes.write_text(listed)
    cfg = _write_config(tmp_path, {"tomato": {"method": "known_size", "shape": "sphere", "width_m": tomato.size_m[0]}})
    given = " " + listed if inline else str(boxes)  # the JSON itself (leading space and all), or its file
    (result,) = _run(["measure", str(img), "--boxes", given, "--config", str(cfg), "--json"], capsys)
    (t,) = result["targets"]
    assert t["status"] == "ok" and t["method"] == "known_size"
    np.testing.assert_allclose(t["xyz_cam_m"], tomato.centre_cam_m, atol=2e-3)
    np.testing.assert_allclose(t["xyz_robot_m"], tomato.centre_robot_m, atol=2e-3)


def test_measure_text_lines_name_each_targets_box(tmp_path, capsys):
    # two boxes of one class in one photo: each line says which object it is (whole pixels)
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), np.full((480, 640, 3), 90, np.uint8))
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "tomato", "box_xyxy": [100.4, 120.6, 140.2, 160.0]},
                                 {"class": "tomato", "box_xyxy": [300, 200, 360, 259.5]}]))
    cfg = _write_config(tmp_path, {"tomato": {"method": "known_size", "shape": "sphere", "width_m": 0.065}})
    assert cli.main(["measure", str(img), "--boxes", str(boxes), "--config", str(cfg)]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    assert len(lines) == 2
    assert sorted(line.split(" box ")[1].split(" range ")[0] for line in lines) == \
        ["(100, 121, 140, 160)", "(300, 200, 360, 260)"]


def test_measure_stereo_pair_with_right(tmp_path, capsys, camera):
    left, right, _disp, truths = make_scene("greenhouse", 6, camera, MOUNT).render_stereo(0.06)
    tomatoes = _whole_tomatoes(truths)[:4]
    assert tomatoes
    lp, rp = tmp_path / "left.png", tmp_path / "right.png"
    cv2.imwrite(str(lp), left)
    cv2.imwrite(str(rp), right)
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "tomato", "box_xyxy": list(t.box_xyxy)} for t in tomatoes]))
    cfg = _write_config(tmp_path, {"tomato": {"method": "stereo", "shape": "sphere", "width_m": 0.07}},
                        {"stereo": {"rectified": True, "baseline_m": 0.06}})
    (result,) = _run(["measure", str(lp), "--right", str(rp), "--boxes", str(boxes), "--config", str(cfg), "--json"], capsys)
    ok = [t for t in result["targets"] if t["status"] == "ok"]
    assert len(ok) >= max(1, len(tomatoes) - 1)
    for t in ok:
        truth = min(tomatoes, key=lambda u: abs(u.box_xyxy[0] - t["box_xyxy"][0]))
        true_range = float(np.linalg.norm(truth.centre_cam_m))
        assert abs(t["range_m"] - true_range) < 0.03 * true_range


def test_measure_rejects_a_box_of_an_unknown_class(tmp_path, capsys):
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), np.zeros((480, 640, 3), np.uint8))
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "pallet", "box_xyxy": [1, 2, 30, 40]}]))
    cfg = _write_config(tmp_path, {})
    assert cli.main(["measure", str(img), "--boxes", str(boxes), "--config", str(cfg)]) == 2
    assert "'pallet' is not one of" in capsys.readouterr().err


def test_measure_inline_boxes_are_checked_and_named_as_the_option(tmp_path, capsys):
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), np.zeros((480, 640, 3), np.uint8))
    cfg = _write_config(tmp_path, {})
    assert cli.main(["measure", str(img), "--boxes", '[{"class": "pallet", "box_xyxy": [1, 2, 30, 40]}]',
                     "--config", str(cfg)]) == 2
    assert "--boxes: [0].class: 'pallet' is not one of" in capsys.readouterr().err
    assert cli.main(["measure", str(img), "--boxes", '[{"class": "box", "box_xyxy": [1, 2, 30]', "--config", str(cfg)]) == 2
    assert "--boxes: not valid JSON" in capsys.readouterr().err
    # one box without its list is inline JSON too, not a file name
    assert cli.main(["measure", str(img), "--boxes", '{"class": "box", "box_xyxy": [1, 2, 30, 40]}',
                     "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "--boxes: expected a list of" in err and "[{...}]" in err and "file not found" not in err


def test_measure_right_count_must_match(tmp_path, capsys):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    for p in (a, b):
        cv2.imwrite(str(p), np.zeros((48, 64, 3), np.uint8))
    boxes = tmp_path / "boxes.json"
    boxes.write_text("[]")
    cfg = _write_config(tmp_path, {}, {"stereo": {"rectified": True, "baseline_m": 0.06}})
    assert cli.main(["measure", str(a), str(b), "--right", str(a), "--boxes", str(boxes), "--config", str(cfg)]) == 2
    assert "one right image per left image" in capsys.readouterr().err


def test_measure_refuses_a_right_image_it_would_not_use(tmp_path, capsys):
    # Without camera.stereo the right image would be ignored while the output names the pair.
    a = tmp_path / "a.png"
    cv2.imwrite(str(a), np.zeros((480, 640, 3), np.uint8))
    boxes = tmp_path / "boxes.json"
    boxes.write_text("[]")
    cfg = _write_config(tmp_path, {}, {})
    assert cli.main(["measure", str(a), "--right", str(a), "--boxes", str(boxes), "--config", str(cfg)]) == 2
    assert "--right: the config has no camera.stereo" in capsys.readouterr().err
    stereo = _write_config(tmp_path, {}, {"stereo": {"rectified": True, "baseline_m": 0.06}})
    assert cli.main(["measure", str(a), "--right", str(tmp_path / "nope.png"), "--boxes", str(boxes),
                     "--config", str(stereo)]) == 2
    assert "--right: " in capsys.readouterr().err


def test_measure_render_writes_each_image_annotated_with_its_targets(tmp_path, capsys, camera):
    from edge.annotate import class_colour

    image, truths = make_scene("greenhouse", 5, camera, MOUNT).render()
    tomato = _whole_tomatoes(truths)[0]
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(photos / name), image)
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "tomato", "box_xyxy": list(tomato.box_xyxy)}]))
    cfg = _write_config(tmp_path, {"tomato": {"method": "known_size", "shape": "sphere", "width_m": tomato.size_m[0]}})
    out = tmp_path / "annotated"
    (a, b) = _run(["measure", str(photos), "--boxes", str(boxes), "--config", str(cfg), "--json", "--render", str(out)], capsys)
    assert a["targets"][0]["status"] == "ok"
    written = sorted(p.name for p in out.iterdir())
    assert written == ["0000_a.png", "0001_b.png"]
    drawn = cv2.imread(str(out / "0000_a.png"))
    assert drawn.shape == image.shape and not np.array_equal(drawn, image)
    x1, y1, x2, y2 = (int(round(v)) for v in tomato.box_xyxy)
    column = drawn[(y1 + y2) // 2, max(0, x1 - 1):x1 + 2].astype(int)  # the box's left edge, in the class colour
    assert (np.abs(column - class_colour(a["targets"][0]["class_id"])).sum(axis=1) < 60).any()


def test_measure_a_box_outside_an_image_is_that_images_error_and_the_others_go_on(tmp_path, capsys):
    # boxes written for a bigger image: a box past the right edge of the small photo, inside the big one
    small, big = tmp_path / "a_small.png", tmp_path / "b_big.png"
    cv2.imwrite(str(small), np.full((240, 320, 3), 90, np.uint8))
    cv2.imwrite(str(big), np.full((480, 640, 3), 90, np.uint8))
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "tomato", "box_xyxy": [400, 100, 440, 140]}]))
    cfg = _write_config(tmp_path, {"tomato": {"method": "known_size", "shape": "sphere", "width_m": 0.065}})
    rc = cli.main(["measure", str(small), str(big), "--boxes", str(boxes), "--config", str(cfg), "--json"])
    cap = capsys.readouterr()
    first, second = (json.loads(line) for line in cap.out.splitlines())
    assert rc == 2 and "--boxes #1 [400, 100, 440, 140] lies outside this 320x240 image" in first["error"]
    assert second["targets"][0]["range_m"] is not None


def test_measure_a_stereo_pair_of_another_size_than_the_calibration_is_that_pairs_error(tmp_path, capsys):
    stereo = REPO / "config" / "examples" / "example-calibration" / "stereo_camera.yaml"  # made at 640x480
    for name, (w, h) in (("a", (800, 600)), ("b", (640, 480))):
        for side in ("l", "r"):
            cv2.imwrite(str(tmp_path / f"{name}_{side}.png"), np.full((h, w, 3), 90, np.uint8))
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(yaml.safe_dump({"camera": {"intrinsics": str(stereo), "stereo": {"calibration": str(stereo)}},
                                   "detector": {"names": ["tomato", "label", "box"]},
                                   "ranging": {"tomato": {"method": "stereo"}}}))
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "tomato", "box_xyxy": [300, 200, 360, 260]}]))
    rc = cli.main(["measure", str(tmp_path / "a_l.png"), str(tmp_path / "b_l.png"), "--right", str(tmp_path / "a_r.png"),
                   str(tmp_path / "b_r.png"), "--boxes", str(boxes), "--config", str(cfg), "--json"])
    first, second = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert rc == 2 and "800x600 but the calibration is for 640x480" in first["error"]
    assert "camera.stereo.calibration" in first["error"] and len(second["targets"]) == 1


def test_a_stereo_pair_its_rig_calibration_does_not_fit_is_refused_not_ranged_by_guess(tmp_path, capsys):
    # a rectified rig calibrated at 640x480 and a 434x383 pair: no focal length of its own, so no
    # range from a guessed one (EXIF, a field of view) either: the pair is skipped, exit 2
    cfg = _write_config(tmp_path, {"box": {"method": "stereo"}}, {"stereo": {"rectified": True, "baseline_m": 0.1}})
    rng = np.random.default_rng(0)
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    for p in (left, right):
        cv2.imwrite(str(p), rng.integers(0, 255, (383, 434, 3), dtype=np.uint8))
    boxes = json.dumps([{"class": "box", "box_xyxy": [100, 100, 150, 150]}])
    assert cli.main(["measure", str(left), "--right", str(right), "--config", str(cfg), "--boxes", boxes]) == 2
    err = capsys.readouterr().err
    assert f"{left} + {right}:" in err and "does not fit this 434x383 image" in err
    assert "ranged with its rig's calibration only" in err
