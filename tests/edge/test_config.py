"""edge.config: schema, messages with key paths, path resolution, immutability, shipped configs."""

from __future__ import annotations

import copy
import json
import pickle
import re
from pathlib import Path

import pytest
import yaml

from edge import config as cfgmod
from edge.camera_model import MountPose
from edge.config import (
    RANGING_METHODS,
    Config,
    check_config_main,
    default_config_path,
    load_config,
    load_row_curve,
    parse_config,
)
from edge.errors import ConfigError
from edge.ranging.registry import METHOD_CODES

REPO = Path(__file__).resolve().parents[2]
BASE = Path("/robot/cfg")


def base() -> dict:
    """A minimal valid config: a sim source (no calibration needed) and one known-size class."""
    return {
        "source": {"url": "sim://warehouse"},
        "ranging": {"tomato": {"method": "known_size", "shape": "sphere", "width_m": 0.065}},
    }


def with_values(data: dict, values: dict) -> dict:
    """``data`` with each dotted key path in ``values`` set (intermediate mappings created)."""
    data = copy.deepcopy(data)
    for dotted, value in values.items():
        node = data
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return data


def errors_of(data, **kw) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(data, source="robot.yaml", base_dir=BASE, check_files=False, **kw)
    return str(info.value).splitlines()


DEV = {"source.url": "/dev/video0", "camera.intrinsics": "cam.yaml"}  # a real camera, calibrated
ROW_CURVE = {"model": "exp2", "coeffs": [3.0, -0.01, 0.5, -0.001], "valid_rows": [200, 470], "rms_m": 0.02}

# (values set on top of base(), the one expected error line after "robot.yaml: ")
BAD = [
    ({"detector.confidence": 1.7}, "detector.confidence: 1.7 is not between 0 and 1"),
    ({"detector.iou": -0.1}, "detector.iou: -0.1 is not between 0 and 1"),
    ({"detector.max_detections": 0}, "detector.max_detections: 0 is not between 1 and 1000"),
    ({"detector.max_detections": 1001}, "detector.max_detections: 1001 is not between 1 and 1000"),
    ({"detector.max_detections": 2.5}, "detector.max_detections: expected an integer, got number 2.5"),
    ({"detector.class_confidence": {"label": 1.5}}, "detector.class_confidence.label: 1.5 is not between 0 and 1"),
    ({"detector.imgsz": [640]}, "detector.imgsz: expected 2 items, got 1: [640]"),
    ({"detector.imgsz": [480, 640, 320]}, "detector.imgsz: expected 2 items, got 3: [480, 640, 320]"),
    ({"detector.imgsz": [0, 320]}, "detector.imgsz[0]: 0 is not between 32 and 4096"),
    ({"detector.imgsz": "640"}, "detector.imgsz: expected a list, got string '640'"),
    ({"detector.names": []}, "detector.names: expected 1 to 256 items, got 0: []"),
    ({"detector.names": ["tomato", "tomato"]}, "detector.names: lists 'tomato' more than once"),
    ({"detector.names": ["tomato", ""]}, "detector.names[1]: expected 1 to 100 characters, got 0: ''"),
    ({"detector.threads": 0}, "detector.threads: 0 is not between 1 and 1024"),
    ({"source.width": -1}, "source.width: -1 is not in (0, 16384]"),
    ({"source.fps": "30"}, "source.fps: expected a number, got string '30'"),
    ({"source.fourcc": "MJPEG"}, "source.fourcc: expected 4 characters, got 5: 'MJPEG'"),
    ({"source.url": ""}, "source.url: expected 1 to 2048 characters, got 0: ''"),
    ({"source.url": "sin://warehouse"}, "source.url: unknown scheme sin:// (did you mean sim://?)"),
    ({"source": "sim://warehouse"}, "source: expected a mapping, got string 'sim://warehouse'"),
    ({"camera.mount.z_m": -0.1}, "camera.mount.z_m: -0.1 is not between 0 and 100"),
    ({"camera.mount.pitch_deg": 190}, "camera.mount.pitch_deg: 190 is not between -180 and 180"),
    ({"camera.mount.roll_deg": -180.5}, "camera.mount.roll_deg: -180.5 is not between -180 and 180"),
    ({"camera.mount.yaw_deg": float("nan")}, "camera.mount.yaw_deg: expected a finite number, got number nan"),
    ({"camera.mount.x_m": "1 m"}, "camera.mount.x_m: expected a number, got string '1 m'"),
    ({"camera.stereo": {"rectified": True}}, "camera.stereo: rectified: true needs baseline_m"),
    ({"camera.stereo": {"rectified": False}}, "camera.stereo: rectified: false needs calibration"),
    ({"camera.stereo": {"rectified": True, "baseline_m": -0.06}}, "camera.stereo.baseline_m: -0.06 is not in (0, 100]"),
    (
        {"camera.stereo": {"rectified": True, "baseline_m": 0.06, "max_disparity_px": 100}},
        "camera.stereo.max_disparity_px: 100 is not a multiple of 16",
    ),
    ({"camera.stereo": {"rectified": True, "baseline_m": 0.06, "block_size": 4}}, "camera.stereo: block_size: 4 must be odd"),
    ({"link.baudrate": 0}, "link.baudrate: 0 is not between 50 and 20000000"),
    ({"link.baudrate": True}, "link.baudrate: expected an integer, got boolean True"),
    ({"link.protocol": "mavlnk"}, "link.protocol: 'mavlnk' is not one of binary, text"),
    ({"link.heartbeat_hz": 0}, "link.heartbeat_hz: 0 is not between 0.1 and 100"),
    ({"link.heartbeat_hz": 0.05}, "link.heartbeat_hz: 0.05 is not between 0.1 and 100"),
    ({"link.heartbeat_hz": 101}, "link.heartbeat_hz: 101 is not between 0.1 and 100"),
    ({"link.max_targets": 256}, "link.max_targets: 256 is not between 0 and 255"),
    ({"link.queue_packets": 0}, "link.queue_packets: 0 is not between 1 and 10000"),
    ({"link.max_age_s": 0}, "link.max_age_s: 0 is not in (0, 60]"),
    ({"link.url": "lop://"}, "link.url: unknown scheme lop:// (did you mean loop://?)"),
    ({"link.url": "socket://localhost"}, "link.url: link URL 'socket://localhost': socket:// needs HOST:PORT"),
    ({"link.url": "socket://localhost:70000"}, "link.url: link URL 'socket://localhost:70000': bad port"),
    ({"link.url": "ttyACM0"}, "link.url: link URL 'ttyACM0': not an absolute device path and no scheme"),
    ({"link.url": "spy://loop://"}, "link.url: link URL 'spy://loop://': spy:// wraps a device path"),
    ({"link.url": "hwgrep://"}, "link.url: link URL 'hwgrep://': hwgrep:// needs an argument"),
    ({"source.width": 640}, "source: width is set but height is not: give both (the size of one view for stereo) or neither"),
    ({"source.height": 480}, "source: height is set but width is not"),
    ({"ranging.tomato.depth_map": {"lower_mm": 100.5}},
     "ranging.tomato.depth_map.lower_mm: expected an integer, got number 100.5"),
    ({"ranging.tomato.depth_map": {"upper_mm": 5000.0}},
     "ranging.tomato.depth_map.upper_mm: expected an integer, got number 5000.0"),
    ({"pipeline.max_fps": -5}, "pipeline.max_fps: -5 is not between 0.01 and 1000"),
    ({"service.watchdog": "yes"}, "service.watchdog: expected true or false, got string 'yes'"),
    ({"service.status_interval_s": 0}, "service.status_interval_s: 0 is not in (0, 86400]"),
    ({"log.level": "VERBOSE"}, "log.level: 'VERBOSE' is not one of DEBUG, INFO, WARNING, ERROR"),
    ({"ranging": ["tomato"]}, "ranging: expected a mapping, got list ['tomato']"),
    ({"ranging.tomato": "known_size"}, "ranging.tomato: expected a mapping, got string 'known_size'"),
    ({"ranging.tomato.method": "knwon_size"}, "ranging.tomato.method: 'knwon_size' is not one of known_size, "
     "ground_plane, row_curve, stereo, depth_map, pnp (did you mean known_size?)"),
    ({"ranging.tomato.method": ["known_size", "stereoo"]}, "ranging.tomato.method[1]: 'stereoo' is not one of"),
    ({"ranging.tomato.method": []}, "ranging.tomato.method: expected at least 1 item, got 0: []"),
    ({"ranging.tomato.method": ["known_size", "known_size"]}, "ranging.tomato.method: lists 'known_size' more than once"),
    ({"ranging.tomato": {"shape": "sphere", "width_m": 0.065}}, "ranging.tomato.method: required key is missing"),
    ({"ranging.tomato": {"method": "known_size"}}, "ranging.tomato: known_size needs width_m and/or height_m"),
    ({"ranging.tomato.width_m": 0}, "ranging.tomato.width_m: 0 is not in (0, 100]"),
    ({"ranging.tomato.shape": "ball"}, "ranging.tomato.shape: 'ball' is not one of sphere, plate, cuboid"),
    ({"ranging.tomato.height_m": 0.07}, "ranging.tomato: a sphere has one diameter, but width_m 0.065 and height_m 0.07 differ"),
    ({"ranging.tomato.depth_m": 0.05}, "ranging.tomato: depth_m is only used with shape: cuboid (shape is sphere)"),
    ({"ranging.tomato.sigma_px": 0}, "ranging.tomato.sigma_px: 0 is not in (0, 1000]"),
    ({"ranging.r": {"method": "row_curve"}}, "ranging.r: row_curve needs row_curve (inline) or curve_file"),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": dict(ROW_CURVE, coeffs=[1.0, 2.0, 3.0])}},
        "ranging.r.row_curve: coeffs: model exp2 needs 4 coefficients (a, b, c, f), got 3",
    ),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": dict(ROW_CURVE, model="poly3", coeffs=[1.0] * 5)}},
        "ranging.r.row_curve: coeffs: model poly3 needs 4 coefficients (c0, c1, c2, c3), got 5",
    ),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": dict(ROW_CURVE, model="exp3")}},
        "ranging.r.row_curve.model: 'exp3' is not one of exp2, poly3 (did you mean exp2?)",
    ),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": dict(ROW_CURVE, valid_rows=[470, 200])}},
        "ranging.r.row_curve.valid_rows: [470.0, 200.0]: the first value must be below the second",
    ),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": dict(ROW_CURVE, rms_m=-0.01)}},
        "ranging.r.row_curve.rms_m: -0.01 is not >= 0",
    ),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": {k: v for k, v in ROW_CURVE.items() if k != "coeffs"}}},
        "ranging.r.row_curve.coeffs: required key is missing",
    ),
    (
        {"ranging.r": {"method": "row_curve", "row_curve": ROW_CURVE, "curve_file": "r.yaml"}},
        "ranging.r: give row_curve or curve_file, not both",
    ),
    # rules that span sections
    ({"source.url": "/dev/video0"}, "camera.intrinsics: required for source /dev/video0 (only sim:// and oak://"),
    (
        {"camera.mount.z_m": 0.0, "ranging.box": {"method": "ground_plane"}},
        "camera.mount.z_m: ranging.box uses ground_plane, which needs the camera height above the floor (> 0), got 0.0",
    ),
    ({"source.right_url": "sim://warehouse"}, "camera.stereo: source.right_url is set, so camera.stereo is needed"),
    ({**DEV, "ranging.tomato.method": ["known_size", "stereo"]}, "ranging.tomato.method: stereo needs camera.stereo"),
    ({**DEV, "ranging.tomato.method": ["depth_map"]},
     "ranging.tomato.method: depth_map needs a depth source (oak:// or replay:// or sim://...?depth=1), source.url is /dev/video0"),
    ({"source.url": "sim://greenhouse?seed=2", "ranging.tomato.method": ["depth_map"]},
     "ranging.tomato.method: depth_map on sim://greenhouse?seed=2 needs its depth image: add ?depth=1 to source.url"),
    ({"source.url": "sim://greenhouse?depth=0", "ranging.tomato.method": ["depth_map"]},
     "ranging.tomato.method: depth_map on sim://greenhouse?depth=0 needs its depth image"),
    ({"source.url": "sim://greenhouse", "ranging.tomato.method": ["known_size", "stereo"]},
     "ranging.tomato.method: stereo on sim://greenhouse needs a rendered pair: add ?stereo=0.06 (the baseline in metres) "
     "to source.url or configure camera.stereo"),
    ({"source.url": "sim://greenhouse?stereo=0", "ranging.tomato.method": "stereo"},
     "ranging.tomato.method: stereo on sim://greenhouse?stereo=0 needs a rendered pair: add ?stereo=0.06"),
    ({"detector.names": ["tomatoe"]}, "ranging.tomato: not a class of detector.names (did you mean tomatoe?)"),
    ({"detector.names": ["pear", "apple"]}, "ranging.tomato: not a class of detector.names (pear, apple)"),
    (
        {"detector.names": ["tomato", "label"], "detector.class_confidence": {"lable": 0.4}},
        "detector.class_confidence.lable: not a class of detector.names (did you mean label?)",
    ),
]


@pytest.mark.parametrize("values, expected", BAD, ids=[e.split(":")[0] + f"-{i}" for i, (_, e) in enumerate(BAD)])
def test_bad_value_names_file_key_and_reason(values, expected):
    lines = errors_of(with_values(base(), values))
    assert len(lines) == 1, lines
    assert lines[0].startswith("robot.yaml: " + expected), lines[0]


GOOD = [
    ({"detector.confidence": 0}, lambda c: c.detector.confidence == 0.0),
    ({"detector.confidence": 1}, lambda c: c.detector.confidence == 1.0),
    ({"detector.imgsz": 320}, lambda c: c.detector.imgsz == (320, 320)),
    ({"detector.imgsz": [256, 320]}, lambda c: c.detector.imgsz == (256, 320)),
    ({"detector.names": ["tomato", "box"]}, lambda c: c.detector.names == ("tomato", "box")),
    ({"link.heartbeat_hz": 100}, lambda c: c.link.heartbeat_hz == 100.0),
    ({"link.heartbeat_hz": 0.1}, lambda c: c.link.heartbeat_hz == 0.1),
    ({"link.heartbeat_hz": None}, lambda c: c.link.heartbeat_hz == 2.0),  # the protocol's rate
    ({"link.heartbeat_hz": None, "link.protocol": "mavlink"}, lambda c: c.link.heartbeat_hz == 1.0),
    ({"link.heartbeat_hz": 2, "link.protocol": "mavlink"}, lambda c: c.link.heartbeat_hz == 2.0),
    ({"link.url": "/dev/serial/by-id/usb-MCU-if00"}, lambda c: c.link.url == "/dev/serial/by-id/usb-MCU-if00"),
    ({"link.url": "COM3"}, lambda c: c.link.url == "COM3"),
    ({"source.width": 640, "source.height": 480}, lambda c: (c.source.width, c.source.height) == (640, 480)),
    (
        {"source.url": "sim://greenhouse?depth=1", "ranging.tomato.method": "depth_map",
         "ranging.tomato.depth_map": {"lower_mm": 150, "upper_mm": 4000}},
        lambda c: (c.ranging["tomato"].depth_map.lower_mm, c.ranging["tomato"].depth_map.upper_mm) == (150, 4000)
        and isinstance(c.ranging["tomato"].depth_map.lower_mm, int),
    ),
    ({"source.url": "oak://", "ranging.tomato.method": "depth_map"}, lambda c: c.ranging["tomato"].method == ("depth_map",)),
    ({"link.max_targets": 0}, lambda c: c.link.max_targets == 0),
    ({"link.max_targets": 255}, lambda c: c.link.max_targets == 255),
    ({"link.url": "socket://127.0.0.1:5760"}, lambda c: c.link.url == "socket://127.0.0.1:5760"),
    ({"link.url": "spy:///dev/ttyACM0"}, lambda c: c.link.url == "spy:///dev/ttyACM0"),
    ({"camera.mount.pitch_deg": -180, "camera.mount.yaw_deg": 180}, lambda c: c.camera.mount.yaw_deg == 180.0),
    ({"log.level": "debug"}, lambda c: c.log.level == "DEBUG"),
    ({"source.url": "oak://"}, lambda c: c.source.scheme == "oak" and c.camera.intrinsics is None),
    ({"source.url": "SIM://greenhouse"}, lambda c: c.source.scheme == "sim"),
    ({"source.url": 0, "camera.intrinsics": "c.yaml"}, lambda c: c.source.url == "0" and c.source.scheme is None),
    (
        {"source.url": "v4l2src device=/dev/video0 ! videoconvert ! appsink", "camera.intrinsics": "c.yaml"},
        lambda c: c.source.url.startswith("v4l2src") and c.source.scheme is None,
    ),
    ({"source.url": "rtsp://10.0.0.5:554/stream", "camera.intrinsics": "c.yaml"}, lambda c: c.source.scheme == "rtsp"),
    ({"ranging.tomato.method": "known_size"}, lambda c: c.ranging["tomato"].method == ("known_size",)),
    (
        {"ranging.tomato.method": ["known_size", "stereo"], "source.url": "sim://greenhouse?stereo=0.06"},
        lambda c: c.ranging["tomato"].method == ("known_size", "stereo") and c.ranging["tomato"].fused,
    ),
    ({"ranging.tomato.height_m": 0.065}, lambda c: c.ranging["tomato"].height_m == 0.065),
    (
        {"ranging.crate": {"method": "known_size", "shape": "cuboid", "width_m": 0.6, "height_m": 0.4, "depth_m": 0.4}},
        lambda c: c.ranging["crate"].depth_m == 0.4,
    ),
    ({"ranging.label": {"method": "known_size", "width_m": 0.1}}, lambda c: c.ranging["label"].shape == "plate"),
    ({"camera": None, "link": None}, lambda c: c.camera.mount.z_m == 0.0 and c.link.url == "loop://"),
    (
        {"camera.stereo": {"rectified": True, "baseline_m": 0.075}},
        lambda c: c.camera.stereo.baseline_m == 0.075 and c.camera.stereo.max_disparity_px == 128,
    ),
]


@pytest.mark.parametrize("values, check", GOOD, ids=[str(v) for v, _ in GOOD])
def test_good_values_are_accepted_and_normalised(values, check):
    cfg = parse_config(with_values(base(), values), source="robot.yaml", base_dir=BASE, check_files=False)
    assert check(cfg)


def test_minimal_config_gets_the_documented_defaults():
    cfg = parse_config({"source": {"url": "sim://greenhouse"}}, base_dir=BASE)
    assert (cfg.detector.confidence, cfg.detector.iou, cfg.detector.max_detections) == (0.25, 0.45, 100)
    assert (cfg.link.url, cfg.link.baudrate, cfg.link.protocol, cfg.link.heartbeat_hz) == ("loop://", 115200, "binary", 2.0)
    assert (cfg.link.max_targets, cfg.link.queue_packets, cfg.link.max_age_s) == (8, 8, 0.5)
    assert cfg.service.watchdog is True and cfg.service.status_interval_s == 10.0
    assert cfg.log.level == "INFO" and cfg.pipeline.max_fps is None and len(cfg.ranging) == 0
    assert parse_config({}, base_dir=BASE).source.url == "sim://warehouse"


@pytest.mark.parametrize(
    "values, expected",
    [
        ({"link.baudrat": 9600}, ["link.baudrat: unknown key (did you mean baudrate?)"]),
        ({"detecter": {}}, ["detecter: unknown key (did you mean detector?)"]),
        ({"ranging.tomato.widht_m": 0.06}, ["ranging.tomato.widht_m: unknown key (did you mean width_m?)"]),
        ({"camera.mount.pitch": 10}, ["camera.mount.pitch: unknown key (did you mean pitch_deg?)"]),
        (
            {"ranging.tomato": {"metod": "known_size", "width_m": 0.065}},
            ["ranging.tomato.method: required key is missing", "ranging.tomato.metod: unknown key (did you mean method?)"],
        ),
    ],
)
def test_unknown_key_is_an_error_with_a_suggestion(values, expected):
    assert errors_of(with_values(base(), values)) == ["robot.yaml: " + line for line in expected]


def test_unknown_key_without_close_match_has_no_suggestion():
    (line,) = errors_of(with_values(base(), {"source.zzzz": 1}))
    assert line == "robot.yaml: source.zzzz: unknown key"


def test_all_errors_are_reported_together_one_per_line():
    data = with_values(
        base(),
        {
            "detector.confidence": 1.7,
            "link.baudrat": 9600,
            "camera.mount.pitch_deg": 200,
            "ranging.tomato.shape": "ball",
            "log.level": 3,
        },
    )
    lines = errors_of(data)
    expected = [
        "camera.mount.pitch_deg: 200 is not between -180 and 180",
        "detector.confidence: 1.7 is not between 0 and 1",
        "ranging.tomato.shape: 'ball' is not one of sphere, plate, cuboid",
        "link.baudrat: unknown key (did you mean baudrate?)",
        "log.level: 3 is not one of DEBUG, INFO, WARNING, ERROR",
    ]
    assert len(lines) == len(expected), lines
    for fragment in expected:
        assert sum(line.startswith("robot.yaml: " + fragment) for line in lines) == 1, (fragment, lines)


def test_cross_section_problems_are_reported_together():
    data = with_values(
        base(),
        {"source.url": "/dev/video0", "ranging.box": {"method": "ground_plane"}, "detector.names": ["tomato"]},
    )
    lines = errors_of(data)
    assert [line.split(": ")[1] for line in lines] == ["camera.intrinsics", "camera.mount.z_m", "ranging.box"]


# ----- files and paths ----------------------------------------------------------------------------
def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


CAM_TEXT = "image_size_wh: [640, 480]\ncamera_matrix: [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]\ndist_coeffs: [0, 0, 0, 0, 0]\n"
CURVE_TEXT = "model: poly3\ncoeffs: [5.0, -0.02, 3.0e-5, -1.0e-8]\nvalid_rows: [240, 479]\nrms_m: 0.015\nsamples: 12\n"


@pytest.fixture
def robot_dir(tmp_path: Path) -> Path:
    d = tmp_path / "robot"
    write(d / "cam.yaml", CAM_TEXT)
    write(tmp_path / "models" / "m.onnx", "not really a model")
    write(d / "curves" / "box.yaml", CURVE_TEXT)
    cam = yaml.safe_load(CAM_TEXT)
    eye, p1 = [[1, 0, 0], [0, 1, 0], [0, 0, 1]], [[500, 0, 319.5, 0], [0, 500, 239.5, 0], [0, 0, 1, 0]]
    p2 = [[500, 0, 319.5, -30], [0, 500, 239.5, 0], [0, 0, 1, 0]]  # baseline 30 / 500 = 0.06 m
    write(d / "stereo.yaml", yaml.safe_dump({"left": cam, "right": cam, "R1": eye, "R2": eye, "P1": p1, "P2": p2}))
    write(d / "clips" / "run1.mp4", "")  # the video file and image folder the sources name
    (d / "frames").mkdir()
    return d


def robot_yaml(d: Path, extra: str = "") -> Path:
    return write(
        d / "robot.yaml",
        "source:\n  url: clips/run1.mp4\n  right_url: frames/\n"
        "camera:\n  intrinsics: cam.yaml\n  mount: {z_m: 0.5}\n  stereo: {calibration: ./stereo.yaml}\n"
        "detector:\n  model: ../models/m.onnx\n"
        "ranging:\n  box:\n    method: row_curve\n    curve_file: curves/box.yaml\n" + extra,
    )


def test_relative_paths_resolve_against_the_config_folder(robot_dir, tmp_path, monkeypatch):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(robot_yaml(robot_dir))
    assert cfg.camera.intrinsics == robot_dir / "cam.yaml"
    assert cfg.camera.stereo.calibration == robot_dir / "stereo.yaml"
    assert cfg.detector.model == tmp_path / "models" / "m.onnx"  # no ".." left
    assert cfg.ranging["box"].curve_file == robot_dir / "curves" / "box.yaml"
    assert cfg.source.url == str(robot_dir / "clips" / "run1.mp4")
    assert cfg.source.right_url == str(robot_dir / "frames") + "/"
    for p in (cfg.camera.intrinsics, cfg.detector.model, cfg.ranging["box"].curve_file):
        assert p.is_absolute() and ".." not in p.parts


def test_absolute_home_and_device_paths(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    data = with_values(base(), {"source.url": "/dev/video2", "camera.intrinsics": "~/cam.yaml", "detector.model": "/opt/m.onnx"})
    cfg = parse_config(data, base_dir=BASE, check_files=False)
    assert cfg.camera.intrinsics == tmp_path / "cam.yaml"
    assert cfg.detector.model == Path("/opt/m.onnx")
    assert cfg.source.url == "/dev/video2"


def test_curve_file_is_loaded_into_row_curve(robot_dir):
    entry = load_config(robot_yaml(robot_dir)).ranging["box"]
    expected = yaml.safe_load(CURVE_TEXT)
    assert entry.row_curve.model == expected["model"]
    assert entry.row_curve.coeffs == tuple(expected["coeffs"])
    assert entry.row_curve.valid_rows == tuple(expected["valid_rows"])
    assert entry.row_curve.rms_m == expected["rms_m"]


def test_a_config_with_a_curve_file_parses_back_from_its_dict_with_the_curve_inline(robot_dir, tmp_path):
    # what a recording stores and `edge replay --config` re-reads: the file need not be there
    cfg = load_config(robot_yaml(robot_dir))
    data = cfg.to_dict()
    assert data["ranging"]["box"]["curve_file"] is None and data["ranging"]["box"]["row_curve"] is not None
    back = parse_config(data, base_dir=tmp_path, check_files=False)
    assert back.ranging["box"].row_curve == cfg.ranging["box"].row_curve


def test_a_curve_for_a_method_that_does_not_read_it_is_an_error(robot_dir):
    path = robot_yaml(robot_dir)
    path.write_text(path.read_text().replace("method: row_curve", "method: known_size\n    width_m: 0.3"))
    with pytest.raises(ConfigError, match="ranging.box: curve_file is only used by method row_curve "
                                          r"\(method is known_size\)"):
        load_config(path)
    path.write_text(path.read_text().replace("method: known_size", "method: [known_size, row_curve]"))
    assert load_config(path).ranging["box"].row_curve is not None


def test_bad_curve_file_is_reported_with_the_key_and_the_file(robot_dir):
    write(robot_dir / "curves" / "box.yaml", "model: exp2\ncoeffs: [1, 2]\nvalid_rows: [240, 479]\nrms_m: 0.01\n")
    with pytest.raises(ConfigError) as info:
        load_config(robot_yaml(robot_dir))
    (line,) = str(info.value).splitlines()
    curve = robot_dir / "curves" / "box.yaml"
    assert line.startswith(f"{robot_dir / 'robot.yaml'}: ranging.box.curve_file: {curve}: ")
    assert "model exp2 needs 4 coefficients" in line


def test_load_row_curve_names_the_file_and_key(tmp_path):
    p = write(tmp_path / "c.yaml", "model: exp2\ncoeffs: [1, 2, 3, 4]\nvalid_rows: [10, 400]\nrms_m: -1\n")
    with pytest.raises(ConfigError, match=re.escape(f"{p}: rms_m: -1 is not >= 0")):
        load_row_curve(p)


def test_missing_files_are_reported_with_their_keys(robot_dir):
    for name in ("cam.yaml", "curves/box.yaml"):
        (robot_dir / name).unlink()
    path = robot_yaml(robot_dir)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    lines = str(info.value).splitlines()
    assert lines == [
        f"{path}: camera.intrinsics: {robot_dir / 'cam.yaml'}: file not found (make one with `edge calibrate intrinsics`)",
        f"{path}: ranging.box.curve_file: {robot_dir / 'curves' / 'box.yaml'}: file not found (fit one with `edge calibrate`)",
    ]
    assert load_config(path, check_files=False).ranging["box"].row_curve is None


# ----- reading the file ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("source:\n  url: sim://x\n  width: 640: 3\n", 3, "mapping values are not allowed"),
        ("link:\n  url: loop://\ndetector:\n  imgsz: [480, 640\nlog: {}\n", 5, "expected ',' or ']'"),
        ("source:\n\turl: sim://x\n", 2, "cannot start any token (while scanning for the next token) "
                                          "(the line holds a tab: YAML indents with spaces only)"),
        ("link:\n  url: loop://\n  baudrate: 9600\n  url: /dev/ttyACM0\n", 4, "duplicate key 'url' (first at line 2)"),
    ],
)
def test_yaml_syntax_error_names_the_line(tmp_path, text, line, fragment):
    p = write(tmp_path / "robot.yaml", text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    message = str(info.value)
    assert message.startswith(f"{p}:{line}:"), message
    assert "YAML syntax error" in message and fragment in message


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("- source\n- link\n", "the top level must be a mapping of sections (source, camera, detector, ranging, link"),
        ("just words\n", "got string"),
    ],
)
def test_top_level_must_be_a_mapping(tmp_path, text, fragment):
    p = write(tmp_path / "robot.yaml", text)
    with pytest.raises(ConfigError, match=re.escape(f"{p}: ") + ".*" + re.escape(fragment)):
        load_config(p)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(ConfigError, match=re.escape(f"{tmp_path / 'nope.yaml'}: file not found")):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="is a folder"):
        load_config(tmp_path)


def test_empty_file_means_all_defaults(tmp_path):
    path = write(tmp_path / "robot.yaml", "# nothing yet\n")
    cfg = load_config(path)
    assert cfg == parse_config({}, base_dir=tmp_path)
    assert cfg.source_path == str(path)


def test_source_path_names_the_file_but_not_the_settings():
    a = parse_config(base(), source="a.yaml", base_dir=BASE)
    b = parse_config(base(), source="b.yaml", base_dir=BASE)
    assert (a.source_path, b.source_path) == ("a.yaml", "b.yaml")
    assert a == b and a != parse_config(with_values(base(), {"detector.iou": 0.5}), base_dir=BASE)
    assert pickle.loads(pickle.dumps(a)).source_path == "a.yaml"


def test_yaml_nan_is_rejected(tmp_path):
    p = write(tmp_path / "robot.yaml", "camera:\n  mount:\n    pitch_deg: .nan\n")
    with pytest.raises(ConfigError, match=re.escape(f"{p}: camera.mount.pitch_deg: expected a finite number")):
        load_config(p)


# ----- the result ---------------------------------------------------------------------------------
def full_config() -> Config:
    data = with_values(
        base(),
        {
            "detector.class_confidence": {"tomato": 0.4},
            "detector.names": ["tomato", "box"],
            "camera.mount.z_m": 0.7,
            "ranging.box": {"method": ["ground_plane", "row_curve"], "row_curve": ROW_CURVE},
        },
    )
    return parse_config(data, base_dir=BASE)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda c: setattr(c.detector, "confidence", 0.5),
        lambda c: setattr(c, "link", None),
        lambda c: setattr(c.camera.mount, "z_m", 1.0),
        lambda c: c.ranging.__setitem__("box", None),
        lambda c: c.detector.class_confidence.__setitem__("tomato", 0.1),
        lambda c: c.detector.names.append("x"),
        lambda c: c.ranging["box"].row_curve.coeffs.append(1.0),
    ],
)
def test_config_is_immutable(mutate):
    cfg = full_config()
    before = cfg.to_dict()
    with pytest.raises((TypeError, AttributeError, ValueError)):
        mutate(cfg)
    assert cfg.to_dict() == before


def test_to_dict_is_plain_json_and_round_trips():
    cfg = full_config()
    data = cfg.to_dict()
    assert json.loads(json.dumps(data)) == data
    assert data["ranging"]["box"]["method"] == ["ground_plane", "row_curve"]
    assert parse_config(data, base_dir=Path("/elsewhere")) == cfg  # paths are absolute already


def test_config_pickles_and_copies():
    cfg = full_config()
    assert pickle.loads(pickle.dumps(cfg)) == cfg
    assert copy.deepcopy(cfg) == cfg


def test_mount_becomes_the_geometry_pose():
    data = with_values(base(), {"camera.mount": {"x_m": 0.3, "y_m": -0.1, "z_m": 0.6, "roll_deg": 1, "pitch_deg": 10, "yaw_deg": -5}})
    pose = parse_config(data, base_dir=BASE).camera.mount.to_pose()
    assert pose == MountPose(0.3, -0.1, 0.6, 1.0, 10.0, -5.0)


def test_ranging_methods_have_wire_codes():
    # every wire code but "none" and "fused" is a method the config offers
    assert set(RANGING_METHODS) == set(METHOD_CODES) - {"none", "fused"}


# ----- shipped configs ----------------------------------------------------------------------------
def test_default_config_path_is_the_checkout_file():
    assert default_config_path() == REPO / "config" / "default.yaml"


@pytest.mark.parametrize("name", ["default.yaml", "sim_camera.yaml"])
def test_packaged_default_is_identical_to_the_checkout_default(name):
    # An installed wheel runs the embedded default from edge/data/: it must be the same files.
    assert (REPO / "edge" / "data" / name).read_bytes() == (REPO / "config" / name).read_bytes()


def test_default_config_validates_and_is_the_documented_embedded_default():
    if not (REPO / "config" / "sim_camera.yaml").is_file():
        pytest.skip("config/sim_camera.yaml (the simulator's calibration) is not in this checkout yet")
    cfg = load_config(default_config_path())
    assert cfg.source.scheme == "sim" and cfg.detector.model is None
    assert cfg.camera.intrinsics is None  # the simulator brings its packaged camera
    assert cfg.camera.mount.z_m > 0 and cfg.camera.mount.pitch_deg > 0
    assert {"tomato", "label", "box"} <= set(cfg.ranging)
    assert cfg.link.url == "loop://" and cfg.link.protocol == "binary"


def test_default_config_schema_without_files():
    cfg = load_config(default_config_path(), check_files=False)
    assert cfg.ranging["box"].method == ("ground_plane",)


EXAMPLES = sorted((REPO / "config" / "examples").glob("*.yaml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_examples_validate_and_lack_only_the_robot_files(path):
    load_config(path, check_files=False)
    try:
        load_config(path)
    except ConfigError as exc:  # calibrations and models are made on the robot
        assert all(line.endswith(")") and ": file not found (" in line for line in str(exc).splitlines()), str(exc)


def test_examples_cover_the_documented_robots():
    names = {p.name for p in EXAMPLES}
    assert {"greenhouse.yaml", "warehouse_agv.yaml"} <= names
    agv = load_config(REPO / "config" / "examples" / "warehouse_agv.yaml", check_files=False)
    assert (agv.source.url, agv.link.url) == ("/dev/video0", "/dev/ttyACM0")
    assert agv.ranging["box"].method == ("ground_plane",) and agv.ranging["label"].method == ("known_size",)
    green = load_config(REPO / "config" / "examples" / "greenhouse.yaml", check_files=False)
    assert green.camera.stereo is None and green.ranging["tomato"].method == ("known_size",)
    stereo = load_config(REPO / "config" / "examples" / "greenhouse_stereo.yaml")
    assert stereo.camera.stereo is not None and not stereo.camera.stereo.rectified
    assert stereo.source.url == "/dev/video0?sbs=1" and stereo.ranging["tomato"].method == ("stereo", "known_size")


# ----- check-config -------------------------------------------------------------------------------
def test_check_config_main_ok(robot_dir, capsys):
    path = robot_yaml(robot_dir)
    assert check_config_main(path) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{path}: OK"
    assert any("row_curve" in line and "box" in line for line in out[1:])


def test_check_config_main_errors(tmp_path, capsys):
    p = write(tmp_path / "robot.yaml", "detector:\n  confidence: 1.7\nlink:\n  baudrat: 9600\n")
    assert check_config_main(p) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.splitlines() == [
        f"{p}: detector.confidence: 1.7 is not between 0 and 1",
        f"{p}: link.baudrat: unknown key (did you mean baudrate?)",
    ]


@pytest.mark.parametrize("url", [
    "/dev/ttyACM0", "COM3", "loop://", "socket://127.0.0.1:5760", "spy:///dev/ttyUSB0", "hwgrep://0483:5740",
    "ttyACM0", "dev/ttyACM0", "socket://h", "socket://h:0", "socket://:1", "spy://", "alt://loop://", "serial://x",
])
def test_check_config_accepts_exactly_the_link_urls_edge_run_opens(url):
    """The config check and the link driver agree: a URL passes one iff it passes the other."""
    from drivers.serial_link import parse_link_url
    from edge.errors import LinkError

    try:
        parse_link_url(url)
        runs = True
    except LinkError:
        runs = False
    data = with_values(base(), {"link.url": url})
    if runs:
        assert parse_config(data, source="robot.yaml", base_dir=BASE, check_files=False).link.url == url
    else:
        lines = errors_of(data)
        assert len(lines) == 1 and lines[0].startswith("robot.yaml: link.url: "), lines


def test_exponents_without_a_point_are_numbers_as_in_yaml_1_2():
    from edge.config_yaml import parse_yaml

    data = parse_yaml("a: 1e-1\nb: -2E+3\nc: 5e3\nd: 1e\ne: '1e3'\nf: 1.5e-3\ng: 12\n", "x.yaml")
    assert data == {"a": 0.1, "b": -2000.0, "c": 5000.0, "d": "1e", "e": "1e3", "f": 0.0015, "g": 12}
    assert isinstance(data["c"], float) and isinstance(data["g"], int)
