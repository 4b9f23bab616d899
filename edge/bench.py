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
    proc = times.summary("process").median_ms
    loop = times.summary("loop").median_ms
    rate = frames / wall_s if wall_s > 0 else float("nan")
    lines.append(f"loop rate: {rate:.1f} frames/s ({frames} frames in {wall_s:.2f} s)")
    if run == run and run > 0:
        over = times.summary("overhead").median_ms
        lines.append(
            f"loop overhead: median {over:.2f} ms per frame = {100 * over / run:.1f} % of the median session.run "
            f"(frame processing / session.run, medians: {proc / run:.3f})"
        )
        lines.append(f"loop period / session.run: {loop / run:.3f}")
    faults = pipeline.stats.faults
    lines.append(f"faults: {faults if faults else 'none'}")
    return "\n".join(lines)
