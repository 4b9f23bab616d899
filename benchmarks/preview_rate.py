"""The loop's rate with the live preview off, on with no viewer, and on with viewers reading
/stream.mjpg, in one run: the config's loop (the embedded default: the simulated greenhouse,
the bundled model, the overlapped loop) with the source as fast as the loop reads it, as
`edge bench` runs it.

    python benchmarks/preview_rate.py [--config CFG] [--rounds 7] [--frames 30] [--viewers 1]

The modes take turns, round after round (their order rotated each round), so a change in the
machine's load falls on all of them alike; each round runs ``--frames`` frames per mode. Printed
per mode: the median loop rate over the rounds (frames over the round's wall time, and one over
its median loop period) and its ratio to the rate with the preview off; the JPEGs encoded a
second and the encoder thread's CPU time per JPEG; the CPU time the process got. The viewers
are processes of their own, as browsers are. The load average is printed because the figures
depend on it; compare ratios, not absolute rates, between machines.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.preview.server import BOUNDARY, PreviewServer  # noqa: E402

MODES = ("off", "on, no viewer", "on, viewers")


# A viewer in a process of its own, as a browser is: it reads /stream.mjpg and counts the parts.
_VIEWER = """
import sys, urllib.request
marker, tail, parts = sys.argv[2].encode(), b"", 0
with urllib.request.urlopen(sys.argv[1], timeout=30) as r:
    print("connected", flush=True)
    while True:
        chunk = r.read1(1 << 20)
        if not chunk:
            break
        data = tail + chunk
        parts += data.count(marker)
        tail = data[-(len(marker) - 1):]
"""


class Viewer:
    """A viewer process reading /stream.mjpg (its own GIL and, on a robot, its own machine)."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _VIEWER, url + "stream.mjpg", f"--{BOUNDARY}\r\n"],
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "connected"

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)
        self.proc.stdout.close()


def run_mode(pipeline, mode: str, frames: int, n_viewers: int, settings) -> tuple[float, float, float]:
    """One round of one mode: (loop rate in frames/s over the round, the rate of its median loop
    period, JPEGs encoded per second, the encoder's CPU ms per JPEG)."""
    server = None if mode == "off" else PreviewServer(pipeline, "127.0.0.1:0", max_fps=settings.max_fps,
                                                      jpeg_quality=settings.jpeg_quality)
    viewers = []
    try:
        if mode == "on, viewers":
            viewers = [Viewer(server.url) for _ in range(n_viewers)]
            while server.hub.viewers < n_viewers:  # connected before the timing starts
                time.sleep(0.01)
        encoded = server.hub.jpegs_encoded if server is not None else 0
        cpu_s = server.hub.encode_cpu_s if server is not None else 0.0
        stop = threading.Event()
        pipeline.times.clear()
        t0 = time.monotonic()
        n = pipeline.run(stop, max_frames=frames)
        wall_s = time.monotonic() - t0
        encoded = server.hub.jpegs_encoded - encoded if server is not None else 0
        cpu_s = server.hub.encode_cpu_s - cpu_s if server is not None else 0.0
    finally:
        for v in viewers:
            v.close()
        if server is not None:
            server.close()
    cpu_ms = 1e3 * cpu_s / encoded if encoded else float("nan")
    return n / wall_s, 1e3 / pipeline.times.summary("loop").median_ms, encoded / wall_s, cpu_ms


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="YAML config (default: the embedded default)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--frames", type=int, default=30, help="frames per mode per round")
    ap.add_argument("--viewers", type=int, default=1, help="stream viewers in the third mode")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from drivers.schemes import SCHEMES
    from edge.app import build_app, make_pipeline, usable_cores
    from edge.bench import cpu_summary
    from edge.config import default_config_path, load_config
    from edge.loop import overlap_switch_interval

    t_start = time.monotonic()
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
    cpu_ms: list[float] = []
    try:
        with overlap_switch_interval(config.pipeline.overlap):
            pipeline.run(threading.Event(), max_frames=warmup)
            for r in range(args.rounds):
                order = MODES[r % len(MODES):] + MODES[: r % len(MODES)]
                for mode in order:
                    rate, period_rate, jpeg_rate, cpu = run_mode(pipeline, mode, args.frames, args.viewers, config.preview)
                    rates[mode].append(rate)
                    period_rates[mode].append(period_rate)
                    if mode == "on, viewers":
                        jpegs.append(jpeg_rate)
                        cpu_ms.append(cpu)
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
    cpu = float(np.median(cpu_ms))
    print(f"JPEGs encoded per second with viewers: median {float(np.median(jpegs)):.2f}; the encoder thread's CPU "
          f"per JPEG (annotate + imencode): median {cpu:.2f} ms, {cpu * config.preview.max_fps / 10:.1f} % of one "
          f"core at max_fps")
    got = time.process_time() / (time.monotonic() - t_start)
    print(f"CPU this process got: {got:.2f} cores on average of {usable_cores()} usable (well below that: the "
          f"machine is busy with other work, and the preview's CPU comes out of the loop's share)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
