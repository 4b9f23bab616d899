"""A camera that is not there when `edge run` starts (a USB camera still enumerating at boot):
the service comes up without it, tells the MCU so in its HEARTBEATs, and takes the camera when
it appears; files, folders and `service.wait_for_camera: false` still end the run with exit 2."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

import edge.app
from drivers.camera import is_live_url, open_source
from edge import cli
from edge.config import load_config
from edge.errors import CameraError, CameraSetupError, CameraUnavailableError, ConfigError
from edge.service import Service
from tests.detectors.onnx_builders import build_random_conv_yolo
from tests.edge.protocol import wire_spec
from tests.edge.service_harness import RecordingNotifier, ServiceThread
from tests.sim_run import sim_run_config, write_config
from tests.tcp_peer import TcpPeer

REPO = Path(__file__).resolve().parents[2]
CAMERA_OK = 1  # HEARTBEAT status bit 0 (docs/protocol.md)
MISSING = "/dev/video63"


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "random.onnx"
    build_random_conv_yolo(path, input_hw=(320, 320), nc=3, seed=1, names=["tomato", "label", "box"], score_bias=0.0)
    return path


@pytest.fixture
def missing_device():
    if Path(MISSING).exists():
        pytest.skip(f"{MISSING} exists on this machine")
    return MISSING


class LateCamera:
    """``edge.app.build_source`` for a device that appears once ``plugged`` is set: until then it
    fails as the real one does for a device node that is not there; then the simulator stands in."""

    def __init__(self) -> None:
        self.plugged = threading.Event()
        self.attempts = 0

    def __call__(self, config, camera, mount, *, fps_override=None):
        self.attempts += 1
        if not self.plugged.is_set():
            raise CameraUnavailableError(f"{config.source.url}: no such video device")
        return open_source("sim://warehouse?fps=20&seed=4", camera=camera, mount=mount)


class Mcu(TcpPeer):
    """The MCU's end of the link: decodes every packet; ``on_heartbeat(n)`` is called with the
    number of HEARTBEATs so far that had the camera bit cleared."""

    def __init__(self, on_heartbeat=None) -> None:
        self.packets: list = []
        self.without_camera = 0
        self.on_heartbeat = on_heartbeat
        super().__init__(on_frame=self._frame)

    def _frame(self, _t, frame) -> None:
        packet = wire_spec.decode(frame + b"\x00")
        self.packets.append(packet)
        if packet["type"] == 2 and not packet["status"] & CAMERA_OK:
            self.without_camera += 1
            if self.on_heartbeat is not None:
                self.on_heartbeat(self.without_camera)

    def targets(self) -> int:
        return sum(p["type"] == 1 for p in list(self.packets))


def _late_service(tmp_path, model, device, mcu, **service):
    cfg = sim_run_config(device, model, f"socket://127.0.0.1:{mcu.port}")
    cfg["link"]["heartbeat_hz"] = 20.0
    cfg["service"] = {"reconnect_max_s": 0.2, **service}
    notifier = RecordingNotifier([])
    return Service(write_config(tmp_path, cfg), notifier=notifier, watchdog_s=0.1), notifier


def _until(cond, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_a_camera_missing_at_start_is_waited_for_with_heartbeats_saying_so(tmp_path, model, missing_device,
                                                                           monkeypatch, caplog):
    late = LateCamera()
    monkeypatch.setattr(edge.app, "build_source", late)
    # the camera is plugged in once the MCU has had 60 HEARTBEATs without it: 3 s, longer than
    # stall_s, so that the watchdog must count the first frame's time from the camera's arrival
    mcu = Mcu(on_heartbeat=lambda n: n == 60 and late.plugged.set())
    svc, notifier = _late_service(tmp_path, model, missing_device, mcu, stall_s=2.0)
    try:
        with ServiceThread(svc):
            assert _until(lambda: mcu.targets() >= 5)
    finally:
        mcu.wait_closed(5.0)
        mcu.stop()
    assert late.attempts >= 3  # at start, then reopened with back-off until it came
    kinds = [p["type"] for p in mcu.packets]
    first_targets = kinds.index(1)
    # HEARTBEATs with the camera bit cleared and no TARGETS until the camera came; then the bit is
    # set (the first TARGETS may take a few more HEARTBEATs: the first detection)
    camera_bits = [bool(p["status"] & CAMERA_OK) for p in mcu.packets[:first_targets] if p["type"] == 2]
    assert len(camera_bits) >= 60 and not any(camera_bits[:60]) and camera_bits == sorted(camera_bits)
    after = [p for p in mcu.packets[first_targets:] if p["type"] == 2]
    assert after and after[-1]["status"] & CAMERA_OK
    # systemd hears READY when the loop starts, with a status that says why the camera is down
    ready = [m for _, m in notifier.messages if "READY=1" in m.splitlines()]
    assert ready and "camera down (" in ready[0] and f"{missing_device}: no such video device)" in ready[0]
    # and the watchdog pings never stopped: not while waiting, not for the first frame after
    assert not [r for r in caplog.records if "watchdog pings stop" in r.getMessage()]
    assert notifier.count("WATCHDOG=1") >= 20


def test_a_reload_while_waiting_takes_the_new_config_and_waits_for_its_camera(tmp_path, model, missing_device,
                                                                              monkeypatch):
    late = LateCamera()
    monkeypatch.setattr(edge.app, "build_source", late)
    mcu = Mcu()
    svc, _notifier = _late_service(tmp_path, model, missing_device, mcu)
    try:
        with ServiceThread(svc):
            assert _until(lambda: mcu.without_camera >= 5)
            path = svc.config_path
            path.write_text(path.read_text().replace("reconnect_max_s: 0.2", "reconnect_max_s: 0.3"))
            svc.request_reload()
            assert _until(lambda: svc.config.service.reconnect_max_s == 0.3)
            assert svc.reloads_ok == 1 and svc.app.camera_wait is not None  # still without its camera
            late.plugged.set()
            assert _until(lambda: mcu.targets() >= 3)
    finally:
        mcu.wait_closed(5.0)
        mcu.stop()


def test_a_run_of_a_fixed_number_of_frames_does_not_wait(tmp_path, capsys, model, missing_device):
    rc, err = _run(tmp_path, capsys, model, missing_device)  # --frames 3, wait_for_camera left at true
    assert rc == 2 and f"{missing_device}: no such video device" in err


@pytest.mark.parametrize("url", ["/dev/video63?sbs=3", "oak://?fsp=10", "/dev/video63?fps=30"])
def test_a_camera_url_the_driver_refuses_is_not_waited_for(tmp_path, url):
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"] = {"url": url}
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    path = write_config(tmp_path, cfg)
    try:
        config = load_config(path)
    except ConfigError:
        return  # refused by the config itself: exit 2 before anything is opened
    with pytest.raises(CameraError) as exc:
        edge.app.build_app(config, wait_for_camera=True)
    assert not isinstance(exc.value, (CameraUnavailableError, CameraSetupError)), exc.value


def _run(tmp_path, capsys, model, url, service=None):
    cfg = sim_run_config(url, model, "loop://")
    if service is not None:
        cfg["service"] = service
    rc = cli.main(["run", "--config", str(write_config(tmp_path, cfg)), "--frames", "3"])
    return rc, capsys.readouterr().err


def test_wait_for_camera_false_exits_2_naming_the_device(tmp_path, capsys, model, missing_device):
    rc, err = _run(tmp_path, capsys, model, missing_device, {"wait_for_camera": False})
    assert rc == 2 and f"{missing_device}: no such video device" in err and "Traceback" not in err


def test_a_video_file_that_does_not_open_is_not_waited_for(tmp_path, capsys, model):
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"not a video")
    rc, err = _run(tmp_path, capsys, model, str(bad))
    assert rc == 2 and "clip.mp4" in err and "Traceback" not in err


@pytest.mark.parametrize("url, right, live", [
    ("/dev/video0", None, True), ("2", None, True), ("/dev/video0?sbs=1", None, True),
    ("/dev/video0", "/dev/video1", True), ("oak://", None, True), ("rtsp://10.0.0.5/stream", None, True),
    ("v4l2src device=/dev/video0 ! videoconvert ! appsink", None, True),
    ("sim://warehouse", None, False), ("replay:///var/rec/run1", None, False), ("clip.mp4", None, False),
    ("frames/", None, False), ("/dev/video0", "right/", False), ("/dev/vdeo0", None, False),
])
def test_which_sources_are_cameras_that_may_come_up_later(url, right, live):
    assert is_live_url(url, right) is live


def test_an_oak_without_its_package_is_not_waited_for(tmp_path, monkeypatch):
    # no OAK plugged in later makes a missing depthai importable: bad input, exit 2 at start
    monkeypatch.setitem(sys.modules, "depthai", None)  # `import depthai` raises ImportError
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"] = {"url": "oak://"}
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    config = load_config(write_config(tmp_path, cfg))
    with pytest.raises(CameraSetupError, match="depthai package is not installed"):
        edge.app.build_app(config, wait_for_camera=True)


def test_a_camera_device_missing_at_start_comes_back_without_a_source_to_wait_for(tmp_path, missing_device):
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"] = {"url": missing_device}
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    config = load_config(write_config(tmp_path, cfg))
    app = edge.app.build_app(config, wait_for_camera=True)
    try:
        assert app.source is None and app.camera_wait == f"{missing_device}: no such video device"
    finally:
        app.close()
    with pytest.raises(CameraError, match="no such video device"):
        edge.app.build_app(config)  # not asked to wait: the error as before
