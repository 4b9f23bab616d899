"""The stage table printed by `edge bench`."""

from __future__ import annotations

_ORDER = ["wait", "prepare", "preprocess", "run", "postprocess", "detect", "range", "encode", "send", "process", "overhead", "loop", "latency"]
_LABELS = {
    "wait": "wait for frame",
    "preprocess": "  letterbox + blob",
    "run": "  session.run",
    "postprocess": "  decode + NMS",
    "detect": "detect (all)",
    "range": "range",
    "prepare": "rectify",
    "encode": "encode",
    "send": "queue on the link",
    "process": "frame processing",
    "overhead": "  of which not session.run",
    "loop": "loop period",
    "latency": "capture -> send",
}


def format_bench(pipeline, frames: int, wall_s: float, config) -> str:
    times = pipeline.times
    lines = [
        f"edge bench: {frames} frames from {config.source.url}, model input {getattr(pipeline.detector, 'input_hw', '?')}",
        f"{'stage':22s} {'median ms':>10s} {'p90 ms':>10s}",
    ]
    names = [n for n in _ORDER if n in times.names()] + [n for n in times.names() if n not in _ORDER]
    for n in names:
        s = times.summary(n)
        lines.append(f"{_LABELS.get(n, n):22s} {s.median_ms:10.2f} {s.p90_ms:10.2f}")
    run = times.summary("run").median_ms
    loop = times.summary("loop").median_ms
    rate = frames / wall_s if wall_s > 0 else float("nan")
    overlap = bool(getattr(pipeline, "overlap", False))
    threads = getattr(pipeline.detector, "threads", None)
    lines.append(f"loop rate: {rate:.1f} frames/s ({frames} frames in {wall_s:.2f} s)")
    mode = ("overlapped: session.run in its own thread, the rest of the loop alongside it"
            if overlap else "one thread: every stage in series")
    lines.append(f"loop mode: {mode}; onnxruntime intra-op threads: {threads if threads else 'its default'}")
    if run == run and run > 0:
        over = times.summary("overhead").median_ms
        lines.append(
            f"loop period: median {loop:.2f} ms = session.run + {100 * (loop / run - 1):.1f} % "
            f"(loop period / session.run: {loop / run:.3f})"
        )
        where = "while the next frame's session.run runs" if overlap else "in series with session.run"
        lines.append(
            f"work outside session.run: median {over:.2f} ms per frame = {100 * over / run:.1f} % of the median "
            f"session.run ({where})"
        )
    faults = pipeline.stats.faults
    lines.append(f"faults: {faults if faults else 'none'}")
    return "\n".join(lines)
