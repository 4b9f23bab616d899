"""The stage table printed by `edge bench`."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from edge.sysinfo import read_cpuinfo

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


# CPU features that decide how fast an int8 model runs relative to a float one: with an int8
# dot-product instruction onnxruntime's int8 convolutions ran about twice the float speed per
# multiply-add (AVX512-VNNI); with AVX2 alone about the same as float (measured on both).
_INT8_DOT = (("avx512_vnni", "AVX512-VNNI"), ("avx_vnni", "AVX-VNNI"), ("amx_int8", "AMX-INT8"),
             ("i8mm", "Arm I8MM"), ("asimddp", "Arm dot product"))
_SIMD = (("avx512f", "AVX512"), ("avx2", "AVX2"), ("asimd", "NEON"), ("neon", "NEON"))


def cpu_summary(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """One line on the CPU for benchmark output: model, logical CPUs, widest SIMD and int8
    dot-product support (speed figures are only comparable on like CPUs)."""
    info = read_cpuinfo(cpuinfo)
    if info is None:
        return f"CPU: {platform.machine() or 'unknown'}, {os.cpu_count()} logical CPUs (no {cpuinfo} to read features from)"
    model, n, flags = info
    simd = next((name for flag, name in _SIMD if flag in flags), "no AVX2/NEON")
    dots = [name for flag, name in _INT8_DOT if flag in flags]
    dot = ", ".join(dots) if dots else "none (int8 runs at about float speed)"
    return f"CPU: {model or platform.machine() or 'unknown'}, {n or os.cpu_count()} logical CPUs, {simd}; int8 dot product: {dot}"


def format_bench(pipeline, frames: int, wall_s: float, config) -> str:
    times = pipeline.times
    lines = [
        f"edge bench: {frames} frames from {config.source.url}, model input {getattr(pipeline.detector, 'input_hw', '?')}",
        cpu_summary(),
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
