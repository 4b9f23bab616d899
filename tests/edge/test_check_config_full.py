"""`edge check-config` checks what `edge run` checks before its loop (the model and its classes,
a non-ONNX model file, the calibration against the source size), without opening the camera or
the serial port, and warns about a serial device that is not there."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge import cli
from tests.detectors.onnx_builders import build_constant_yolo, build_random_conv_yolo

REPO = Path(__file__).resolve().parents[2]
SIM_CAMERA = REPO / "config" / "sim_camera.yaml"  # 640x480


def _config(tmp_path, **sections):
    cfg = {"source": {"url": "/dev/video0"}, "camera": {"intrinsics": str(SIM_CAMERA)}, "link": {"url": "loop://"}}
    for key, value in sections.items():
        cfg.setdefault(key, {}).update(value)
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _check(capsys, path):
    rc = cli.main(["check-config", str(path)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_the_config_may_be_given_with_config_as_edge_run_takes_it(tmp_path, capsys):
    good = REPO / "config" / "default.yaml"
    bad = _config(tmp_path, ranging={"box": {"method": "known_size", "size_wh": [0.4, 0.3]}})
    assert cli.main(["check-config", "--config", str(good)]) == 0
    assert "config/default.yaml: OK" in capsys.readouterr().out
    assert cli.main(["check-config", str(good), "--config", str(bad)]) == 2
    cap = capsys.readouterr()
    assert "config/default.yaml: OK" in cap.out and "ranging.box.size_wh: unknown key" in cap.err
    with pytest.raises(SystemExit) as exc:
        cli.main(["check-config"])
    assert exc.value.code == 2 and "give the config file to check" in capsys.readouterr().err


def test_the_default_config_is_ok_and_names_the_model_classes(capsys):
    rc, out, err = _check(capsys, REPO / "config" / "default.yaml")
    assert rc == 0, err
    assert "OK" in out and "classes tomato, label, box" in out
    assert "network:  input 448x608 (h x w); output layout v8, [1, 4+nc, N]: NMS in edge" in out


def test_the_model_line_says_input_size_and_output_layout(tmp_path, capsys):
    # an export with NMS inside ([1, 300, 6]) at a non-square input
    model = build_constant_yolo(tmp_path / "nms.onnx", "end2end", np.zeros((1, 300, 6), np.float32), (384, 640),
                                ["carton", "barcode"], {"end2end": None, "args": "{'nms': True}"})
    rc, out, err = _check(capsys, _config(tmp_path, detector={"model": str(model)}))
    assert rc == 0, err
    assert "classes carton, barcode" in out
    assert "network:  input 384x640 (h x w); output layout end2end, [1, K, 6]: chosen inside the model" in out


def test_model_class_names_that_miss_the_ranging_classes_fail(tmp_path, capsys):
    # an Ultralytics model built from a yaml carries the names '0'..'79'
    model = tmp_path / "yolo.onnx"
    build_random_conv_yolo(model, input_hw=(64, 64), nc=80, names=[str(i) for i in range(80)])
    rc, out, err = _check(capsys, _config(tmp_path, detector={"model": str(model)},
                                          ranging={"tomato": {"method": "known_size", "shape": "sphere", "width_m": 0.065}}))
    assert rc == 2 and "OK" not in out
    assert "ranging: classes ['tomato'] are not in the model's classes" in err and "'79'" in err


def test_a_pytorch_checkpoint_as_model_fails_naming_the_export(tmp_path, capsys):
    pt = tmp_path / "best.pt"
    with zipfile.ZipFile(pt, "w") as z:  # torch.save writes a zip archive
        z.writestr("archive/data.pkl", b"\x80\x02}q\x00.")
    rc, _, err = _check(capsys, _config(tmp_path, detector={"model": str(pt)}))
    assert rc == 2 and "PyTorch checkpoint" in err and "format=onnx" in err


def test_a_text_file_as_model_fails(tmp_path, capsys):
    txt = tmp_path / "model.onnx"
    txt.write_text("not a model\n")
    cfg = _config(tmp_path, detector={"model": str(txt)})
    rc, _, err = _check(capsys, cfg)
    assert rc == 2 and "onnxruntime cannot load the model" in err
    assert f"{cfg}: detector.model: {txt}:" in err  # the config file and the key, as edge run says it
    assert cli.main(["run", "--config", str(cfg), "--frames", "1"]) == 2
    assert f"{cfg}: detector.model: {txt}:" in capsys.readouterr().err


def test_intrinsics_of_another_aspect_than_the_source_size_fail(tmp_path, capsys):
    rc, _, err = _check(capsys, _config(tmp_path, source={"width": 1280, "height": 720}))
    assert rc == 2
    # reported by the config loader, under the key that disagrees with the calibration
    assert "source.width: 1280x720 does not fit camera.intrinsics" in err and "not the same aspect ratio" in err
    # the same aspect scales: fine
    rc, out, err = _check(capsys, _config(tmp_path, source={"width": 1280, "height": 960}))
    assert rc == 0, err


def test_a_missing_serial_device_is_a_warning(tmp_path, capsys):
    dev = tmp_path / "ttyACM9"
    rc, out, err = _check(capsys, _config(tmp_path, link={"url": str(dev)}))
    assert rc == 0 and "OK" in out
    assert f"warning: link.url: {dev} does not exist now" in err
    master, slave = os.openpty()  # now it exists (a link to a terminal, as udev makes): no warning
    try:
        dev.symlink_to(os.ttyname(slave))
        rc, _, err = _check(capsys, _config(tmp_path, link={"url": str(dev)}))
    finally:
        os.close(master)
        os.close(slave)
    assert rc == 0 and "warning: link.url" not in err


def test_a_missing_video_device_is_a_warning_and_a_source_that_cannot_work_an_error(tmp_path, capsys):
    import cv2
    import numpy as np

    rc, out, err = _check(capsys, _config(tmp_path, source={"url": "/dev/video97"}))
    assert rc == 0 and "OK" in out and "warning: source: /dev/video97 does not exist now" in err
    rc, out, err = _check(capsys, _config(tmp_path, source={"url": "/dev/video97?sbs=1"}))
    assert rc == 0 and "warning: source: /dev/video97 does not exist now" in err
    good = tmp_path / "good"
    good.mkdir()
    cv2.imwrite(str(good / "a.png"), np.full((480, 640, 3), 90, np.uint8))
    rc, out, err = _check(capsys, _config(tmp_path, source={"url": str(good)}))
    assert rc == 0 and "warning" not in err, err
    empty = tmp_path / "empty"
    empty.mkdir()
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "a.jpg").write_text("hello")
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"not a video at all" * 50)
    for url, says in ((str(empty), "no image files"),
                      (str(fake), "none of its 1 image files is an image OpenCV can decode"),
                      (str(good / "a.png"), "a single image is not a frame source"),
                      (f"{good}?loop=yes", "bad option value loop='yes'"),
                      (str(video), "not a video file OpenCV can read")):
        rc, out, err = _check(capsys, _config(tmp_path, source={"url": url}))
        assert rc == 2 and says in err and "OK" not in out, (url, err)


def test_a_link_url_option_pyserial_does_not_know_is_an_error(tmp_path, capsys):
    for url, says in (("loop://?foo=1", "loop:// has no option 'foo' (its options: logging)"),
                      ("socket://127.0.0.1:5760?logging=loud", "logging='loud': expected one of debug"),
                      ("alt:///dev/ttyS0?class=Nope", "class='Nope' is not a pyserial port class"),
                      ("alt:///dev/ttyS0?class=SerialBase", "class='SerialBase' is not a pyserial port class"),
                      ("loop://?logging=debug&logging=bogus", "logging='bogus': expected one of")):
        rc, _, err = _check(capsys, _config(tmp_path, link={"url": url}))
        assert rc == 2 and says in err, (url, err)
    rc, _, err = _check(capsys, _config(tmp_path, link={"url": "loop://?logging=warning"}))
    assert rc == 0, err


@pytest.mark.parametrize("example", sorted((REPO / "config" / "examples").glob("*.yaml")), ids=lambda p: p.name)
def test_every_example_config_checks_as_shipped(example, capsys):
    rc, out, err = _check(capsys, example)
    assert rc == 0, err
    assert "OK" in out


def test_example_calibrations_are_marked_and_named_in_the_first_line(capsys):
    for example in sorted((REPO / "config" / "examples").glob("*.yaml")):
        first = example.read_text().splitlines()[0]
        cfg = yaml.safe_load(example.read_text())
        # the first line names the file to make and the command that makes it
        mine = first.split()[2]
        tool = "stereo" if cfg["camera"].get("stereo") else "intrinsics"
        assert first.startswith(f"# Make {mine} next to this file: edge calibrate {tool} ") and f"--out {mine}" in first
        shipped = example.parent / cfg["camera"]["intrinsics"]
        assert yaml.safe_load(shipped.read_text())["example"] is True
        rc, _, err = _check(capsys, example)
        assert rc == 0 and err.count("is an EXAMPLE calibration") == 1 and f"`edge calibrate {tool}`" in err


def test_a_copy_of_the_default_config_elsewhere_still_works(tmp_path, capsys):
    copy = tmp_path / "somewhere" / "robot.yaml"
    copy.parent.mkdir()
    copy.write_text((REPO / "config" / "default.yaml").read_text())
    rc, out, err = _check(capsys, copy)
    assert rc == 0, err
    assert "intrinsics from the source" in out


def test_the_sources_own_camera_of_another_aspect_is_named_not_none(tmp_path, capsys):
    # intrinsics null on sim://: the simulator's packaged 640x480 camera, which a 480x640 source cannot use
    rc, _, err = _check(capsys, _config(tmp_path, source={"url": "sim://greenhouse", "width": 480, "height": 640},
                                        camera={"intrinsics": None}))
    assert rc == 2
    assert "camera.intrinsics null, so the source's own camera (640x480), does not fit the source.width/height 480x640" in err
    assert "None" not in err and "edge calibrate intrinsics" in err


def test_a_calibration_file_given_as_the_config_says_what_it_is_and_where_it_goes(tmp_path, capsys):
    cases = [(REPO / "config" / "sim_camera.yaml", "not a config but a camera calibration", "camera.intrinsics: FILE"),
             (REPO / "config" / "examples" / "example-calibration" / "stereo_camera.yaml",
              "not a config but a stereo calibration", "camera.stereo.calibration: FILE")]
    ground = tmp_path / "mount.yaml"
    ground.write_text("camera: {mount: {z_m: 0.5, pitch_deg: 10.0}}\nsource: chessboard_on_floor\n")
    cases.append((ground, "not a config but a ground calibration", "copy its camera.mount section"))
    for path, what, where in cases:
        rc, out, err = _check(capsys, path)
        assert rc == 2 and what in err and where in err and err.count("\n") == 1, err


def test_a_stereo_calibration_in_squares_is_a_warning_that_ranges_are_not_in_metres(tmp_path, capsys):
    example = REPO / "config" / "examples"
    (tmp_path / "example-calibration").mkdir()
    stereo = yaml.safe_load((example / "example-calibration" / "stereo_camera.yaml").read_text())
    stereo["board"]["square_m"] = 1.0
    (tmp_path / "example-calibration" / "stereo_camera.yaml").write_text(yaml.safe_dump(stereo))
    cfg = tmp_path / "greenhouse_stereo.yaml"
    cfg.write_text((example / "greenhouse_stereo.yaml").read_text())
    rc, out, err = _check(capsys, cfg)
    assert rc == 0 and "OK" in out
    assert "was calibrated with --square 1: its baseline, and so every stereo range, is in that unit" in err
    rc, _, err = _check(capsys, example / "greenhouse_stereo.yaml")  # 0.025 m squares: no such warning
    assert rc == 0 and "--square" not in err
    # measure and run say it too: they print the ranges in squares
    import cv2
    import numpy as np

    for side in ("l", "r"):
        cv2.imwrite(str(tmp_path / f"{side}.png"), np.full((480, 640, 3), 100, np.uint8))
    (tmp_path / "boxes.json").write_text('[{"class": "tomato", "box_xyxy": [100, 100, 200, 200]}]')
    rc = cli.main(["measure", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"), "--config", str(cfg),
                   "--boxes", str(tmp_path / "boxes.json")])
    assert rc == 0 and "was calibrated with --square 1" in capsys.readouterr().err
    from edge.app import build_app
    from edge.config import load_config
    from edge.errors import CameraError

    with pytest.raises(CameraError):  # no /dev/video0 here: it stops after the note
        build_app(load_config(cfg))
    assert "was calibrated with --square 1" in capsys.readouterr().err  # logged (the CLI's handler, on stderr)


def test_a_record_folder_this_user_may_not_enter_is_a_warning_not_a_traceback(tmp_path, capsys, monkeypatch):
    from pathlib import Path

    locked = tmp_path / "state"
    real_exists = Path.exists

    def exists(self, *a, **k):
        if locked in (self, *self.parents) and self != locked:
            raise PermissionError(13, "Permission denied", str(self))
        return real_exists(self, *a, **k)

    cfg = _config(tmp_path, record={"dir": str(locked / "rec")})
    monkeypatch.setattr(Path, "exists", exists)
    rc, out, err = _check(capsys, cfg)
    assert rc == 0 and "OK" in out and "Traceback" not in err, err
    assert f"warning: record.dir: {locked / 'rec'}: cannot record there: Permission denied (as user" in err


def _stereo_rig(tmp_path, left_wh, right_wh, source_wh=None):
    """Two folders of three gray images each (left at ``left_wh``, right at ``right_wh``) and a
    config ranging them by stereo with the example stereo calibration (made at 640x480)."""
    import cv2
    import numpy as np

    tmp_path.mkdir(exist_ok=True)
    for side, (w, h) in (("L", left_wh), ("R", right_wh)):
        (tmp_path / side).mkdir()
        for i in range(3):
            cv2.imwrite(str(tmp_path / side / f"{i}.png"), np.full((h, w, 3), 90 + 10 * i, np.uint8))
    stereo = REPO / "config" / "examples" / "example-calibration" / "stereo_camera.yaml"
    source = {"url": str(tmp_path / "L"), "right_url": str(tmp_path / "R")}
    if source_wh is not None:
        source.update(width=source_wh[0], height=source_wh[1])
    cfg = {"source": source, "camera": {"intrinsics": str(stereo), "stereo": {"calibration": str(stereo)}},
           "ranging": {"box": {"method": "stereo"}}, "link": {"url": "loop://"}}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def test_a_stereo_calibration_made_at_another_size_fails_check_and_run(tmp_path, capsys):
    # the pairs are 800x600, the calibration 640x480: same aspect, but a stereo calibration is not rescaled
    cfg = _stereo_rig(tmp_path, (800, 600), (800, 600), source_wh=(800, 600))
    rc, _, err = _check(capsys, cfg)
    assert rc == 2 and "source.width: 800x600 is not the size camera.stereo.calibration" in err
    cfg = _stereo_rig(tmp_path / "nosize", (800, 600), (800, 600))  # no size given: the first pair's is read
    rc, _, err = _check(capsys, cfg)
    assert rc == 2 and "made at 640x480, but the source's first frame is 800x600" in err, err
    rc = cli.main(["run", "--config", str(cfg), "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "camera.stereo.calibration" in err and "800x600 but the calibration is for 640x480" in err


def test_stereo_folders_whose_pairs_never_load_fail_check_and_run(tmp_path, capsys):
    cfg = _stereo_rig(tmp_path, (640, 480), (800, 600))
    rc, _, err = _check(capsys, cfg)
    assert rc == 2 and "none of its 3 stereo pairs can be loaded" in err and "is 640x480 but" in err
    for overlap in (True, False):  # the overlapped loop and the one-thread loop alike
        data = yaml.safe_load(cfg.read_text())
        data["pipeline"] = {"overlap": overlap}
        cfg.write_text(yaml.safe_dump(data))
        rc = cli.main(["run", "--config", str(cfg), "--frames", "2"])
        err = capsys.readouterr().err
        assert rc == 2 and "it ended without giving a single frame" in err, overlap


def test_check_config_reads_an_image_folders_first_image_against_the_intrinsics(tmp_path, capsys):
    import cv2
    import numpy as np

    (tmp_path / "imgs").mkdir()
    cv2.imwrite(str(tmp_path / "imgs" / "a.png"), np.zeros((500, 400, 3), np.uint8))  # portrait; camera 640x480
    box = {"box": {"method": "known_size", "shape": "cuboid", "width_m": 0.4, "height_m": 0.3, "depth_m": 0.3}}
    rc, _, err = _check(capsys, _config(tmp_path, source={"url": str(tmp_path / "imgs")}, ranging=box))
    assert rc == 2 and "does not fit the first frame of the source, which is 400x500" in err
    # nothing to range: run does not use the calibration, and neither does the check
    rc, _, err = _check(capsys, _config(tmp_path, source={"url": str(tmp_path / "imgs")}))
    assert rc == 0, err


def test_one_stereo_pair_of_another_size_after_the_first_is_skipped_by_either_loop(tmp_path, capsys):
    import cv2
    import numpy as np

    cfg = _stereo_rig(tmp_path, (640, 480), (640, 480))
    for side in ("L", "R"):  # the second of three pairs at 800x600 on both sides
        cv2.imwrite(str(tmp_path / side / "1.png"), np.full((600, 800, 3), 100, np.uint8))
    for overlap in (True, False):
        data = yaml.safe_load(cfg.read_text())
        data["pipeline"] = {"overlap": overlap}
        cfg.write_text(yaml.safe_dump(data))
        rc = cli.main(["run", "--config", str(cfg), "--frames", "2"])
        err = capsys.readouterr().err
        assert rc == 0 and "frame_size 1" in err, (overlap, err[-500:])


def test_a_folder_played_once_whose_files_never_decode_fails_the_run(tmp_path, capsys):
    (tmp_path / "imgs").mkdir()
    (tmp_path / "imgs" / "a.jpg").write_bytes(b"\xff\xd8\xff\xe0" + b"\x00" * 64)  # a JPEG's start, nothing after
    rc = cli.main(["run", "--config", str(_config(tmp_path, source={"url": str(tmp_path / "imgs")})), "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "it failed before giving a single frame" in err and "can be decoded" in err


def test_a_calibration_beside_rectified_input_is_not_held_to_the_source_size(tmp_path, capsys):
    stereo = REPO / "config" / "examples" / "example-calibration" / "stereo_camera.yaml"  # 640x480
    cfg = _config(tmp_path, source={"url": "/dev/video0?sbs=1", "width": 1280, "height": 960},
                  camera={"intrinsics": None, "stereo": {"rectified": True, "baseline_m": 0.06,
                                                         "calibration": str(stereo)}})
    rc, _, err = _check(capsys, cfg)
    assert "is not the size camera.stereo.calibration" not in err, err


def test_the_simulator_feeding_a_real_controller_is_a_warning(tmp_path, capsys):
    # a robot config that lost its source section runs the simulator: its controller would steer
    # on simulated targets; fine on a bench (it is a warning), never silent
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump({"link": {"url": "socket://127.0.0.1:5760"}}))
    rc, _out, err = _check(capsys, p)
    assert rc == 0 and "is the simulator and link.url is socket://127.0.0.1:5760" in err
    p.write_text(yaml.safe_dump({"link": {"url": "loop://"}}))  # the in-memory port: nothing is steered
    rc, _out, err = _check(capsys, p)
    assert rc == 0 and "is the simulator" not in err


def test_lengths_written_in_millimetres_or_centimetres_are_warned_about(tmp_path, capsys):
    p = _config(tmp_path, ranging={"box": {"method": "known_size", "width_m": 90, "height_m": 0.3}},
                camera={"mount": {"z_m": 45}})
    rc, _out, err = _check(capsys, p)
    assert rc == 0 and "ranging.box.width_m: 90 m; lengths are in metres" in err
    assert "camera.mount.z_m: the camera 45 m above the floor" in err and "height_m" not in err
    p = _config(tmp_path, ranging={"box": {"method": "known_size", "width_m": 0.4, "height_m": 0.3}},
                camera={"mount": {"z_m": 0.45}})
    rc, _out, err = _check(capsys, p)
    assert rc == 0 and "lengths are in metres" not in err


def test_a_schema_error_and_a_class_the_model_lacks_are_reported_in_one_round(tmp_path, capsys):
    # the schema's errors and the model's class names used to come in two rounds: a user fixed the
    # key, ran it again, and only then heard that `lable` is no class of the bundled model
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump({"link": {"url": "loop://", "baudrat": 9600},
                                 "ranging": {"lable": {"method": "known_size", "width_m": 0.1, "height_m": 0.05},
                                             "box": {"method": "known_size", "width_m": 0.4, "height_m": 0.3}}}))
    rc, _out, err = _check(capsys, p)
    assert rc == 2 and "link.baudrat: unknown key" in err
    assert "ranging: classes ['lable'] are not in the model's classes ['tomato', 'label', 'box']" in err
    p.write_text(yaml.safe_dump({"link": {"url": "loop://", "baudrat": 9600},
                                 "ranging": {"box": {"method": "known_size", "width_m": 0.4, "height_m": 0.3}}}))
    rc, _out, err = _check(capsys, p)
    assert rc == 2 and "baudrat" in err and "not in the model's classes" not in err
