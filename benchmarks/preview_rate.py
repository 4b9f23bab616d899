"""The loop's rate with the live preview off, on with no viewer, and on with viewers reading
/stream.mjpg, in one run: the config's loop (the embedded default: the simulated greenhouse,
the bundled model, the overlapped loop) with the source as fast as the loop reads it, as
`edge bench` runs it.

    python benchmarks/preview_rate.py [--config CFG] [--rounds 7] [--frames 30] [--viewers 1]

The modes take turns, round after round (their order rotated each round), so a change in the
machine's load falls on all of them alike; each round runs ``--frames`` frames per mode. Printed
per mode: the median loop rate over the rounds and its ratio to the rate with the preview off,
and the JPEGs a second the viewers got. The load average is printed because the figures depend
on it; compare ratios, not absolute rates, between machines.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.preview.server import BOUNDARY, PreviewServer  # noqa: E402

MODES = ("off", "on, no viewer", "on, viewers")


class Viewer:
    """Reads /stream.mjpg in a thread, counting the JPEGs (boundaries) it gets."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.parts = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        marker = f"--{BOUNDARY}\r\n".encode()
        with urllib.request.urlopen(self.url + "stream.mjpg", timeout=30) as r:
            tail = b""
            while not self.stop.is_set():
                chunk = r.read1(1 << 16)
                if not chunk:
                    return
                data = tail + chunk
                self.parts += data.count(marker)
                tail = data[-(len(marker) - 1):]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)


def run_mode(pipeline, mode: str, frames: int, n_viewers: int, settings) -> tuple[float, float, float]:
    """One round of one mode: (loop rate in frames/s over the round, the rate of its median loop
    period, JPEGs/s per viewer)."""
    server = None if mode == "off" else PreviewServer(pipeline, "127.0.0.1:0", max_fps=settings.max_fps,
                                                      jpeg_quality=settings.jpeg_quality)
    viewers = []
    try:
        if mode == "on, viewers":
            viewers = [Viewer(server.url) for _ in range(n_viewers)]
            while server.hub.viewers < n_viewers:  # connected before the timing starts
                time.sleep(0.01)
        counted = [v.parts for v in viewers]
        stop = threading.Event()
        pipeline.times.clear()
        t0 = time.monotonic()
        n = pipeline.run(stop, max_frames=frames)
        wall_s = time.monotonic() - t0
        got = [v.parts - c for v, c in zip(viewers, counted)]
    finally:
        for v in viewers:
            v.close()
        if server is not None:
            server.close()
    jpeg_rate = float(np.mean(got)) / wall_s if got else float("nan")
    return n / wall_s, 1e3 / pipeline.times.summary("loop").median_ms, jpeg_rate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="YAML config (default: the embedded default)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--frames", type=int, default=30, help="frames per mode per round")
    ap.add_argument("--viewers", type=int, default=1, help="stream viewers in the third mode")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from drivers.schemes import SCHEMES
    from edge.app import build_app, make_pipeline
    from edge.bench import cpu_summary
    from edge.config import default_config_path, load_config
    from edge.loop import overlap_switch_interval

    config = load_config(args.config or default_config_path())
    scheme = SCHEMES.get(config.source.scheme or "")
    renders = scheme is not None and scheme.renders
    app = build_app(config, source_fps=0 if renders else None)
    pipeline = make_pipeline(app)
    extra = scheme.warmup_frames(config.source.url) if scheme is not None else None
    warmup = 10 + (extra or 0)
    rates: dict[str, list[float]] = {m: [] for m in MODES}
    period_rates: dict[str, list[float]] = {m: [] for m in MODES}
    jpegs: list[float] = []
    try:
        with overlap_switch_interval(config.pipeline.overlap):
            pipeline.run(threading.Event(), max_frames=warmup)
            for r in range(args.rounds):
                order = MODES[r % len(MODES):] + MODES[: r % len(MODES)]
                for mode in order:
                    rate, period_rate, jpeg_rate = run_mode(pipeline, mode, args.frames, args.viewers, config.preview)
                    rates[mode].append(rate)
                    period_rates[mode].append(period_rate)
                    if mode == "on, viewers":
                        jpegs.append(jpeg_rate)
    finally:
        app.close()

    print(f"preview_rate: {config.source.url}, {args.rounds} rounds x {args.frames} frames per mode, "
          f"preview max_fps {config.preview.max_fps:g}, jpeg_quality {config.preview.jpeg_quality}")
    print(cpu_summary())
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for what, table in (("frames / wall time of the round", rates),
                        ("1 / median loop period of the round (robust to stalls from other processes)", period_rates)):
        base = float(np.median(table["off"]))
        print(f"loop rate as {what}:")
        print(f"  {'preview':20s} {'median frames/s':>16s} {'ratio to off':>13s}   per round")
        for mode in MODES:
            med = float(np.median(table[mode]))
            label = f"on, {args.viewers} viewer{'s' if args.viewers != 1 else ''}" if mode == "on, viewers" else mode
            print(f"  {label:20s} {med:16.2f} {med / base:13.3f}   {' '.join(f'{x:.2f}' for x in table[mode])}")
    print(f"JPEGs per second per viewer: median {float(np.median(jpegs)):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
