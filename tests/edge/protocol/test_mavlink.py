"""MAVLink wire format: OBSTACLE_DISTANCE sectors against hand-computed bearings and distances,
DISTANCE_SENSOR and HEARTBEAT fields, the stream decoder's error counts, the autopilot watch, and
the ``link.mavlink`` config section. Every message is decoded by pymavlink's own parser."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

pytest.importorskip("pymavlink", reason="pymavlink not installed (pip install 'edgerange[mavlink]')")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from edge.camera_model import CameraModel, MountPose  # noqa: E402
from edge.config import parse_config  # noqa: E402
from edge.errors import ConfigError  # noqa: E402
from edge.protocol.mavlink import (  # noqa: E402
    UINT16_MAX,
    AutopilotWatch,
    MavlinkDecoder,
    MavlinkEncoder,
    SectorLayout,
    describe,
    frd_angle_deg,
    obstacle_distances,
)
from edge.protocol.packets import STATUS_CAMERA_OK, STATUS_DETECTOR_OK, STATUS_LINK_OK, STATUS_RANGING_CALIBRATED  # noqa: E402
from edge.protocol.registry import WIRE_FORMATS  # noqa: E402
from edge.types import Target  # noqa: E402

# A pinhole camera with a 90° horizontal view: fx = 320 / tan(45°) = 320, the image edges
# (u = -0.5 and 639.5) at exactly ±45°.
CAM90 = CameraModel.from_fov(640, 480, 90.0)
MIN_CM, MAX_CM = 20, 1000


def ranged(x: float, y: float, z: float = 0.0, *, range_m: float | None = None, sigma_m: float | None = 0.05,
           conf: float = 0.9) -> Target:
    r = range_m if range_m is not None else (x * x + y * y + z * z) ** 0.5
    return Target("box", 2, conf, (0.0, 0.0, 1.0, 1.0), xyz_cam_m=(0.0, 0.0, r), xyz_robot_m=(x, y, z),
                  range_m=r, sigma_m=sigma_m, method="ground_plane")


def parse(data: bytes) -> list:
    rx = mavlink2.MAVLink(None)
    msgs = rx.parse_buffer(data) or []
    assert rx.total_receive_errors == 0
    return msgs


def test_frd_bearings_are_clockwise_from_forward():
    assert frd_angle_deg(1.0, 0.0) == 0.0
    assert frd_angle_deg(1.0, -1.0) == pytest.approx(45.0)  # REP-103 y < 0 is right: clockwise
    assert frd_angle_deg(1.0, 1.0) == pytest.approx(-45.0)  # left: counter-clockwise
    assert frd_angle_deg(0.0, 2.0) == pytest.approx(-90.0)


def test_default_layout_tiles_the_view_and_targets_land_in_hand_computed_sectors():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose(), min_distance_m=0.2, max_distance_m=10.0)
    lay = enc.layout
    # 90° / 72 = 1.25° per sector; sector 0 centred half a sector right of the left edge.
    assert lay.increment_deg == pytest.approx(1.25)
    assert lay.angle_offset_deg == pytest.approx(-44.375)
    targets = [
        ranged(2.0, 0.0),     # straight ahead: FRD 0°, (0 + 45) / 1.25 = 36 -> sector 36, 200 cm
        ranged(3.0, -1.0),    # right: FRD +18.435°, 63.435 / 1.25 = 50.75 -> 50, sqrt(10) m = 316 cm
        ranged(4.0, 1.0),     # left: FRD -14.036°, 30.964 / 1.25 = 24.77 -> 24, sqrt(17) m = 412 cm
        ranged(5.0, 1.25),    # the same bearing, farther (515 cm): sector 24 keeps the nearer
        ranged(12.0, 0.0),    # beyond max_distance: no obstacle within range
    ]
    d = obstacle_distances(targets, lay, MIN_CM, MAX_CM)
    expect = [MAX_CM + 1] * 72
    expect[36], expect[50], expect[24] = 200, 316, 412
    assert d == expect


def test_a_target_closer_than_min_distance_is_sent_at_min_distance():
    lay = SectorLayout.for_view((-45.0, 45.0), None)
    d = obstacle_distances([ranged(0.1, 0.0, 0.3)], lay, MIN_CM, MAX_CM)  # 10 cm horizontal
    assert d[36] == MIN_CM


def test_sector_width_from_config_marks_sectors_outside_the_view_unknown():
    lay = SectorLayout.for_view((-45.0, 45.0), 5.0)
    # Centred on the view: element 0 at 0 - 35.5 * 5 = -177.5°, centres -177.5 + 5 i; seen where
    # the centre is within ±45°: -45 <= -177.5 + 5 i <= 45  ->  i = 27 .. 44.
    assert lay.angle_offset_deg == pytest.approx(-177.5)
    d = obstacle_distances([ranged(4.0, 1.0)], lay, MIN_CM, MAX_CM)
    # FRD -14.036°: (-14.036 + 177.5 + 2.5) / 5 = 33.19 -> element 33 (centre -12.5°).
    assert d[33] == 412
    assert [i for i, v in enumerate(d) if v == UINT16_MAX] == list(range(0, 27)) + list(range(45, 72))
    assert all(d[i] == MAX_CM + 1 for i in range(27, 45) if i != 33)


def test_a_camera_turned_left_puts_a_target_on_the_left_in_the_middle_of_its_sectors():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose(yaw_deg=90.0))
    assert enc.layout.fov_deg == pytest.approx((-135.0, -45.0))  # turned left = counter-clockwise in FRD
    d = obstacle_distances([ranged(0.0, 2.0)], enc.layout, MIN_CM, MAX_CM)
    # FRD -90°: (-90 + 135) / 1.25 = 36 -> sector 36. With the sign wrong (+90°) it would be
    # outside the array and land on an end instead.
    assert d[36] == 200 and d.count(200) == 1


def test_a_camera_looking_backwards_has_its_view_across_180_degrees():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose(yaw_deg=180.0))
    # Image left edge -> robot (-1, -1): FRD +135°; right edge -> robot (-1, +1): FRD -135° = 225°.
    assert enc.layout.fov_deg == pytest.approx((135.0, 225.0))
    assert enc.layout.angle_offset_deg == pytest.approx(135.625)
    d = obstacle_distances([ranged(-2.0, 0.0), ranged(-3.0, 1.0)], enc.layout, MIN_CM, MAX_CM)
    # Straight behind: FRD -180° = 180°: (180 - 135) / 1.25 = 36. Behind and left, (-3, 1):
    # FRD -atan2(1, -3) = -161.565° = 198.435°: 63.435 / 1.25 = 50.75 -> 50, sqrt(10) m.
    assert (d[36], d[50]) == (200, 316)
    assert d.count(MAX_CM + 1) == 70
    _, sensor = parse(enc.targets(0, 0, [ranged(-2.0, 0.0)]))
    assert sensor.orientation == mavlink2.MAV_SENSOR_ROTATION_YAW_180  # it faces backwards
    left = MavlinkEncoder(camera=CAM90, mount=MountPose(yaw_deg=90.0))
    assert left.orientation == mavlink2.MAV_SENSOR_ROTATION_YAW_270  # 90° counter-clockwise


def test_an_upside_down_camera_keeps_left_and_right_apart():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose(roll_deg=180.0))
    assert enc.layout.fov_deg == pytest.approx((-45.0, 45.0))
    d = obstacle_distances([ranged(3.0, -1.0)], enc.layout, MIN_CM, MAX_CM)
    assert d[50] == 316  # right of forward: still clockwise


def test_a_target_without_a_range_makes_its_sectors_unknown_never_empty():
    lay = SectorLayout.for_view((-45.0, 45.0), None)
    # Box columns 300 .. 340 at the camera's centre row: bearings atan((300 - 319.5) / 320) =
    # -3.487° and atan(20.5 / 320) = +3.665°: sectors floor(41.513 / 1.25) = 33 .. floor(48.665 / 1.25) = 38.
    unranged = Target("tomato", 0, 0.5, (300.0, 200.0, 340.0, 280.0), method="known_size", status="cut_by_border")
    d = obstacle_distances([unranged], lay, MIN_CM, MAX_CM, CAM90, MountPose())
    assert [i for i, v in enumerate(d) if v == UINT16_MAX] == list(range(33, 39))
    # A ranged target in the same span still gives its distance there.
    d = obstacle_distances([unranged, ranged(3.0, 0.0)], lay, MIN_CM, MAX_CM, CAM90, MountPose())
    assert d[36] == 300 and d[35] == UINT16_MAX


def test_obstacle_distance_and_distance_sensor_as_pymavlink_decodes_them():
    enc = MavlinkEncoder(7, 191, camera=CAM90, mount=MountPose(), min_distance_m=0.2, max_distance_m=10.0)
    near = ranged(2.0, 0.0, range_m=2.346, sigma_m=0.05, conf=0.9)
    far = ranged(4.0, 1.0, sigma_m=0.5)
    obstacle, sensor = parse(enc.targets(123, 4567, [near, far]))
    assert obstacle.get_type() == "OBSTACLE_DISTANCE" and sensor.get_type() == "DISTANCE_SENSOR"
    assert (obstacle.get_srcSystem(), obstacle.get_srcComponent()) == (7, 191)
    assert obstacle.time_usec == 4_567_000 and sensor.time_boot_ms == 4567  # the frame's capture time
    assert obstacle.frame == mavlink2.MAV_FRAME_BODY_FRD
    assert obstacle.increment_f == pytest.approx(1.25) and obstacle.angle_offset == pytest.approx(-44.375)
    assert (obstacle.min_distance, obstacle.max_distance) == (20, 1000)
    assert obstacle.distances[36] == 200 and obstacle.distances[24] == 412
    assert sensor.current_distance == 235  # the nearest target's range, 2.346 m
    assert sensor.covariance == 25  # (5 cm)^2
    assert sensor.signal_quality == 90
    assert sensor.orientation == mavlink2.MAV_SENSOR_ROTATION_NONE
    assert sensor.horizontal_fov == pytest.approx(3.14159265 / 2, abs=1e-6)
    assert (obstacle.get_seq(), sensor.get_seq()) == (0, 1)  # MAVLink's own sequence


def test_distance_sensor_without_a_target_and_with_a_wide_sigma():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose(), min_distance_m=0.2, max_distance_m=10.0)
    _, sensor = parse(enc.targets(0, 0, []))
    assert sensor.current_distance == MAX_CM + 1 and sensor.covariance == 255
    _, sensor = parse(enc.targets(0, 0, [ranged(3.0, 0.0, sigma_m=0.2)]))
    assert sensor.covariance == 254  # (20 cm)^2 = 400 saturates below UINT8_MAX (unknown)
    _, sensor = parse(enc.targets(0, 0, [ranged(3.0, 0.0, sigma_m=None)]))
    assert sensor.covariance == 255


def test_heartbeat_is_critical_while_the_camera_or_detector_is_down():
    enc = MavlinkEncoder(3, 191)
    every = STATUS_CAMERA_OK | STATUS_DETECTOR_OK | STATUS_LINK_OK | STATUS_RANGING_CALIBRATED
    (hb,) = parse(enc.heartbeat(0, 0, every, 30.0, 20.0, 0))
    assert (hb.type, hb.autopilot) == (mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID)
    assert hb.system_status == mavlink2.MAV_STATE_ACTIVE and hb.get_srcSystem() == 3
    for status in (every & ~STATUS_CAMERA_OK, every & ~STATUS_DETECTOR_OK):
        (hb,) = parse(enc.heartbeat(0, 0, status, 0.0, None, 0))
        assert hb.system_status == mavlink2.MAV_STATE_CRITICAL
    (hb,) = parse(enc.heartbeat(0, 0, STATUS_CAMERA_OK | STATUS_DETECTOR_OK, 0.0, None, 0))
    assert hb.system_status == mavlink2.MAV_STATE_ACTIVE  # link and calibration do not make it critical


def test_decoder_counts_crc_errors_and_skips_garbage():
    enc = MavlinkEncoder()
    good = enc.heartbeat(0, 0, 3, 0.0, None, 0)
    bad = bytearray(enc.heartbeat(0, 0, 3, 0.0, None, 0))
    bad[12] ^= 0x01  # a payload bit: the CRC does not match
    dec = MavlinkDecoder()
    msgs = dec.feed(good + bytes(bad) + b"junk" + good)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HEARTBEAT"]
    # the bad frame and the junk are discarded, the rest decoded: every byte counted once
    assert (dec.packets, dec.crc_errors, dec.format_errors, dec.bytes_discarded) == (2, 1, 0, len(bad) + 4)
    assert (dec.bytes_decoded, dec.bytes_idle, dec.bytes_pending) == (2 * len(good), 0, 0)
    assert "HEARTBEAT sys=1 comp=191" in describe(msgs[0])


def test_monitor_format_names_the_obstacles():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose())
    msgs = WIRE_FORMATS["mavlink"].decoder().feed(enc.targets(0, 10, [ranged(2.0, 0.0)]))
    line = describe(msgs[0])
    assert line.startswith("OBSTACLE_DISTANCE") and "[36]200" in line and "empty=71" in line
    assert "distance=200cm" in describe(msgs[1])


class _Chunks:
    """A link for the monitor that hands out prepared chunks, then nothing."""

    def __init__(self, chunks):
        self.chunks = list(chunks)

    def read(self, n, timeout_s):
        return self.chunks.pop(0) if self.chunks else b""

    def close(self):
        pass


def test_edge_monitor_decodes_mavlink():
    import io

    from edge.monitor import monitor

    enc = MavlinkEncoder(camera=CAM90, mount=MountPose())
    stream = enc.targets(0, 10, [ranged(2.0, 0.0)]) + enc.heartbeat(0, 20, 3, 0.0, None, 0)
    out = io.StringIO()
    rc = monitor("loop://", out, protocol="mavlink", max_packets=3,
                 link_factory=lambda url, baudrate: _Chunks([stream[:9], stream[9:]]))
    lines = out.getvalue().splitlines()
    assert rc == 0
    assert [x.split()[0] for x in lines[:3]] == ["OBSTACLE_DISTANCE", "DISTANCE_SENSOR", "HEARTBEAT"]
    assert lines[-1] == (f"# 3 packets, 0 bad (crc=0 format=0); {len(stream)} bytes arrived: "
                         f"{len(stream)} decoded, 0 discarded")


def test_distance_sensor_can_be_left_out():
    enc = MavlinkEncoder(camera=CAM90, mount=MountPose(), distance_sensor=False)
    assert [m.get_type() for m in parse(enc.targets(0, 0, [ranged(2.0, 0.0)]))] == ["OBSTACLE_DISTANCE"]


def test_autopilot_watch_sees_an_autopilot_heartbeat_and_loses_it():
    now = [100.0]
    watch = AutopilotWatch(timeout_s=3.0, clock=lambda: now[0])
    assert watch.state == "never"
    ours = MavlinkEncoder().heartbeat(0, 0, 3, 0.0, None, 0)  # MAV_AUTOPILOT_INVALID: not an autopilot
    watch.feed(ours)
    assert watch.state == "never"
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    rover = ap.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                mavlink2.MAV_STATE_ACTIVE).pack(ap)
    watch.feed(rover[:7])
    watch.feed(rover[7:])  # split across reads
    assert watch.state == "seen" and watch.system_id == 1
    now[0] += 3.5
    assert watch.state == "lost"


# ----- config ------------------------------------------------------------------------------------
def _config(link: dict):
    return parse_config({"source": {"url": "sim://warehouse"}, "link": link}, source="robot.yaml", base_dir=Path("."), check_files=False)


def test_config_defaults_and_mavlink_heartbeat_rate():
    c = _config({"protocol": "mavlink"})
    assert c.link.heartbeat_hz == 1.0
    m = c.link.mavlink
    assert (m.system_id, m.component_id, m.sector_deg, m.min_distance_m, m.max_distance_m) == (1, 191, None, 0.2, 10.0)
    assert m.distance_sensor is True
    assert _config({"protocol": "mavlink", "heartbeat_hz": 2.0}).link.heartbeat_hz == 2.0
    assert _config({}).link.heartbeat_hz == 2.0


@pytest.mark.parametrize("mavlink, fragment", [
    ({"system_id": 0}, "link.mavlink.system_id"),
    ({"component_id": 256}, "link.mavlink.component_id"),
    ({"sector_deg": 6}, "link.mavlink.sector_deg"),
    ({"min_distance_m": 5.0, "max_distance_m": 5.0}, "min_distance_m 5.0 must be below max_distance_m 5.0"),
    ({"max_distance_m": 700}, "link.mavlink.max_distance_m"),
    ({"sector": 5}, "link.mavlink.sector"),
])
def test_bad_mavlink_settings_name_the_key(mavlink, fragment):
    with pytest.raises(ConfigError) as info:
        _config({"protocol": "mavlink", "mavlink": mavlink})
    assert fragment in str(info.value)


def test_without_pymavlink_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "pymavlink.dialects.v20.common", None)
    with pytest.raises(ConfigError, match=r"link.protocol mavlink needs pymavlink: pip install 'edgerange\[mavlink\]'"):
        MavlinkEncoder()


def test_autopilot_link_reads_the_far_end_of_a_real_serial_link():
    from drivers.serial_link import SerialLink

    from edge.protocol.mavlink import AutopilotLink

    link = AutopilotLink(SerialLink("loop://"))  # loop:// hands every written byte back
    try:
        assert link.wait_connected(2.0)
        link.send(MavlinkEncoder().heartbeat(0, 0, 3, 0.0, None, 0), "heartbeat")  # ours: not an autopilot
        assert link.flush(2.0)
        ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        rover = ap.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                    mavlink2.MAV_STATE_ACTIVE).pack(ap)
        deadline = time.monotonic() + 5.0
        while link.watch.decoder.packets < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.watch.decoder.packets == 1 and link.autopilot == "never"
        link.send(rover, "heartbeat")
        while link.autopilot != "seen" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.autopilot == "seen" and link.stats.sent == 2 and link.is_connected
    finally:
        link.close(drain_s=0.1)
    link.close()  # idempotent
