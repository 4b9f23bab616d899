"""What the machine is: the CPU's model, logical CPU count and feature flags.

A vocabulary module (standard library only): ``edge bench`` reports the CPU with it and training
asks it whether the CPU computes bfloat16 natively, so ``detectors/`` may import it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional


def read_cpuinfo(cpuinfo: Path = Path("/proc/cpuinfo")) -> Optional[tuple[str, int, frozenset[str]]]:
    """(model name, logical CPUs, feature flags) from a Linux cpuinfo file (x86 ``flags``, Arm
    ``Features``); None where there is none to read."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    flags: set[str] = set()
    model, n = "", 0
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("flags", "features"):
            flags.update(value.split())
        elif key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
        elif key == "processor":
            n += 1
    return model, n, frozenset(flags)
