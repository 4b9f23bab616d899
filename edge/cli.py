"""The `edge` command: run | measure | monitor | bench | eval | calibrate | check-config.

Only this module configures logging. Heavy imports stay inside the commands so that start-up
and `--help` are fast. Exit codes: 0 ok, 1 runtime failure, 2 usage or configuration error.
"""

from __future__ import annotations

import argparse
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
    from edge.progress import ClearLiveLine

    handler.addFilter(ClearLiveLine())  # a log line starts on a line of its own, not after the status line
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
        from edge.progress import LiveLine

        self.line = LiveLine(stream)
        self.enabled = self.line.enabled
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
        autopilot = getattr(pipeline.link, "autopilot", None)  # a link that reads the far end (MAVLink)
        self.line.show(
            f"{pipeline.fps():5.1f} fps | {len(result.targets):2d} targets | nearest {nearest:>8s} "
            f"| latency {pipeline.latency_ms():5.1f} ms | methods disagree {pipeline.stats.methods_disagree} "
            + (f"| autopilot {autopilot:5s} " if autopilot is not None else "")
        )

    def close(self) -> None:
        self.line.end()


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


def _seconds_arg(text: str) -> float:
    """A duration option (``--timeout``): a number of seconds over 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"{text} is not a positive number of seconds")
    return v


def _count_arg(text: str) -> int:
    """A count option (``--frames``, ``--count``, ``--limit``): a whole number of at least 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} is not at least 1")
    return n


def cmd_run(args) -> int:
    # A SIGHUP (a reload) that comes while the service starts would end the process (its default
    # action): it is held from here and done once the loop runs.
    hup_while_starting = threading.Event()
    old_hup = signal.signal(signal.SIGHUP, lambda _signum, _frame: hup_while_starting.set())
    from edge.results import strict_json
    from edge.service import run_service

    status = _StatusLine(sys.stderr)
    out = sys.stdout

    def on_result(pipeline, result) -> None:
        if args.json:
            out.write(strict_json(result.to_json_dict()) + "\n")
            out.flush()
        status.update(pipeline, result)

    try:
        return run_service(args.config, max_frames=args.frames, on_result=on_result,
                           configure_logging=setup_logging, log_level=args.log_level, preview=args.preview,
                           record_dir=None if args.record is None else os.path.abspath(args.record),
                           reload_requested=hup_while_starting)
    finally:
        status.close()
        signal.signal(signal.SIGHUP, old_hup)


# ----- measure -----------------------------------------------------------------------------
def cmd_measure(args) -> int:
    from edge.cli_measure import measure_main
    from edge.measure_input import load_boxes

    return measure_main(args, load_boxes=lambda names: load_boxes(args.boxes, names), model_names=_model_names,
                        configure_logging=lambda config: setup_logging(args.log_level or config.log.level))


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
def _monitor_names(names: Optional[str]) -> tuple[str, ...]:
    """``--names a,b,c``, else the bundled model's class names (none when it cannot be read)."""
    if names is not None:
        return tuple(n.strip() for n in names.split(","))
    try:
        from detectors.yolo import YoloDetector, bundled_model_path

        return tuple(YoloDetector(bundled_model_path()).names)
    except (EdgeError, ImportError):
        return ()


def cmd_monitor(args) -> int:
    # SIGINT and SIGTERM end the monitor as --timeout does (summary, exit 0 or 1), also while it
    # still loads the model's class names or opens the port (signals reach the main thread only)
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        _install_stop_handlers(stop)
    try:
        return _monitor(args, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _monitor(args, stop: threading.Event) -> int:
    from edge.monitor import monitor

    setup_logging(args.log_level or "WARNING")
    if args.url is not None and args.listen is not None:
        raise ConfigError(f"monitor: give a serial URL ({args.url}) or --listen ({args.listen}), not both")
    if args.url is None and args.listen is None:
        raise ConfigError("monitor: give a serial URL to read, or --listen HOST:PORT for a socket:// link to connect to")
    factory, url = None, args.url
    if args.listen is not None:
        from drivers.tcp_listen import ListenLink, parse_host_port

        listener = ListenLink(*parse_host_port(args.listen))
        host, port = listener.address
        print(f"# listening on {host}:{port} (link.url: socket://{host}:{port})", file=sys.stderr, flush=True)
        factory, url = (lambda _url, baudrate: listener), f"listen://{host}:{port}"
    names = _monitor_names(args.names)
    return monitor(url, sys.stdout, protocol=args.protocol, baudrate=args.baudrate, max_packets=args.count,
                   timeout_s=args.timeout, class_names=names, link_factory=factory, stop=stop)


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
        warmup = _bench_warmup(args.warmup, config.source.url)
        with overlap_switch_interval(config.pipeline.overlap):
            if warmup:
                pipeline.run(stop, max_frames=warmup)
            pipeline.times.clear()
            t0 = time.monotonic()
            n = pipeline.run(stop, max_frames=args.frames)
            wall_s = time.monotonic() - t0
    finally:
        app.close()
    print(format_bench(pipeline, n, wall_s, config))
    if n == 0 and not stop.is_set():
        print(f"edge bench: no frame was measured: the source {config.source.url} ended "
              f"{f'within the {warmup} warm-up frames (--warmup 0 measures from the first)' if warmup else 'at once'}",
              file=sys.stderr)
        return 1
    return 0


# ----- check-config / eval / calibrate -----------------------------------------------------
def cmd_check_config(args) -> int:
    from edge.cli_check import check_config_full

    setup_logging(args.log_level or "WARNING")
    files = list(args.file) + list(args.config)
    if not files:
        args.parser.error("give the config file to check (edge check-config robot.yaml)")
    return max(check_config_full(f) for f in files)


def cmd_eval(args) -> int:
    from edge.cli_eval import eval_main

    if args.data is None:
        # `edge eval --plot DATA`: the optional PNG name took the data set
        if args.plot is None or args.plot.lower().endswith(".png"):
            raise ConfigError("eval: give the data set to evaluate (a folder or sim://KIND?seeds=A-B)")
        args.data, args.plot = args.plot, "pr_curve.png"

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
    r.add_argument("--frames", type=_count_arg, default=None, help="stop after N processed frames (a camera missing at start is then an error, not waited for)")
    r.add_argument("--json", action="store_true", help="print one JSON object per processed frame to stdout")
    r.add_argument("--record", metavar="DIR", default=None,
                   help="record every processed frame and its targets into DIR (a new folder; see docs/recording.md)")
    r.add_argument("--preview", metavar="HOST:PORT", default=None, type=_listen_arg,
                   help="serve the live preview page there (PORT alone: 127.0.0.1:PORT); overrides preview.listen")
    r.set_defaults(func=cmd_run)

    m = sub.add_parser("measure", help="detect and range objects in image files (each image answered on its own)")
    m.add_argument("images", nargs="+", help="image files or folders")
    m.add_argument("--config", help="config whose detector, ranging, calibration and mount are used (default: the "
                   "embedded one's detector and known_size classes, no camera)")
    m.add_argument("--boxes", metavar="JSON|FILE",
                   help='boxes instead of the detector, for every image: a JSON list [{"class": "label", '
                   '"box_xyxy": [x1, y1, x2, y2]}, ...] given inline or in a file (pixel-centre convention, as `edge run --json` prints them: the pixels x1+0.5 .. x2-0.5; '
                   'from an annotation tool\'s edges subtract 0.5); an optional "confidence" is a number in 0..1 (default 1)')
    m.add_argument("--right", nargs="+", default=None, metavar="RIGHT",
                   help="the right image(s) of stereo pairs, one per left image (needs camera.stereo)")
    m.add_argument("--json", action="store_true")
    m.add_argument("--hfov-deg", type=float, default=None, metavar="DEG",
                   help="range with a nominal camera of this field of view across the image's long side (a data sheet's horizontal figure; no calibration "
                        "needed; a larger sigma). Without it: the --config calibration where it fits the "
                        "image, else the focal length in the photo's EXIF, else range unknown (uncalibrated)")
    m.add_argument("--render", metavar="DIR", default=None, help="write each image annotated with its targets into DIR (PNG)")
    m.set_defaults(func=cmd_measure)

    mo = sub.add_parser("monitor", help="print decoded packets read from a serial URL, or from a socket:// link that connects (--listen)")
    mo.add_argument("url", nargs="?", default=None, help="serial port or pyserial URL to read")
    mo.add_argument("--listen", default=None, metavar="HOST:PORT",
                    help="wait on this TCP port for `edge run` with link.url socket://HOST:PORT to connect (port 0: any free one)")
    mo.add_argument("--names", default=None, metavar="A,B,...",
                    help="class names in class-id order (default: the bundled model's)")
    mo.add_argument("--protocol", choices=list(WIRE_FORMATS), default="binary",
                    help="; ".join(f"{f.name}: {f.help}" for f in WIRE_FORMATS.values()))
    mo.add_argument("--baudrate", type=int, default=115200)
    mo.add_argument("--count", type=_count_arg, default=None, help="stop after N packets")
    mo.add_argument("--timeout", type=_seconds_arg, default=None, help="stop after this many seconds (over 0)")
    mo.set_defaults(func=cmd_monitor)

    b = sub.add_parser("bench", help="time each stage of the loop on the configured source")
    b.add_argument("--config")
    b.add_argument("--frames", type=_count_arg, default=200)
    b.add_argument("--warmup", type=int, default=None,
                   help="frames run before timing starts (default 10; for a cached sim:// scene, its whole "
                        "first period, which is rendered while later ones are replayed)")
    b.set_defaults(func=cmd_bench)

    e = sub.add_parser("eval", help="per-class AP of a model on a VOC folder, a YOLO folder or sim:// scenes")
    e.add_argument("data", nargs="?", default=None,
                   help="a VOC folder (images/, annotations/), a YOLO folder (images/, labels/, "
                   "optional ignore/ and sources.json) or sim://KIND?seeds=A-B")
    e.add_argument("--model", default=None, help="ONNX model (default: the configured or bundled one)")
    e.add_argument("--config", help="config whose detector settings and camera are used (default: the embedded one)")
    e.add_argument("--json", action="store_true", help="print the report as JSON")
    e.add_argument("--plot", nargs="?", const="pr_curve.png", default=None, metavar="PNG",
                   help="also write the precision-recall plot (PNG; default file pr_curve.png; needs matplotlib)")
    e.add_argument("--limit", type=_count_arg, default=None, metavar="N", help="evaluate at most N images")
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

    c = sub.add_parser("check-config", help="check config files as `edge run` would, without opening the camera or "
                       "the serial port: schema, files, model and its classes, calibration against the source size "
                       "(exit 0, or 2 with the errors)")
    c.add_argument("file", nargs="*")
    c.add_argument("--config", action="append", default=[], metavar="FILE",
                   help="a config file, as `edge run --config` takes it (the same as giving it plainly)")
    c.set_defaults(func=cmd_check_config, parser=c)

    try:
        from edge.calibration.cli import add_calibrate_parser
    except ImportError:
        pass
    else:
        add_calibrate_parser(sub)
    from edge.install import add_service_parser

    add_service_parser(sub)
    from edge.cli_replay import add_replay_parser

    add_replay_parser(sub, setup_logging)
    _with_log_level(p)
    return p


# Threads that may still be inside a camera driver or the model's runtime after a run stops (a
# camera whose close took longer than the service waits for finishes in the background): the
# capture loop, the camera's close and reopen, the service's close, the detection worker.
_NATIVE_THREADS = ("capture:", "close:", "reconnect:", "edge-close-source", "edge-detect")


def await_native_threads(timeout_s: float = 3.0, before: frozenset = frozenset()) -> bool:
    """Join the threads of :data:`_NATIVE_THREADS` still alive (but those in ``before``: threads
    that were running when the command started), for at most ``timeout_s`` in all; True when none
    is left. A process that exits while such a daemon thread is inside native code (OpenCV, a
    camera driver, onnxruntime) can abort at interpreter shutdown ("terminate called without an
    active exception") instead of returning its exit code; a stuck camera still lets it exit
    after the timeout."""
    def waiting() -> list:
        return [t for t in threading.enumerate() if t is not threading.current_thread() and t not in before
                and t.is_alive() and t.name.startswith(_NATIVE_THREADS)]

    deadline = time.monotonic() + timeout_s
    for t in waiting():
        t.join(max(0.0, deadline - time.monotonic()))
    return not waiting()


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from edge.progress import enable

    enable(sys.stderr)  # long commands report their progress on stderr
    running = frozenset(threading.enumerate())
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
    finally:
        enable(None)
        try:
            await_native_threads(before=running)
        except KeyboardInterrupt:  # a second Ctrl-C: stop waiting
            pass


if __name__ == "__main__":
    sys.exit(main())
