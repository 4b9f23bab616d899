"""The test doubles shared by the test files: a recording link, a camera rig and a list of frames
as sources, a scripted detector, a fake clock, ``wait_for`` and a detections builder.

They stand in for the stages the loop, the service and the reconnecting source are built from,
so a test drives the real code with inputs it chooses and reads what came out. Import them as
``from tests.fakes import ...`` (run pytest as ``python -m pytest`` from the repository root)."""

from __future__ import annotations

import threading
import time
from typing import Callable, NamedTuple, Sequence

import numpy as np

from drivers.source import SourceStats
from edge.errors import CameraError
from edge.types import Detections, Frame, RangeResult

NAMES = ("tomato", "label", "box")


def wait_for(cond: Callable[[], object], timeout_s: float = 3.0, step_s: float = 0.01) -> bool:
    """Polls ``cond`` until it holds or ``timeout_s`` has passed; whether it held at the end."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return bool(cond())


def dets(boxes, classes, conf=0.9, names: Sequence[str] = NAMES, shift: float = 0.0) -> Detections:
    """Detections from plain lists: ``boxes`` xyxy, ``classes`` indices into ``names``, ``conf`` one
    score for all or one per box. ``shift`` is subtracted from every coordinate: 0.5 turns boxes
    drawn as annotation files draw them (pixel edges) into boxes as a detector gives them (pixel
    centres), so a detection equal to an annotation is a perfect hit."""
    xyxy = np.array(boxes, np.float32).reshape(-1, 4) - np.float32(shift)
    scores = np.broadcast_to(np.asarray(conf, np.float32), (len(xyxy),)).copy()
    return Detections(xyxy, scores, np.array(classes, np.int32).reshape(-1), tuple(names))


class FakeClock:
    """A monotonic nanosecond clock that moves only when told (``clock_ns=`` of the pipeline)."""

    def __init__(self, t_ns: int = 10_000_000_000) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns

    def advance_ms(self, ms: float) -> None:
        self.t_ns += int(ms * 1e6)


def frame(seq: int, t_ns: int, shape=(48, 64, 3), source: str = "list://") -> Frame:
    """A black frame with the given sequence number and capture time."""
    return Frame(np.zeros(shape, np.uint8), t_ns, seq, source=source)


class ScriptedDetector:
    """A detector that answers from a script, one item per ``detect`` call: Detections are
    returned, an exception is raised. Once the script is used up ``then`` is returned on every
    call (IndexError when ``then`` is None). ``raise_on`` holds call numbers (from 1) that raise
    ValueError whatever the script says. ``mode`` switches it while a loop runs: ``"raise"``
    raises RuntimeError, ``"hang"`` blocks the call until ``release`` is set."""

    staged, last_timing = False, None  # one detect() call, no timing split

    def __init__(self, script=(), names: Sequence[str] = NAMES, then: Detections | None = None,
                 raise_on: Sequence[int] = ()) -> None:
        self.names = tuple(names)
        self.script = list(script)
        self.then = then
        self.raise_on = set(raise_on)
        self.mode = "ok"
        self.release = threading.Event()
        self.calls = 0

    @classmethod
    def from_outputs(cls, outputs, names: Sequence[str] = NAMES, shift: float = 0.0) -> "ScriptedDetector":
        """A script of ``(xyxy, conf, cls)`` outputs, one per call, built with :func:`dets`."""
        return cls([dets(xyxy, classes, conf, names, shift) for xyxy, conf, classes in outputs], names)

    def detect(self, image):
        self.calls += 1
        if self.mode == "raise":
            raise RuntimeError("inference failed")
        if self.mode == "hang":
            self.release.wait(5.0)
        if self.calls in self.raise_on:
            raise ValueError(f"bad tensor on call {self.calls}")
        if self.script:
            item = self.script.pop(0)
        elif self.then is not None:
            item = self.then
        else:
            raise IndexError("the detector's script is used up")
        if isinstance(item, BaseException):
            raise item
        return item


class FixedRanger:
    """A known_size ranger with the answer per box, looked up by the box's x1; a box it has no
    answer for raises ZeroDivisionError (a ranging fault)."""

    method = "known_size"
    estimate_many = None  # one box at a time

    def __init__(self, xyz_by_x1: dict) -> None:
        self.xyz_by_x1 = xyz_by_x1

    def estimate(self, box, frame):
        xyz = self.xyz_by_x1.get(float(box[0]))
        if xyz is None:
            raise ZeroDivisionError("boom")
        return RangeResult("known_size", "ok", xyz, 0.01)


class ListSource:
    """Frames from a list, one per read; ``ended`` after the last. With a ``clock`` every read
    advances it by ``step_ms`` (the time a camera takes to deliver the next frame)."""

    synchronous, stats = False, None  # frames made beforehand, no counters

    def __init__(self, frames, clock: FakeClock | None = None, step_ms: float = 33.0) -> None:
        self.frames = list(frames)
        self.clock = clock
        self.step_ms = step_ms
        self.ended = False
        self.name = "list://"

    def read(self, timeout_s):
        if self.clock is not None:
            self.clock.advance_ms(self.step_ms)
        if not self.frames:
            self.ended = True
            return None
        return self.frames.pop(0)


class Rig:
    """The camera hardware behind :class:`RigSource`: ``plugged`` or not, ``fps`` frames a second
    (``period_s`` may be changed while it runs); counts open attempts, opens and closes; every
    source made by ``factory`` (the ReconnectingSource factory) is kept in ``made``."""

    def __init__(self, fps: float = 100.0) -> None:
        self.plugged = True
        self.period_s = 1.0 / fps
        self.opens = 0
        self.open_attempts = 0
        self.closes = 0
        self.lock = threading.Lock()
        self.made: list[RigSource] = []
        self.finite = False  # the sources made say they are finite (a video file)
        self.new_mode = "ok"  # the mode every source made from now on starts in

    def factory(self) -> "RigSource":
        src = RigSource(self)
        src.finite, src.mode = self.finite, self.new_mode
        self.made.append(src)
        return src


class RigSource:
    """A FrameSource over a :class:`Rig`: paced frames while the rig is plugged and ``mode`` is
    ``"ok"``; ``mode`` can be ``"fail"`` (state failed), ``"end"`` (state ended), ``"raise"``
    (read raises) or ``"silent"`` (no frames, no error). Unplugged, open raises CameraError and
    read fails. Its stats count one dropped frame, so sums over reopened sources can be checked."""

    synchronous = False  # frames come paced, as from a capture thread

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.name = "rig://cam"
        self.state = "new"
        self.mode = "ok"
        self.seq = 0
        self.error: BaseException | None = None
        self._next = 0.0

    def open(self) -> None:
        with self.rig.lock:
            self.rig.open_attempts += 1
            if not self.rig.plugged:
                raise CameraError("rig://cam: no such device")
            self.rig.opens += 1
        self.state = "running"

    def read(self, timeout_s: float):
        if self.mode == "raise":
            raise OSError("VIDIOC_DQBUF: No such device")
        if self.mode == "fail" or not self.rig.plugged:
            self.state, self.error = "failed", OSError("gone")
            return None
        if self.mode == "end":
            self.state = "ended"
            return None
        wait = self._next - time.monotonic()
        if self.mode == "silent" or wait > timeout_s:
            time.sleep(max(0.0, min(timeout_s, 0.01)))
            return None
        if wait > 0:
            time.sleep(wait)
        self._next = time.monotonic() + self.rig.period_s
        self.seq += 1
        return Frame(image=np.zeros((48, 64, 3), np.uint8), t_mono_ns=time.monotonic_ns(), seq=self.seq,
                     source=self.name)

    def close(self) -> None:
        self.rig.closes += 1
        self.state = "closed"

    @property
    def ended(self) -> bool:
        return self.state == "ended"

    @property
    def stats(self) -> SourceStats:
        return SourceStats(self.seq, 1, self.seq)


class Sent(NamedTuple):
    """One packet a :class:`RecordingLink` was handed: when (time.monotonic), its kind, its bytes."""

    t_s: float
    kind: str
    data: bytes


class RecordingLink:
    """A Link that keeps every packet (:class:`Sent`) instead of writing it; each send is also
    appended to ``events`` as ``("link", kind)`` (a list a test may share with other fakes to see
    the order of things). ``connected`` and ``drops`` set what ``is_connected`` and ``stats`` say."""

    def __init__(self, events: list | None = None) -> None:
        self.packets: list[Sent] = []
        self.events = events if events is not None else []
        self.connected = True
        self.closed = 0
        self.drops = 0

    def send(self, packet: bytes, kind: str) -> None:
        self.packets.append(Sent(time.monotonic(), kind, bytes(packet)))
        self.events.append(("link", kind))

    @property
    def is_connected(self) -> bool:
        return self.connected

    @property
    def stats(self):
        from drivers.serial_link import LinkStats

        return LinkStats(sent=len(self.packets), dropped_full=self.drops, connected=self.connected)

    def close(self, drain_s: float = 0.5) -> None:
        self.closed += 1

    def decoded(self) -> list:
        """The packets as edge's own decoder (Packetizer) reads the byte stream; no framing errors."""
        from edge.protocol.binary import Packetizer

        pk = Packetizer()
        out = []
        for sent in list(self.packets):
            out.extend(pk.feed(sent.data))
        assert pk.errors == 0
        return out

    def spec_decoded(self, since_s: float = 0.0) -> list[dict]:
        """The packets sent since ``since_s`` as dicts read by the independent table decoder
        (tests/edge/protocol/wire_spec.py), which shares no code with edge.protocol."""
        from tests.edge.protocol import wire_spec

        return [wire_spec.decode(s.data) for s in list(self.packets) if s.t_s >= since_s]
