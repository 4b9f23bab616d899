"""OAK driver against a fake depthai v3 module (no hardware): pipeline set-up, frames and depth
conversion, RGB/depth pairing by timestamp, intrinsics from the device calibration, reopening a
lost device; and a ``hardware`` test on a real OAK when one is attached."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from datetime import timedelta
from types import SimpleNamespace

import numpy as np
import pytest

from edge.errors import CameraError
from drivers.oak import OakSource, depth_mm_to_m, import_depthai, open_oak_source, pair_latest, parse_oak_url

W, H = 64, 48


# ----- the fake depthai -------------------------------------------------------------------------
class FakeMsg:
    def __init__(self, array: np.ndarray, t_ns: int, seq: int) -> None:
        self.array, self.t_ns, self.seq = array, t_ns, seq

    def getCvFrame(self):
        return self.array.copy()

    def getFrame(self):
        return self.array.copy()

    def getTimestamp(self):
        return timedelta(microseconds=self.t_ns // 1000)

    def getSequenceNum(self):
        return self.seq


class World:
    """What the fake devices do: the messages each stream delivers (a list per device opened),
    when a queue raises (an XLink error), how many Device() calls fail; and a log of calls."""

    def __init__(self, sessions, fail_calls=(), raise_after=None) -> None:
        self.sessions = list(sessions)  # per device opened: {"rgb": [msgs], "depth": [msgs]}
        self.fail_calls = set(fail_calls)  # which Device() calls (0-based) find no device
        self.raise_after = raise_after  # per session index: raise after this many tryGet hits
        self.calls: list = []
        self.opened = 0
        self.closed = 0
        self.lock = threading.Lock()

    def module(self):
        world = self

        class DeviceInfo:
            def __init__(self, device_id):
                self.device_id = device_id

        class Device:
            def __init__(self, info=None):
                with world.lock:
                    n_call = sum(c[0] == "Device" for c in world.calls)
                    world.calls.append(("Device", None if info is None else info.device_id))
                    if n_call in world.fail_calls:
                        raise RuntimeError("No available devices")
                    self.index = world.opened
                    world.opened += 1
                self.hits = 0

            def readCalibration(self):
                return Calibration()

            def close(self):
                world.closed += 1

        class Calibration:
            def getCameraIntrinsics(self, socket, w, h):
                world.calls.append(("getCameraIntrinsics", socket, w, h))
                return [[500.0 * w / 640, 0.0, (w - 1) / 2 + 3.0], [0.0, 501.0 * w / 640, (h - 1) / 2 - 2.0], [0.0, 0.0, 1.0]]

            def getDistortionCoefficients(self, socket):
                return [0.01 * (i + 1) if i < 5 else 0.0 for i in range(14)]

            def getBaselineDistance(self, a, b):
                return 7.5

        class Queue:
            def __init__(self, device, stream):
                self.device, self.stream = device, stream
                self.items = deque(world.sessions[device.index][stream]) if device.index < len(world.sessions) else deque()
                self.empty_next = False  # messages arrive one per poll: every other tryGet is empty

            def tryGet(self):
                if self.empty_next:
                    self.empty_next = False
                    return None
                self.empty_next = True
                limit = None if world.raise_after is None else world.raise_after.get(self.device.index)
                if limit is not None and self.device.hits >= limit:
                    raise RuntimeError("Communication exception - possible device error/misconfiguration. X_LINK_ERROR")
                if not self.items:
                    return None
                self.device.hits += 1
                return self.items.popleft()

        class Output:
            def __init__(self, pipeline, stream):
                self.pipeline, self.stream = pipeline, stream

            def link(self, inp):
                world.calls.append(("link", self.stream, inp))

            def createOutputQueue(self, maxSize=16, blocking=True):
                world.calls.append(("createOutputQueue", self.stream, maxSize, blocking))
                return Queue(self.pipeline.device, self.stream)

        class CameraNode:
            def __init__(self, pipeline):
                self.pipeline = pipeline

            def build(self, socket):
                self.socket = socket
                return self

            def requestOutput(self, size, type=None, resizeMode=None, fps=None):
                world.calls.append(("requestOutput", self.socket, tuple(size), type, resizeMode, fps))
                return Output(self.pipeline, "rgb" if self.socket == "CAM_A" else self.socket)

        class StereoConfig:
            def setConfidenceThreshold(self, v):
                world.calls.append(("setConfidenceThreshold", v))

            def setMedianFilter(self, v):
                world.calls.append(("setMedianFilter", v))

        class StereoNode:
            PresetMode = SimpleNamespace(DEFAULT="preset-default", ROBOTICS="preset-robotics")

            def __init__(self, pipeline):
                self.left, self.right = "stereo.left", "stereo.right"
                self.depth = Output(pipeline, "depth")
                self.initialConfig = StereoConfig()

            def __getattr__(self, name):  # setLeftRightCheck, setSubpixel, setDepthAlign, ...
                if name.startswith("set"):
                    return lambda *a: world.calls.append((name,) + a)
                raise AttributeError(name)

        class Pipeline:
            def __init__(self, device):
                self.device = device
                self.running = False

            def create(self, cls):
                return cls(self)

            def start(self):
                world.calls.append(("start",))
                self.running = True

            def stop(self):
                self.running = False

            def isRunning(self):
                return self.running

        return SimpleNamespace(
            __version__="3.0.0", Device=Device, DeviceInfo=DeviceInfo, Pipeline=Pipeline,
            node=SimpleNamespace(Camera=CameraNode, StereoDepth=StereoNode),
            CameraBoardSocket=SimpleNamespace(CAM_A="CAM_A", CAM_B="CAM_B", CAM_C="CAM_C"),
            ImgFrame=SimpleNamespace(Type=SimpleNamespace(BGR888i="BGR888i")),
            ImgResizeMode=SimpleNamespace(CROP="CROP"),
            MedianFilter=SimpleNamespace(MEDIAN_OFF="off", KERNEL_3x3="k3", KERNEL_5x5="k5", KERNEL_7x7="k7"),
        )


def stream(n: int, t0_ns: int, period_ns: int, base: int, depth_offset_ns: int = 0, skip_depth=()):
    rgb, depth = [], []
    for i in range(n):
        t = t0_ns + i * period_ns
        rgb.append(FakeMsg(np.full((H, W, 3), base + i, np.uint8), t, i))
        if i in skip_depth:
            continue
        d = np.full((H, W), 1000 + 10 * (base + i), np.uint16)
        d[0, :5] = 0  # unknown
        d[1, 0] = 65535
        depth.append(FakeMsg(d, t + depth_offset_ns, i))
    return {"rgb": rgb, "depth": depth}


def drain(src, n_max: int = 100, timeout_s: float = 1.0) -> list:
    out = []
    while len(out) < n_max:
        f = src.read(timeout_s)
        if f is None:
            break
        out.append(f)
    return out


# ----- pure pieces ------------------------------------------------------------------------------
def test_depth_mm_to_m():
    mm = np.array([[0, 1, 999], [1000, 12345, 65535]], np.uint16)
    before = mm.copy()
    m = depth_mm_to_m(mm)
    assert m.dtype == np.float32 and m.shape == mm.shape
    assert math.isnan(m[0, 0])
    np.testing.assert_allclose(m[~np.isnan(m)], np.float32([0.001, 0.999, 1.0, 12.345, 65.535]), rtol=1e-7)
    np.testing.assert_array_equal(mm, before)


def test_pair_latest_takes_the_newest_match_and_drops_older():
    rgb = deque([(100, "r1"), (200, "r2"), (300, "r3")])
    depth = deque([(101, "d1"), (199, "d2")])
    assert pair_latest(rgb, depth, tol_ns=5) == ("r2", "d2", 200)
    assert list(rgb) == [(300, "r3")] and list(depth) == []
    assert pair_latest(rgb, depth, tol_ns=5) is None
    depth.append((350, "d3"))
    assert pair_latest(rgb, depth, tol_ns=5) is None and len(rgb) == 1 and len(depth) == 1


@pytest.mark.parametrize("url, fields", [
    ("oak://", {"device_id": None, "lr_check": True, "subpixel": True, "extended": False, "confidence": None}),
    ("oak://14442C10D13EABCE00?fps=15&confidence=200", {"device_id": "14442C10D13EABCE00", "fps": 15.0, "confidence": 200}),
    ("oak://169.254.1.222?lr=0&subpixel=0&extended=1&median=5", {"device_id": "169.254.1.222", "lr_check": False,
                                                                  "subpixel": False, "extended": True, "median": 5}),
    ("oak://?mono=1280x800&preset=ROBOTICS", {"mono_wh": (1280, 800), "preset": "ROBOTICS"}),
])
def test_parse_oak_url(url, fields):
    o = parse_oak_url(url)
    for k, v in fields.items():
        assert getattr(o, k) == v


@pytest.mark.parametrize("url, match", [
    ("oak://?fsp=3", "unknown option"),
    ("oak://?confidence=300", "0..255"),
    ("oak://?median=4", "median"),
    ("oak://?lr=yes", "use 0 or 1"),
    ("oak://?mono=640", "WIDTHxHEIGHT"),
    ("oak://?fps=0", "fps must be > 0"),
    ("sim://x", "not an oak"),
])
def test_parse_oak_url_errors(url, match):
    with pytest.raises(CameraError, match=match):
        parse_oak_url(url)


def test_depthai_missing_or_old():
    def missing(name):
        raise ImportError(f"No module named {name!r}")

    with pytest.raises(CameraError, match=r"pip install 'edgerange\[oak\]'"):
        import_depthai(missing)
    with pytest.raises(CameraError, match="needs depthai 3"):
        import_depthai(lambda name: SimpleNamespace(__version__="2.28.0.0"))
    fake = SimpleNamespace(__version__="3.1.0")
    assert import_depthai(lambda name: fake) is fake


def test_importing_the_driver_does_not_import_depthai():
    import subprocess
    import sys

    code = "import sys, drivers.oak; print('depthai' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ----- the source against the fake ----------------------------------------------------------------
def make_source(world: World, url: str = "oak://", **kw) -> OakSource:
    kw.setdefault("backoff_s", (0.01, 0.04))
    return OakSource(url, width=W, height=H, fps=30, dai_module=world.module(), **kw)


def test_pipeline_is_set_up_for_aligned_subpixel_depth():
    now = time.monotonic_ns()
    world = World([stream(1, now, 33_000_000, 0)])
    src = make_source(world, "oak://ABC?confidence=180&median=7")
    src.open()
    src.close()
    calls = world.calls
    assert ("Device", "ABC") in calls
    assert ("requestOutput", "CAM_A", (W, H), "BGR888i", "CROP", 30) in calls
    assert ("requestOutput", "CAM_B", (640, 400), None, "CROP", 30) in calls
    assert ("requestOutput", "CAM_C", (640, 400), None, "CROP", 30) in calls
    assert ("link", "CAM_B", "stereo.left") in calls and ("link", "CAM_C", "stereo.right") in calls
    for expected in [("setDepthAlign", "CAM_A"), ("setOutputSize", W, H), ("setSubpixel", True),
                     ("setLeftRightCheck", True), ("setExtendedDisparity", False),
                     ("setConfidenceThreshold", 180), ("setMedianFilter", "k7")]:
        assert expected in calls
    assert ("createOutputQueue", "rgb", 4, False) in calls and ("createOutputQueue", "depth", 4, False) in calls
    assert calls.index(("start",)) > calls.index(("setDepthAlign", "CAM_A"))
    assert world.closed == 1


def test_intrinsics_from_the_device_calibration():
    now = time.monotonic_ns()
    world = World([stream(1, now, 33_000_000, 0)])
    src = make_source(world)
    assert src.camera is None
    src.open()
    src.close()
    assert ("getCameraIntrinsics", "CAM_A", W, H) in world.calls
    cam = src.camera
    assert cam.image_size_wh == (W, H)
    np.testing.assert_allclose(cam.K, [[500.0 * W / 640, 0, (W - 1) / 2 + 3.0], [0, 501.0 * W / 640, (H - 1) / 2 - 2.0], [0, 0, 1]])
    np.testing.assert_allclose(cam.dist, [0.01, 0.02, 0.03, 0.04, 0.05] + [0.0] * 9)
    assert src.baseline_m == pytest.approx(0.075)


def test_frames_flow_with_depth_in_metres_and_device_timestamps():
    now = time.monotonic_ns()
    period = 33_000_000
    world = World([stream(6, now - 10 * period, period, 10, depth_offset_ns=1_000_000, skip_depth=(2,))])
    src = make_source(world, stall_s=0.2)
    src.open()
    frames = drain(src, timeout_s=0.5)
    src.close()
    assert frames
    for f in frames:
        i = int(f.image[5, 5, 0]) - 10
        assert i != 2  # its depth never came: not paired with another frame's depth
        assert f.image.shape == (H, W, 3) and f.depth_m.shape == (H, W) and f.depth_m.dtype == np.float32
        assert f.depth_m[5, 5] == pytest.approx((1000 + 10 * (10 + i)) / 1000.0)
        assert np.all(np.isnan(f.depth_m[0, :5])) and np.isfinite(f.depth_m[0, 5])
        assert f.depth_m[1, 0] == pytest.approx(65.535)
        assert f.t_mono_ns == (now - 10 * period + i * period) // 1000 * 1000  # the RGB capture time


def test_a_lost_device_is_reopened_with_back_off():
    now = time.monotonic_ns()
    period = 33_000_000
    # the first device raises an XLink error after 4 messages (2 pairs); the next two opens find no device
    world = World([stream(4, now, period, 0), stream(4, now + 5 * period, period, 100)],
                  fail_calls={1, 2}, raise_after={0: 4})
    src = make_source(world, stall_s=5.0)
    src.open()
    later = []
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not later:
        f = src.read(0.2)
        if f is not None and int(f.image[0, 0, 0]) >= 100:
            later.append(f)
    st = src.stats
    src.close()
    assert later, "no frames after the device came back"
    assert st.losses == 1 and st.reconnects == 1
    assert st.captured > len(later)  # the first device delivered too
    assert [c[0] for c in world.calls].count("Device") == 4  # first open + two failed + one good reopen
    assert src.state == "closed"


def test_a_stalled_device_is_reopened():
    now = time.monotonic_ns()
    world = World([stream(1, now, 33_000_000, 0), stream(2, now, 33_000_000, 50)])
    src = make_source(world, stall_s=0.1)
    src.open()
    frames = drain(src, timeout_s=0.4)
    src.close()
    assert any(int(f.image[0, 0, 0]) >= 50 for f in frames)
    assert src.stats.reconnects >= 1


def test_no_device_at_open_is_a_camera_error():
    world = World([], fail_calls={0})
    src = make_source(world)
    with pytest.raises(CameraError, match=r"oak://: cannot open the OAK: No available devices"):
        src.open()
    assert src.state == "failed"
    src.close()


def test_bad_preset_and_sizes():
    world = World([stream(1, time.monotonic_ns(), 33_000_000, 0)])
    with pytest.raises(CameraError, match="preset 'FAST'"):
        make_source(world, "oak://?preset=FAST").open()
    with pytest.raises(CameraError, match="both width and height"):
        OakSource("oak://", width=640, dai_module=world.module())
    src = open_oak_source("oak://?preset=robotics", width=W, height=H, dai_module=world.module())
    src.open()
    src.close()
    assert ("setDefaultProfilePreset", "preset-robotics") in world.calls


@pytest.mark.hardware
def test_real_oak_delivers_aligned_depth():
    pytest.importorskip("depthai")
    with OakSource("oak://", width=640, height=480) as src:
        frame = None
        deadline = time.monotonic() + 15.0
        while frame is None and time.monotonic() < deadline:
            frame = src.read(1.0)
        assert frame is not None, "no frame from the OAK within 15 s"
        assert frame.depth_m is not None and frame.depth_m.shape == frame.image.shape[:2] == (480, 640)
        assert np.isfinite(frame.depth_m).mean() > 0.2  # most of a normal scene has depth
        assert src.camera.image_size_wh == (640, 480) and 300 < src.camera.fx < 1500
