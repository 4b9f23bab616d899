"""The checks of a config that read the files it names (run by :func:`edge.config.parse_config`
with ``check_files``): a video file or image folder named as the source exists, and the camera
and stereo calibrations load the way ``edge run`` loads them, so a config the check accepts is
one the run can start with."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

from edge.config_sections import Config
from edge.config_yaml import parse_yaml, read_text
from edge.errors import ConfigError, EdgeError
from edge.urls import split_query, url_scheme

__all__ = ["file_problems", "is_file"]

Problem = tuple[tuple[Union[str, int], ...], str]


def is_file(path: Path) -> bool:
    """``path.is_file()``, False for a name the file system cannot hold (too long, a NUL byte)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def file_problems(cfg: Config) -> list[Problem]:
    """(key path, reason) of every file the config names that the run could not use."""
    problems: list[Problem] = []
    for key in ("url", "right_url"):
        url = getattr(cfg.source, key)
        if url is None or url_scheme(url) is not None or "!" in url or url.isdigit() or url.startswith("/dev/"):
            continue  # a scheme, a pipeline, a camera index or a device (it may appear later)
        path = split_query(url)[0]
        if not os.path.exists(path):
            problems.append((("source", key), f"{path}: no such video file or image folder"))
    # a missing calibration is reported with the other missing files
    if cfg.camera.intrinsics is not None and is_file(cfg.camera.intrinsics):
        problems += _intrinsics_problems(cfg)
    stereo = cfg.camera.stereo.calibration if cfg.camera.stereo is not None else None
    if stereo is not None and is_file(stereo):
        problems += _stereo_problems(stereo, cfg)
    return problems


def _read_calibration(path: Path) -> dict:
    data = parse_yaml(read_text(path, str(path), what="calibration file"), str(path))
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping (the output of `edge calibrate`)")
    return data


def _intrinsics_problems(cfg: Config) -> list[Problem]:
    """camera.intrinsics must be a calibration `edge run` can read (not merely a file), and
    scale to source.width x height when those are given."""
    from edge.camera_model import CameraModel

    path = cfg.camera.intrinsics
    try:
        camera = CameraModel.from_dict(_read_calibration(path), where=str(path))
    except Exception as exc:  # noqa: BLE001 - every way the file is unusable is reported, none raised
        return [(("camera", "intrinsics"), f"not a camera calibration: {exc}")]
    w, h = cfg.source.width, cfg.source.height
    if w and h:
        try:
            camera.scaled_to(int(w), int(h))
        except EdgeError as exc:
            return [(("source", "width"), f"{w}x{h} does not fit camera.intrinsics {path}: {exc}")]
    return []


def _stereo_problems(path: Path, cfg: Config) -> list[Problem]:
    """camera.stereo.calibration must be a stereo calibration the rectifier can use, made at
    source.width x height when those are given (a stereo calibration is not rescaled)."""
    from edge.ranging.rectify import Rectifier

    try:
        rect = Rectifier.from_dict(_read_calibration(path), where=str(path))
    except Exception as exc:  # noqa: BLE001 - every way the file is unusable is reported, none raised
        return [(("camera", "stereo", "calibration"), f"not a stereo calibration: {exc}")]
    w, h = cfg.source.width, cfg.source.height
    # beside rectified: true the calibration does not rectify (the pairs come rectified): any size
    if w and h and not cfg.camera.stereo.rectified and (int(w), int(h)) != tuple(rect.image_size_wh):
        cw, ch = rect.image_size_wh
        return [(("source", "width"), f"{w}x{h} is not the size camera.stereo.calibration {path} was made at "
                                      f"({cw}x{ch}); a stereo calibration serves that size only")]
    return []


def simulated_source_note(config: Config) -> list[str]:
    """A warning where the simulator feeds a real controller: ``source`` is ``sim://`` (also when
    a config leaves ``source`` out) while ``link.url`` is not the in-memory ``loop://``. Right for
    bench-testing a controller; wrong on a robot, whose controller would steer on simulated targets."""
    if config.source.scheme != "sim" or config.link.url.strip().startswith("loop://"):
        return []
    return [f"source.url: {config.source.url} is the simulator and link.url is {config.link.url}: that controller "
            "gets simulated targets (right on a bench; on a robot set source.url to its camera)"]


def calibration_notes(config: Config) -> list[str]:
    """Warnings about the calibration files a config names (``check-config`` prints them,
    ``run`` and ``measure`` log them): one that says ``example: true`` is a stand-in shipped
    with the examples; a stereo calibration made with a square of 0.5 or more gives its ranges
    in that unit (squares), not metres."""
    import yaml

    found, seen = [], set()
    # a stereo calibration also holds the left camera's intrinsics: one note, naming the stereo tool
    for key, path, tool in (("camera.stereo.calibration",
                             config.camera.stereo.calibration if config.camera.stereo else None, "stereo"),
                            ("camera.intrinsics", config.camera.intrinsics, "intrinsics")):
        if path is None or Path(path) in seen:
            continue
        seen.add(Path(path))
        try:
            data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            continue  # loading it already passed; this is only a note
        if isinstance(data, dict) and data.get("example") is True:
            found.append(f"{key}: {path} is an EXAMPLE calibration, not your camera's: make yours with "
                         f"`edge calibrate {tool}` and point the config at it")
        square = (data.get("board") or {}).get("square_m") if isinstance(data, dict) and tool == "stereo" else None
        if isinstance(square, (int, float)) and square >= 0.5:
            # T (the baseline) is in the unit of --square: a square of 1 means squares, not metres
            found.append(f"{key}: {path} was calibrated with --square {square:g}: its baseline, and so every stereo "
                         "range, is in that unit, not metres; calibrate again with the square's side in metres")
    return found
