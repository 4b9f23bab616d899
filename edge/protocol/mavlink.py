"""MAVLink 2 wire format (``link.protocol: mavlink``), encoded with pymavlink's ``common`` dialect.

For an autopilot (ArduPilot, PX4) instead of our own MCU firmware; docs/protocol.md, "MAVLink",
is the reference. Per processed frame the encoder sends ``OBSTACLE_DISTANCE`` (72 sectors over the
camera's horizontal view, body frame FRD) and ``DISTANCE_SENSOR`` (the nearest target, facing
the camera's way: forward for a camera looking ahead; ``link.mavlink.distance_sensor: false``
leaves it out); on the heartbeat schedule a ``HEARTBEAT`` (onboard controller, ``MAV_STATE_CRITICAL``
while the camera or the detector is down). Messages carry the encoder's own 8-bit MAVLink
sequence number; the loop's 16-bit seq is not sent.

Angles: the robot frame is REP-103 (x forward, y left, z up), MAVLink's body frame is FRD
(x forward, y right, z down) and its sector angles run clockwise from forward, so a robot-frame
point (x, y) lies at ``-atan2(y, x)`` (in degrees) in FRD. Distances are horizontal
(``hypot(x, y)`` from the robot frame's origin) in centimetres.

pymavlink is an optional dependency (``pip install 'edgerange[mavlink]'``), imported when a
MAVLink encoder or decoder is first made.
"""

from __future__ import annotations

import functools
import importlib
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.errors import ConfigError
from edge.protocol.packets import STATUS_CAMERA_OK, STATUS_DETECTOR_OK
from edge.types import Target

__all__ = [
    "SECTORS",
    "UINT16_MAX",
    "AutopilotLink",
    "AutopilotWatch",
    "MavlinkDecoder",
    "MavlinkEncoder",
    "SectorLayout",
    "describe",
    "encode_heartbeat",
    "encode_targets",
    "encoder_from_config",
    "frd_angle_deg",
    "obstacle_distances",
]

SECTORS = 72  # OBSTACLE_DISTANCE's fixed array length
UINT16_MAX = 0xFFFF
DEFAULT_COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
AUTOPILOT_TIMEOUT_S = 3.0  # an autopilot heartbeat older than this: "lost"

log = logging.getLogger(__name__)


def dialect() -> Any:
    """pymavlink's generated MAVLink 2 ``common`` module; ConfigError (exit 2) when missing."""
    try:
        common = importlib.import_module("pymavlink.dialects.v20.common")
    except ImportError as exc:
        raise ConfigError(
            "link.protocol mavlink needs pymavlink: pip install 'edgerange[mavlink]' (or pip install pymavlink)"
        ) from exc
    return common


def frd_angle_deg(x_m: float, y_m: float) -> float:
    """The FRD bearing (degrees, clockwise from forward) of a REP-103 robot-frame point."""
    return -math.degrees(math.atan2(y_m, x_m))


def _wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class SectorLayout:
    """Where the 72 elements of OBSTACLE_DISTANCE point: element ``i`` is centred at
    ``angle_offset_deg + i * increment_deg`` (FRD) and spans ``increment_deg`` around that.
    ``fov_deg`` is the camera's horizontal view (left, right) in FRD degrees, None when unknown."""

    angle_offset_deg: float
    increment_deg: float
    fov_deg: Optional[tuple[float, float]]

    @classmethod
    def for_view(cls, fov_deg: Optional[tuple[float, float]], sector_deg: Optional[float]) -> "SectorLayout":
        """Sectors of ``sector_deg`` centred on the view (None: the 72 sectors tile the view
        exactly); without a known view, 5° sectors around the whole circle from -177.5°."""
        if fov_deg is None:
            inc = 5.0 if sector_deg is None else float(sector_deg)
            return cls(-180.0 + inc / 2.0, inc, None)
        left, right = fov_deg
        inc = (right - left) / SECTORS if sector_deg is None else float(sector_deg)
        centre = (left + right) / 2.0
        return cls(centre - (SECTORS - 1) / 2.0 * inc, inc, (left, right))

    def centre_deg(self, i: int) -> float:
        return self.angle_offset_deg + i * self.increment_deg

    def index(self, angle_deg: float) -> int:
        """The element whose span holds ``angle_deg``; an angle beyond both ends of the array
        goes to the nearer end (a target the camera saw lies at the edge of its view)."""
        rel = (angle_deg - self.angle_offset_deg + self.increment_deg / 2.0) % 360.0
        i = int(math.floor(rel / self.increment_deg))
        if 0 <= i < SECTORS:
            return i
        over = _wrap180(angle_deg - self.centre_deg(SECTORS - 1))
        under = _wrap180(self.centre_deg(0) - angle_deg)
        return SECTORS - 1 if abs(over) < abs(under) else 0

    def seen(self) -> list[bool]:
        """Whether each element's centre lies inside the camera's view."""
        return list(self._seen)

    @functools.cached_property
    def _seen(self) -> tuple[bool, ...]:
        if self.fov_deg is None:
            return (False,) * SECTORS
        left, right = self.fov_deg
        return tuple(left - 1e-9 <= self.centre_deg(i) <= right + 1e-9 for i in range(SECTORS))


def camera_view_deg(camera: Optional[CameraModel], mount: MountPose) -> Optional[tuple[float, float]]:
    """The FRD bearings (left, right) of the rays through the left and right image edges at the
    principal point's row, turned into the robot frame by the mount; None without a camera.
    ``left`` is in [-180, 180) and ``right`` = left + the view's width, so a camera looking
    backwards has, e.g., (135, 225): the view never wraps inside the pair."""
    if camera is None:
        return None
    w, _ = camera.image_size_wh
    a, b = _pixel_bearings(camera, mount, np.array([[-0.5, camera.cy], [w - 0.5, camera.cy]]))
    width = (b - a) % 360.0  # the image's right edge lies clockwise of its left edge ...
    if width > 180.0:  # ... unless the camera is mounted upside down
        a, width = b, (a - b) % 360.0
    left = _wrap180(a)
    return (left, left + width)


def _pixel_bearings(camera: CameraModel, mount: MountPose, uv: np.ndarray) -> list[float]:
    rays = camera.pixel_to_ray(uv) @ mount.R_robot_cam.T
    return [frd_angle_deg(x, y) for x, y, _ in rays.tolist()]


def _cm(m: float) -> int:
    return int(round(m * 100.0))


def obstacle_distances(targets: Sequence[Target], layout: SectorLayout, min_cm: int, max_cm: int,
                       camera: Optional[CameraModel] = None, mount: Optional[MountPose] = None) -> list[int]:
    """The 72 distances (cm) of one frame: each element the nearest ranged target's horizontal
    distance in its span (clamped up to ``min_cm``; beyond ``max_cm`` it counts as nothing),
    ``max_cm + 1`` where the camera sees and nothing is there, UINT16_MAX outside the view and
    where a target without a range covers the element (its box, through ``camera``)."""
    out = [max_cm + 1 if s else UINT16_MAX for s in layout.seen()]
    unranged = [t.box_xyxy for t in targets if (t.xyz_robot_m is None or t.range_m is None) and t.box_xyxy is not None]
    if unranged and camera is not None and mount is not None:
        # Both ends of each box at its middle row, all boxes in one call.
        uv = np.array([[(x1, (y1 + y2) / 2.0), (x2, (y1 + y2) / 2.0)] for x1, y1, x2, y2 in unranged]).reshape(-1, 2)
        ends = _pixel_bearings(camera, mount, uv)
        for a, b in zip(ends[0::2], ends[1::2]):
            if not (math.isfinite(a) and math.isfinite(b)):
                continue  # a box end outside the lens model's valid area
            lo, hi = sorted((layout.index(a), layout.index(b)))
            for i in range(lo, hi + 1):
                out[i] = UINT16_MAX  # something is there, its distance unknown: never "empty"
    nearest: dict[int, int] = {}
    for t in targets:
        if t.xyz_robot_m is None or t.range_m is None:
            continue
        x, y = t.xyz_robot_m[0], t.xyz_robot_m[1]
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        d = _cm(math.hypot(x, y))
        if d > max_cm:
            continue
        i = layout.index(frd_angle_deg(x, y))
        nearest[i] = min(nearest.get(i, UINT16_MAX), max(d, min_cm))
    for i, d in nearest.items():
        out[i] = d
    return out


def _nearest(targets: Sequence[Target]) -> Optional[Target]:
    ranged = [t for t in targets if t.range_m is not None and t.xyz_robot_m is not None]
    return min(ranged, key=lambda t: t.range_m) if ranged else None


class MavlinkEncoder:
    """The loop's Encoder for MAVLink 2: :meth:`targets` gives OBSTACLE_DISTANCE +
    DISTANCE_SENSOR for one frame, :meth:`heartbeat` a HEARTBEAT. ``t_ms`` (the frame's capture
    time in ms since the loop started) is the messages' ``time_usec`` / ``time_boot_ms``."""

    def __init__(self, system_id: int = 1, component_id: int = DEFAULT_COMPONENT_ID, *,
                 sector_deg: Optional[float] = None, min_distance_m: float = 0.2, max_distance_m: float = 10.0,
                 camera: Optional[CameraModel] = None, mount: Optional[MountPose] = None,
                 max_targets: int = 8, distance_sensor: bool = True) -> None:
        self.m = dialect()
        self.mav = self.m.MAVLink(None, srcSystem=int(system_id), srcComponent=int(component_id))
        self.mount = mount if mount is not None else MountPose()
        self.camera = camera
        self.layout = SectorLayout.for_view(camera_view_deg(camera, self.mount), sector_deg)
        self.min_cm = _cm(min_distance_m)
        self.max_cm = _cm(max_distance_m)
        self.max_targets = max_targets  # the binary formats' cap; every target counts here
        self.distance_sensor = bool(distance_sensor)
        fov = self.layout.fov_deg
        self.hfov_rad = math.radians(fov[1] - fov[0]) if fov is not None else 0.0
        # DISTANCE_SENSOR's direction: MAV_SENSOR_ROTATION_YAW_<45 k> (k = 0: NONE, forward) nearest
        # the view's centre, clockwise like FRD.
        self.orientation = int(round((fov[0] + fov[1]) / 2.0 / 45.0)) % 8 if fov is not None else 0

    @classmethod
    def from_config(cls, link: Any, camera: Optional[CameraModel], mount: Optional[MountPose]) -> "MavlinkEncoder":
        """The encoder of a validated ``link`` section (its ``mavlink`` settings)."""
        c = link.mavlink
        return cls(c.system_id, c.component_id, sector_deg=c.sector_deg, min_distance_m=c.min_distance_m,
                   max_distance_m=c.max_distance_m, camera=camera, mount=mount, max_targets=link.max_targets,
                   distance_sensor=c.distance_sensor)

    def _pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def targets(self, seq: int, t_ms: int, targets: Sequence[Target]) -> bytes:
        m = self.m
        distances = obstacle_distances(targets, self.layout, self.min_cm, self.max_cm, self.camera, self.mount)
        obstacle = m.MAVLink_obstacle_distance_message(
            int(t_ms) * 1000, m.MAV_DISTANCE_SENSOR_UNKNOWN, distances, 0, self.min_cm, self.max_cm,
            float(self.layout.increment_deg), float(self.layout.angle_offset_deg), m.MAV_FRAME_BODY_FRD)
        if not self.distance_sensor:
            return self._pack(obstacle)
        return self._pack(obstacle) + self._pack(self._distance_sensor(t_ms, _nearest(targets)))

    def _distance_sensor(self, t_ms: int, t: Optional[Target]) -> Any:
        m = self.m
        if t is None:
            current, covariance, quality = self.max_cm + 1, 255, 0  # nothing within max_distance
        else:
            current = min(max(_cm(t.range_m), self.min_cm), self.max_cm + 1)
            covariance = 255 if t.sigma_m is None else min(254, int(round((t.sigma_m * 100.0) ** 2)))
            quality = max(2, min(100, int(round(100.0 * t.confidence))))  # 1 would mean "invalid"
        return m.MAVLink_distance_sensor_message(
            int(t_ms) & 0xFFFFFFFF, self.min_cm, self.max_cm, current, m.MAV_DISTANCE_SENSOR_UNKNOWN, 0,
            self.orientation, covariance, self.hfov_rad, 0.0, (0.0, 0.0, 0.0, 0.0), quality)

    def heartbeat(self, seq: int, t_ms: int, status: int, fps: float, latency_ms: Optional[float],
                  dropped_frames: int) -> bytes:
        m = self.m
        ok = STATUS_CAMERA_OK | STATUS_DETECTOR_OK
        state = m.MAV_STATE_ACTIVE if status & ok == ok else m.MAV_STATE_CRITICAL
        return self._pack(m.MAVLink_heartbeat_message(
            m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, state, 3))


def encoder_from_config(link: Any, camera: Optional[CameraModel], mount: Optional[MountPose]) -> MavlinkEncoder:
    """The loop's encoder of a validated ``link`` section (the registry's ``encoder_factory``)."""
    return MavlinkEncoder.from_config(link, camera, mount)


_DEFAULT: dict[str, MavlinkEncoder] = {}


def _default_encoder() -> MavlinkEncoder:
    enc = _DEFAULT.get("encoder")
    if enc is None:
        enc = _DEFAULT["encoder"] = MavlinkEncoder()
    return enc


def encode_targets(seq: int, t_ms: int, targets: Sequence[Target], max_targets: int = 8) -> bytes:
    """OBSTACLE_DISTANCE + DISTANCE_SENSOR with the default settings and no known camera view
    (the registry's plain encoder; ``edge run`` builds a :class:`MavlinkEncoder` from the config)."""
    return _default_encoder().targets(seq, t_ms, targets)


def encode_heartbeat(seq: int, t_ms: int, status_bits: int, fps: Optional[float], latency_ms: Optional[float],
                     dropped_frames: int) -> bytes:
    """A HEARTBEAT with the default system and component ids."""
    return _default_encoder().heartbeat(seq, t_ms, status_bits, fps or 0.0, latency_ms, dropped_frames)


# ----- receiving -------------------------------------------------------------------------------
class MavlinkDecoder:
    """A stream decoder for MAVLink 1 and 2: bytes in, pymavlink messages out. Bad CRCs
    (``crc_errors``) and other undecodable frames (``format_errors``) are counted and dropped;
    bytes before a frame start are skipped. Every byte fed is counted once, as in
    :class:`~edge.protocol.framing.StreamDecoder`: ``bytes_decoded`` (the messages),
    ``bytes_discarded`` (skipped bytes and dropped frames), ``bytes_pending`` (a frame not
    complete yet); ``bytes_idle`` is always 0 (MAVLink has no empty frames)."""

    def __init__(self) -> None:
        self.m = dialect()
        self.mav = self.m.MAVLink(None)
        self.mav.robust_parsing = True
        self.packets = 0
        self.crc_errors = 0
        self.format_errors = 0
        self.bytes_decoded = 0
        self.bytes_discarded = 0
        self.bytes_idle = 0

    @property
    def errors(self) -> int:
        return self.crc_errors + self.format_errors

    @property
    def bytes_pending(self) -> int:
        return self.mav.buf_len()

    def feed(self, data: bytes) -> list[Any]:
        out = []
        for msg in self.mav.parse_buffer(bytes(data)) or []:
            if msg.get_type() == "BAD_DATA":
                reason = str(getattr(msg, "reason", "")).lower()
                self.bytes_discarded += len(msg.get_msgbuf())
                if "prefix" in reason:
                    pass
                elif "crc" in reason:
                    self.crc_errors += 1
                else:
                    self.format_errors += 1
                continue
            self.packets += 1
            self.bytes_decoded += len(msg.get_msgbuf())
            out.append(msg)
        return out


def describe(msg: Any) -> str:
    """One line for one MAVLink message (``edge monitor --protocol mavlink``)."""
    head = f"{msg.get_type()} sys={msg.get_srcSystem()} comp={msg.get_srcComponent()} seq={msg.get_seq()}"
    kind = msg.get_type()
    if kind == "OBSTACLE_DISTANCE":
        d = list(msg.distances)
        hits = [(i, v) for i, v in enumerate(d) if v <= msg.max_distance]
        near = " ".join(f"[{i}]{v}" for i, v in hits) or "none"
        return (f"{head} t={msg.time_usec}us offset={msg.angle_offset:.2f}° inc={msg.increment_f:.3f}° "
                f"empty={sum(v == msg.max_distance + 1 for v in d)} unknown={d.count(UINT16_MAX)} obstacles(cm)={near}")
    if kind == "DISTANCE_SENSOR":
        return (f"{head} t={msg.time_boot_ms}ms distance={msg.current_distance}cm "
                f"range=[{msg.min_distance},{msg.max_distance}] covariance={msg.covariance} quality={msg.signal_quality}")
    if kind == "HEARTBEAT":
        return (f"{head} type={msg.type} autopilot={msg.autopilot} status={msg.system_status}")
    return head


class AutopilotWatch:
    """Reads what the far end sends and remembers when an autopilot's HEARTBEAT (one whose
    ``autopilot`` is not MAV_AUTOPILOT_INVALID) last arrived. Nothing else is acted on."""

    def __init__(self, timeout_s: float = AUTOPILOT_TIMEOUT_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.decoder = MavlinkDecoder()
        self.timeout_s = float(timeout_s)
        self._clock = clock
        self.last_seen_s: Optional[float] = None
        self.system_id: Optional[int] = None

    def feed(self, data: bytes) -> None:
        for msg in self.decoder.feed(data):
            if msg.get_type() == "HEARTBEAT" and msg.autopilot != self.decoder.m.MAV_AUTOPILOT_INVALID:
                self.last_seen_s = self._clock()
                self.system_id = msg.get_srcSystem()

    @property
    def state(self) -> str:
        """``seen`` (a heartbeat within ``timeout_s``), ``lost`` (one came, none since) or
        ``never``."""
        if self.last_seen_s is None:
            return "never"
        return "seen" if self._clock() - self.last_seen_s <= self.timeout_s else "lost"


class AutopilotLink:
    """A link (with ``read``) whose incoming bytes a thread feeds to an :class:`AutopilotWatch`;
    sending, stats and closing are the wrapped link's. ``autopilot`` is the watch's state."""

    def __init__(self, link: Any, watch: Optional[AutopilotWatch] = None) -> None:
        self.link = link
        self.watch = watch if watch is not None else AutopilotWatch()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="mavlink-input", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.link.read(4096, 0.2)
                if data:
                    self.watch.feed(data)
            except Exception:  # noqa: BLE001 - a dying reader would leave the autopilot "lost" for good
                log.debug("mavlink input: read failed", exc_info=True)
                self._stop.wait(0.2)

    @property
    def autopilot(self) -> str:
        return self.watch.state

    @property
    def is_connected(self) -> bool:
        return self.link.is_connected

    @property
    def stats(self) -> Any:
        return self.link.stats

    def send(self, packet: bytes, kind: str = "targets") -> None:
        self.link.send(packet, kind)

    def flush(self, timeout_s: float) -> bool:
        return self.link.flush(timeout_s)

    def wait_connected(self, timeout_s: float) -> bool:
        return self.link.wait_connected(timeout_s)

    def close(self, drain_s: float = 0.5) -> None:
        """Stop reading, then close the wrapped link (after up to ``drain_s`` of writing what is
        queued). Idempotent."""
        self._stop.set()
        self.link.close(drain_s=drain_s)
        self._thread.join(1.0)
