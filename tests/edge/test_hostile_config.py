"""Hostile and clumsy input (issue 24, "The service"): a config, a reload, a boxes file or an image
that is wrong in any way gets a clear error and exit 2 (or a rejected reload), never a traceback,
a hang or a dead service; values the check accepts are values the run can use; --json is strict
JSON; a bounded run that sent nothing says so and exits non-zero."""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge import cli
from edge.config import load_config, parse_config
from edge.errors import ConfigError
from edge.service import Service, run_service
from tests.detectors.onnx_builders import build_random_conv_yolo
from tests.edge.service_harness import RecordingNotifier, Stages, write_config

REPO = Path(__file__).resolve().parents[2]
SIM_CAMERA = REPO / "config" / "sim_camera.yaml"


def _finishes(fn, timeout_s: float = 20.0):
    """Run ``fn`` in a thread; (True, its result or exception) when it returned within
    ``timeout_s`` (a liveness bound for input that used to hang, not a speed check)."""
    box: dict = {}

    def go():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["value"] = exc

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(timeout_s)
    return (not t.is_alive()), box.get("value")


def _billion_laughs(levels: int = 7) -> str:
    lines = ['l0: &l0 "lol"']
    for i in range(1, levels + 1):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]")
    return "\n".join(lines) + f"\ndetector:\n  confidence: *l{levels}\n"


def _hostile(tmp_path: Path, kind: str) -> Path:
    """A config path whose content (or nature) is ``kind``."""
    p = tmp_path / f"{kind}.yaml"
    texts = {
        "timestamp": "source:\n  url: sim://warehouse\nzz: 2024-02-30\n",
        "timestamp_url": "source:\n  url: 2001-13-45\n",
        "bad_float": "detector:\n  confidence: !!float abc\n",
        "bad_int": "detector:\n  max_detections: !!int abc\n",
        "huge_int": "detector:\n  max_detections: " + "1" * 4301 + "\n",
        "nested_lists": "detector:\n  names: " + "[" * 1000 + "\n",
        "nested_maps": "detector:\n  names: " + "{a: " * 1000 + "\n",
        "long_model": "detector:\n  model: " + "m" * 100_000 + "\n",
        "set_names": "detector:\n  names: !!set {tomato, label, box}\n",
        "alias_bomb": _billion_laughs(),
        "many_names": "detector:\n  names: [" + ", ".join(f"c{i}" for i in range(100_000)) + "]\n",
    }
    if kind in texts:
        p.write_text(texts[kind])
    elif kind == "non_utf8":
        p.write_bytes(b"detector:\n  confidence: \xff\xfe 0.5\n")
    elif kind == "folder":
        p.mkdir()
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "dev_zero":
        p.symlink_to("/dev/zero")
    elif kind == "dev_urandom":
        p.symlink_to("/dev/urandom")
    elif kind == "fifty_mb":
        with open(p, "wb") as f:
            f.write(b"# a comment\n")
            f.truncate(50 * 1024 * 1024)
    else:
        raise AssertionError(kind)
    return p


HANGS = ["fifo", "dev_zero", "dev_urandom", "fifty_mb", "folder", "alias_bomb", "many_names"]
TRACEBACKS = ["timestamp", "timestamp_url", "bad_float", "bad_int", "huge_int", "nested_lists", "nested_maps",
              "long_model", "non_utf8", "folder", "set_names"]


# ----- 1. a SIGHUP reload of any file keeps the service running -----------------------------------
@pytest.mark.parametrize("kind", sorted(set(HANGS + TRACEBACKS) - {"timestamp_url"}))
def test_reload_of_any_hostile_file_is_rejected_and_the_old_config_kept(tmp_path, kind, caplog):
    stages = Stages()
    cfg_path = write_config(tmp_path / "robot.yaml", hz=20.0)
    svc = Service(cfg_path, notifier=RecordingNotifier(stages.events), watchdog_s=None, builder=stages)
    svc.start()
    try:
        hostile = _hostile(tmp_path, kind)
        cfg_path.unlink()
        if hostile.is_symlink():
            cfg_path.symlink_to(os.readlink(hostile))
        else:
            hostile.rename(cfg_path)
        with caplog.at_level(logging.ERROR, logger="edge.service"):
            done, result = _finishes(svc.reload)
        assert done, f"reload of {kind} did not return"
        assert result is False, result
        assert svc.config.link.heartbeat_hz == 20.0 and svc.reloads_rejected == 1 and len(stages.configs) == 1
        assert any("keeping the running config" in r.getMessage() for r in caplog.records)
    finally:
        svc.close()


def test_reload_survives_a_loader_or_builder_that_raises_anything(tmp_path, caplog):
    stages = Stages()
    cfg_path = write_config(tmp_path / "robot.yaml", hz=20.0)
    calls = {"n": 0}

    def loader(path):
        calls["n"] += 1
        if calls["n"] == 2:
            raise ValueError("day is out of range for month")
        return load_config(path)

    svc = Service(cfg_path, notifier=RecordingNotifier(stages.events), watchdog_s=None, loader=loader, builder=stages)
    svc.start()
    try:
        with caplog.at_level(logging.ERROR, logger="edge.service"):
            assert svc.reload() is False  # the loader's ValueError
            write_config(cfg_path, hz=10.0)
            stages.fail_with = RuntimeError("the driver fell over")
            assert svc.reload() is False  # the builder's RuntimeError
        messages = [r.getMessage() for r in caplog.records]
        assert any("ValueError: day is out of range for month" in m for m in messages)
        assert any("RuntimeError: the driver fell over" in m for m in messages)
        assert svc.config.link.heartbeat_hz == 20.0 and svc.reloads_rejected == 2
        stages.fail_with = None
        assert svc.reload() is True and svc.config.link.heartbeat_hz == 10.0  # a good file still switches
    finally:
        svc.close()


# ----- 2. input that would hang or exhaust memory: exit 2, short messages ------------------------
@pytest.mark.parametrize("kind", HANGS)
def test_config_that_would_hang_or_exhaust_memory_is_refused(tmp_path, kind):
    path = _hostile(tmp_path, kind)
    done, result = _finishes(lambda: load_config(path))
    assert done, f"{kind}: load_config did not return"
    assert isinstance(result, ConfigError), result
    message = str(result)
    assert message.startswith(str(path)) and len(message) < 600, message[:2000]
    expected = {"fifo": "not a regular file", "dev_zero": "not a regular file", "dev_urandom": "not a regular file",
                "fifty_mb": "larger than the 1048576", "folder": "is a folder", "alias_bomb": "aliases",
                "many_names": "more than"}
    assert expected[kind] in message, message


def test_every_error_line_is_short_whatever_the_value():
    data = {"detector": {"confidence": ["x" * 1000] * 1000, "names": ["a" * 5000]}, "link": {"url": "/dev/" + "y" * 3000},
            "k" * 100_000: 1, "ranging": {f"c{i}": {"method": "known_size", "width_m": 0.1} for i in range(300)}}
    with pytest.raises(ConfigError) as info:
        parse_config(data, base_dir=REPO)
    lines = str(info.value).splitlines()
    assert len(lines) == 5 and all(len(line) < 500 for line in lines), [len(line) for line in lines]
    assert any("link.url: expected 1 to 2048 characters, got 3005" in line for line in lines)
    assert any("ranging: expected at most 256 items, got 300" in line for line in lines)


def test_many_class_names_are_refused_without_a_quadratic_duplicate_check():
    names = [f"c{i}" for i in range(100_000)]
    done, result = _finishes(lambda: parse_config({"detector": {"names": names}}, base_dir=REPO, check_files=False))
    assert done and isinstance(result, ConfigError), result
    assert "detector.names: expected 1 to 256 items" in str(result)
    with pytest.raises(ConfigError, match=r"lists 'c7' more than once"):
        parse_config({"detector": {"names": names[:200] + ["c7"]}}, base_dir=REPO, check_files=False)


# ----- 3. tracebacks: check-config exits 2 with a clear message ----------------------------------
@pytest.mark.parametrize("kind, fragment", [
    ("timestamp", "zz: unknown key"),
    ("timestamp_url", "camera.intrinsics: required for source"),  # the date stayed a string: a path
    ("bad_float", ":2:15: YAML syntax error: not a number: 'abc'"),
    ("bad_int", ":2:19: YAML syntax error: not an integer: 'abc'"),
    ("huge_int", "YAML syntax error: not an integer: 4301 characters, more than the 100 a number may have"),
    ("nested_lists", "YAML syntax error"),
    ("nested_maps", "YAML syntax error: nested deeper than 32 levels"),
    ("long_model", "detector.model: not a usable path (100000 characters"),
    ("non_utf8", ":2: not UTF-8 text (byte 0xff"),
    ("folder", "is a folder, expected a YAML file"),
    ("set_names", "sets have no order; write a list"),
])
def test_check_config_exits_2_with_a_clear_message(tmp_path, capsys, kind, fragment):
    path = _hostile(tmp_path, kind)
    assert cli.main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err, err[:2000]
    assert len(err) < 1000


def test_dates_stay_strings_and_explicit_timestamps_are_refused(tmp_path):
    p = tmp_path / "robot.yaml"
    p.write_text("source:\n  url: sim://warehouse\ndetector:\n  names: [2024-02-03, box]\n")
    cfg = load_config(p, check_files=False)
    assert cfg.detector.names == ("2024-02-03", "box")
    p.write_text("detector:\n  names: [!!timestamp 2024-02-03]\n")
    with pytest.raises(ConfigError, match=r":2:11: YAML syntax error: tag:yaml.org,2002:timestamp: write dates"):
        load_config(p)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "random.onnx"
    build_random_conv_yolo(path, input_hw=(320, 320), nc=3, seed=1, names=["tomato", "label", "box"], score_bias=0.0)
    return path


def _measure_config(tmp_path: Path, model: Path) -> Path:
    cfg = {"source": {"url": "sim://greenhouse"}, "camera": {"intrinsics": str(SIM_CAMERA), "mount": {"z_m": 0.9}},
           "detector": {"model": str(model), "names": ["tomato", "label", "box"]},
           "ranging": {"tomato": {"method": "known_size", "shape": "sphere", "width_m": 0.07}}}
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _image(tmp_path: Path, h: int = 480, w: int = 640) -> Path:
    import cv2

    p = tmp_path / f"img_{h}x{w}.png"
    cv2.imwrite(str(p), np.full((h, w, 3), 90, np.uint8))
    return p


def test_measure_a_very_thin_image_is_detected_not_a_cv2_error(tmp_path, capsys, model):
    from detectors.yolo_ops import letterbox

    out, box = letterbox(np.zeros((4, 10000, 3), np.uint8), (320, 320))
    assert out.shape == (320, 320, 3) and box.resized_hw == (1, 320)
    # detected without a cv2.error; the 640x480 calibration cannot describe it: the image is
    # answered unranged (uncalibrated) with the reason, and stderr names the way out
    rc = cli.main(["measure", str(_image(tmp_path, 4, 10000)), "--config", str(_measure_config(tmp_path, model)), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0 and "Traceback" not in err, err
    answer = json.loads(out.strip())
    assert answer["camera"]["kind"] == "uncalibrated"
    assert "does not fit this 10000x4 image" in answer["camera"]["how"]
    assert all(t["range_m"] is None and t["status"] == "uncalibrated" for t in answer["targets"])
    assert "--hfov-deg" in err


def test_measure_an_image_path_too_long_for_the_file_system_is_a_clear_error(tmp_path, capsys, model):
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([{"class": "tomato", "box_xyxy": [100, 100, 140, 140]}]))
    rc = cli.main(["measure", "p" * 5000, "--boxes", str(boxes), "--config", str(_measure_config(tmp_path, model))])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot be read: File name too long" in err and len(err) < 300, err[:500]


BOX = [100, 100, 140, 140]


@pytest.mark.parametrize("content, fragment", [
    ([{"class": "tomato", "box_xyxy": BOX, "confidence": "high"}], "[0].confidence: 'high' is not a number in 0..1"),
    ([{"class": "tomato", "box_xyxy": BOX, "confidence": None}], "[0].confidence: None is not a number in 0..1"),
    ([{"class": "tomato", "box_xyxy": BOX, "confidence": [0.5]}], "[0].confidence: [0.5] is not a number in 0..1"),
    ([{"class": "tomato", "box_xyxy": BOX, "confidence": -0.5}], "[0].confidence: -0.5 is not a number in 0..1"),
    ('[{"class": "tomato", "box_xyxy": [100, 100, 140, 140], "confidence": NaN}]', "NaN is not a number JSON allows"),
    ('[{"class": "tomato", "box_xyxy": [100, 100, 140, 1e999]}]', "[0].box_xyxy: expected 4 finite numbers"),
    ([{"class": ["tomato"], "box_xyxy": BOX}], "[0].class: ['tomato'] is not one of"),
    ([{"class": "tomato", "box": BOX}], "[0]: unknown key 'box' (the keys are class, box_xyxy, confidence)"),
    ([{"class": "tomato", "box_xyxy": BOX}, {"box_xyxy": BOX}], "[1]: no 'class' (expected"),
    (["tomato"], "[0]: expected {\"class\": name"),
    ("[" * 100_000 + "]" * 100_000, "not usable JSON: RecursionError"),
    (b"[{\"class\": \"tom\xffato\"}]", ":1: not UTF-8 text"),
    ("folder", "is a folder, expected a boxes file"),
])
def test_measure_boxes_file_errors_are_clear(tmp_path, capsys, model, content, fragment):
    boxes = tmp_path / "boxes.json"
    if content == "folder":
        boxes.mkdir()
    elif isinstance(content, bytes):
        boxes.write_bytes(content)
    elif isinstance(content, str):
        boxes.write_text(content)
    else:
        boxes.write_text(json.dumps(content))
    rc = cli.main(["measure", str(_image(tmp_path)), "--boxes", str(boxes), "--config",
                   str(_measure_config(tmp_path, model)), "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and fragment in err and "Traceback" not in err, err[:2000]


# ----- 4. values that pass the check must be values the run can use ------------------------------
@pytest.mark.parametrize("values, fragment", [
    ({"pipeline": {"max_fps": 1.0e-300}}, "pipeline.max_fps: 1e-300 is not between 0.01 and 1000"),
    ({"link": {"baudrate": 10**20}}, "link.baudrate: 100000000000000000000 is not between 50 and 20000000"),
    ({"source": {"url": "sim://warehouse", "fps": 1.0e19}}, "source.fps: 1e+19 is not between 0.01 and 1000"),
    ({"camera": {"mount": {"x_m": 9.2e18}}}, "camera.mount.x_m: 9.2e+18 is not between -100 and 100"),
    ({"detector": {"imgsz": [7, 13]}}, "detector.imgsz[0]: 7 is not a multiple of 32"),
    ({"detector": {"imgsz": [0, 8192]}}, "detector.imgsz[1]: 8192 is not between 32 and 4096"),
    ({"detector": {"imgsz": [320, 330]}}, "detector.imgsz[1]: 330 is not a multiple of 32"),
    ({"source": {"url": "sim://moon"}}, "source.url: sim://moon: unknown scene 'moon'"),
    ({"source": {"url": "sim://warehouse?period=nan&fps=inf"}}, "source.url: sim://warehouse?period=nan&fps=inf: fps must be in 0..1000"),
    ({"source": {"url": "sim://warehouse?stereo=inf"}}, "source.url: sim://warehouse?stereo=inf: fps must be in 0..1000, stereo in 0..10 (metres)"),
    ({"camera": {"intrinsics": "/etc/passwd"}}, "camera.intrinsics: not a camera calibration: /etc/passwd"),
    ({"camera": {"stereo": {"calibration": "/etc/passwd"}}}, "camera.stereo.calibration: not a stereo calibration: /etc/passwd"),
    ({"source": {"url": "sim://warehouse", "width": 641, "height": 480}, "camera": {"intrinsics": str(SIM_CAMERA)}},
     "source.width: 641x480 does not fit camera.intrinsics"),
    ({"source": {"url": "clips/missing.mp4"}, "camera": {"intrinsics": str(SIM_CAMERA)}},
     "source.url: " + str(REPO / "clips" / "missing.mp4") + ": no such video file or image folder"),
    ({"source": {"url": "sim://warehouse?cache=1&period=3600"}}, "source.url: sim://warehouse?cache=1&period=3600: cache=1 keeps period x fps = 54000 frames"),
])
def test_values_no_run_can_use_are_refused_by_the_check(values, fragment):
    with pytest.raises(ConfigError) as info:
        parse_config(values, source="robot.yaml", base_dir=REPO)
    assert f"robot.yaml: {fragment}" in str(info.value), str(info.value)


def test_a_calibration_with_a_date_in_it_loads_at_check_and_at_run(tmp_path):
    from edge.camera_model import CameraModel

    cal = tmp_path / "cam.yaml"
    cal.write_text("created: 2024-02-30\n" + SIM_CAMERA.read_text())  # an impossible date: a string, not an error
    assert CameraModel.from_yaml(cal).image_size_wh == (640, 480)
    cfg = parse_config({"source": {"url": "sim://warehouse"}, "camera": {"intrinsics": str(cal)}}, base_dir=tmp_path)
    assert cfg.camera.intrinsics == cal


def test_the_sim_scenes_a_url_may_name_are_the_simulator_s():
    from drivers.sim_url import SIM_SCENES
    from sim.scenes import SCENE_KINDS

    assert set(SIM_SCENES) == set(SCENE_KINDS)


def test_set_of_names_is_refused_so_class_ids_cannot_change_between_restarts(tmp_path):
    p = tmp_path / "robot.yaml"
    p.write_text("detector:\n  names: !!set {tomato, label, box}\n")
    with pytest.raises(ConfigError, match=r"robot.yaml:2:10: YAML syntax error: tag:yaml.org,2002:set: sets have no order"):
        load_config(p)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_config(tmp_path: Path, model: Path, link_url: str, **pipeline) -> Path:
    cfg = {"source": {"url": "sim://warehouse?fps=0&seed=2"}, "camera": {"intrinsics": str(SIM_CAMERA), "mount": {"z_m": 0.6}},
           "detector": {"model": str(model)}, "link": {"url": link_url}, "pipeline": pipeline}
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def test_smallest_accepted_max_fps_runs(tmp_path, model):
    # the lower bound itself: one frame, then a wait the loop can compute (1e-300 overflowed)
    path = _run_config(tmp_path, model, "loop://", max_fps=0.01)
    assert cli.main(["check-config", str(path)]) == 0
    assert cli.main(["run", "--config", str(path), "--frames", "1"]) == 0


# ----- 5. --json is strict JSON ------------------------------------------------------------------
def _strict_loads(line: str):
    def refuse(name):
        raise AssertionError(f"{name} in JSON output: {line}")

    return json.loads(line, parse_constant=refuse)


def test_strict_json_turns_non_finite_numbers_into_null():
    from edge.results import FrameResult, strict_json
    from edge.types import Target

    t = Target("box", 0, float("nan"), (1.0, 2.0, 3.0, float("inf")), range_m=float("nan"), status="no_range")
    line = strict_json(FrameResult(1, 2, 1, "sim://x", (t,), 0, 0).to_json_dict())
    (target,) = _strict_loads(line)["targets"]
    assert target["confidence"] is None and target["range_m"] is None and target["box_xyxy"] == [1.0, 2.0, 3.0, None]
    assert strict_json({"a": [1.5, -math.inf]}) == '{"a": [1.5, null]}'


def test_measure_json_with_a_nan_confidence_box_is_refused_not_printed(tmp_path, capsys, model):
    boxes = tmp_path / "boxes.json"
    boxes.write_text('[{"class": "tomato", "box_xyxy": [100, 100, 140, 140], "confidence": NaN}]')
    rc = cli.main(["measure", str(_image(tmp_path)), "--boxes", str(boxes), "--config",
                   str(_measure_config(tmp_path, model)), "--json"])
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == "" and "NaN is not a number JSON allows" in captured.err


# ----- 6. a bounded run that sent nothing exits non-zero ----------------------------------------
def test_bounded_run_whose_link_never_came_up_exits_1_and_says_so(tmp_path, model, caplog):
    path = _run_config(tmp_path, model, f"socket://127.0.0.1:{_free_port()}")  # nobody listens there
    with caplog.at_level(logging.ERROR, logger="edge.service"):
        assert run_service(path, max_frames=2, install_signals=False) == 1
    assert any("never came up" in r.getMessage() and "no packet sent" in r.getMessage() for r in caplog.records)


def test_bounded_run_over_a_working_link_exits_0(tmp_path, model):
    assert cli.main(["run", "--config", str(_run_config(tmp_path, model, "loop://")), "--frames", "2"]) == 0
