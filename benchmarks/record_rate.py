"""The loop's rate with recording off and on, measured in one run: the embedded default config on
a cached simulated scene read as fast as the loop goes (``fps=0``), the cases taking turns round
after round (their order rotated) on one pipeline, so that load from elsewhere falls on all of
them alike. Compare the ratios, not the absolute rates, between machines.

    python benchmarks/record_rate.py [--frames 150] [--rounds 5] [--config CFG]

Cases: ``off``; ``lossless`` (PNG images, the default ``record.format``); ``lossless-n0``
(the same with the writer thread at the loop's priority instead of nice +10); ``mjpeg``. Printed per
case: the median frames/s over the rounds, its ratio to ``off``, the frames written and the
frames the recorder dropped (queue full). Recordings go to a temporary folder, deleted after.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CASES = ("off", "lossless", "lossless-n0", "mjpeg")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150, help="frames timed per case and round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--config", default=None, help="config to run (default: the embedded default)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    import yaml

    from edge.app import build_app, make_pipeline
    from edge.config import default_config_path, parse_config
    from edge.loop import overlap_switch_interval
    from edge.recorder import WRITER_NICE, Recorder, make_manifest
    from edge.bench import cpu_summary

    path = Path(args.config) if args.config else default_config_path()
    data = yaml.safe_load(path.read_text()) or {}
    url = data.get("source", {}).get("url", "sim://greenhouse?period=4&cache=1")
    if url.startswith("sim://") and "fps=" not in url:
        url += ("&" if "?" in url else "?") + "fps=0"  # the loop's own pace, not the camera's
    data.setdefault("source", {})["url"] = url
    config = parse_config(data, source=str(path), base_dir=path.parent)
    app = build_app(config, source_fps=0)
    pipeline = make_pipeline(app)
    stop = threading.Event()
    rates: dict[str, list[float]] = {c: [] for c in CASES}
    written = {c: 0 for c in CASES}
    dropped = {c: 0 for c in CASES}
    with tempfile.TemporaryDirectory() as tmp, overlap_switch_interval(config.pipeline.overlap):
        pipeline.run(stop, max_frames=100)  # warm-up: the scene's cache, the model's first runs
        for r in range(args.rounds):
            for case in CASES[r % len(CASES):] + CASES[:r % len(CASES)]:  # the order rotates each round
                recorder = None
                if case != "off":
                    fmt = "jpeg" if case == "mjpeg" else "png"
                    recorder = Recorder(Path(tmp) / f"{case}-{r}", make_manifest(config, app.camera, pipeline.t0_ns, fmt),
                                        max_mb=2048, min_free_mb=512, image_format=fmt,
                                        writer_nice=0 if case.endswith("-n0") else WRITER_NICE)
                    recorder.open()
                    pipeline.sinks.append(recorder)
                t0 = time.monotonic()
                n = pipeline.run(stop, max_frames=args.frames)
                rates[case].append(n / (time.monotonic() - t0))
                if recorder is not None:
                    pipeline.sinks.remove(recorder)
                    recorder.close()
                    written[case] += recorder.stats.frames_written
                    dropped[case] += recorder.stats.dropped_queue
    app.close()
    print(f"loop rate with recording off and on: {config.source.url}, {args.frames} frames x {args.rounds} rounds")
    print(cpu_summary() + f"; load average {os.getloadavg()[0]:.1f}")
    off = statistics.median(rates["off"])
    for case in CASES:
        med = statistics.median(rates[case])
        print(f"  {case:9s} {med:7.2f} frames/s (median)  ratio {med / off:5.3f}  written {written[case]:5d}  "
              f"dropped {dropped[case]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
