"""Decoded packets and the rules that turn a :class:`~edge.types.Target` into wire fields.

Both wire formats (binary, in either version, and the text lines) carry the same numbers, so both share these
classes: the encoders build :class:`WireTarget` records with :func:`wire_targets`, the decoders
return :class:`TargetsPacket` / :class:`HeartbeatPacket`. Wire fields are integers in mm;
properties give SI values.

Rules (normative, see docs/protocol.md):

* **Position is all or nothing.** A target has a position on the wire only when both
  ``xyz_robot_m`` and ``range_m`` are known and finite. Otherwise x, y, z go as 0 (binary) or
  empty (text), range and sigma as unknown; ``method`` and ``flags`` still go as they are.
  A receiver must treat x/y/z as meaningless whenever range is unknown.
* **Rounding and clamping.** Values are rounded to the nearest mm. x, y, z are clamped to int16
  [-32768, 32767]; range to [0, 65534] (65535 means unknown); either clamp sets flag bit0
  (``FLAG_CLAMPED``). sigma saturates at 65534 mm without a flag.
* **Order.** Nearest first (by ``range_m``), targets without a position last, ties in input
  order; at most ``max_targets`` records, the farthest / unknown ones are cut.
* **Confidence** is ``round(conf * 255)`` after clamping conf to [0, 1].
* **track_id** 0 means untracked; ids above 65535 wrap into 1..65535 (never onto 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

from edge.ranging.registry import METHOD_CODES
from edge.types import FLAG_CLAMPED, FLAG_PREDICTED, Target

__all__ = [
    "UNKNOWN_U16",
    "STATUS_CAMERA_OK",
    "STATUS_DETECTOR_OK",
    "STATUS_LINK_OK",
    "STATUS_RANGING_CALIBRATED",
    "STATUS_NAMES",
    "WireTarget",
    "TargetsPacket",
    "HeartbeatPacket",
    "wire_targets",
    "heartbeat_fields",
]

UNKNOWN_U16 = 0xFFFF
_RANGE_MAX_MM = 0xFFFE
_I16_MIN, _I16_MAX = -32768, 32767
_TRACK_ID_MAX = 0xFFFF

# HEARTBEAT status bits.
STATUS_CAMERA_OK = 0x0001
STATUS_DETECTOR_OK = 0x0002
STATUS_LINK_OK = 0x0004
STATUS_RANGING_CALIBRATED = 0x0008
STATUS_NAMES: tuple[tuple[int, str], ...] = (
    (STATUS_CAMERA_OK, "camera"),
    (STATUS_DETECTOR_OK, "detector"),
    (STATUS_LINK_OK, "link"),
    (STATUS_RANGING_CALIBRATED, "calibrated"),
)

_METHOD_NAMES: dict[int, str] = {code: name for name, code in METHOD_CODES.items()}


@dataclass(frozen=True)
class WireTarget:
    """One target record as it is on the wire (integers, mm). ``range_mm``/``sigma_mm`` are
    ``None`` when unknown (0xFFFF in binary, an empty field in text)."""

    track_id: int
    class_id: int
    confidence_u8: int
    x_mm: int
    y_mm: int
    z_mm: int
    range_mm: Optional[int]
    sigma_mm: Optional[int]
    method_code: int
    flags: int

    @property
    def confidence(self) -> float:
        return self.confidence_u8 / 255.0

    @property
    def has_position(self) -> bool:
        return self.range_mm is not None

    @property
    def xyz_robot_m(self) -> Optional[tuple[float, float, float]]:
        """Robot-frame XYZ in metres, ``None`` when the record carries no position."""
        if self.range_mm is None:
            return None
        return (self.x_mm / 1000.0, self.y_mm / 1000.0, self.z_mm / 1000.0)

    @property
    def range_m(self) -> Optional[float]:
        return None if self.range_mm is None else self.range_mm / 1000.0

    @property
    def sigma_m(self) -> Optional[float]:
        return None if self.sigma_mm is None else self.sigma_mm / 1000.0

    @property
    def method(self) -> str:
        return _METHOD_NAMES.get(self.method_code, f"method{self.method_code}")

    @property
    def clamped(self) -> bool:
        return bool(self.flags & FLAG_CLAMPED)

    @property
    def predicted(self) -> bool:
        return bool(self.flags & FLAG_PREDICTED)


@dataclass(frozen=True)
class TargetsPacket:
    """A decoded TARGETS packet; ``targets`` nearest first."""

    seq: int
    t_ms: int
    targets: tuple[WireTarget, ...]


@dataclass(frozen=True)
class HeartbeatPacket:
    """A decoded HEARTBEAT packet. ``latency_ms`` 0xFFFF means unknown or >= 65.535 s."""

    seq: int
    t_ms: int
    status: int
    fps_x10: int
    latency_ms: int
    dropped_frames: int

    @property
    def fps(self) -> float:
        return self.fps_x10 / 10.0

    @property
    def status_names(self) -> tuple[str, ...]:
        return tuple(name for bit, name in STATUS_NAMES if self.status & bit)


def _finite(value: Optional[float]) -> bool:
    return value is not None and math.isfinite(value)


def _clamp(value: int, lo: int, hi: int) -> tuple[int, bool]:
    if value < lo:
        return lo, True
    if value > hi:
        return hi, True
    return value, False


def _to_wire(index: int, t: Target) -> WireTarget:
    where = f"target {index} (class {t.class_name!r})"
    if not 0 <= int(t.class_id) <= 0xFF:
        raise ValueError(f"{where}: class_id {t.class_id} does not fit in u8 (0..255)")
    if t.method not in METHOD_CODES:
        raise ValueError(f"{where}: unknown method {t.method!r}; known: {sorted(METHOD_CODES)}")
    if not 0 <= int(t.flags) <= 0xFF:
        raise ValueError(f"{where}: flags {t.flags} do not fit in u8")
    track_id = int(t.track_id)
    if track_id < 0:
        raise ValueError(f"{where}: track_id {track_id} is negative")
    if track_id > _TRACK_ID_MAX:
        track_id = (track_id - 1) % _TRACK_ID_MAX + 1
    conf = float(t.confidence)
    if math.isnan(conf):
        raise ValueError(f"{where}: confidence is NaN")
    conf_u8 = round(min(max(conf, 0.0), 1.0) * 255)
    flags = int(t.flags)

    xyz = t.xyz_robot_m
    positioned = (
        xyz is not None and len(xyz) == 3 and all(_finite(v) for v in xyz) and _finite(t.range_m)
    )
    if positioned:
        if t.range_m < 0:
            raise ValueError(f"{where}: range_m {t.range_m} is negative")
        x_mm, cx = _clamp(round(xyz[0] * 1000.0), _I16_MIN, _I16_MAX)
        y_mm, cy = _clamp(round(xyz[1] * 1000.0), _I16_MIN, _I16_MAX)
        z_mm, cz = _clamp(round(xyz[2] * 1000.0), _I16_MIN, _I16_MAX)
        range_mm, cr = _clamp(round(t.range_m * 1000.0), 0, _RANGE_MAX_MM)
        if cx or cy or cz or cr:
            flags |= FLAG_CLAMPED
        sigma_mm: Optional[int] = None
        if _finite(t.sigma_m):
            if t.sigma_m < 0:
                raise ValueError(f"{where}: sigma_m {t.sigma_m} is negative")
            sigma_mm = min(round(t.sigma_m * 1000.0), _RANGE_MAX_MM)
        return WireTarget(track_id, int(t.class_id), conf_u8, x_mm, y_mm, z_mm, range_mm,
                          sigma_mm, METHOD_CODES[t.method], flags)
    return WireTarget(track_id, int(t.class_id), conf_u8, 0, 0, 0, None, None,
                      METHOD_CODES[t.method], flags)


def wire_targets(targets: Sequence[Target], max_targets: int = 8) -> tuple[WireTarget, ...]:
    """Apply the ordering, truncation, rounding and clamping rules; return the wire records.

    Raises ``ValueError`` naming the target for values no rule can carry (NaN confidence,
    negative range, class_id over 255, an unknown method name).
    """
    if not 0 <= int(max_targets) <= 255:
        raise ValueError(f"max_targets {max_targets} is not between 0 and 255")
    records = [_to_wire(i, t) for i, t in enumerate(targets)]
    order = sorted(
        range(len(records)),
        key=lambda i: (0, float(targets[i].range_m)) if records[i].has_position else (1, 0.0),
    )
    return tuple(records[i] for i in order[: int(max_targets)])


def heartbeat_fields(
    status_bits: int, fps: Optional[float], latency_ms: Optional[float], dropped_frames: int
) -> tuple[int, int, int, int]:
    """``(status, fps_x10, latency_ms, dropped)`` as u16: fps and latency saturate at 65535
    (unknown fps goes as 0, unknown latency as 65535), dropped frames wrap."""
    status = int(status_bits)
    if not 0 <= status <= 0xFFFF:
        raise ValueError(f"heartbeat status bits {status_bits:#x} do not fit in u16")
    fps_x10 = 0 if not _finite(fps) else min(max(round(fps * 10.0), 0), 0xFFFF)
    latency = 0xFFFF if not _finite(latency_ms) else min(max(round(latency_ms), 0), 0xFFFF)
    return status, fps_x10, latency, int(dropped_frames) & 0xFFFF
