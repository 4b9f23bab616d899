"""Every entry of the three extension registries is complete: ranging methods (a unique wire code
that the MCU header and the protocol reference agree with, a config check, a builder, a line in
the configuration reference), wire formats (encoders and a decoder that round-trip, the config
and CLI choices) and source schemes (an opener, a help line, the config's choices)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from drivers.schemes import SCHEMES
from edge.camera_model import CameraModel
from edge.config import RANGING_METHODS, parse_config
from edge.config_sections import SOURCE_SCHEMES, LinkConfig
from edge.errors import ConfigError
from edge.protocol.packets import HeartbeatPacket, TargetsPacket
from edge.protocol.registry import WIRE_FORMATS, PacketEncoder
from edge.ranging import StereoContext, build_ranger
from edge.ranging.registry import METHOD_CODES, METHODS, WIRE_ONLY_CODES
from edge.types import Target

REPO = Path(__file__).resolve().parents[2]
CURVE = {"model": "poly3", "coeffs": [20.0, -0.05, 0.0, 0.0], "valid_rows": [250, 470], "rms_m": 0.05}
MONO = {"source": {"url": "/dev/video0"}, "camera": {"intrinsics": "/robot/cam.yaml", "mount": {"z_m": 1.0}}}

# method -> (a config that names it and validates, the same config missing what the method
# needs, the key path of the error). A new method needs its row here.
CASES = {
    "known_size": ({**MONO, "ranging": {"box": {"method": "known_size", "width_m": 0.3}}},
                   {**MONO, "ranging": {"box": {"method": "known_size"}}}, "ranging.box"),
    "ground_plane": ({**MONO, "ranging": {"box": {"method": "ground_plane"}}},
                     {"source": MONO["source"], "camera": {"intrinsics": "/robot/cam.yaml"},
                      "ranging": {"box": {"method": "ground_plane"}}}, "camera.mount.z_m"),
    "row_curve": ({**MONO, "ranging": {"box": {"method": "row_curve", "row_curve": CURVE}}},
                  {**MONO, "ranging": {"box": {"method": "row_curve"}}}, "ranging.box"),
    "stereo": ({"source": {"url": "sim://warehouse?stereo=0.06"}, "ranging": {"box": {"method": "stereo"}}},
               {**MONO, "ranging": {"box": {"method": "stereo"}}}, "ranging.box.method"),
    "depth_map": ({"source": {"url": "oak://"}, "ranging": {"box": {"method": "depth_map"}}},
                  {**MONO, "ranging": {"box": {"method": "depth_map"}}}, "ranging.box.method"),
    "pnp": ({**MONO, "ranging": {"box": {"method": "pnp", "width_m": 0.1, "height_m": 0.06}}},
            {**MONO, "ranging": {"box": {"method": "pnp", "width_m": 0.1}}}, "ranging.box"),
}


def _parse(data: dict):
    return parse_config(data, source="robot.yaml", base_dir=Path("/robot"), check_files=False)


# ----- ranging methods ---------------------------------------------------------------------------
def test_every_method_has_a_unique_wire_code():
    assert set(METHODS) <= set(METHOD_CODES) and not set(METHODS) & set(WIRE_ONLY_CODES)
    assert len(set(METHOD_CODES.values())) == len(METHOD_CODES)
    assert all(METHOD_CODES[name] == spec.code for name, spec in METHODS.items())
    assert RANGING_METHODS == tuple(METHODS)


def test_the_mcu_header_defines_the_registry_codes():
    header = (REPO / "mcu" / "edgerange_proto.h").read_text()
    defines = {m.group(1).lower(): int(m.group(2)) for m in re.finditer(r"#define ER_METHOD_(\w+) (\d+)", header)}
    assert defines == METHOD_CODES


def test_the_protocol_reference_lists_the_registry_codes():
    doc = (REPO / "docs" / "protocol.md").read_text()
    line = re.search(r"\| method: (.*) \|", doc).group(1)
    listed = {name: int(code) for code, name in re.findall(r"(\d+) (\w+)", line)}
    assert listed == METHOD_CODES


def test_every_method_has_a_config_case():
    assert set(CASES) == set(METHODS)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_a_config_naming_the_method_validates_and_builds(name):
    cfg = _parse(CASES[name][0])
    assert cfg.ranging["box"].method == (name,)
    camera = CameraModel(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), np.zeros(0), (640, 480))
    stereo = StereoContext(cfg.camera.stereo or _parse({"camera": {"stereo": {"rectified": True, "baseline_m": 0.06}}}).camera.stereo, 0.06)
    ranger = build_ranger(cfg.ranging["box"], camera, cfg.camera.mount.to_pose(), stereo=stereo)
    assert callable(ranger.estimate)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_a_config_missing_what_the_method_needs_fails_with_the_key_path(name):
    _, broken, where = CASES[name]
    with pytest.raises(ConfigError) as exc:
        _parse(broken)
    lines = str(exc.value).splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"robot.yaml: {where}: ") and name in lines[0], lines


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_is_in_the_configuration_reference(name):
    doc = (REPO / "docs" / "config.md").read_text()
    assert re.search(rf"^\| `{name}` \| ", doc, re.M), f"docs/config.md: no row for method {name} in 'What each method needs'"
    assert METHODS[name].help


# ----- wire formats ------------------------------------------------------------------------------
TARGETS = [
    Target("box", 2, 0.9, (10.0, 20.0, 110.0, 220.0), xyz_cam_m=(0.1, 0.2, 3.0), xyz_robot_m=(3.0, -0.1, 0.5),
           range_m=3.05, sigma_m=0.04, method="ground_plane", track_id=7),
    Target("label", 1, 0.5, (0.0, 0.0, 5.0, 5.0)),
]


#: The formats that carry edgerange's own records (MAVLink carries autopilot messages instead).
RECORD_FORMATS = sorted(n for n in WIRE_FORMATS if not WIRE_FORMATS[n].encoder_factory)


def test_mavlink_round_trips_the_same_frame_as_autopilot_messages():
    pytest.importorskip("pymavlink", reason="pymavlink not installed (pip install 'edgerange[mavlink]')")
    wire = WIRE_FORMATS["mavlink"]
    enc = PacketEncoder(wire, max_targets=8)
    decoder = wire.decoder()
    msgs = decoder.feed(enc.targets(12, 3400, TARGETS) + enc.heartbeat(13, 3500, 0x000F, 29.8, 31.0, 2))
    assert decoder.errors == 0
    assert [m.get_type() for m in msgs] == ["OBSTACLE_DISTANCE", "DISTANCE_SENSOR", "HEARTBEAT"]
    assert msgs[1].current_distance == 305 and msgs[1].time_boot_ms == 3400
    assert all(hasattr(decoder, attr) for _, attr in wire.counters) and wire.help


@pytest.mark.parametrize("name", RECORD_FORMATS)
def test_every_wire_format_round_trips_targets_and_heartbeats(name):
    wire = WIRE_FORMATS[name]
    enc = PacketEncoder(wire, max_targets=8)
    decoder = wire.decoder()
    packets = decoder.feed(enc.targets(12, 3400, TARGETS) + enc.heartbeat(13, 3500, 0x000F, 29.8, 31.0, 2))
    assert decoder.errors == 0 and len(packets) == 2
    targets, heartbeat = packets
    assert isinstance(targets, TargetsPacket) and (targets.seq, targets.t_ms) == (12, 3400)
    got = [(t.track_id, t.class_id, t.method, t.has_position) for t in targets.targets]
    assert sorted(got) == sorted([(7, 2, "ground_plane", True), (0, 1, "none", False)])
    ranged = next(t for t in targets.targets if t.has_position)
    assert (ranged.z_mm, ranged.range_mm, ranged.sigma_mm) == (500, 3050, 40)
    assert isinstance(heartbeat, HeartbeatPacket) and (heartbeat.seq, heartbeat.status, heartbeat.dropped_frames) == (13, 0x000F, 2)
    assert all(hasattr(decoder, attr) for _, attr in wire.counters) and wire.preamble and wire.help


def test_config_and_cli_offer_every_wire_format():
    from edge.cli import build_parser
    from edge.monitor import PROTOCOLS

    assert PROTOCOLS == tuple(WIRE_FORMATS)
    for name in WIRE_FORMATS:
        assert LinkConfig(protocol=name).protocol == name
        assert build_parser().parse_args(["monitor", "loop://", "--protocol", name]).protocol == name


# ----- source schemes ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_every_source_scheme_has_an_opener_a_help_line_and_is_accepted(name):
    scheme = SCHEMES[name]
    assert callable(scheme.open) and scheme.help.startswith(f"{name}://") and "\n" not in scheme.help
    assert name in SOURCE_SCHEMES
    url = "sim://warehouse" if name == "sim" else f"{name}://robot/cam"  # sim:// names one of its scenes
    data = {"source": {"url": url}, "camera": {"intrinsics": "/robot/cam.yaml"}}
    assert _parse(data).source.scheme == name
    assert f"`{name}://" in (REPO / "docs" / "config.md").read_text()


def test_a_source_url_the_scheme_rejects_fails_the_config():
    assert all(callable(s.check) for s in SCHEMES.values())
    with pytest.raises(ConfigError, match=r"^robot.yaml: source.url: sim://warehouse\?colour=3: unknown option"):
        _parse({"source": {"url": "sim://warehouse?colour=3"}})
