"""`edge measure` on photos without a calibration: detections always answered, ranges from a
nominal camera (--hfov-deg, the photo's EXIF focal length) with a larger sigma, or range unknown
(status uncalibrated) with the way out named; every image of a folder answered on its own."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from edge import cli
from edge.camera_model import CameraModel, MountPose
from edge.cli_measure import FOCAL_SIGMA_REL_EXIF_35MM, FOCAL_SIGMA_REL_HFOV
from sim import make_scene
from tests.edge.exif_builder import SHORT, with_exif

REPO = Path(__file__).resolve().parents[2]
MOUNT = MountPose(z_m=0.9, pitch_deg=5.0)
DEFAULT_TOMATO_M = 0.065  # the embedded default's tomato width_m


def _pinhole(w, h, fx):
    return CameraModel([[fx, 0, (w - 1) / 2], [0, fx, (h - 1) / 2], [0, 0, 1]], [], (w, h))


def _render_tomato(camera, seed=5):
    """A greenhouse render and one whole tomato of it at 0.3..1.5 m."""
    image, truths = make_scene("greenhouse", seed, camera, MOUNT).render()
    whole = [t for t in truths if t.class_name == "tomato" and t.box_xyxy is not None and t.visible_fraction > 0.99
             and 0.3 < np.linalg.norm(t.centre_cam_m) < 1.5]
    assert whole
    return image, whole[0]


def _boxes(tmp_path, tomato):
    p = tmp_path / "boxes.json"
    p.write_text(json.dumps([{"class": "tomato", "box_xyxy": list(tomato.box_xyxy)}]))
    return p


def _json_lines(capsys, argv, rc=0):
    got = cli.main(argv)
    cap = capsys.readouterr()
    assert got == rc, cap.err
    return [json.loads(line) for line in cap.out.splitlines()], cap.err


def test_no_config_no_camera_reports_detections_with_range_unknown(tmp_path, capsys):
    image, tomato = _render_tomato(_pinhole(640, 480, 500.0))
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), image)
    (res,), err = _json_lines(capsys, ["measure", str(img), "--boxes", str(_boxes(tmp_path, tomato)), "--json"])
    (t,) = res["targets"]
    assert (t["class"], t["range_m"], t["status"], t["method"]) == ("tomato", None, "uncalibrated", "none")
    assert t["box_xyxy"] == pytest.approx(list(tomato.box_xyxy), abs=0.01)
    assert res["camera"]["kind"] == "uncalibrated"
    # the way out is named
    assert "--hfov-deg" in err and "edge calibrate focal" in err


def test_hfov_deg_is_the_field_of_view_across_the_long_side_also_for_a_portrait_photo(tmp_path, capsys):
    # a data sheet's 70 deg is across the sensor's long side; a portrait photo (the camera held
    # turned) is ranged with the same focal length as the landscape one, not 4/3 times shorter
    hfov = 70.0
    fx = 320 / math.tan(math.radians(hfov / 2))
    image, tomato = _render_tomato(_pinhole(640, 480, fx))
    land, port = tmp_path / "land.png", tmp_path / "port.png"
    cv2.imwrite(str(land), image)
    cv2.imwrite(str(port), cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE))
    x1, y1, x2, y2 = tomato.box_xyxy
    turned = [{"class": "tomato", "box_xyxy": [480 - y2, x1, 480 - y1, x2]}]  # the same box, rotated
    (a,), _ = _json_lines(capsys, ["measure", str(land), "--boxes", str(_boxes(tmp_path, tomato)), "--json",
                                   "--hfov-deg", str(hfov)])
    (b,), _ = _json_lines(capsys, ["measure", str(port), "--boxes", json.dumps(turned), "--json", "--hfov-deg", str(hfov)])
    assert a["camera"]["fx_px"] == pytest.approx(fx, abs=0.01) and b["camera"]["fx_px"] == pytest.approx(fx, abs=0.01)
    assert b["targets"][0]["range_m"] == pytest.approx(a["targets"][0]["range_m"], rel=0.01)


def test_hfov_deg_ranges_with_a_nominal_camera_and_a_larger_sigma(tmp_path, capsys):
    w, h, hfov = 640, 480, 70.0
    image, tomato = _render_tomato(_pinhole(w, h, w / 2 / math.tan(math.radians(hfov / 2))))
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), image)
    (res,), _ = _json_lines(capsys, ["measure", str(img), "--boxes", str(_boxes(tmp_path, tomato)), "--json",
                                     "--hfov-deg", str(hfov)])
    (t,) = res["targets"]
    assert t["status"] == "ok" and t["method"] == "known_size"
    assert res["camera"]["kind"] == "nominal" and res["camera"]["fx_px"] == pytest.approx(w / 2 / math.tan(math.radians(35)), abs=0.01)
    # a sphere's range scales with its assumed size: the default's 6.5 cm against the truth's
    expected = np.asarray(tomato.centre_cam_m) * DEFAULT_TOMATO_M / tomato.size_m[0]
    np.testing.assert_allclose(t["xyz_cam_m"], expected, atol=3e-3)
    assert t["xyz_robot_m"] is None  # no config: no mount pose, no robot-frame position
    # the same image ranged with the true camera as a calibration: the sigma grows by the
    # nominal focal length's 5 % of the range, in quadrature
    cal = tmp_path / "cam.yaml"
    cal.write_text(yaml.safe_dump({"image_size_wh": [w, h], "camera_matrix": _pinhole(w, h, w / 2 / math.tan(math.radians(hfov / 2))).K.tolist(),
                                   "dist_coeffs": [0, 0, 0, 0, 0]}))
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(yaml.safe_dump({"source": {"url": "/dev/video0"}, "camera": {"intrinsics": str(cal)},
                                   "detector": {"names": ["tomato", "label", "box"]},
                                   "ranging": {"tomato": {"method": "known_size", "shape": "sphere", "width_m": DEFAULT_TOMATO_M}}}))
    (calibrated,), _ = _json_lines(capsys, ["measure", str(img), "--boxes", str(_boxes(tmp_path, tomato)), "--json", "--config", str(cfg)])
    (c,) = calibrated["targets"]
    assert calibrated["camera"]["kind"] == "calibrated"
    np.testing.assert_allclose(c["xyz_cam_m"], t["xyz_cam_m"], atol=2e-4)
    assert t["sigma_m"] == pytest.approx(math.hypot(c["sigma_m"], FOCAL_SIGMA_REL_HFOV * c["range_m"]), abs=2e-4)


def test_exif_35mm_focal_length_ranges_a_jpeg(tmp_path, capsys):
    w, h, f35 = 640, 480, 28
    fx = f35 * math.hypot(w, h) / math.hypot(36, 24)  # the camera that EXIF's 28 mm equivalent describes
    image, tomato = _render_tomato(_pinhole(w, h, fx))
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    img = tmp_path / "phone.jpg"
    img.write_bytes(with_exif(buf.tobytes(), {0xA405: (SHORT, f35)}))
    (res,), _ = _json_lines(capsys, ["measure", str(img), "--boxes", str(_boxes(tmp_path, tomato)), "--json"])
    (t,) = res["targets"]
    assert res["camera"]["kind"] == "nominal" and "FocalLengthIn35mmFilm 28" in res["camera"]["how"]
    assert res["camera"]["focal_sigma_rel"] == FOCAL_SIGMA_REL_EXIF_35MM
    expected = np.asarray(tomato.centre_cam_m) * DEFAULT_TOMATO_M / tomato.size_m[0]
    np.testing.assert_allclose(t["xyz_cam_m"], expected, atol=3e-3)


def test_a_folder_of_landscape_portrait_and_broken_images_answers_each(tmp_path, capsys):
    # The config's calibration is the simulator's 640x480 camera: the landscape render is ranged
    # with it, the portrait one (480x640) and the broken file are reported, and every image is answered.
    sim_cam = CameraModel.from_yaml(REPO / "config" / "sim_camera.yaml")
    image, tomato = _render_tomato(sim_cam)
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_landscape.png"), image)
    cv2.imwrite(str(folder / "b_portrait.png"), np.ascontiguousarray(np.rot90(image)))
    (folder / "c_broken.png").write_bytes(b"not a png")
    cv2.imwrite(str(folder / "d_landscape.png"), image)
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(yaml.safe_dump({"source": {"url": "sim://greenhouse"}, "camera": {"intrinsics": None, "mount": {"z_m": 0.9, "pitch_deg": 5.0}},
                                   "detector": {"names": ["tomato", "label", "box"]},
                                   "ranging": {"tomato": {"method": "known_size", "shape": "sphere", "width_m": tomato.size_m[0]}}}))
    lines, err = _json_lines(capsys, ["measure", str(folder), "--boxes", str(_boxes(tmp_path, tomato)), "--json", "--config", str(cfg)], rc=2)
    assert [Path(r["source"]).name for r in lines] == ["a_landscape.png", "b_portrait.png", "c_broken.png", "d_landscape.png"]
    a, b, c, d = lines
    for r in (a, d):
        (t,) = r["targets"]
        assert r["camera"]["kind"] == "calibrated" and t["status"] == "ok"
        np.testing.assert_allclose(t["xyz_cam_m"], tomato.centre_cam_m, atol=2e-3)
    # the landscape render's box lies past the portrait image's right edge: an error of that image
    # (an image the calibration does not fit is answered uncalibrated: test_hostile_config)
    assert "lies outside this 480x640 image" in b["error"]
    assert "cannot be read" in c["error"] and "c_broken.png" in err
    assert "edge measure: images: 4/4" in err  # progress on stderr


def test_the_no_config_answer_of_real_tomato_photos(shared_data, capsys):
    folder = shared_data / "tomato" / "val"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    n = len(list((folder / "images").glob("*.jpg")))
    lines, _ = _json_lines(capsys, ["measure", str(folder), "--json"])
    assert len(lines) == n > 100
    assert all(r["camera"]["kind"] == "uncalibrated" for r in lines)
    assert all(t["status"] == "uncalibrated" and t["range_m"] is None for r in lines for t in r["targets"])
    assert sum(len(r["targets"]) for r in lines) > n  # the detector answers: tomatoes found


def test_a_truncated_jpeg_is_told_from_a_whole_one_and_measure_skips_it(tmp_path, capsys):
    import cv2
    import numpy as np

    from edge import cli
    from drivers.camera import jpeg_truncated

    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (5, 5), 0)
    data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    whole, cut, trailer = tmp_path / "whole.jpg", tmp_path / "cut.jpg", tmp_path / "trailer.jpg"
    whole.write_bytes(data)
    cut.write_bytes(data[: len(data) // 2])
    trailer.write_bytes(data + b"SEFT" + bytes(3000))  # data some cameras append after the image
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), image)
    assert [jpeg_truncated(p) for p in (whole, cut, trailer, png, tmp_path / "none.jpg")] == [False, True, False, False, False]
    assert cv2.imread(str(cut)) is not None  # OpenCV alone would hand on a half-grey image
    rc = cli.main(["measure", str(cut), "--boxes", str(_one_box(tmp_path))])
    err = capsys.readouterr().err
    assert rc == 2 and "cut.jpg: the JPEG data ends before the image does (a truncated file)" in err


def _one_box(tmp_path):
    import json

    p = tmp_path / "boxes.json"
    p.write_text(json.dumps([{"class": "tomato", "box_xyxy": [100, 100, 140, 140]}]))
    return p


def test_a_photo_turned_against_the_calibration_is_ranged_without_the_config_mount(tmp_path, capsys):
    # a portrait photo beside a landscape calibration was taken with the camera held turned (90 deg
    # of roll): the config's mount pose is not its camera's, so ground_plane (which rests on it) gives
    # no range and no robot-frame position is made up; known_size needs no mount and still ranges
    sim_cam = CameraModel.from_yaml(REPO / "config" / "sim_camera.yaml")
    image, tomato = _render_tomato(sim_cam)
    land, port = tmp_path / "land.png", tmp_path / "port.png"
    cv2.imwrite(str(land), image)
    cv2.imwrite(str(port), cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE))
    x1, y1, x2, y2 = tomato.box_xyxy
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(yaml.safe_dump({
        "source": {"url": "/dev/video0"}, "camera": {"intrinsics": str(REPO / "config" / "sim_camera.yaml"),
                                                     "mount": {"z_m": MOUNT.z_m, "pitch_deg": MOUNT.pitch_deg}},
        "detector": {"names": ["tomato", "label", "box"]},
        "ranging": {"tomato": {"method": "known_size", "shape": "sphere", "width_m": DEFAULT_TOMATO_M},
                    "box": {"method": "ground_plane"}}}))
    floor = {"class": "box", "box_xyxy": [300, 380, 340, 420]}  # a box standing on the floor, low in the image
    args = ["--json", "--hfov-deg", "70", "--config", str(cfg)]
    (a,), _ = _json_lines(capsys, ["measure", str(land), "--boxes", json.dumps(
        [{"class": "tomato", "box_xyxy": [x1, y1, x2, y2]}, floor]), *args])
    turned_floor = {"class": "box", "box_xyxy": [480 - 420, 300, 480 - 380, 340]}
    (b,), _ = _json_lines(capsys, ["measure", str(port), "--boxes", json.dumps(
        [{"class": "tomato", "box_xyxy": [480 - y2, x1, 480 - y1, x2]}, turned_floor]), *args])
    by_class = lambda res: {t["class"]: t for t in res["targets"]}  # noqa: E731
    la, pb = by_class(a), by_class(b)
    assert la["box"]["status"] == "ok" and la["box"]["xyz_robot_m"] is not None  # landscape: the mount applies
    assert pb["box"]["range_m"] is None and pb["box"]["status"] == "no_ranging_configured"
    assert pb["tomato"]["status"] == "ok" and pb["tomato"]["xyz_robot_m"] is None
    assert pb["tomato"]["range_m"] == pytest.approx(la["tomato"]["range_m"], rel=0.02)
    assert "turned against the calibration" in b["camera"]["how"]
    # a square photo (the landscape one's centre crop) is turned against neither: the mount applies
    # and the floor box ranges as in the full photo (the crop's field of view given across its 480 px)
    square = tmp_path / "square.png"
    cv2.imwrite(str(square), image[:, 80:560])
    f_px = 320 / math.tan(math.radians(35))
    hfov_sq = math.degrees(2 * math.atan(240 / f_px))
    (c,), _ = _json_lines(capsys, ["measure", str(square), "--boxes", json.dumps(
        [{"class": "box", "box_xyxy": [300 - 80, 380, 340 - 80, 420]}]), "--json", "--hfov-deg", str(hfov_sq),
        "--config", str(cfg)])
    (sq,) = c["targets"]
    assert "turned" not in c["camera"]["how"]
    assert sq["status"] == "ok" and sq["xyz_robot_m"] is not None
    assert sq["range_m"] == pytest.approx(la["box"]["range_m"], rel=0.01)
