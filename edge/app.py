"""Assembles the loop's stages from a validated configuration.

Everything heavy (onnxruntime, OpenCV capture, pyserial) is imported here, inside the builders,
so that `edge --help` and `edge check-config` start fast.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

from edge.camera_model import CameraModel, MountPose
from edge.config import Config
from edge.errors import CalibrationError, CameraError, CameraSetupError, CameraUnavailableError, ConfigError, ModelError
from edge.interfaces import Detector, Encoder, FrameSource, Link, Ranger, Tracker
from edge.protocol.registry import WIRE_FORMATS, PacketEncoder
from edge.types import Frame

if TYPE_CHECKING:
    from edge.pipeline import FrameResult, Pipeline
    from edge.ranging import StereoContext
    from edge.ranging.rectify import Rectifier

log = logging.getLogger(__name__)


def mount_from_config(config: Config) -> MountPose:
    """The camera's mount pose (``camera.mount``) as the geometry code takes it."""
    return config.camera.mount.to_pose()


def _packaged_sim_camera() -> CameraModel:
    from importlib.resources import as_file, files

    with as_file(files("edge") / "data" / "sim_camera.yaml") as path:
        return CameraModel.from_yaml(path)


def camera_from_config(config: Config) -> Optional[CameraModel]:
    """The calibrated camera; for a source whose scheme uses the packaged camera (sim://) without
    intrinsics, edge/data/sim_camera.yaml; None when nothing is configured (an OAK brings its own)."""
    path = config.camera.intrinsics
    if path is None:
        scheme = _source_scheme(config)
        if scheme is None or scheme.intrinsics != "packaged":
            return None
        camera = _packaged_sim_camera()
    else:
        camera = CameraModel.from_yaml(path)
    w, h = config.source.width, config.source.height
    if w and h:
        camera = scaled_camera(camera, int(w), int(h), config, "source.width/height")
    return camera


def scaled_camera(camera: CameraModel, w: int, h: int, config: Config, what: str) -> CameraModel:
    """``camera.scaled_to(w, h)``, a CalibrationError naming the calibration file and the config."""
    try:
        return camera.scaled_to(w, h)
    except CalibrationError as exc:
        name = config.camera.intrinsics
        if name is None:  # the camera the source brings (the simulator's packaged one)
            name = f"null, so the source's own camera ({camera.image_size_wh[0]}x{camera.image_size_wh[1]}),"
        raise CalibrationError(
            f"{config.source_path}: camera.intrinsics {name} does not fit the {what} {w}x{h}: {exc} "
            "(`edge calibrate intrinsics` or `edge calibrate focal`; for photos, `edge measure --hfov-deg DEG`)"
        ) from exc


@dataclass(frozen=True)
class StereoSetup:
    """How stereo frames are prepared and ranged: the ranging context (settings, baseline) and
    the rectifier that turns raw pairs into rectified ones (None when they come rectified)."""

    context: StereoContext
    rectifier: Optional[Rectifier] = None
    where: str = ""  # the config and key of the calibration, for errors

    def prepare(self, frame: Frame) -> Frame:
        """The rectified frame (left and right remapped with the cached maps); a
        CalibrationError naming the calibration when the pair is not the size it was made for."""
        if self.rectifier is None or frame.right is None:
            return frame
        from dataclasses import replace

        try:
            left, right = self.rectifier.rectify(frame.image, frame.right)
        except CalibrationError as exc:
            raise CalibrationError(f"{self.where}: {exc} (a stereo calibration serves the image size it was made "
                                   "at: calibrate the pair at the size the source delivers)") from exc
        return replace(frame, image=left, right=right, raw=frame)

    def order_problem(self, frame: Frame) -> tuple[Optional[str], Optional[str]]:
        """``(verdict, problem)`` of a raw pair's views (``edge.ranging.pair_check``): the
        verdict ``ok``, ``swapped``, ``same_image`` or None (cannot be told), and for a wrong
        pair a sentence naming the fix."""
        if frame.right is None:
            return None, None
        from edge.ranging.pair_check import pair_order_problem

        rectify = None if self.rectifier is None else self.rectifier.rectify
        try:
            verdict = pair_order_problem(frame.image, frame.right, rectify)
        except CalibrationError:  # a pair of another size: prepare() says so
            return None, None
        if verdict == "swapped":
            return verdict, ("the stereo views look swapped: the right view's points lie right of the left "
                             "view's (exchange the left and right cameras, files or source.url and source.right_url)")
        if verdict == "same_image":
            return verdict, "the two stereo views are the same image (source.right_url names the left view again?)"
        return verdict, None


def _source_scheme(config):
    """The registry entry of the config's source URL scheme (None for devices, files, folders)."""
    from drivers.schemes import SCHEMES

    return SCHEMES.get(config.source.scheme or "")


def stereo_from_config(config: Config) -> Optional[StereoSetup]:
    """The stereo set-up of a config: from ``camera.stereo`` (a calibration to rectify with, or
    rectified input with its baseline), or a source that renders its own pair (``sim://...?stereo=B``);
    None for mono."""
    from edge.config import StereoConfig
    from edge.ranging import StereoContext

    st = config.camera.stereo
    if st is None:
        scheme = _source_scheme(config)
        b = scheme.baseline_m(config.source.url) if scheme is not None else None
        if b is None:
            return None
        return StereoSetup(StereoContext(StereoConfig(rectified=True, baseline_m=b), b))
    if st.rectified:
        return StereoSetup(StereoContext(st, float(st.baseline_m)))
    from edge.ranging.rectify import Rectifier

    rect = Rectifier.from_calibration_yaml(st.calibration)
    return StereoSetup(StereoContext(st, rect.baseline_m, rect.disparity_offset_px), rect,
                       f"{config.source_path}: camera.stereo.calibration {st.calibration}")


def ranging_camera(camera: Optional[CameraModel], stereo: Optional[StereoSetup]) -> Optional[CameraModel]:
    """The camera the rangers see. Rectified stereo frames have no lens distortion left: the
    rectifier's left camera, or the configured intrinsics with the distortion dropped."""
    if stereo is None or camera is None:
        return camera
    if stereo.rectifier is not None:
        return stereo.rectifier.camera_left
    return CameraModel(camera.K, [], camera.image_size_wh, camera.rms_px)


#: stereo pairs of a run checked at most for swapped or repeated views, until one tells (each a
#: few tens of ms)
ORDER_CHECKS = 30


class StereoOrderError(CalibrationError):
    """A stereo source whose views are swapped or one image twice."""

    fault = "stereo_views"


class RangerCache:
    """Builds the per-class rangers once per image size, scaling the calibration to it."""

    def __init__(self, config: Config, camera: Optional[CameraModel], mount: MountPose,
                 stereo: Optional[StereoSetup] = None) -> None:
        self._entries = dict(config.ranging)
        self._config = config
        self._camera = camera
        self._mount = mount
        self._stereo = stereo
        self._cache: dict[tuple[int, int], dict[str, Ranger]] = {}
        self._order_checks = 0  # stereo pairs checked for the order of their views
        self._order = "unchecked"  # "ok", or the problem found

    @property
    def stereo(self) -> Optional[StereoSetup]:
        """The stereo set-up the rangers were built with (None for mono)."""
        return self._stereo

    @property
    def prepare(self) -> Optional[Callable[[Frame], Frame]]:
        """The per-frame preparation the rangers need (a stereo pair checked for the order of its
        views, rectified), or None."""
        if self._stereo is None:
            return None
        return self._prepare_pair

    @property
    def views_refused(self) -> bool:
        """A stereo rig whose views were found swapped or one image twice: its ranges mean
        nothing (the HEARTBEAT's calibrated bit goes)."""
        return self._order not in ("unchecked", "ok")

    def _prepare_pair(self, frame: Frame) -> Frame:
        """A stereo frame as the rangers need it. Pairs are checked for swapped or repeated
        views (:meth:`StereoSetup.order_problem`) until one tells (``ORDER_CHECKS`` at most: dark
        or blank pairs tell nothing); a pair found right ends the checks, one found wrong makes
        every pair refused (:class:`StereoOrderError`: at the first frame the run stops with
        exit 2, later each frame is skipped and counted), since each of its ranges would be wrong."""
        if self._order == "unchecked" and self._order_checks < ORDER_CHECKS and frame.right is not None:
            self._order_checks += 1
            verdict, problem = self._stereo.order_problem(frame)
            if verdict is not None:
                self._order = problem or "ok"
                if problem:
                    log.error("%s", problem)
        if self.views_refused:
            raise StereoOrderError(f"{frame.source}: {self._order}")
        return self._stereo.prepare(frame)

    def set_camera(self, camera: CameraModel) -> None:
        """Use a camera known only once the source is open (an OAK's own calibration, a
        recording's camera), as the rangers see it (:func:`ranging_camera`)."""
        self._camera = ranging_camera(camera, self._stereo)
        self._cache.clear()

    @property
    def calibrated(self) -> bool:
        return self._camera is not None

    def __call__(self, shape_hw: tuple[int, int]) -> dict[str, Ranger]:
        rangers = self._cache.get(shape_hw)
        if rangers is None:
            rangers = self._build(shape_hw)
            self._cache[shape_hw] = rangers
        return rangers

    def _build(self, shape_hw: tuple[int, int]) -> dict[str, Ranger]:
        from edge.ranging import build_ranger

        if not self._entries:
            return {}
        if self._camera is None:
            raise CalibrationError(
                "camera.intrinsics is not set, so nothing can be ranged: give a calibration YAML "
                "(`edge calibrate intrinsics`) or remove the ranging entries"
            )
        h, w = shape_hw
        camera = scaled_camera(self._camera, w, h, self._config, "frames")
        context = self._stereo.context if self._stereo is not None else None
        where = self._config.source_path
        rangers = {}
        for name, entry in self._entries.items():
            try:
                rangers[name] = build_ranger(entry, camera, self._mount, stereo=context)
            except (ConfigError, ValueError) as exc:
                msg = str(exc)
                msg = msg[len("ranging: "):] if msg.startswith("ranging: ") else msg
                raise ConfigError(f"{where}: ranging.{name}: {msg}") from exc
        return rangers

    def build_now(self, source_size_wh: Optional[tuple[int, int]] = None) -> None:
        """Build the rangers before the loop starts, at the source size when known, else at the
        calibration's own size, so a ranging set-up that cannot work fails now (exit 2)."""
        if self._camera is None or not self._entries:
            return
        w, h = source_size_wh or self._camera.image_size_wh
        self((int(h), int(w)))


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def detector_threads(config: Config, *, loop: bool) -> Optional[int]:
    """onnxruntime intra-op threads: ``detector.threads`` when set; for the overlapped loop all
    cores but one (the ranging thread runs on the last: two inference threads on two cores
    stall each other against it, measured); otherwise None (onnxruntime's own choice)."""
    if config.detector.threads is not None:
        return config.detector.threads
    if loop and config.pipeline.overlap:
        return max(1, usable_cores() - 1)
    return None


def build_detector(config: Config, *, confidence: Optional[float] = None, loop: bool = False) -> Detector:
    """The detector of ``config``; ``loop``: it will run in the live loop (threads by
    :func:`detector_threads`)."""
    from detectors.yolo import YoloDetector, bundled_model_path

    d = config.detector
    path = Path(d.model) if d.model is not None else bundled_model_path()
    try:
        return YoloDetector(
            path,
            confidence=d.confidence if confidence is None else confidence,
            iou=d.iou,
            class_confidence=dict(d.class_confidence) or None,
            max_detections=d.max_detections,
            imgsz=d.imgsz,
            names=list(d.names) if d.names else None,
            threads=detector_threads(config, loop=loop),
            layout=d.layout,
        )
    except ModelError as exc:
        if d.model is None:
            raise
        where = f"{config.source_path}: " if config.source_path else ""
        raise ModelError(f"{where}detector.model: {exc}") from exc


def check_ranging_names(config: Config, detector: Detector) -> None:
    problem = ranging_names_problem(config.ranging, detector.names)
    if problem:
        raise ModelError(f"{config.source_path}: {problem}")


def ranging_names_problem(classes, names) -> Optional[str]:
    """What is wrong where ``ranging`` names ``classes`` that the model's ``names`` lack, or None."""
    missing = [str(n) for n in classes if str(n) not in names]
    if not missing:
        return None
    return (f"ranging: classes {missing} are not in the model's classes {list(names)}; rename the ranging entries "
            "or use a model trained for them")


class BinaryEncoder(PacketEncoder):
    """The binary encoder (the default wire format, in its default version)."""

    def __init__(self, max_targets: int = 8) -> None:
        super().__init__(WIRE_FORMATS["binary"], max_targets)


def build_encoder(config: Config, camera: Optional[CameraModel] = None, mount: Optional[MountPose] = None) -> Encoder:
    """The encoder of ``link.protocol`` (a name of :data:`edge.protocol.registry.WIRE_FORMATS`);
    ``camera`` and ``mount`` give a format that needs it the camera's view (MAVLink's sectors)."""
    return WIRE_FORMATS[config.link.protocol].loop_encoder(config.link, camera, mount or mount_from_config(config))


def build_link(config: Config) -> Link:
    from drivers.serial_link import SerialLink

    c = config.link
    # The preamble, written after every (re)open, ends any frame the MCU had half-received when
    # the port went away. The loop never reads the link, so incoming bytes are discarded (on
    # loop:// they would otherwise fill pyserial's buffer and stall every write).
    # A format that reads the far end (MAVLink: the autopilot's heartbeat) wraps the link instead.
    wire = WIRE_FORMATS[c.protocol]
    return wire.wrap_link(SerialLink(c.url, baudrate=c.baudrate, queue_packets=c.queue_packets, max_age_s=c.max_age_s,
                                     preamble=wire.preamble, discard_input=not wire.link_wrapper))


def build_source(config: Config, camera: Optional[CameraModel], mount: MountPose, *, fps_override: Optional[float] = None) -> FrameSource:
    from drivers.camera import open_source

    s = config.source
    return open_source(
        s.url, width=s.width, height=s.height, fps=s.fps if fps_override is None else fps_override,
        fourcc=s.fourcc, camera=camera, mount=mount, right_url=s.right_url,
    )


@dataclass
class App:
    """The assembled stages. ``close()`` releases the drivers (idempotent)."""

    config: Config
    camera: Optional[CameraModel]
    mount: MountPose
    detector: Detector
    rangers: RangerCache
    source: Optional[FrameSource]
    link: Link
    encoder: Encoder
    # why the camera could not be opened at start, where it is waited for (``source`` is None)
    camera_wait: Optional[str] = None

    def close(self) -> None:
        for part in (self.source, self.link):
            try:
                if part is not None:
                    part.close()
            except Exception:  # closing must never mask the real error
                log.debug("close failed", exc_info=True)


def prepare_stages(config: Config) -> tuple[MountPose, Optional[CameraModel], Detector, RangerCache]:
    """The stages that need no device: ``(mount, camera, detector, rangers)``. Raises on a bad
    model, calibration or class names, or a wire format that cannot be built (a reload checks a
    new config with this before it touches the camera or the link)."""
    mount = mount_from_config(config)
    camera = camera_from_config(config)
    detector = build_detector(config, loop=True)
    check_ranging_names(config, detector)
    stereo = stereo_from_config(config)
    rangers = RangerCache(config, ranging_camera(camera, stereo), mount, stereo)
    size = (config.source.width, config.source.height)
    rangers.build_now(size if all(size) else None)  # fail now, not on the first frame
    build_encoder(config, camera, mount)  # a wire format that cannot be built (its package missing) fails now too
    return mount, camera, detector, rangers


def open_source_for(config: Config, source: FrameSource, rangers: RangerCache,
                    camera: Optional[CameraModel]) -> Optional[CameraModel]:
    """Open ``source``; a source that brings its own calibration (an OAK) gives the camera when
    none is configured. Returns the camera in use."""
    source.open()
    if camera is None and getattr(source, "camera", None) is not None:
        camera = source.camera
        rangers.set_camera(camera)
        rangers.build_now(camera.image_size_wh)
    return camera


def build_app(config: Config, *, source_fps: Optional[float] = None, link_override: Optional[Link] = None,
              wait_for_camera: bool = False) -> App:
    """Build and open every stage, failing before the loop starts on any bad input. With
    ``wait_for_camera``, a camera that is not there yet (:func:`camera_may_come`) is not an
    error: the app comes without a source, ``camera_wait`` saying why, for the caller to keep
    trying."""
    from edge.config_files import calibration_notes, simulated_source_note

    for note in calibration_notes(config) + simulated_source_note(config):
        log.warning("%s", note)
    mount, camera, detector, rangers = prepare_stages(config)
    link = link_override if link_override is not None else build_link(config)
    try:
        source, camera, why = open_or_wait(config, camera, mount, rangers, wait_for_camera, source_fps)
    except BaseException:
        link.close()
        raise
    return App(config, camera, mount, detector, rangers, source, link, build_encoder(config, camera, mount), why)


def open_or_wait(config: Config, camera: Optional[CameraModel], mount: MountPose, rangers: "RangerCache",
                 wait_for_camera: bool, source_fps: Optional[float] = None,
                 before_open: Optional[Callable[[], None]] = None):
    """``(source, camera, None)``: the config's source opened and the camera in use (see
    :func:`open_source_for`); or, where ``wait_for_camera`` and the camera may come later,
    ``(None, camera, why)``; raises otherwise. ``before_open()`` runs between building the source
    and opening it (a reload closes the old camera there: it may be the same device)."""
    source = None
    try:
        source = build_source(config, camera, mount, fps_override=source_fps)
        if before_open is not None:
            before_open()
        return source, open_source_for(config, source, rangers, camera), None
    except CameraError as exc:
        if source is not None:
            source.close()
        if not (wait_for_camera and camera_may_come(config, camera, exc, opened=source is not None)):
            raise
        return None, camera, str(exc)
    except BaseException:
        if source is not None:
            source.close()
        raise


def camera_may_come(config: Config, camera: Optional[CameraModel], exc: CameraError, *, opened: bool) -> bool:
    """Whether the camera that failed with ``exc`` may come up later, so that it is worth waiting
    for: a camera device or stream (:func:`drivers.camera.is_live_url`) whose device node is
    absent (:class:`CameraUnavailableError`) or that was built and failed to open (``opened``);
    not a URL the driver refused to build (a bad option), not a driver whose package is missing
    (:class:`CameraSetupError`), not a camera whose model must come from the device itself."""
    from drivers.camera import is_live_url

    if isinstance(exc, CameraSetupError) or camera is None:
        return False
    if not (opened or isinstance(exc, CameraUnavailableError)):
        return False
    return is_live_url(config.source.url, config.source.right_url)


def make_pipeline(app: App, on_result: Optional[Callable[[FrameResult], None]] = None) -> Pipeline:
    from edge.pipeline import Pipeline

    return Pipeline(
        app.source, app.detector, app.rangers, app.mount, app.encoder, app.link,
        heartbeat_hz=app.config.link.heartbeat_hz,
        calibrated=app.rangers.calibrated,
        on_result=on_result,
        prepare=app.rangers.prepare,
        max_fps=app.config.pipeline.max_fps,
        tracker=build_tracker(app.config),
        overlap=app.config.pipeline.overlap,
    )


def build_tracker(config: Config) -> Optional[Tracker]:
    """The tracker of ``pipeline.tracking`` (None when disabled), its lines of sight starting at
    the camera's mount pose."""
    from edge.tracking import Tracker

    t = config.pipeline.tracking
    if not t.enabled:
        return None
    return Tracker(iou_min=t.iou_min, max_missed=t.max_missed, keep_lost_frames=t.keep_lost_frames,
                   mount=mount_from_config(config), filter=t.filter,
                   send=t.send, high_confidence=t.high_confidence, low_confidence=t.low_confidence,
                   accel_sigma_mps2=t.accel_sigma_mps2, speed_sigma_mps=t.speed_sigma_mps,
                   bearing_sigma_deg=t.bearing_sigma_deg, gate_chi2=t.gate_chi2, predict_to_send=t.predict_to_send,
                   velocity_prior=t.velocity_prior)
