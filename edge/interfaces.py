"""The stages of the loop, as the loop calls them.

Each stage is a :class:`typing.Protocol`: a class implements one by having the members below, it
never needs to import this module (drivers and detectors do not). Every member is required; a
capability that only some implementations have is a member too, whose value says whether it is
there (``None`` or ``False``), so the loop asks for it instead of probing for it.

Times are ``time.monotonic_ns()`` nanoseconds unless a name says otherwise; boxes are xyxy pixels
of the original image. All stages are called from the loop's own thread, except where a member
says otherwise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from edge.types import Detections, Frame, RangeResult, Target

if TYPE_CHECKING:
    from detectors.yolo import DetectTiming
    from drivers.serial_link import LinkStats
    from drivers.source import SourceStats

__all__ = ["Detector", "Encoder", "FrameSource", "Link", "Ranger", "StagedDetector", "Tracker"]


@runtime_checkable
class FrameSource(Protocol):
    """What the loop reads frames from (a camera, a file, a folder, the simulator)."""

    name: str
    """The URL or a name for logs."""

    synchronous: bool
    """True when :meth:`read` makes the frame itself (renders or decodes it, no capture thread):
    the overlapped loop then counts the read in the time it takes to fetch a frame."""

    def open(self) -> None:
        """Start capturing; raises :class:`edge.errors.CameraError` naming the URL when it cannot."""

    def read(self, timeout_s: float) -> Optional[Frame]:
        """The newest frame not read yet, or ``None`` when none arrives within ``timeout_s``
        seconds (also once the source has ended or failed: see ``state``)."""

    def close(self) -> None:
        """Stop capturing and release the device; safe to call more than once."""

    @property
    def ended(self) -> bool:
        """True once the source will deliver no more frames (end of a file or folder): the loop
        stops. A source that reopens itself ends only with a finite source it wraps."""

    @property
    def stats(self) -> Optional[SourceStats]:
        """Frame counters (``dropped``: frames replaced by a newer one before they were read);
        ``None`` for a source that keeps none."""

    @property
    def state(self) -> str:
        """``new``, ``running``, ``ended``, ``failed`` or ``closed`` (a source that reopens
        itself also ``reconnecting``)."""

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc) -> None: ...


class Detector(Protocol):
    """Finds the objects in an image."""

    staged: bool
    """True when the detector is also a :class:`StagedDetector`: the overlapped loop then runs
    only its ``infer`` in the inference thread. False: that thread runs the whole :meth:`detect`."""

    @property
    def names(self) -> tuple[str, ...]:
        """The class names; a detection's class id indexes them."""

    def detect(self, image_bgr: np.ndarray) -> Detections:
        """The detections in one BGR image (H, W, 3) uint8, boxes in that image's pixels. The
        overlapped loop calls it from its inference thread, one call at a time."""

    @property
    def last_timing(self) -> Optional[DetectTiming]:
        """Where the last :meth:`detect` spent its time (``preprocess_ns``, ``run_ns``,
        ``postprocess_ns``); ``None`` for a detector that keeps no such split."""


class StagedDetector(Detector, Protocol):
    """A detector whose :meth:`detect` is three steps the loop may run apart (``staged`` True)."""

    def prepare_input(self, image_bgr: np.ndarray) -> tuple[object, object]:
        """``(input, letterbox)``: the network input made from the image, and what maps boxes
        back to it. Called from the loop's thread."""

    def infer(self, blob: object) -> object:
        """The raw network output for one input; called from the inference thread."""

    def decode(self, raw: object, letterbox: object) -> Detections:
        """Detections (boxes in the original image's pixels) from the raw output; called from
        the loop's thread."""


RangeMany = Callable[[np.ndarray, Optional[Frame]], list[RangeResult]]


@runtime_checkable
class Ranger(Protocol):
    """Ranges the boxes of one class. Everything but the box and its frame (camera, mount,
    object size, stereo settings) arrives in the constructor."""

    method: str
    """The ranging method's name (``known_size``, ``stereo``, ...): a failed result carries it."""

    estimate_many: Optional[RangeMany]
    """``estimate_many(boxes_xyxy (N, 4), frame) -> list[RangeResult]``, the results of all boxes
    of a frame in one call (the same as :meth:`estimate` box by box); ``None`` for a ranger that
    ranges one box at a time."""

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame]) -> RangeResult:
        """An XYZ in the camera frame (metres) and the 1-sigma uncertainty of its range, or
        ``RangeResult.fail(method, reason)``. ``frame`` is the image the box came from; ``None``
        for the methods that need only the box (those needing pixels fail without it). Raises
        :class:`edge.errors.CalibrationError` when the frame does not fit the calibration."""


class Tracker(Protocol):
    """Gives targets stable track ids across frames (and may filter their positions)."""

    def update(self, targets: Sequence[Target], t_mono_ns: int) -> list[Target]:
        """The targets to send for this frame, nearest first, with their track ids (values
        filtered or as measured, coasted tracks added, unused weak detections left out: see
        :mod:`edge.tracking`); ``t_mono_ns`` is the frame's capture time."""

    def reset(self) -> None:
        """Forget every track (a new source: earlier boxes mean nothing)."""


class Encoder(Protocol):
    """Turns targets and heartbeats into complete wire packets of one format."""

    def targets(self, seq: int, t_ms: int, targets: list[Target]) -> bytes:
        """A TARGETS packet; ``seq`` is the 16-bit packet counter, ``t_ms`` the capture time in
        ms since the loop started. Raises on a value the format cannot carry."""

    def heartbeat(self, seq: int, t_ms: int, status: int, fps: float, latency_ms: Optional[float],
                  dropped_frames: int) -> bytes:
        """A HEARTBEAT packet: status bits, the frames sent in the last second, the median
        capture-to-send latency (``None``: none measured yet) and the frames the source dropped."""


class Link(Protocol):
    """Carries packets to the MCU."""

    @property
    def is_connected(self) -> bool:
        """True while the port is open."""

    def send(self, packet: bytes, kind: str) -> None:
        """Queue one packet (``kind``: ``targets`` or ``heartbeat``); never blocks the loop."""

    def close(self) -> None:
        """Flush what it can and release the port; safe to call more than once."""

    @property
    def stats(self) -> Optional[LinkStats]:
        """Counters; the loop reads the packets lost (``dropped_full``, ``dropped_stale``,
        ``write_timeouts``, ``write_errors``). ``None`` for a link that keeps none."""
