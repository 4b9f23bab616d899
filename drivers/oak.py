"""Luxonis OAK cameras (depthai v3): RGB plus stereo depth aligned to the RGB camera.

``oak://`` opens the first device, ``oak://<id>`` one device by its id (MxId / serial number, or
the IP address of a PoE model). Query options (all optional)::

    fps=30            frame rate of the RGB and mono cameras
    confidence=N      StereoDepth confidence threshold, 0..255 (depthai's default when absent)
    lr=1              left-right consistency check (default on)
    subpixel=1        subpixel disparity (default on: finer depth far away)
    extended=0        extended disparity (closer minimum range; default off)
    median=0|3|5|7    median filter kernel (depthai's default when absent)
    preset=NAME       a StereoDepth.PresetMode (DEFAULT, ROBOTICS, HIGH_DETAIL, ...) applied first
    mono=640x400      the mono cameras' output size

Frames are ``Frame(image=BGR, depth_m=float32 metres, NaN where the device has no depth)``; the
depth is aligned to the RGB image pixel for pixel (``StereoDepth.setDepthAlign(CAM_A)`` and
``setOutputSize`` = the RGB size), and ``t_mono_ns`` is the RGB frame's capture time, which
depthai gives on the host's steady clock (CLOCK_MONOTONIC on Linux, as ``time.monotonic_ns``).
Use an RGB size with the sensor's aspect ratio (4:3 on OAK-D, OAK-D Lite and Pro: 640x480,
1280x960) so that no crop separates the colour image from the depth's field of view. RVC2 devices
(OAK-D family) support ``setDepthAlign``; RVC4 ones (OAK 4) align with an ImageAlign node instead,
which this driver does not build yet.

``source.camera`` is the RGB camera's :class:`~edge.camera_model.CameraModel` read from the
device's own calibration (``readCalibration().getCameraIntrinsics(CAM_A, w, h)`` scaled and cropped
to the output size, and ``getDistortionCoefficients(CAM_A)``), set once the device is open;
``source.baseline_m`` is the stereo baseline from the same calibration.

A lost device (XLink errors surface as RuntimeError from the queues, or no message for
``stall_s``) is closed and reopened in the capture thread with exponential back-off
(``backoff_s`` = (first, max)); meanwhile ``read()`` returns None. ``stats.reconnects`` counts it.

depthai is an optional dependency (``pip install 'edgerange[oak]'``): it is imported when a
source is opened, never at module import. The depthai calls are those of depthai 3.x (the v3 API:
``dai.Pipeline(device)``, ``pipeline.create(dai.node.Camera).build(socket)``,
``camera.requestOutput(size, type, resizeMode, fps)``, ``output.createOutputQueue()``,
``pipeline.start()``, ``queue.tryGet()``); tests pass a fake module as ``dai_module``.
"""

from __future__ import annotations

import importlib
import logging
import re
import time
from collections import deque
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable, Optional

import cv2
import numpy as np

from edge.camera_model import CameraModel
from edge.errors import CameraError, CameraSetupError
from edge.urls import parse_url
from drivers.source import SourceStats
from drivers.stereo import StampedSource

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'edgerange[oak]'"
DEFAULT_SIZE_WH = (640, 480)
DEFAULT_MONO_WH = (640, 400)
_OPTIONS = ("fps", "confidence", "lr", "subpixel", "extended", "median", "preset", "mono")
#: Host clock vs depthai's frame timestamps: a stamp further than this from now is not trusted.
_MAX_CLOCK_GAP_NS = 5_000_000_000


def import_depthai(importer: Callable[[str], Any] = importlib.import_module):
    """The depthai module (v3 or later); CameraSetupError with the install command when it is
    missing or older (no OAK plugged in later would help)."""
    try:
        dai = importer("depthai")
    except ImportError as exc:
        raise CameraSetupError(f"oak://: the depthai package is not installed; {INSTALL_HINT}") from exc
    version = str(getattr(dai, "__version__", ""))
    m = re.match(r"(\d+)\.", version)
    if m and int(m.group(1)) < 3:
        raise CameraSetupError(f"oak://: depthai {version} is installed but this driver needs depthai 3 or later; "
                               f"{INSTALL_HINT} (or pip install -U depthai)")
    return dai


def depth_mm_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """An OAK depth frame (uint16 millimetres, 0 = unknown) as float32 metres with NaN for unknown
    (a new array; the input is not changed)."""
    d = np.asarray(depth_mm)
    out = d.astype(np.float32) * np.float32(1e-3)
    out[d == 0] = np.nan
    return out


def pair_latest(rgb: deque, depth: deque, tol_ns: int) -> Optional[tuple[Any, Any, int]]:
    """The newest (rgb_msg, depth_msg, t_rgb_ns) whose timestamps differ by at most ``tol_ns``,
    from deques of (t_ns, msg) in arrival order; the pair and everything older are removed from
    both deques. None (deques untouched) when no pair matches."""
    for i in range(len(rgb) - 1, -1, -1):
        t_r, m_r = rgb[i]
        for j in range(len(depth) - 1, -1, -1):
            t_d, m_d = depth[j]
            if abs(t_r - t_d) <= tol_ns:
                for _ in range(i + 1):
                    rgb.popleft()
                for _ in range(j + 1):
                    depth.popleft()
                return m_r, m_d, t_r
    return None


@dataclass(frozen=True)
class OakOptions:
    """The parsed ``oak://`` URL."""

    device_id: Optional[str] = None
    fps: Optional[float] = None
    confidence: Optional[int] = None
    lr_check: bool = True
    subpixel: bool = True
    extended: bool = False
    median: Optional[int] = None
    preset: Optional[str] = None
    mono_wh: tuple[int, int] = DEFAULT_MONO_WH


def parse_oak_url(url: str) -> OakOptions:
    """:class:`OakOptions` of ``oak://[id][?options]``; CameraError naming the URL otherwise."""
    parsed = parse_url(url, error=CameraError)
    if parsed.scheme != "oak":
        raise CameraError(f"{url}: not an oak:// URL")
    device_id = parsed.target.strip("/") or None
    q = parsed.options.check(_OPTIONS)

    def flag(key: str, default: bool) -> bool:
        if key not in q:
            return default
        if q[key] not in ("0", "1"):
            raise CameraError(f"{url}: {key}={q[key]!r}; use 0 or 1")
        return q[key] == "1"

    fps = q.number("fps")
    confidence = q.integer("confidence")
    median = q.integer("median")
    if fps is not None and not fps > 0:
        raise CameraError(f"{url}: fps must be > 0, got {fps:g}")
    if confidence is not None and not 0 <= confidence <= 255:
        raise CameraError(f"{url}: confidence must be 0..255, got {confidence}")
    if median is not None and median not in (0, 3, 5, 7):
        raise CameraError(f"{url}: median must be 0 (off), 3, 5 or 7, got {median}")
    mono = DEFAULT_MONO_WH
    if "mono" in q:
        m = re.fullmatch(r"(\d+)x(\d+)", q["mono"])
        if not m:
            raise CameraError(f"{url}: mono={q['mono']!r}; give WIDTHxHEIGHT, e.g. 640x400")
        mono = (int(m.group(1)), int(m.group(2)))
    return OakOptions(device_id, fps, confidence, flag("lr", True), flag("subpixel", True), flag("extended", False),
                      median, q.get("preset") or None, mono)


@dataclass(frozen=True)
class OakStats(SourceStats):
    """SourceStats plus ``reconnects`` (devices reopened after a loss) and ``losses``."""

    reconnects: int = 0
    losses: int = 0


class _Session:
    """One open device: its pipeline and the two output queues."""

    def __init__(self, device, pipeline, rgb_q, depth_q) -> None:
        self.device, self.pipeline, self.rgb_q, self.depth_q = device, pipeline, rgb_q, depth_q
        self.rgb: deque = deque(maxlen=4)
        self.depth: deque = deque(maxlen=4)
        self.last_msg_ns = time.monotonic_ns()

    def close(self) -> None:
        for what, fn in (("pipeline", getattr(self.pipeline, "stop", None)), ("device", getattr(self.device, "close", None))):
            if fn is None:
                continue
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - closing a lost device may fail in any way
                log.debug("oak: closing the %s failed: %s", what, exc)


class OakSource(StampedSource):
    """An OAK device as a frame source (see the module docstring). ``width``/``height`` are the RGB
    (and depth) size; ``dai_module`` replaces ``import depthai`` (tests pass a fake)."""

    def __init__(self, url: str = "oak://", *, width: Optional[int] = None, height: Optional[int] = None,
                 fps: Optional[float] = None, dai_module: Any = None, backoff_s: tuple[float, float] = (0.5, 8.0),
                 stall_s: float = 5.0, poll_s: float = 0.002) -> None:
        super().__init__(url)
        self.url = url
        self.options = parse_oak_url(url)
        if (width is None) != (height is None):
            raise CameraError(f"{url}: give both width and height for an OAK (the RGB size), or neither")
        self.size_wh = (int(width), int(height)) if width is not None else DEFAULT_SIZE_WH
        self.fps = self.options.fps if self.options.fps is not None else fps
        if not (backoff_s[0] > 0 and backoff_s[1] >= backoff_s[0]):
            raise ValueError(f"OakSource: backoff_s must be (first > 0, max >= first), got {backoff_s}")
        self.backoff_s = (float(backoff_s[0]), float(backoff_s[1]))
        self.stall_s = float(stall_s)
        self.poll_s = float(poll_s)
        self._dai_module = dai_module
        self._dai = None
        self._session: Optional[_Session] = None
        self._backoff = self.backoff_s[0]
        self.camera: Optional[CameraModel] = None
        self.baseline_m: Optional[float] = None
        self.reconnects = 0
        self.losses = 0
        self._warned_resize = False

    # ----- device ---------------------------------------------------------------------------
    def _start_session(self) -> _Session:
        dai = self._dai
        o = self.options
        w, h = self.size_wh
        device = dai.Device(dai.DeviceInfo(o.device_id)) if o.device_id else dai.Device()
        try:
            pipeline = dai.Pipeline(device)  # v3: the pipeline is built for an open device
            sock = dai.CameraBoardSocket
            rgb = pipeline.create(dai.node.Camera).build(sock.CAM_A)
            rgb_out = rgb.requestOutput((w, h), dai.ImgFrame.Type.BGR888i, dai.ImgResizeMode.CROP, self.fps)
            left = pipeline.create(dai.node.Camera).build(sock.CAM_B)
            right = pipeline.create(dai.node.Camera).build(sock.CAM_C)
            stereo = pipeline.create(dai.node.StereoDepth)
            if o.preset:
                try:
                    preset = getattr(dai.node.StereoDepth.PresetMode, o.preset.upper())
                except AttributeError as exc:
                    raise CameraError(f"{self.url}: preset {o.preset!r} is not a StereoDepth.PresetMode of this depthai") from exc
                stereo.setDefaultProfilePreset(preset)
            left.requestOutput(o.mono_wh, None, dai.ImgResizeMode.CROP, self.fps).link(stereo.left)
            right.requestOutput(o.mono_wh, None, dai.ImgResizeMode.CROP, self.fps).link(stereo.right)
            stereo.setLeftRightCheck(o.lr_check)
            stereo.setSubpixel(o.subpixel)
            stereo.setExtendedDisparity(o.extended)
            if o.confidence is not None:
                stereo.initialConfig.setConfidenceThreshold(o.confidence)
            if o.median is not None:
                kernels = {0: "MEDIAN_OFF", 3: "KERNEL_3x3", 5: "KERNEL_5x5", 7: "KERNEL_7x7"}
                stereo.initialConfig.setMedianFilter(getattr(dai.MedianFilter, kernels[o.median]))
            stereo.setDepthAlign(sock.CAM_A)  # depth in the RGB camera's view ...
            stereo.setOutputSize(w, h)  # ... at the RGB size: one depth per RGB pixel
            rgb_q = rgb_out.createOutputQueue(maxSize=4, blocking=False)
            depth_q = stereo.depth.createOutputQueue(maxSize=4, blocking=False)
            calib = device.readCalibration()
            K = np.array(calib.getCameraIntrinsics(sock.CAM_A, w, h), dtype=np.float64)
            dist = np.array(calib.getDistortionCoefficients(sock.CAM_A), dtype=np.float64)
            camera = CameraModel(K, dist, (w, h))
            try:
                self.baseline_m = float(calib.getBaselineDistance(sock.CAM_C, sock.CAM_B)) / 100.0  # cm
            except Exception as exc:  # noqa: BLE001 - the baseline is informational
                log.debug("%s: no stereo baseline in the calibration: %s", self.url, exc)
            pipeline.start()
        except BaseException:
            try:
                device.close()
            except Exception:  # noqa: BLE001
                pass
            raise
        self.camera = camera
        log.info("%s: RGB %dx%d + depth aligned, fps %s, fx %.1f, baseline %s m", self.url, w, h, self.fps or "auto",
                 camera.fx, "?" if self.baseline_m is None else f"{self.baseline_m:.4f}")
        return _Session(device, pipeline, rgb_q, depth_q)

    def _open_device(self) -> None:
        self._dai = self._dai_module if self._dai_module is not None else import_depthai()
        try:
            self._session = self._start_session()
        except CameraError:
            raise
        except Exception as exc:  # depthai raises RuntimeError for "no device", XLink errors, ...
            raise CameraError(f"{self.url}: cannot open the OAK: {exc} (is it plugged in and allowed by the udev "
                              "rules? `lsusb | grep 03e7` lists it)") from exc
        self._backoff = self.backoff_s[0]

    def _close_device(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    # ----- capture ----------------------------------------------------------------------------
    def _stamp_ns(self, msg) -> int:
        now = time.monotonic_ns()
        try:
            ts = msg.getTimestamp()
            t_ns = int(ts // timedelta(microseconds=1)) * 1000
        except Exception:  # noqa: BLE001 - a message without a usable stamp gets the host time
            return now
        return t_ns if abs(now - t_ns) < _MAX_CLOCK_GAP_NS else now

    def _poll(self, s: _Session) -> Optional[tuple[np.ndarray, dict]]:
        got_any = False
        for q, buf in ((s.rgb_q, s.rgb), (s.depth_q, s.depth)):
            while True:
                msg = q.tryGet()
                if msg is None:
                    break
                got_any = True
                buf.append((self._stamp_ns(msg), msg))
        if got_any:
            s.last_msg_ns = time.monotonic_ns()
        tol_ns = int(0.5e9 / self.fps) if self.fps else 10_000_000
        pair = pair_latest(s.rgb, s.depth, tol_ns)
        if pair is None:
            return None
        rgb_msg, depth_msg, t_ns = pair
        image = rgb_msg.getCvFrame()
        depth = depth_mm_to_m(depth_msg.getFrame())
        if depth.shape[:2] != image.shape[:2]:
            if not self._warned_resize:
                log.warning("%s: depth is %dx%d, RGB %dx%d: resizing the depth (nearest)", self.url,
                            depth.shape[1], depth.shape[0], image.shape[1], image.shape[0])
                self._warned_resize = True
            depth = cv2.resize(depth, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        return image, {"depth_m": depth, "t_mono_ns": t_ns}

    def _lost(self, why: str) -> None:
        self.losses += 1
        log.warning("%s: device lost (%s); reopening with back-off", self.url, why)
        if self._session is not None:
            self._session.close()
            self._session = None

    def _reopen(self) -> None:
        if self._stop.wait(self._backoff):
            return
        try:
            self._session = self._start_session()
        except Exception as exc:  # noqa: BLE001 - keep trying until stopped
            log.info("%s: reopen failed (%s); next try in %.1f s", self.url, exc, min(2 * self._backoff, self.backoff_s[1]))
            self._backoff = min(2 * self._backoff, self.backoff_s[1])
            return
        self.reconnects += 1
        self._backoff = self.backoff_s[0]
        log.info("%s: device reopened (%d reconnects)", self.url, self.reconnects)

    def _grab(self):
        while not self._stop.is_set():
            if self._session is None:
                self._reopen()
                continue
            try:
                got = self._poll(self._session)
            except (RuntimeError, OSError) as exc:  # XLinkError is a RuntimeError
                self._lost(str(exc))
                continue
            if got is not None:
                return got
            if time.monotonic_ns() - self._session.last_msg_ns > self.stall_s * 1e9:
                self._lost(f"no frames for {self.stall_s:g} s")
                continue
            self._stop.wait(self.poll_s)
        return None

    @property
    def connected(self) -> bool:
        return self._session is not None

    @property
    def stats(self) -> OakStats:
        base = super().stats
        return OakStats(base.captured, base.dropped, base.delivered, self.reconnects, self.losses)


def open_oak_source(url: str = "oak://", *, width: Optional[int] = None, height: Optional[int] = None,
                    fps: Optional[float] = None, dai_module: Any = None) -> OakSource:
    """An :class:`OakSource` for ``url`` (not opened yet); URL errors raise CameraError now."""
    return OakSource(url, width=width, height=height, fps=fps, dai_module=dai_module)
