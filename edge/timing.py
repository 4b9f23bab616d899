"""Per-stage timing of the loop: rolling windows of nanosecond durations, medians and p90s."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StageSummary:
    name: str
    count: int
    median_ms: float
    p90_ms: float
    mean_ms: float


class StageTimes:
    """Keeps the last ``window`` durations of each named stage."""

    def __init__(self, window: int = 1000) -> None:
        self._window = int(window)
        self._stages: dict[str, deque[int]] = {}

    def add(self, name: str, duration_ns: int) -> None:
        q = self._stages.get(name)
        if q is None:
            q = self._stages[name] = deque(maxlen=self._window)
        q.append(int(duration_ns))

    def names(self) -> list[str]:
        return list(self._stages)

    def summary(self, name: str) -> StageSummary:
        q = self._stages.get(name)
        if not q:
            return StageSummary(name, 0, float("nan"), float("nan"), float("nan"))
        a = np.fromiter(q, dtype=np.float64, count=len(q)) / 1e6
        return StageSummary(name, len(a), float(np.median(a)), float(np.percentile(a, 90)), float(a.mean()))

    def clear(self) -> None:
        self._stages.clear()
