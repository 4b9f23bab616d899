"""``edge replay DIR``: the loop run again on a recording (docs/recording.md).

The frames come from a ``replay://DIR`` source, each with its recorded capture time; the config is
the recording's own (saved in its manifest) or ``--config``'s, with the source replaced by the
recording, the link by ``loop://`` (a replay never drives the robot's controller), no rate cap,
no recording, and the recording's camera model unless the config names ``camera.intrinsics``.

A replay is deterministic: the packet clock starts at the recording's time origin, so ``t_ms`` is
the live run's; no HEARTBEATs are sent (their wall-clock schedule would take sequence numbers
between frames), so ``seq`` counts the TARGETS packets from 0; every recorded frame is delivered,
none dropped. Two replays of one recording print the same bytes.
"""

from __future__ import annotations

import copy
import json
import logging
import sys
import threading
from pathlib import Path
from typing import Optional

log = logging.getLogger("edge.replay")

__all__ = ["add_replay_parser", "replay_config", "replay_main"]


def replay_config(recording, folder: Path, config_path: Optional[str], speed: str):
    """The config a replay runs: the recording's (or ``config_path``'s) with the source, link,
    rate cap and recording replaced (see the module docstring)."""
    from edge.config import load_config, parse_config
    from drivers.replay import MANIFEST

    if config_path is not None:
        cfg = load_config(config_path)
        data, source, base = cfg.to_dict(), str(config_path), Path(config_path).resolve().parent
    else:
        data, source, base = copy.deepcopy(recording.manifest.get("config") or {}), str(folder / MANIFEST), folder
        data.setdefault("camera", {})["intrinsics"] = None  # the recorded camera, from the source
    data["source"] = {"url": f"replay://{folder}?speed={speed}"}
    data.setdefault("link", {})["url"] = "loop://"
    data.setdefault("pipeline", {})["max_fps"] = None
    data.setdefault("record", {})["dir"] = None
    return parse_config(data, source=source, base_dir=base)


def _recorded_fps(recording) -> float:
    """Frames per second of the recording's closed segments (15 when it cannot tell)."""
    segs = recording.segments()
    if not segs:
        return 15.0
    n = sum(s["frames"] for s in segs)
    span_ns = segs[-1]["t_last_ns"] - segs[0]["t_first_ns"]
    return (n - 1) / (span_ns / 1e9) if n > 1 and span_ns > 0 else 15.0


def replay_main(args, setup_logging) -> int:
    """``edge replay DIR [--json] [--speed recorded|max] [--config CFG] [--render OUT]``."""
    from drivers.replay import Recording
    from edge.app import build_app, make_pipeline
    from edge.loop import overlap_switch_interval

    folder = Path(args.dir).resolve()
    recording = Recording(folder)
    config = replay_config(recording, folder, args.config, args.speed)
    setup_logging(args.log_level or "WARNING")
    out = sys.stdout
    renderer = None
    if args.render:
        from edge.render import FrameRenderer

        renderer = FrameRenderer(args.render, fps=_recorded_fps(recording))

    def on_result(result) -> None:
        if args.json:
            out.write(json.dumps(result.to_json_dict()) + "\n")
            out.flush()

    app = build_app(config)
    try:
        pipeline = make_pipeline(app, on_result=on_result)
        pipeline.t0_ns = recording.t0_ns  # t_ms from the recorded capture times
        pipeline.heartbeat_period_ns = 0  # no wall-clock schedule taking sequence numbers
        if renderer is not None:
            pipeline.sinks.append(lambda frame, result: renderer.write(frame.image, result.targets))
        stop = threading.Event()
        _stop_on_signals(stop)
        with overlap_switch_interval(config.pipeline.overlap):
            n = pipeline.run(stop)
    finally:
        app.close()
        if renderer is not None:
            renderer.close()
            sys.stderr.write(f"edge replay: rendered {renderer.frames} frames to {renderer.path}\n")
    faults = ", ".join(f"{k} {v}" for k, v in sorted(pipeline.stats.faults.items())) or "none"
    log.info("replayed %d frames of %s; faults: %s", n, folder, faults)
    return 0


def _stop_on_signals(stop: threading.Event) -> None:
    import signal

    def handler(_signum, _frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def add_replay_parser(sub, setup_logging) -> None:
    p = sub.add_parser("replay", help="run the loop again on a recording of `edge run --record DIR`")
    p.add_argument("dir", metavar="DIR", help="the recording folder")
    p.add_argument("--json", action="store_true", help="print one JSON object per frame, as `edge run --json`")
    p.add_argument("--speed", choices=("recorded", "max"), default="recorded",
                   help="recorded: frames no sooner than they were captured (default); max: as fast as the loop goes")
    p.add_argument("--config", default=None,
                   help="run this config instead of the recording's own (its source, link and recording are replaced)")
    p.add_argument("--render", metavar="OUT", default=None,
                   help="write the annotated frames: a video when OUT ends in .mp4/.avi/..., else a folder of PNGs")
    p.set_defaults(func=lambda args: replay_main(args, setup_logging))
