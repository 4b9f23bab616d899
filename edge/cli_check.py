"""``edge check-config FILE``: everything ``edge run`` checks before its loop, without opening the
camera or the serial port.

After the schema and the cross-section rules (:func:`edge.config.load_config`), the stages that
need no device are built as ``run`` builds them (:func:`edge.app.prepare_stages`): the model is
loaded (an ONNX file, its class names against the ranging classes and ``class_confidence``), the
calibration is scaled to the configured source size (a calibration of another aspect is an
error), the stereo calibration is read, the rangers and the wire format's encoder are built (a
format whose package is missing is an error). The source is built from its URL without opening
it: an image folder's files and a video file are checked, a device is not opened. The record
folder is checked as ``run`` checks it. A serial device that does not exist now is a warning (it
may be plugged in later; ``run`` waits for it).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional, TextIO

from edge.errors import CalibrationError, ConfigError, EdgeError

def link_warnings(config) -> list[str]:
    """Warnings about the link that do not stop ``run``: a serial device that is not there now."""
    url = config.link.url
    if "://" in url:
        return []
    if not Path(url).exists():
        return [f"link.url: {url} does not exist now (plug in the controller, check its udev rule or "
                "the port name; `edge run` keeps reopening it)"]
    return []


def _user() -> str:
    import getpass

    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return str(os.getuid())


def check_source(config, camera, mount, stereo=None) -> list[str]:
    """The source as ``run`` builds it, not opened: its URL and options parsed, a folder's image
    files, its first image, a video file's first frame and a stereo file source's first pair
    that loads read (``drivers.camera.probe_source``) and the calibration (``camera``, and
    ``stereo``, the rangers' stereo set-up) checked against that first frame
    (``_check_first_frame``); raises :class:`~edge.errors.EdgeError`. A device is not opened (it
    may be busy); a V4L2 device that does not exist now is a warning (this may not be the
    robot), returned."""
    import re

    from drivers.camera import probe_source
    from edge.app import build_source

    devices = [str(u).strip().split("?", 1)[0] for u in (config.source.url, config.source.right_url) if u]
    missing = [d for d in devices if re.fullmatch(r"/dev/video\d+", d) and not Path(d).exists()]
    if missing:
        return [f"source: {d} does not exist now (plug in the camera and check its udev rule; "
                "`edge run` waits for it, unless service.wait_for_camera is false or --frames is given)" for d in missing]
    size = probe_source(build_source(config, camera, mount))
    if size is not None:
        _check_first_frame(config, camera, stereo, size)
    return []


def _check_first_frame(config, camera, stereo, size_wh: tuple[int, int]) -> None:
    """The calibration must fit the source's first frame as ``run`` will check it there, when
    there is something to range (a run without ``ranging`` entries does not use it): a stereo
    calibration (``stereo``, the rangers' set-up) was made at its size, the intrinsics
    otherwise scale to it."""
    from edge.app import scaled_camera

    if not config.ranging:
        return
    w, h = size_wh
    if stereo is not None and stereo.rectifier is not None:
        if tuple(stereo.rectifier.image_size_wh) != (w, h):
            cw, ch = stereo.rectifier.image_size_wh
            raise CalibrationError(f"{stereo.where}: made at {cw}x{ch}, but the source's first frame is {w}x{h}; "
                                   "a stereo calibration serves the size it was made at")
    elif camera is not None:
        scaled_camera(camera, w, h, config, "first frame of the source, which is")


# What each output layout of detectors.yolo_ops is, for the model line of check-config.
_LAYOUTS = {
    "v8": "v8, [1, 4+nc, N]: NMS in edge",
    "v5": "v5, [1, N, 5+nc]: NMS in edge",
    "end2end": "end2end, [1, K, 6]: chosen inside the model, no NMS in edge",
}

# Sizes and heights past these are almost surely written in millimetres or centimetres (25 for a
# 25 mm label, 45 for a camera 45 cm up): the config's lengths are metres.
_SLIP_SIZE_M, _SLIP_HEIGHT_M = 20.0, 10.0


def unit_slips(config) -> list[str]:
    """Warnings for lengths no robot's object or camera has in metres: an object larger than
    ``_SLIP_SIZE_M`` on a side, a camera higher than ``_SLIP_HEIGHT_M`` above the floor."""
    found = []
    for name, entry in config.ranging.items():
        for key in ("width_m", "height_m", "depth_m"):
            v = getattr(entry, key, None)
            if v is not None and v > _SLIP_SIZE_M:
                found.append(f"ranging.{name}.{key}: {v:g} m; lengths are in metres (0.025 for 25 mm)")
    z = config.camera.mount.z_m
    if z > _SLIP_HEIGHT_M:
        found.append(f"camera.mount.z_m: the camera {z:g} m above the floor; lengths are in metres (0.45 for 45 cm)")
    return found


def _class_problems_beside(path) -> list[str]:
    """For a config that fails its schema: its ``ranging`` classes that the model it names (or
    the bundled one) does not have, where ``detector.names`` does not give them (the schema checks
    those). Anything unreadable gives nothing: the schema errors already say it."""
    import yaml

    from detectors.yolo import YoloDetector, bundled_model_path
    from edge.app import ranging_names_problem

    try:
        raw = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
        ranging, det = raw.get("ranging") or {}, raw.get("detector") or {}
        if not isinstance(ranging, dict) or not isinstance(det, dict) or det.get("names") is not None or not ranging:
            return []
        model = det.get("model")
        model_path = bundled_model_path() if model is None else Path(path).parent / Path(str(model)).expanduser()
        names = list(YoloDetector(model_path, threads=1).names)
    except Exception:  # noqa: BLE001 - only extra detail for a config already refused
        return []
    problem = ranging_names_problem(ranging, names)
    return [problem] if problem else []


def check_config_full(path: str, *, out: Optional[TextIO] = None, err: Optional[TextIO] = None) -> int:
    """Check ``path`` as ``edge run`` would; print ``FILE: OK``, the summary and what the model
    says (exit 0, warnings on stderr), or every error (exit 2)."""
    from edge.app import prepare_stages
    from edge.config import config_summary, load_config
    from edge.config_files import calibration_notes, simulated_source_note

    out = out if out is not None else sys.stdout
    err = err if err is not None else sys.stderr
    try:
        try:
            config = load_config(path)
        except ConfigError as exc:  # add what the model's classes say, so that one round shows it all
            more = _class_problems_beside(path)
            raise (ConfigError(f"{exc}\n" + "\n".join(f"{path}: {m}" for m in more)) if more else exc) from None
        mount, camera, detector, rangers = prepare_stages(config)
        warnings = check_source(config, camera, mount, rangers.stereo)
        if config.record.dir is not None:
            from edge.recorder import RecordAccessError, check_record_folder

            try:
                check_record_folder(Path(config.record.dir), new=False)
            except RecordAccessError as exc:  # only the service's user may enter or write it: a note here
                warnings.append(f"record.dir: {exc} (as user {_user()}; the service's user may differ)")
    except EdgeError as exc:
        msg = str(exc)
        err.write((msg if msg.startswith(str(path)) else f"{path}: {msg}") + "\n")
        return exc.exit_code
    out.write(f"{path}: OK\n")
    out.write("\n".join(config_summary(config)) + "\n")
    names = list(detector.names)
    shown = ", ".join(names[:8]) + (f", ... ({len(names)} classes)" if len(names) > 8 else "")
    out.write(f"  model:    classes {shown}\n")
    input_hw, layout = getattr(detector, "input_hw", None), getattr(detector, "layout", None)
    if input_hw is not None and layout is not None:
        out.write(f"  network:  input {input_hw[0]}x{input_hw[1]} (h x w); output layout "
                  f"{_LAYOUTS.get(layout.value, layout.value)}\n")
    for line in calibration_notes(config) + simulated_source_note(config) + unit_slips(config) + warnings + link_warnings(config):
        err.write(f"{path}: warning: {line}\n")
    return 0
