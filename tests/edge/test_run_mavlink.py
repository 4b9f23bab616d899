"""`edge run` with ``link.protocol: mavlink`` end to end: the simulator, a real ONNX model, mono
ranging, the MAVLink stream read by a TCP server over socket:// and parsed by pymavlink. The
server plays an ArduPilot autopilot that sends its own HEARTBEAT, which the status line reports.
Checked against the --json lines: one OBSTACLE_DISTANCE per processed frame whose sectors hold
the JSON targets' horizontal distances at their bearings (to 1 cm), DISTANCE_SENSOR the nearest
range (to 1 cm), HEARTBEAT at 1 Hz, no CRC errors."""

from __future__ import annotations

import json
import logging
import math
import socket
import statistics
import threading
import time

import pytest

pytest.importorskip("pymavlink", reason="pymavlink not installed (pip install 'edgerange[mavlink]')")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from edge import cli  # noqa: E402
from tests.detectors.onnx_builders import build_random_conv_yolo  # noqa: E402
from tests.sim_run import sim_run_config, write_config  # noqa: E402


class Autopilot:
    """A TCP server on 127.0.0.1 that parses every MAVLink message it receives (with the time it
    arrived) and sends an ArduPilot Rover HEARTBEAT every 0.25 s while connected."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[tuple[float, object]] = []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            self._talk(conn)

    def _talk(self, conn: socket.socket) -> None:
        conn.settimeout(0.05)
        me = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        next_hb = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                hb = me.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                         mavlink2.MAV_STATE_ACTIVE)
                try:
                    conn.sendall(hb.pack(me))
                except OSError:
                    return
                me.seq = (me.seq + 1) % 256
                next_hb = now + 0.25
            try:
                chunk = conn.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            if not chunk:
                return
            t = time.monotonic()
            for msg in self.parser.parse_buffer(chunk) or []:
                self.received.append((t, msg))

    def close(self) -> None:
        self.thread.join(10.0)
        self.sock.close()


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "random.onnx"
    build_random_conv_yolo(path, input_hw=(320, 320), nc=3, seed=1, names=["tomato", "label", "box"], score_bias=0.0)
    return path


def _position(bearing_deg: float, offset_deg: float, inc_deg: float) -> float:
    """Where a bearing falls in OBSTACLE_DISTANCE's array, in elements: element ``i`` spans
    [i, i + 1), so floor() is the element and the nearest integer the nearest span boundary."""
    return (bearing_deg - offset_deg) / inc_deg + 0.5


def test_edge_run_mavlink_stream_matches_its_json(tmp_path, capsys, model):
    ap = Autopilot()
    cfg = sim_run_config("sim://warehouse?fps=6&seed=4", model, f"socket://127.0.0.1:{ap.port}")
    cfg["link"]["protocol"] = "mavlink"
    cfg["link"].pop("heartbeat_hz", None)  # MAVLink's default: 1 Hz
    cfg["link"]["mavlink"] = {"system_id": 1, "component_id": 191, "max_distance_m": 20.0}
    cfg["service"]["status_interval_s"] = 1.0
    path = write_config(tmp_path, cfg)
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:
        rc = cli.main(["run", "--config", str(path), "--frames", "30", "--json", "--log-level", "INFO"])
    finally:
        root.handlers[:], root.level = handlers, level  # `edge run` logged to the captured stderr
        ap.close()
    assert rc == 0
    out, err = capsys.readouterr()
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 30

    assert ap.parser.total_receive_errors == 0  # no CRC (or any other) errors
    msgs = [(t, m) for t, m in ap.received]
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for _, m in msgs)
    obstacles = [m for _, m in msgs if m.get_type() == "OBSTACLE_DISTANCE"]
    sensors = [m for _, m in msgs if m.get_type() == "DISTANCE_SENSOR"]
    beats = [t for t, m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(obstacles) == len(sensors) == len(lines)  # one of each per processed frame

    # HEARTBEAT at 1 Hz +- 10 % (median of the intervals as they arrived).
    assert len(beats) >= 4
    assert statistics.median(b - a for a, b in zip(beats, beats[1:])) == pytest.approx(1.0, rel=0.1)

    max_cm = 2000
    n_placed = 0
    for line, obs, ds in zip(lines, obstacles, sensors):
        assert obs.time_usec == line["t_ms"] * 1000 and ds.time_boot_ms == line["t_ms"]  # capture time
        assert obs.frame == mavlink2.MAV_FRAME_BODY_FRD and (obs.min_distance, obs.max_distance) == (20, max_cm)
        inc, offset = obs.increment_f, obs.angle_offset
        assert 60.0 < 72 * inc < 90.0  # the simulated camera's ~70° view, tiled by the 72 sectors
        assert offset == pytest.approx(-35.5 * inc, abs=0.2)  # centred on the optical axis
        expected: dict[int, float] = {}
        on_boundary: list[tuple[tuple[int, int], float]] = []  # JSON's rounding cannot tell which side
        unranged = 0
        for t in line["targets"]:
            if t["range_m"] is None:
                unranged += 1
                continue
            x, y, _ = t["xyz_robot_m"]
            d_cm = math.hypot(x, y) * 100.0
            if d_cm > max_cm:
                continue
            pos = _position(-math.degrees(math.atan2(y, x)), offset, inc)
            # JSON rounds x and y to 0.1 mm: near the camera that moves the bearing by up to
            # 1e-4 m / distance (a target 0.4 m away: 0.014°), so closer to a boundary than that
            # it may lie on either side
            if abs(pos - round(pos)) * inc < max(0.01, math.degrees(1e-4 / max(math.hypot(x, y), 1e-3))):
                on_boundary.append(((min(max(round(pos) - 1, 0), 71), min(max(round(pos), 0), 71)), max(d_cm, 20.0)))
                continue
            i = min(max(math.floor(pos), 0), 71)
            expected[i] = min(expected.get(i, 10**9), max(d_cm, 20.0))
        d = list(obs.distances)
        for i, d_cm in expected.items():
            # a target on a boundary may be the nearer one in either of its two sectors
            near_boundary = [bd for pair, bd in on_boundary if i in pair]
            assert abs(d[i] - d_cm) <= 1.0 or (near_boundary and abs(d[i] - min(near_boundary)) <= 1.0), \
                (i, d[i], d_cm)
            n_placed += 1
        for (a, b), d_cm in on_boundary:
            assert min(d[a], d[b]) <= d_cm + 1.0
        either = {i for pair, _ in on_boundary for i in pair}
        rest = [v for i, v in enumerate(d) if i not in expected and i not in either]
        if unranged == 0:
            assert rest == [max_cm + 1] * len(rest)  # seen and empty
        else:
            assert set(rest) <= {max_cm + 1, 0xFFFF}  # an unranged box's sectors are unknown
        ranges = [t["range_m"] for t in line["targets"] if t["range_m"] is not None]
        if ranges:
            assert abs(ds.current_distance - min(min(ranges) * 100.0, max_cm + 1)) <= 1.0
        else:
            assert ds.current_distance == max_cm + 1
    assert n_placed > 0
    status = [line for line in err.splitlines() if "edge.service: status:" in line]
    assert status and "autopilot seen" in status[-1]  # the status line reports the autopilot
