"""The `edge` command: run | measure | monitor | bench | eval | calibrate | check-config.

Only this module configures logging. Heavy imports stay inside the commands so that start-up
and `--help` are fast. Exit codes: 0 ok, 1 runtime failure, 2 usage or configuration error.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Optional, Sequence

from edge.errors import ConfigError, EdgeError

log = logging.getLogger("edge")


class _JournalFormatter(logging.Formatter):
    """Prefixes each line with its syslog priority (``<3>`` error ... ``<7>`` debug), which
    journald reads from a service's stderr, so ``journalctl -p warning`` works."""

    _PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}

    def format(self, record: logging.LogRecord) -> str:
        prio = self._PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        return f"<{prio}>" + super().format(record)


def setup_logging(level: str = "INFO") -> None:
    """Plain lines with a priority prefix under systemd (journald adds the time), timestamps on a
    terminal or in a file; never colour."""
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM") or os.environ.get("INVOCATION_ID"):
        handler.setFormatter(_JournalFormatter("%(levelname)s %(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper(), logging.INFO))


def _load(path: Optional[str]):
    from edge.config import default_config_path, load_config

    return load_config(Path(path) if path else default_config_path())


# ----- run ---------------------------------------------------------------------------------
class _StatusLine:
    """A one-line live status on a terminal, refreshed a few times a second."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.enabled = stream.isatty()
        self._last = 0.0

    def update(self, pipeline, result) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.25:
            return
        self._last = now
        ranged = [t.range_m for t in result.targets if t.range_m is not None]
        nearest = f"{min(ranged):.2f} m" if ranged else "-"
        self.stream.write(
            f"\r{pipeline.fps():5.1f} fps | {len(result.targets):2d} targets | nearest {nearest:>8s} "
            f"| latency {pipeline.latency_ms():5.1f} ms | methods disagree {pipeline.stats.methods_disagree} "
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _install_stop_handlers(stop: threading.Event) -> None:
    def handler(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def _listen_arg(text: str) -> str:
    """``--preview HOST:PORT``, checked before anything is built (a usage error, exit 2)."""
    from edge.preview.address import parse_listen

    try:
        parse_listen(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def cmd_run(args) -> int:
    from edge.service import run_service

    status = _StatusLine(sys.stderr)
    out = sys.stdout

    def on_result(pipeline, result) -> None:
        if args.json:
            out.write(json.dumps(result.to_json_dict()) + "\n")
            out.flush()
        status.update(pipeline, result)

    try:
        return run_service(args.config, max_frames=args.frames, on_result=on_result,
                           configure_logging=setup_logging, log_level=args.log_level, preview=args.preview)
    finally:
        status.close()


# ----- measure -----------------------------------------------------------------------------
def _image_paths(items: Sequence[str]) -> list[Path]:
    exts = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            paths.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in exts))
        elif p.is_file():
            paths.append(p)
        else:
            raise ConfigError(f"{item}: no such image file or folder")
    if not paths:
        raise ConfigError(f"no images found in {list(items)}")
    return paths


def _load_boxes(path: str, names: Sequence[str]):
    import numpy as np

    from edge.types import Detections

    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: boxes file not found") from exc
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{p}: not valid JSON: {exc}") from exc
    if not isinstance(data, list):
        raise ConfigError(f'{p}: expected a list of {{"class": ..., "box_xyxy": [x1, y1, x2, y2]}}')
    xyxy, cls, conf = [], [], []
    for i, item in enumerate(data):
        if not isinstance(item, dict) or "class" not in item or "box_xyxy" not in item:
            raise ConfigError(f'{p}: [{i}]: expected {{"class": name, "box_xyxy": [x1, y1, x2, y2]}}')
        name, box = item["class"], item["box_xyxy"]
        if name not in names:
            raise ConfigError(f"{p}: [{i}].class: {name!r} is not one of {list(names)}")
        if not (isinstance(box, list) and len(box) == 4 and all(isinstance(v, (int, float)) for v in box)):
            raise ConfigError(f"{p}: [{i}].box_xyxy: expected 4 numbers, got {box!r}")
        if not (box[2] > box[0] and box[3] > box[1]):
            raise ConfigError(f"{p}: [{i}].box_xyxy: needs x2 > x1 and y2 > y1, got {box}")
        xyxy.append(box)
        cls.append(list(names).index(name))
        conf.append(float(item.get("confidence", 1.0)))
    return Detections(np.array(xyxy, np.float32).reshape(-1, 4), np.array(conf, np.float32), np.array(cls, np.int32), tuple(names))


def cmd_measure(args) -> int:
    from edge.app import (
        RangerCache, build_detector, camera_from_config, check_ranging_names, mount_from_config,
        ranging_camera, stereo_from_config,
    )
    from edge.pipeline import FrameResult, Pipeline

    config = _load(args.config)
    setup_logging(args.log_level or config.log.level)
    mount = mount_from_config(config)
    camera = camera_from_config(config)
    stereo = stereo_from_config(config)
    rangers = RangerCache(config, ranging_camera(camera, stereo), mount, stereo)
    detector = None
    if args.boxes is None:
        detector = build_detector(config)
        check_ranging_names(config, detector)
        names = detector.names
    else:
        names = tuple(config.detector.names) if config.detector.names else _model_names(config)
        boxes = _load_boxes(args.boxes, names)
    ranger_pipe = Pipeline(None, detector, rangers, mount, None, None, heartbeat_hz=0)
    results = []
    for i, frame in enumerate(_measure_frames(args)):
        if rangers.prepare is not None:
            frame = rangers.prepare(frame)  # rectify a raw stereo pair
        dets = boxes if detector is None else detector.detect(frame.image)
        targets = ranger_pipe.range_detections(dets, frame)
        results.append(FrameResult(i, 0, i, frame.source, tuple(targets), 0, 0))
    for r in results:
        if args.json:
            print(json.dumps(r.to_json_dict()))
        else:
            print(f"{r.source}: {len(r.targets)} targets")
            for t in r.targets:
                rng = "unknown" if t.range_m is None else f"{t.range_m:.3f} m"
                sig = "" if t.sigma_m is None else f" ± {t.sigma_m:.3f}"
                xyz = "" if t.xyz_robot_m is None else " robot xyz (%.3f, %.3f, %.3f) m" % t.xyz_robot_m
                print(f"  {t.class_name:8s} conf {t.confidence:.2f} range {rng}{sig}{xyz} [{t.method}: {t.status}]")
    return 0


def _measure_frames(args):
    """The frames `edge measure` ranges: each image, or with --right the stereo pair(s)."""
    from dataclasses import replace

    from edge.types import Frame

    lefts = _image_paths(args.images)
    if args.right:
        from drivers.stereo import load_pair

        rights = _image_paths(args.right)
        if len(rights) != len(lefts):
            raise ConfigError(f"--right: {len(rights)} right images for {len(lefts)} left images; give one right image per left image")
        for i, (lp, rp) in enumerate(zip(lefts, rights)):
            yield replace(load_pair(lp, rp, seq=i), source=f"{lp} + {rp}")
        return
    import cv2

    for i, path in enumerate(lefts):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ConfigError(f"{path}: cannot be read as an image")
        yield Frame(image=image, t_mono_ns=0, seq=i, source=str(path))


def _model_names(config) -> tuple[str, ...]:
    """The class names (in class-id order) for --boxes: detector.names, else the model's. Class
    ids go on the wire, so they are never guessed."""
    from edge.app import build_detector

    try:
        return tuple(build_detector(config).names)
    except EdgeError as exc:
        raise ConfigError(
            f"--boxes needs the class names in model order: set detector.names in the config, "
            f"or make the model loadable ({exc})"
        ) from exc


# ----- monitor -----------------------------------------------------------------------------
def cmd_monitor(args) -> int:
    from edge.monitor import monitor

    setup_logging(args.log_level or "WARNING")
    return monitor(args.url, sys.stdout, protocol=args.protocol, baudrate=args.baudrate,
                   max_packets=args.count, timeout_s=args.timeout)


# ----- bench -------------------------------------------------------------------------------
def _bench_warmup(warmup: Optional[int], url: str) -> int:
    if warmup is not None:
        return max(0, warmup)
    from drivers.schemes import SCHEMES
    from edge.urls import url_scheme

    scheme = SCHEMES.get(url_scheme(url) or "")
    frames = scheme.warmup_frames(url) if scheme is not None else None
    return 10 if frames is None else frames + 10


def cmd_bench(args) -> int:
    from edge.app import build_app, make_pipeline
    from edge.bench import format_bench
    from edge.loop import overlap_switch_interval

    config = _load(args.config)
    setup_logging(args.log_level or "WARNING")
    from drivers.schemes import SCHEMES

    scheme = SCHEMES.get(config.source.scheme or "")
    app = build_app(config, source_fps=0 if scheme is not None and scheme.renders else None)
    pipeline = make_pipeline(app)
    stop = threading.Event()
    _install_stop_handlers(stop)
    try:
        # Timed as `edge run` runs it: with the GIL switch interval of the overlapped loop
        # (process-wide, so set here, where this process starts its loop).
        with overlap_switch_interval(config.pipeline.overlap):
            pipeline.run(stop, max_frames=_bench_warmup(args.warmup, config.source.url))
            pipeline.times.clear()
            t0 = time.monotonic()
            n = pipeline.run(stop, max_frames=args.frames)
            wall_s = time.monotonic() - t0
    finally:
        app.close()
    print(format_bench(pipeline, n, wall_s, config))
    return 0


# ----- check-config / eval / calibrate -----------------------------------------------------
def cmd_check_config(args) -> int:
    from edge.config import check_config_main

    return check_config_main(Path(args.file))


def cmd_eval(args) -> int:
    from edge.cli_eval import eval_main

    setup_logging(args.log_level or "WARNING")
    return eval_main(args)


_LEVELS = ["DEBUG", "INFO", "WARNING", "ERROR"]


def _with_log_level(sub) -> None:
    """Let --log-level also follow the command (`edge run --log-level DEBUG`)."""
    for action in sub._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                if not any("--log-level" in a.option_strings for a in child._actions):
                    child.add_argument("--log-level", default=argparse.SUPPRESS, choices=_LEVELS,
                                       help="overrides log.level")
                _with_log_level(child)


def build_parser() -> argparse.ArgumentParser:
    from edge.protocol.registry import WIRE_FORMATS

    p = argparse.ArgumentParser(prog="edge", description="edgerange: capture, detect, range and send targets to an MCU")
    p.add_argument("--log-level", default=None, choices=_LEVELS, help="overrides log.level")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run the loop (default: the embedded default config)")
    r.add_argument("--config", help="YAML config (default: config/default.yaml)")
    r.add_argument("--frames", type=int, default=None, help="stop after N processed frames")
    r.add_argument("--json", action="store_true", help="print one JSON object per processed frame to stdout")
    r.add_argument("--preview", metavar="HOST:PORT", default=None, type=_listen_arg,
                   help="serve the live preview page there (PORT alone: 127.0.0.1:PORT); overrides preview.listen")
    r.set_defaults(func=cmd_run)

    m = sub.add_parser("measure", help="range objects in image files")
    m.add_argument("images", nargs="+", help="image files or folders")
    m.add_argument("--config")
    m.add_argument("--boxes", help='JSON [{"class": "label", "box_xyxy": [x1, y1, x2, y2]}, ...] instead of the detector '
                   '(pixel-centre convention, as `edge run --json` prints them: the pixels x1+0.5 .. x2-0.5; '
                   'from an annotation tool\'s edges subtract 0.5)')
    m.add_argument("--right", nargs="+", default=None, metavar="RIGHT",
                   help="the right image(s) of stereo pairs, one per left image (needs camera.stereo)")
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=cmd_measure)

    mo = sub.add_parser("monitor", help="print decoded packets read from a serial URL")
    mo.add_argument("url")
    mo.add_argument("--protocol", choices=list(WIRE_FORMATS), default="binary",
                    help="; ".join(f"{f.name}: {f.help}" for f in WIRE_FORMATS.values()))
    mo.add_argument("--baudrate", type=int, default=115200)
    mo.add_argument("--count", type=int, default=None, help="stop after N packets")
    mo.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    mo.set_defaults(func=cmd_monitor)

    b = sub.add_parser("bench", help="time each stage of the loop on the configured source")
    b.add_argument("--config")
    b.add_argument("--frames", type=int, default=200)
    b.add_argument("--warmup", type=int, default=None,
                   help="frames run before timing starts (default 10; for a cached sim:// scene, its whole "
                        "first period, which is rendered while later ones are replayed)")
    b.set_defaults(func=cmd_bench)

    e = sub.add_parser("eval", help="per-class AP of a model on a VOC folder, a YOLO folder or sim:// scenes")
    e.add_argument("data", help="a VOC folder (images/, annotations/), a YOLO folder (images/, labels/, "
                   "optional ignore/ and sources.json) or sim://KIND?seeds=A-B")
    e.add_argument("--model", default=None, help="ONNX model (default: the configured or bundled one)")
    e.add_argument("--config", help="config whose detector settings and camera are used (default: the embedded one)")
    e.add_argument("--json", action="store_true", help="print the report as JSON")
    e.add_argument("--plot", default="pr_curve.png", help="precision-recall plot to write (PNG; default pr_curve.png)")
    e.add_argument("--limit", type=int, default=None, metavar="N", help="evaluate at most N images")
    e.add_argument("--min-size", type=float, default=None, metavar="PX",
                   help="leave out objects smaller than PX (square root of the box area, image pixels): "
                        "such ground truth is ignored, and so are unmatched detections that small")
    e.add_argument("--ap", choices=("coco", "voc"), default="coco",
                   help="AP interpolation: COCO's 101 recall points (default) or VOC's all-point area")
    e.add_argument("--nms-iou", type=float, default=None, metavar="IOU",
                   help="NMS IoU of the detector for this evaluation (default: the config's detector.iou)")
    e.add_argument("--absent", nargs="+", default=None, metavar="CLASS",
                   help="classes known to be in none of the images: with a sources.json, count them as "
                        "annotated everywhere (every detection of them is a false positive); without "
                        "one every class already counts as annotated (put DATA first)")
    e.set_defaults(func=cmd_eval)

    c = sub.add_parser("check-config", help="validate a config file (exit 0, or 2 with the errors)")
    c.add_argument("file")
    c.set_defaults(func=cmd_check_config)

    try:
        from edge.calibration.cli import add_calibrate_parser
    except ImportError:
        pass
    else:
        add_calibrate_parser(sub)
    from edge.install import add_service_parser

    add_service_parser(sub)
    _with_log_level(p)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except EdgeError as exc:
        print(f"edge: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (`edge run --json | head`): stop quietly.
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0


if __name__ == "__main__":
    sys.exit(main())
