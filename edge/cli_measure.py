"""``edge measure``: detect and range the objects in image files, each image answered on its own.

Which camera ranges an image, first match wins:

1. ``--hfov-deg``: a nominal pinhole camera of that field of view across the image's long side (a
   data sheet's horizontal figure, also for a portrait photo; no distortion);
2. the calibration of ``--config`` (``camera.intrinsics``, scaled to the image) when it fits;
3. the focal length in the photo's EXIF (:mod:`edge.exif`), a nominal camera;
4. none: the detections are reported with range unknown and status ``uncalibrated``, and the
   line says how to get ranges (``--hfov-deg``, ``edge calibrate focal``, ``edge calibrate
   intrinsics``).

Without ``--config`` the embedded default's detector and ``known_size`` entries are used, but not
its camera (the simulator's) nor its mount (a photo's camera height and tilt are unknown, so
``ground_plane`` and ``row_curve`` classes are reported ``no_ranging_configured``). A nominal
camera's focal length is known to a few percent only: that relative error times the range is
added (in quadrature) to each range's sigma, and the image's ``camera`` entry says which camera
ranged it. An image that cannot be read is reported and the others go on (exit 2 at the end).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence, TextIO

from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError, EdgeError
from edge.results import strict_json
from edge.types import Detections, Frame, Target

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}

# The 1-sigma relative error of a nominal camera's focal length: a field of view from a data
# sheet, or EXIF's physical focal length with the sensor's pixel pitch (lens-to-lens spread and
# focus breathing, a few percent); the 35 mm equivalent is rounded to whole millimetres and
# defined on the diagonal, so a crop to another aspect shifts it further.
FOCAL_SIGMA_REL_HFOV = 0.05
FOCAL_SIGMA_REL_EXIF = 0.05
FOCAL_SIGMA_REL_EXIF_35MM = 0.08

UNCALIBRATED_HINT = ("give --hfov-deg DEG (the camera's horizontal field of view), or calibrate: "
                     "`edge calibrate focal` (one photo of an object at a known distance) or "
                     "`edge calibrate intrinsics` (a chessboard), then --config")


@dataclass(frozen=True)
class ImageCamera:
    """The camera that ranges one image: ``kind`` calibrated, nominal or uncalibrated."""

    kind: str
    camera: Optional[CameraModel] = None
    how: str = ""
    focal_sigma_rel: float = 0.0

    def to_json(self) -> dict:
        d: dict = {"kind": self.kind, "how": self.how}
        if self.camera is None:
            d["hint"] = UNCALIBRATED_HINT
        else:
            d["fx_px"] = round(float(self.camera.fx), 2)
        if self.focal_sigma_rel:
            d["focal_sigma_rel"] = self.focal_sigma_rel
        return d

    def describe(self) -> str:
        if self.camera is None:
            return f"range unknown, uncalibrated: {self.how}"
        text = f"camera {self.kind}: {self.how}, fx {self.camera.fx:.1f} px"
        if self.focal_sigma_rel:
            text += f"; sigma includes {self.focal_sigma_rel:.0%} of the range for the focal length"
        return text


def nominal_camera(width: int, height: int, fx_px: float) -> CameraModel:
    """A pinhole camera without distortion, square pixels, the principal point at the centre
    (pixel-centre convention: ((w-1)/2, (h-1)/2))."""
    K = [[fx_px, 0.0, (width - 1) / 2.0], [0.0, fx_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    return CameraModel(K, [], (width, height))


class CameraChooser:
    """Picks the camera of each image (see the module's docstring for the order)."""

    def __init__(self, configured: Optional[CameraModel], configured_name: str, hfov_deg: Optional[float]) -> None:
        if hfov_deg is not None and not (math.isfinite(hfov_deg) and 1.0 <= hfov_deg <= 179.0):
            raise ConfigError(f"--hfov-deg: {hfov_deg} is not a field of view between 1 and 179 degrees")
        self.configured = configured
        self.configured_name = configured_name  # how the output names it: "camera.intrinsics FILE", ...
        self.hfov_deg = hfov_deg

    def for_image(self, path: Optional[Path], width: int, height: int) -> ImageCamera:
        from edge.exif import read_exif_focal

        if self.hfov_deg is not None:
            # a data sheet's field of view is across the sensor's long side: a portrait photo's
            # camera was held turned, its horizontal field is the short side's
            camera = CameraModel.from_fov(width, height, self.hfov_deg, across_px=max(width, height))
            return ImageCamera("nominal", camera,
                               f"--hfov-deg {self.hfov_deg:g} across the long side", FOCAL_SIGMA_REL_HFOV)
        why = "no calibration for these photos"
        if self.configured is not None:
            try:
                return ImageCamera("calibrated", self.configured.scaled_to(width, height),
                                   self.configured_name)
            except CalibrationError as exc:
                why = f"{self.configured_name} does not fit this {width}x{height} image: {exc}"
        exif = read_exif_focal(path) if path is not None and path.suffix.lower() in (".jpg", ".jpeg") else None
        got = exif.fx_px(width, height) if exif is not None else None
        if got is not None:
            fx, how = got
            rel = FOCAL_SIGMA_REL_EXIF_35MM if "In35mmFilm" in how else FOCAL_SIGMA_REL_EXIF
            return ImageCamera("nominal", nominal_camera(width, height, fx), how, rel)
        return ImageCamera("uncalibrated", None, why)


def image_paths(items: Sequence[str]) -> list[Path]:
    """The image files of ``items`` (files, or folders: their images, else those below them,
    e.g. the ``images/`` of a VOC or YOLO data folder), sorted per folder."""
    from edge.config_yaml import brief

    paths: list[Path] = []
    for item in items:
        p = Path(item)
        try:
            if p.is_dir():
                found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS)
                paths.extend(found or sorted(q for q in p.rglob("*")
                                             if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS))
            elif p.is_file():
                paths.append(p)
            else:
                raise ConfigError(f"{brief(item)}: no such image file or folder")
        except OSError as exc:  # a name too long, a folder that cannot be listed
            raise ConfigError(f"{brief(item)}: cannot be read: {exc.strerror or exc}") from None
    if not paths:
        raise ConfigError(f"no images found in {list(items)}")
    return paths


def _frames(args) -> Iterator[tuple[Optional[Path], object]]:
    """``(left path, Frame or the reason it could not be read)`` for each image or stereo pair."""
    lefts = image_paths(args.images)
    if args.right:
        from drivers.stereo import load_pair

        try:
            rights = image_paths(args.right)
        except ConfigError as exc:
            raise ConfigError(f"--right: {exc}") from None
        if len(rights) != len(lefts):
            raise ConfigError(f"--right: {len(rights)} right images for {len(lefts)} left images; give one right image per left image")
        for i, (lp, rp) in enumerate(zip(lefts, rights)):
            try:
                yield lp, replace(load_pair(lp, rp, seq=i), source=f"{lp} + {rp}")
            except EdgeError as exc:
                yield lp, str(exc)
        return
    import cv2

    from drivers.camera import jpeg_truncated

    for i, path in enumerate(lefts):
        if jpeg_truncated(path):
            yield path, f"{path}: the JPEG data ends before the image does (a truncated file)"
            continue
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            yield path, f"{path}: cannot be read as an image"
        else:
            yield path, Frame(image=image, t_mono_ns=0, seq=i, source=str(path))


def _boxes_outside(boxes: Detections, w: int, h: int) -> Optional[str]:
    """The first box (as ``#k [x1, y1, x2, y2]``) that does not overlap a ``w`` x ``h`` image at
    all, else None."""
    for k, (x1, y1, x2, y2) in enumerate(boxes.xyxy.tolist()):
        if x1 >= w or y1 >= h or x2 <= 0 or y2 <= 0:
            return f"#{k + 1} [{x1:g}, {y1:g}, {x2:g}, {y2:g}]"
    return None


class _Nowhere:
    """A stream that drops what is written (no progress line for a single image)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_NOWHERE = _Nowhere()


def _uncalibrated(dets: Detections) -> list[Target]:
    return [Target(dets.class_name(i), int(dets.class_id[i]), float(dets.confidence[i]),
                   tuple(float(v) for v in dets.xyxy[i]), method="none", status="uncalibrated")
            for i in range(len(dets))]


def _with_focal_sigma(t: Target, rel: float) -> Target:
    if t.range_m is None or t.sigma_m is None or not rel:
        return t
    return replace(t, sigma_m=math.hypot(t.sigma_m, rel * t.range_m))


def _orientation(w: int, h: int) -> int:
    """1 for a landscape image, -1 for a portrait one, 0 for a square one."""
    return (w > h) - (h > w)


def _mount_free(config):
    """``config`` with only the ranging entries that need no mount pose (known_size)."""
    from edge.config_sections import FrozenMap

    keep = {n: e for n, e in config.ranging.items() if all(m == "known_size" for m in e.method)}
    return config.model_copy(update={"ranging": FrozenMap(keep)})


def _print_text(out: TextIO, source: str, targets: Sequence[Target], cam: ImageCamera) -> None:
    out.write(f"{source}: {len(targets)} target{'' if len(targets) == 1 else 's'} ({cam.describe()})\n")
    for t in targets:
        rng = "unknown" if t.range_m is None else f"{t.range_m:.3f} m"
        sig = "" if t.sigma_m is None else f" ± {t.sigma_m:.3f}"
        xyz = "" if t.xyz_robot_m is None else " robot xyz (%.3f, %.3f, %.3f) m" % t.xyz_robot_m
        # the box in whole pixels tells which object of the image a line is about
        box = "" if t.box_xyxy is None else " box (%d, %d, %d, %d)" % tuple(round(v) for v in t.box_xyxy)
        out.write(f"  {t.class_name:8s} conf {t.confidence:.2f}{box} range {rng}{sig}{xyz} [{t.method}: {t.status}]\n")


def measure_main(args, *, load_boxes: Callable[[Sequence[str]], Detections],
                 model_names: Callable[[object], Sequence[str]], out: Optional[TextIO] = None,
                 err: Optional[TextIO] = None, configure_logging: Optional[Callable[[object], None]] = None) -> int:
    """Answer every image of ``args.images`` (``args.config``, ``boxes``, ``right``, ``json``,
    ``hfov_deg``); ``load_boxes(names)`` reads ``--boxes``, ``model_names(config)`` gives the
    class names for it; ``configure_logging(config)`` sets up logging once the config is read.
    Exit 0, or 2 when some image could not be read (the others answered)."""
    from edge.app import (
        RangerCache, build_detector, camera_from_config, check_ranging_names, mount_from_config,
        ranging_camera, stereo_from_config,
    )
    from edge.config import default_config_path, load_config
    from edge.pipeline import FrameResult, Pipeline
    from edge.progress import Progress

    out = out if out is not None else sys.stdout
    err = err if err is not None else sys.stderr
    given = getattr(args, "config", None)
    config = load_config(Path(given) if given else default_config_path())
    if configure_logging is not None:
        configure_logging(config)
    from edge.config_files import calibration_notes

    for note in calibration_notes(config):
        err.write(f"warning: {note}\n")
    stereo = stereo_from_config(config)
    if getattr(args, "right", None) and stereo is None:
        raise ConfigError("--right: the config has no camera.stereo, so a right image would not be used; "
                          "give a config with camera.stereo (config/examples/greenhouse_stereo.yaml) or leave "
                          "out --right")
    if given:
        configured = ranging_camera(camera_from_config(config), stereo)
        if stereo is not None:
            name = f"camera.stereo {config.camera.stereo.calibration or 'rectified'}, rectified left view"
        else:
            own = ("the simulator's camera: right for its renders, not for photos"
                   if config.source.scheme == "sim" else "the source's own camera")
            name = "camera.intrinsics " + (str(config.camera.intrinsics) if config.camera.intrinsics else f"null ({own})")
    else:
        config, configured, name = _mount_free(config), None, ""
    mount = mount_from_config(config)
    chooser = CameraChooser(configured, name, getattr(args, "hfov_deg", None))
    detector, boxes = None, None
    if args.boxes is None:
        detector = build_detector(config)
        check_ranging_names(config, detector)
    else:
        boxes = load_boxes(tuple(config.detector.names) if config.detector.names else model_names(config))
    caches: dict[tuple, RangerCache] = {}
    n_images = len(image_paths(args.images))
    progress = Progress("edge measure: images", n_images, stream=None if n_images > 1 else _NOWHERE)
    unreadable = uncalibrated = 0
    renderer = None
    if getattr(args, "render", None):
        from edge.render import FrameRenderer

        renderer = FrameRenderer(args.render)
    for i, (path, frame) in enumerate(_frames(args)):
        if not isinstance(frame, str) and detector is None:
            h, w = frame.image.shape[:2]
            outside = _boxes_outside(boxes, w, h)
            if outside:  # boxes written for another image (or another size of it)
                frame = f"{path}: --boxes {outside} lies outside this {w}x{h} image"
        if not isinstance(frame, str) and stereo is not None:
            problem = stereo.order_problem(frame)[1]
            if problem:
                frame = f"{frame.source}: {problem}"
        if not isinstance(frame, str) and stereo is not None:
            try:
                frame = stereo.prepare(frame)  # rectify a raw stereo pair
            except CalibrationError as exc:  # a pair of another size than the calibration's
                frame = str(exc)
        if not isinstance(frame, str):
            h, w = frame.image.shape[:2]
            cam = chooser.for_image(path, w, h)
            if stereo is not None and frame.right is not None and configured is not None and cam.camera is None:
                # a disparity is a range only through its rig's focal length
                frame = f"{frame.source}: {cam.how} (a stereo pair is ranged with its rig's calibration only)"
        if isinstance(frame, str):
            unreadable += 1
            err.write(f"edge measure: {frame}" + (" (skipped; the other images go on)\n" if n_images > 1 else "\n"))
            if args.json:
                out.write(strict_json({"source": str(path), "error": frame}) + "\n")
            progress.step()
            continue
        dets = boxes if detector is None else detector.detect(frame.image)
        targets = _uncalibrated(dets)
        # a photo turned against the calibration (portrait against landscape) was taken with the
        # camera turned: the config's mount pose is not its camera's; a square photo (a crop)
        # is turned against neither
        turned = given and configured is not None and cam.kind != "calibrated" and \
            _orientation(w, h) * _orientation(*configured.image_size_wh) < 0
        if turned:
            cam = replace(cam, how=cam.how + "; turned against the calibration, so without the config's mount pose")
        if cam.camera is not None:
            key = (cam.kind, float(cam.camera.fx), w, h, turned)
            rangers = caches.get(key)
            if rangers is None:
                rangers = caches[key] = RangerCache(_mount_free(config) if turned else config, cam.camera, mount, stereo)
            pipe = Pipeline(None, detector, rangers, mount, None, None, heartbeat_hz=0)
            try:
                targets = [_with_focal_sigma(t, cam.focal_sigma_rel) for t in pipe.range_detections(dets, frame)]
                if not given or turned:  # no mount pose: a position in the robot frame would be made up
                    targets = [replace(t, xyz_robot_m=None) for t in targets]
            except CalibrationError as exc:
                cam = ImageCamera("uncalibrated", None, str(exc))
        uncalibrated += cam.camera is None
        result = FrameResult(i, 0, i, frame.source, tuple(targets), 0, 0)
        if renderer is not None:
            renderer.write(frame.image, targets, name=f"{i:04d}_{Path(frame.source.split(' + ')[0]).stem}.png")
        if args.json:
            out.write(strict_json({**result.to_json_dict(), "camera": cam.to_json()}) + "\n")
        else:
            _print_text(out, frame.source, result.targets, cam)
        out.flush()
        progress.step()
    progress.close()
    if uncalibrated:
        err.write(f"edge measure: {uncalibrated} image(s) without a camera to range with, so range unknown: "
                  f"{UNCALIBRATED_HINT}\n")
    return 2 if unreadable else 0
