"""Between the loop and the preview's viewers: the loop hands over each frame (a reference to its
image and its result, newest wins, nothing copied or drawn on the loop's thread); an encoder
thread draws the annotations and encodes a JPEG at most ``max_fps`` times a second, and only
while someone is watching; every viewer takes the newest JPEG when it is ready for one, so a slow
viewer misses frames and never holds up the encoder, the other viewers or the loop.

The loop's thread also takes a snapshot of the loop's state (fps, latency, counters, stage
timings, the heartbeat's status bits) a few times a second, since the pipeline's counters are
kept by that thread alone; the server's threads read the snapshot, a plain dict replaced whole.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable, Optional

import numpy as np

from edge.annotate import annotate
from edge.lazy import cv2 as _cv2
from edge.protocol.packets import STATUS_NAMES
from edge.results import FrameResult, RateLimitedLog, target_to_json
from edge.types import Frame

log = logging.getLogger(__name__)

#: Seconds between two snapshots of the loop's state (taken on the loop's thread), and between
#: two summaries of its stage timings in them (a millisecond's work: medians of the windows).
STATUS_INTERVAL_S = 0.25
STAGES_INTERVAL_S = 1.0


def _num(v: Optional[float], nd: int = 2) -> Optional[float]:
    """A finite number rounded, else None (the status is strict JSON: no NaN)."""
    if v is None:
        return None
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def status_names(bits: int) -> dict[str, bool]:
    """The heartbeat's status bits by name: ``{"camera": True, "detector": True, ...}``."""
    return {name: bool(bits & bit) for bit, name in STATUS_NAMES}


def stage_summary(pipeline) -> dict:
    """Median and p90 of every stage's timing window, in ms."""
    stages = {}
    for name in pipeline.times.names():
        s = pipeline.times.summary(name)
        stages[name] = {"median_ms": _num(s.median_ms, 3), "p90_ms": _num(s.p90_ms, 3)}
    return stages


def loop_snapshot(pipeline, now_ns: int, stages: Optional[dict] = None) -> dict:
    """The loop's state as the heartbeat reports it, and its counters and stage timings
    (``stages``: a :func:`stage_summary` made before, None: made now). Call it on the loop's
    thread (it reads the pipeline's rolling windows)."""
    bits = pipeline.status_bits(now_ns)
    stats = pipeline.stats
    if stages is None:
        stages = stage_summary(pipeline)
    link_stats = getattr(pipeline.link, "stats", None)
    link = {"connected": bool(pipeline.link.is_connected)}
    if link_stats is not None:
        for key in ("sent", "dropped_full", "dropped_stale", "write_timeouts", "write_errors", "reconnects"):
            if hasattr(link_stats, key):
                link[key] = int(getattr(link_stats, key))
    return {
        "status_bits": bits,
        "status": status_names(bits),
        "fps": _num(pipeline.fps(now_ns), 1),
        "latency_ms": _num(pipeline.latency_ms(now_ns), 1),
        "frames": int(stats.frames),
        "heartbeats_sent": int(stats.heartbeats_sent),
        "camera_drops": int(pipeline.dropped_frames()),
        "methods_disagree": int(stats.methods_disagree),
        "faults": dict(stats.faults),
        "link": link,
        "camera_up": getattr(pipeline.source, "is_up", True) is not False,
        "stages": stages,
    }


def status_line(snapshot: dict) -> str:
    """What the annotated frame's footer says about the loop: ``camera ok  link down``."""
    state = snapshot.get("status", {})
    return "  ".join(f"{name} {'ok' if state.get(name) else 'down'}" for name in ("camera", "link"))


class PreviewHub:
    """Takes the loop's frames (:meth:`sink`, a :attr:`edge.pipeline.Pipeline.sinks` entry) and
    makes the JPEGs and the status the server hands out. :meth:`start` starts the encoder
    thread, :meth:`close` ends it."""

    def __init__(self, pipeline, *, max_fps: float = 10.0, jpeg_quality: int = 80,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.pipeline = pipeline
        self.period_s = 1.0 / float(max_fps)
        self.jpeg_quality = int(jpeg_quality)
        self._clock = clock_ns
        self._latest: Optional[tuple[np.ndarray, FrameResult, int]] = None  # (image, result, handed at ns)
        self._new = threading.Event()  # a frame came, or a viewer arrived
        self._cond = threading.Condition()  # guards the JPEG, its number and the viewer count
        self._jpeg: Optional[bytes] = None
        self._jpeg_seq = 0
        self._viewers = 0
        self._closed = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._next_status_ns = 0
        self._next_stages_ns = 0
        self._faultlog = RateLimitedLog()
        self.snapshot: dict = {}
        self.frames_handed = 0
        self.jpegs_encoded = 0
        self.encode_errors = 0
        self.encode_cpu_s = 0.0  # CPU time the encoder thread spent drawing and encoding

    # ----- the loop's side -----------------------------------------------------------------------
    def sink(self, frame: Frame, result: FrameResult) -> None:
        """Hand over one frame (loop thread): a reference and a flag, and now and then the
        loop's snapshot."""
        now = self._clock()
        self._latest = (frame.image, result, now)
        self.frames_handed += 1
        if now >= self._next_status_ns:
            self._next_status_ns = now + int(STATUS_INTERVAL_S * 1e9)
            stages = None
            if now < self._next_stages_ns:
                stages = self.snapshot.get("stages")
            else:
                self._next_stages_ns = now + int(STAGES_INTERVAL_S * 1e9)
            self.snapshot = loop_snapshot(self.pipeline, now, stages)
        if self._viewers:
            self._new.set()

    # ----- the encoder thread --------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._encode_loop, name="edge-preview-encode", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closed.set()
        self._new.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def _encode_loop(self) -> None:
        next_s = 0.0
        while not self._closed.is_set():
            if not self._new.wait(0.5):
                continue
            rest = next_s - time.monotonic()
            if rest > 0 and self._closed.wait(rest):  # max_fps: the newest frame after the rest
                return
            self._new.clear()
            latest = self._latest
            if latest is None or not self._viewers:
                continue
            next_s = time.monotonic() + self.period_s
            cpu0 = time.thread_time()
            try:
                jpeg = self.encode(latest[0], latest[1])
            except Exception as exc:  # one bad frame never ends the preview
                self.encode_errors += 1
                self._faultlog.warn("preview", "preview: frame %d not encoded: %r", latest[1].frame_seq, exc)
                continue
            finally:
                self.encode_cpu_s += time.thread_time() - cpu0
            with self._cond:
                self._jpeg = jpeg
                self._jpeg_seq += 1
                self.jpegs_encoded += 1
                self._cond.notify_all()

    def encode(self, image: np.ndarray, result: FrameResult) -> bytes:
        """The annotated JPEG of one frame."""
        cv2 = _cv2()
        snap = self._live(self.snapshot)
        drawn = annotate(image, result.targets, fps=snap.get("fps"), status=status_line(snap) or None)
        ok, buf = cv2.imencode(".jpg", drawn, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError("cv2.imencode returned no JPEG")
        return buf.tobytes()

    # ----- the viewers' side (server threads) ----------------------------------------------------
    def add_viewer(self) -> None:
        with self._cond:
            self._viewers += 1
        self._new.set()  # the frame handed last is encoded at once for a new viewer

    def remove_viewer(self) -> None:
        with self._cond:
            self._viewers = max(0, self._viewers - 1)

    @property
    def viewers(self) -> int:
        return self._viewers

    @property
    def jpeg_seq(self) -> int:
        """The number of the newest JPEG (0: none yet); :meth:`next_jpeg` after it waits for a
        new one."""
        return self._jpeg_seq

    def next_jpeg(self, after: int, timeout_s: float) -> tuple[Optional[bytes], int]:
        """The newest JPEG once its number is above ``after`` (``(None, after)`` after
        ``timeout_s``, or when the hub closes): ``(jpeg, number)``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._jpeg_seq <= after and not self._closed.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    return None, after
                self._cond.wait(left)
            if self._jpeg_seq <= after:
                return None, after
            return self._jpeg, self._jpeg_seq

    def _live(self, snapshot: dict) -> dict:
        """A copy of ``snapshot`` with the heartbeat's status bits as of now (safe from this
        thread: the capture watch they read locks), not as of the last frame: a camera lost since
        then shows as down."""
        out = dict(snapshot)
        try:
            bits = int(self.pipeline.status_bits(self._clock()))
            out["status_bits"], out["status"] = bits, status_names(bits)
        except Exception:  # noqa: BLE001 - the snapshot's bits stand
            log.debug("live status bits unavailable", exc_info=True)
        return out

    def status(self) -> dict:
        """The status the server sends as JSON: the loop's snapshot, the last frame and its
        targets, and the preview's own counters (strict-JSON values only)."""
        out = self._live(self.snapshot)
        latest = self._latest
        if latest is not None:
            _, result, handed_ns = latest
            out["last_frame"] = {
                "seq": result.seq, "frame_seq": result.frame_seq, "t_ms": result.t_ms, "source": result.source,
                "age_s": _num((self._clock() - handed_ns) / 1e9, 3),
                "targets": [target_to_json(t) for t in result.targets],
            }
        else:
            out["last_frame"] = None
        out["preview"] = {"viewers": self._viewers, "frames_handed": self.frames_handed,
                          "jpegs_encoded": self.jpegs_encoded, "encode_errors": self.encode_errors,
                          "encode_cpu_ms_per_jpeg": _num(1e3 * self.encode_cpu_s / self.jpegs_encoded, 2)
                          if self.jpegs_encoded else None,
                          "max_fps": _num(1.0 / self.period_s, 2), "jpeg_quality": self.jpeg_quality}
        return out
