"""Faults the service survives, driven with fakes and real local peers, and bad input refused
with exit code 2 before the loop.

* camera lost (unplugged, file ended): HEARTBEATs with the camera bit cleared, no TARGETS, back by itself;
* serial peer gone: a socket:// TCP server stopped and restarted, a pty whose far end is closed and
  a new one appears behind the same symlink (what udev does on replug): fresh packets within 2 s;
* detector/ranging exceptions on single frames: skipped, counted, logged once per kind;
* a slow link: bounded queue, drops counted, HEARTBEAT link bit cleared while it drops.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.serial_link import SerialLink
from edge.app import App, BinaryEncoder, RangerCache, mount_from_config
from edge.cli import main
from edge.service import Service
from tests.edge.protocol import wire_spec
from tests.edge.service_harness import CAMERA_OK, LINK_OK, RecordingNotifier, ServiceThread, Stages, write_config
from tests.fakes import NAMES, ScriptedDetector, dets, wait_for
from tests.tcp_peer import TcpPeer

REPO = Path(__file__).resolve().parents[2]


# ----- camera ----------------------------------------------------------------------------------
def test_unplugged_camera_heartbeats_without_targets_then_resumes(tmp_path):
    stages = Stages()
    svc = Service(write_config(tmp_path / "robot.yaml", hz=20.0), notifier=RecordingNotifier(stages.events),
                  watchdog_s=None, builder=stages)
    with ServiceThread(svc):
        assert wait_for(lambda: svc.pipeline.stats.frames > 5)
        stages.rig.plugged = False
        t_unplug = time.monotonic()
        assert wait_for(lambda: svc.pipeline.source.state == "reconnecting")
        t_down = time.monotonic()
        time.sleep(1.5)  # past the pipeline's 1 s camera timeout
        t_plug = time.monotonic()
        down = stages.link.spec_decoded(since_s=t_down + 0.05)
        stages.rig.plugged = True
        assert wait_for(lambda: any(p["type"] == 1 for p in stages.link.spec_decoded(since_s=t_plug)), timeout_s=2.0)
        back_s = next(t for t, k, _ in stages.link.packets if k == "targets" and t >= t_plug) - t_plug
    assert t_down - t_unplug < 0.5
    assert down and all(p["type"] == 2 for p in down), "TARGETS sent while the camera was down"
    late = [p for p in down if p["t_ms"] >= down[0]["t_ms"] + 1100]
    assert late and all(p["status"] & CAMERA_OK == 0 for p in late)
    assert back_s < 0.1 + 0.5, f"targets again {back_s:.2f} s after the camera came back"
    rs = svc.pipeline.source.reconnect_stats
    assert rs.losses == 1 and rs.reconnects == 1 and rs.open_failures >= 3


def _image_folder(path: Path, n: int, size_wh=(64, 48)) -> Path:
    path.mkdir()
    for i in range(n):
        cv2.imwrite(str(path / f"{i:03d}.png"), np.full((size_wh[1], size_wh[0], 3), 10 * i, np.uint8))
    return path


@pytest.mark.parametrize("loop", [False, True])
def test_a_folder_played_once_ends_the_service_and_a_looped_one_plays_on(tmp_path, loop):
    from drivers.camera import ImageFolderSource

    folder = _image_folder(tmp_path / "frames", 5)
    stages = Stages()

    def factory():
        return ImageFolderSource(folder, loop=loop)  # unpaced: every image is processed

    def build(config):
        app = stages(config)
        app.source.close()
        app.source = factory()
        app.source.open()
        app.source_factory = factory
        return app

    svc = Service(write_config(tmp_path / "robot.yaml"), notifier=RecordingNotifier(stages.events),
                  watchdog_s=None, builder=build)
    with ServiceThread(svc) as th:
        if loop:
            assert wait_for(lambda: svc.pipeline.stats.frames >= 12, timeout_s=5.0)
        else:
            th.thread.join(5.0)
            assert not th.thread.is_alive() and svc.exit_reason == "source ended"
            assert svc.pipeline.stats.frames == 5
    assert svc.pipeline.source.reconnect_stats.losses == 0


# ----- serial peer gone and back ------------------------------------------------------------
class McuServer(TcpPeer):
    """A TCP 'MCU' on 127.0.0.1 that decodes what arrives with the independent wire spec."""

    def __init__(self, port: int = 0) -> None:
        self.arrivals: list[tuple[float, dict]] = []
        super().__init__(port, on_frame=lambda t, f: self.arrivals.append((t, wire_spec.decode(f + b"\x00"))))


def _service_with_link(tmp_path, link) -> tuple[Service, Stages]:
    stages = Stages()
    stages.link = link
    svc = Service(write_config(tmp_path / "robot.yaml", hz=20.0), notifier=RecordingNotifier(stages.events),
                  watchdog_s=None, builder=stages)
    return svc, stages


def test_socket_peer_restarted_gets_fresh_packets_within_2_s(tmp_path):
    server = McuServer()
    port = server.port
    link = SerialLink(f"socket://127.0.0.1:{port}", reconnect_min_s=0.05, reconnect_max_s=0.5, preamble=b"\x00")
    svc, _ = _service_with_link(tmp_path, link)
    try:
        with ServiceThread(svc):
            assert wait_for(lambda: len(server.arrivals) > 10)
            server.stop()
            assert wait_for(lambda: not link.is_connected and link.stats.open_failures >= 1)
            time.sleep(0.6)  # let the back-off grow to its maximum
            frames_before = svc.pipeline.stats.frames
            t_restart = time.monotonic()
            server = McuServer(port)
            assert wait_for(lambda: any(d["type"] == 1 for _, d in server.arrivals), timeout_s=3.0)
            first_t = next(t for t, d in server.arrivals if d["type"] == 1)
            # The outage's drops clear the link bit in the first heartbeat after it; then it is set.
            assert wait_for(lambda: any(d["type"] == 2 and d["status"] & LINK_OK for _, d in server.arrivals))
        assert svc.pipeline.stats.frames > frames_before  # the loop kept running through it
    finally:
        server.stop()
        link.close()
    assert first_t - t_restart < 2.0, f"fresh packets {first_t - t_restart:.2f} s after the port came back"
    assert link.stats.reconnects >= 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pty behaviour checked on Linux only")
def test_pty_far_end_closed_and_reopened_behind_a_symlink(tmp_path):
    port_link = tmp_path / "edgerange-mcu"  # what the udev rule's SYMLINK+= gives

    def new_pty() -> int:
        master, slave = os.openpty()
        name = os.ttyname(slave)
        os.close(slave)
        if port_link.is_symlink():
            port_link.unlink()
        port_link.symlink_to(name)
        return master

    def read_packets(master: int, until_s: float) -> list[tuple[float, dict]]:
        buf, out = b"", []
        while time.monotonic() < until_s and not any(d["type"] == 1 for _, d in out):
            ready, _, _ = select.select([master], [], [], 0.05)
            if ready:
                try:
                    buf += os.read(master, 4096)
                except OSError:  # EIO until the link has opened the slave side
                    time.sleep(0.02)
                    continue
                *frames, buf = buf.split(b"\x00")
                out += [(time.monotonic(), wire_spec.decode(f + b"\x00")) for f in frames if f]
        return out

    master = new_pty()
    link = SerialLink(str(port_link), reconnect_min_s=0.05, reconnect_max_s=0.5, preamble=b"\x00")
    svc, _ = _service_with_link(tmp_path, link)
    try:
        with ServiceThread(svc):
            got = read_packets(master, time.monotonic() + 3.0)
            assert any(d["type"] == 1 for _, d in got)
            os.close(master)
            master = -1
            port_link.unlink()
            assert wait_for(lambda: not link.is_connected and link.stats.open_failures >= 1)
            time.sleep(0.6)
            master = new_pty()
            t_back = time.monotonic()
            got = read_packets(master, t_back + 3.0)
            first_targets_t = next((t for t, d in got if d["type"] == 1), None)
    finally:
        if master >= 0:
            os.close(master)
        link.close()
    assert first_targets_t is not None, "no TARGETS after the port came back"
    assert first_targets_t - t_back < 2.0, f"fresh packets {first_targets_t - t_back:.2f} s after the port came back"
    assert link.stats.reconnects >= 1 and link.stats.write_errors >= 1


# ----- one bad frame ---------------------------------------------------------------------------
class FlakyRanger:
    method = "known_size"
    estimate_many = None

    def __init__(self) -> None:
        self.calls = 0

    def estimate(self, box, frame):
        from edge.types import RangeResult

        self.calls += 1
        if self.calls % 3 == 0:
            raise ZeroDivisionError("degenerate box")
        return RangeResult("known_size", "ok", (0.0, 0.0, 2.0), 0.05)


def test_exceptions_on_single_frames_skip_them_count_and_log_once(tmp_path, caplog):
    import logging

    from edge.pipeline import Pipeline

    stages = Stages()
    ranger = FlakyRanger()
    det = ScriptedDetector(then=dets([[10, 10, 30, 30], [40, 10, 60, 30]], [2, 1], conf=[0.9, 0.8]),
                           raise_on={3, 5, 6, 9})
    cfg = write_config(tmp_path / "robot.yaml")
    from edge.config import load_config

    config = load_config(cfg)
    source = stages.rig.factory()
    source.open()
    p = Pipeline(source, det, lambda shape: {"box": ranger, "label": ranger}, mount_from_config(config),
                 BinaryEncoder(), stages.link, heartbeat_hz=0)
    with caplog.at_level(logging.WARNING, logger="edge.pipeline"):
        n = p.run(threading.Event(), max_frames=10)
    assert n == 10 and det.calls == 14
    assert p.stats.faults["detector_exception"] == 4
    assert p.stats.faults["ranging_exception"] == ranger.calls // 3
    targets = [d for d in stages.link.spec_decoded() if d["type"] == 1]
    assert len(targets) == 10  # the 4 bad frames sent nothing
    statuses = [r["range_mm"] for d in targets for r in d["records"]]
    assert statuses.count(0xFFFF) == ranger.calls // 3  # a box that failed goes without a range
    messages = [r.getMessage() for r in caplog.records]
    assert sum("detector failed" in m for m in messages) == 1
    # logged once per kind of fault, whichever class hit it first
    assert sum(m.startswith("ranging ") and " failed on frame " in m for m in messages) == 1


# ----- slow link ---------------------------------------------------------------------------------
class SlowPort:
    """A pyserial-like port taking ``delay_s`` per write, keeping what it wrote."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s, self.data, self.is_open = delay_s, bytearray(), False

    def open(self):
        self.is_open = True

    def close(self):
        self.is_open = False

    def write(self, data):
        time.sleep(self.delay_s)
        self.data += data
        return len(data)

    def read(self, n=1):
        return b""

    def reset_input_buffer(self):
        pass


def test_slow_link_bounded_queue_drops_counted_and_heartbeat_link_bit_cleared(tmp_path):
    port = SlowPort(0.06)  # about 16 packets/s: congested even for a loop slowed to 15 fps + 20 Hz heartbeats
    link = SerialLink("loop://", queue_packets=4, serial_factory=lambda *a, **k: port)
    svc, _ = _service_with_link(tmp_path, link)
    queued = []
    try:
        with ServiceThread(svc):
            assert wait_for(lambda: link.stats.dropped_full > 50, timeout_s=10.0)
            for _ in range(20):
                queued.append(link.stats.queued)
                time.sleep(0.01)
    finally:
        link.close(drain_s=0.0)
    got = [wire_spec.decode(f + b"\x00") for f in wire_spec.split_frames(bytes(port.data))]
    hbs = [d for d in got if d["type"] == 2]
    assert max(queued) <= 4
    assert hbs and sum(1 for d in hbs[1:] if not d["status"] & LINK_OK) >= len(hbs[1:]) // 2
    st = link.stats
    assert svc.pipeline.stats.targets_sent + svc.pipeline.stats.heartbeats_sent == (
        st.sent + st.dropped_full + st.dropped_stale + st.write_timeouts + st.write_errors + st.queued)


# ----- bad input: exit 2 before the loop, the file named ------------------------------------
def _model(path: Path, names=NAMES) -> Path:
    from tests.detectors.onnx_builders import build_constant_yolo

    raw = np.zeros((1, 4 + len(names), 1), np.float32)
    return build_constant_yolo(path, "v8", raw, (32, 32), list(names))


def _config(tmp_path: Path, **overrides) -> Path:
    calib = tmp_path / "calib.yaml"
    calib.write_text((REPO / "config" / "sim_camera.yaml").read_text())
    model = overrides.pop("model", None) or _model(tmp_path / "model.onnx")
    folder = tmp_path / "frames"
    if not folder.exists():
        _image_folder(folder, 3, size_wh=overrides.pop("frame_wh", (64, 48)))
    body = {
        "source": overrides.pop("source", f"{{url: '{folder}?loop=1', width: {overrides.pop('width', 'null')}, height: {overrides.pop('height', 'null')}}}"),
        "camera": f"{{intrinsics: {overrides.pop('intrinsics', str(calib))}}}",
        "detector": f"{{model: '{model}'}}",
        "ranging": overrides.pop("ranging", "{box: {method: known_size, width_m: 0.3}}"),
        "link": f"{{url: '{overrides.pop('link', 'loop://')}'}}",
    }
    path = tmp_path / "robot.yaml"
    path.write_text("".join(f"{k}: {v}\n" for k, v in body.items()))
    return path


def _corrupt(tmp_path):
    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"\x08\x07not a protobuf" * 10)
    return {"model": bad}


@pytest.mark.parametrize(
    "name,overrides,expect",
    [
        ("missing model", lambda t: {"model": t / "nope.onnx"}, ["nope.onnx", "not found"]),
        ("corrupt model", _corrupt, ["broken.onnx", "cannot load"]),
        ("class names", lambda t: {"ranging": "{crate: {method: known_size, width_m: 0.3}}"}, ["crate", "not in the model", "rename"]),
        ("missing calibration", lambda t: {"intrinsics": str(t / "cal_missing.yaml")}, ["cal_missing.yaml", "edge calibrate"]),
        ("calibration vs configured size", lambda t: {"width": 640, "height": 640}, ["calib.yaml", "640x640", "calibrate"]),
        ("calibration vs first frame", lambda t: {"frame_wh": (64, 64)}, ["calib.yaml", "64x64", "calibrate"]),
        ("camera scheme", lambda t: {"source": "{url: 'rtps://cam'}"}, ["rtps://", "did you mean rtsp"]),
        ("serial url", lambda t: {"link": "socket://robot"}, ["link.url", "socket://127.0.0.1:5760"]),
        ("serial url at open", lambda t: {"link": "spy://"}, ["spy://", "spy:///dev/ttyACM0"]),
    ],
)
def test_bad_input_exits_2_naming_the_file(tmp_path, capsys, name, overrides, expect):
    cfg = _config(tmp_path, **overrides(tmp_path))
    rc = main(["run", "--config", str(cfg), "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 2, err
    for word in expect:
        assert word in err, f"{name}: {word!r} not in {err!r}"


def test_good_input_runs_through_the_cli(tmp_path, capsys):
    import json

    cfg = _config(tmp_path)
    assert main(["run", "--config", str(cfg), "--frames", "3", "--json"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and all("targets" in json.loads(line) for line in lines)


def test_reload_through_the_real_builder_swaps_or_rejects(tmp_path, caplog):
    import logging

    cfg = _config(tmp_path)
    notifier = RecordingNotifier([])
    svc = Service(cfg, notifier=notifier, watchdog_s=None)
    with ServiceThread(svc):
        assert wait_for(lambda: svc.pipeline.stats.frames >= 3, timeout_s=5.0)
        good = cfg.read_text().replace("link: {url: 'loop://'}", "link: {url: 'loop://', heartbeat_hz: 25.0}")
        assert good != cfg.read_text()
        cfg.write_text(good)
        svc.request_reload()
        assert wait_for(lambda: svc.reloads_ok == 1, timeout_s=5.0)
        assert svc.config.link.heartbeat_hz == 25.0
        n = svc.pipeline.stats.frames
        assert wait_for(lambda: svc.pipeline.stats.frames > n + 3, timeout_s=5.0)
        cfg.write_text(good.replace(str(tmp_path / "model.onnx"), str(tmp_path / "gone.onnx")))
        with caplog.at_level(logging.ERROR, logger="edge.service"):
            svc.request_reload()
            assert wait_for(lambda: svc.reloads_rejected == 1, timeout_s=5.0)
        n = svc.pipeline.stats.frames
        assert wait_for(lambda: svc.pipeline.stats.frames > n + 3, timeout_s=5.0)  # the old one runs on
    assert any("gone.onnx" in r.getMessage() for r in caplog.records)
    assert svc.config.link.heartbeat_hz == 25.0


def _without_pymavlink(monkeypatch) -> None:
    """Imports of pymavlink fail, as in an install without the ``mavlink`` extra."""
    for name in [m for m in sys.modules if m == "pymavlink" or m.startswith("pymavlink.")] + ["pymavlink"]:
        monkeypatch.setitem(sys.modules, name, None)


def test_a_wire_format_whose_package_is_missing_fails_check_config_as_run_does(tmp_path, capsys, monkeypatch):
    _without_pymavlink(monkeypatch)
    cfg = _config(tmp_path)
    cfg.write_text(cfg.read_text().replace("link: {url: 'loop://'}", "link: {url: 'loop://', protocol: mavlink}"))
    for argv in (["check-config", str(cfg)], ["run", "--config", str(cfg), "--frames", "2"]):
        assert main(argv) == 2, argv
        assert "needs pymavlink" in capsys.readouterr().err, argv


def test_a_reload_to_a_wire_format_whose_package_is_missing_keeps_the_old_config_running(tmp_path, caplog, monkeypatch):
    import logging

    cfg = _config(tmp_path)
    svc = Service(cfg, notifier=RecordingNotifier([]), watchdog_s=None)
    with ServiceThread(svc):
        assert wait_for(lambda: svc.pipeline.stats.frames >= 3, timeout_s=5.0)
        _without_pymavlink(monkeypatch)
        cfg.write_text(cfg.read_text().replace("link: {url: 'loop://'}", "link: {url: 'loop://', protocol: mavlink}"))
        with caplog.at_level(logging.ERROR, logger="edge.service"):
            svc.request_reload()
            assert wait_for(lambda: svc.reloads_rejected == 1, timeout_s=5.0)
        n = svc.pipeline.stats.frames
        assert wait_for(lambda: svc.pipeline.stats.frames > n + 3, timeout_s=5.0)  # the old source and link run on
    assert svc.config.link.protocol == "binary"
    assert any("needs pymavlink" in r.getMessage() for r in caplog.records)
