"""The loop's rate with the live preview off, on with no viewer, on with viewers reading
/stream.mjpg, and with recording on (``edge run --record``, lossless, no preview), in one run: the config's loop (the embedded default: the simulated greenhouse,
the bundled model, the overlapped loop) with the source as fast as the loop reads it, as
`edge bench` runs it.

    python benchmarks/preview_rate.py [--config CFG] [--rounds 7] [--frames 30] [--viewers 1]

The modes take turns, round after round (their order rotated each round), so a change in the
machine's load falls on all of them alike; each round runs ``--frames`` frames per mode. Printed
per mode: the median loop rate over the rounds (frames over the round's wall time, and one over
its median loop period) and its ratio to the rate with the preview off; the JPEGs encoded a
second and the encoder thread's CPU time per JPEG; the CPU time the process got; and, without
the loop, how much a GIL-bound thread slows down beside the encoder thread. The viewers
are processes of their own, as browsers are. The load average is printed because the figures
depend on it; compare ratios, not absolute rates, between machines.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.preview.server import BOUNDARY, PreviewServer  # noqa: E402

MODES = ("off", "on, no viewer", "on, viewers", "recording")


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


def run_mode(pipeline, mode: str, frames: int, n_viewers: int, settings, recorder=None) -> tuple[float, float, float]:
    """One round of one mode: (loop rate in frames/s over the round, the rate of its median loop
    period, JPEGs encoded per second, the encoder's CPU ms per JPEG). ``recorder``: an opened
    :class:`edge.recorder.Recorder` for the ``recording`` mode (closed here)."""
    server = None if mode in ("off", "recording") else PreviewServer(
        pipeline, "127.0.0.1:0", max_fps=settings.max_fps, jpeg_quality=settings.jpeg_quality)
    viewers = []
    if recorder is not None:
        pipeline.sinks.append(recorder)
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
        if recorder is not None:
            pipeline.sinks.remove(recorder)
            recorder.close()
    cpu_ms = 1e3 * cpu_s / encoded if encoded else float("nan")
    return n / wall_s, 1e3 / pipeline.times.summary("loop").median_ms, encoded / wall_s, cpu_ms


def gil_interference(rounds: int, switch_interval_s: float) -> tuple[float, float]:
    """How much slower a thread of many short numpy calls (as the loop's ranging is) runs while
    the encoder draws and encodes 10 frames a second beside it in a thread, against alone:
    (median seconds alone, median seconds beside the encoder). A synthetic 640x480 frame with
    twenty targets; the GIL switch interval of the overlapped loop."""
    import cv2

    from edge.annotate import annotate
    from edge.types import Target

    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (9, 9), 3)
    targets = [Target("box", 2, 0.9, (float(x), float(y), float(x) + 40.0, float(y) + 40.0), range_m=2.0,
                      sigma_m=0.1, method="ground_plane", track_id=i + 1)
               for i, (x, y) in enumerate(rng.uniform(0, 590, (20, 2)))]
    a = rng.random((64, 3))

    def work() -> float:
        t0 = time.perf_counter()
        for _ in range(20000):
            np.dot(a.T, a)
            a.sum()
        return time.perf_counter() - t0

    def encoder(stop: threading.Event) -> None:
        while not stop.is_set():
            t0 = time.monotonic()
            drawn = annotate(image, targets, fps=10.0, status="camera ok  link ok")
            cv2.imencode(".jpg", drawn, [cv2.IMWRITE_JPEG_QUALITY, 80])
            stop.wait(max(0.0, 0.1 - (time.monotonic() - t0)))

    alone, beside = [], []
    before = sys.getswitchinterval()
    sys.setswitchinterval(switch_interval_s)
    try:
        for _ in range(rounds):
            alone.append(work())
            stop = threading.Event()
            t = threading.Thread(target=encoder, args=(stop,), daemon=True)
            t.start()
            beside.append(work())
            stop.set()
            t.join()
    finally:
        sys.setswitchinterval(before)
    return float(np.median(alone)), float(np.median(beside))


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
    from edge.recorder import Recorder, make_manifest

    try:
        with overlap_switch_interval(config.pipeline.overlap), tempfile.TemporaryDirectory() as tmp:
            pipeline.run(threading.Event(), max_frames=warmup)
            for r in range(args.rounds):
                order = MODES[r % len(MODES):] + MODES[: r % len(MODES)]
                for mode in order:
                    recorder = None
                    if mode == "recording":
                        recorder = Recorder(Path(tmp) / f"round-{r}", make_manifest(config, app.camera, pipeline.t0_ns, "png"),
                                            max_mb=2048, min_free_mb=512, image_format="png")
                        recorder.open()
                    rate, period_rate, jpeg_rate, cpu = run_mode(pipeline, mode, args.frames, args.viewers, config.preview,
                                                                  recorder)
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
        print(f"  {'mode':20s} {'median frames/s':>16s} {'ratio to off':>13s}   per round")
        for mode in MODES:
            med = float(np.median(table[mode]))
            label = f"on, {args.viewers} viewer{'s' if args.viewers != 1 else ''}" if mode == "on, viewers" else mode
            print(f"  {label:20s} {med:16.2f} {med / base:13.3f}   {' '.join(f'{x:.2f}' for x in table[mode])}")
    cpu = float(np.median(cpu_ms))
    print(f"JPEGs encoded per second with viewers: median {float(np.median(jpegs)):.2f}; the encoder thread's CPU "
          f"per JPEG (annotate + imencode): median {cpu:.2f} ms, {cpu * config.preview.max_fps / 10:.1f} % of one "
          f"core at max_fps")
    got = time.process_time() / (time.monotonic() - t_start)
    from edge.loop import OVERLAP_SWITCH_INTERVAL_S

    alone_s, beside_s = gil_interference(2 * args.rounds + 1, OVERLAP_SWITCH_INTERVAL_S)
    print(f"a GIL-bound thread (short numpy calls) beside the encoder thread: median {beside_s * 1e3:.1f} ms "
          f"against {alone_s * 1e3:.1f} ms alone (ratio {alone_s / beside_s:.3f})")
    print(f"CPU this process got: {got:.2f} cores on average of {usable_cores()} usable (well below that: the "
          f"machine is busy with other work, and the preview's CPU comes out of the loop's share)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
