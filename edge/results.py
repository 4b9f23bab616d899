"""What the loop reports: the result of one frame (and its JSON form) and the loop's counters."""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional

from edge.types import Target

log = logging.getLogger("edge.pipeline")  # the faults it logs are the pipeline's


@dataclass(frozen=True)
class FrameResult:
    """What the loop did with one frame: the TARGETS packet's seq and t_ms, and the targets."""

    seq: int
    t_ms: int
    frame_seq: int
    source: str
    targets: tuple[Target, ...]
    t_capture_ns: int
    t_sent_ns: int
    packet: bytes = b""  # the TARGETS packet sent for it

    def to_json_dict(self) -> dict:
        return {
            "seq": self.seq,
            "t_ms": self.t_ms,
            "source": self.source,
            "targets": [target_to_json(t) for t in self.targets],
        }


def _finite_or_null(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    return value


def strict_json(obj: Any, **kwargs: Any) -> str:
    """``json.dumps(obj)`` as strict JSON: a NaN or infinite number becomes null (never the
    ``NaN``/``Infinity`` tokens a JSON parser rejects)."""
    return json.dumps(_finite_or_null(obj), allow_nan=False, **kwargs)


def _rounded(v: Optional[Iterable[float]], nd: int = 4) -> Optional[list[float]]:
    return None if v is None else [round(float(x), nd) for x in v]


def target_to_json(t: Target) -> dict:
    return {
        "track_id": t.track_id,
        "class": t.class_name,
        "class_id": t.class_id,
        "confidence": round(float(t.confidence), 4),
        "box_xyxy": _rounded(t.box_xyxy, 2),
        "xyz_cam_m": _rounded(t.xyz_cam_m),
        "xyz_robot_m": _rounded(t.xyz_robot_m),
        "range_m": None if t.range_m is None else round(float(t.range_m), 4),
        "sigma_m": None if t.sigma_m is None else round(float(t.sigma_m), 4),
        "method": t.method,
        "status": t.status,
    }


def sort_nearest_first(targets: Iterable[Target]) -> list[Target]:
    """Nearest first, unknown range last (stable within equal keys)."""
    return sorted(targets, key=lambda t: (t.range_m is None, t.range_m if t.range_m is not None else 0.0))


class RateLimitedLog:
    """Logs each kind of fault at most once per ``interval_s``, counting the ones it held back."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def warn(self, kind: str, msg: str, *args) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        held = self._held.pop(kind, 0)
        self._last[kind] = now
        if held:
            log.warning(msg + " (%d more since last report)", *args, held)
        else:
            log.warning(msg, *args)


@dataclass
class LoopStats:
    """Counts of the loop: frames sent, TARGETS and HEARTBEAT packets sent, faults by kind, and
    targets whose fused methods disagreed (sent with ``FLAG_METHODS_DISAGREE``)."""

    frames: int = 0
    targets_sent: int = 0
    heartbeats_sent: int = 0
    methods_disagree: int = 0
    faults: dict[str, int] = field(default_factory=dict)

    def fault(self, kind: str) -> None:
        self.faults[kind] = self.faults.get(kind, 0) + 1  # always from the loop thread


