"""Recordings of the loop (``edge run --record DIR``) read back: the folder layout, the reader and
the ``replay://DIR`` frame source.

The layout (docs/recording.md describes it for readers without this code)::

    DIR/manifest.json        written once when the recording starts (atomically: tmp + rename)
    DIR/index.jsonl          one JSON line per closed segment, appended when it is closed
    DIR/seg-00000000.tar     closed segments: plain (ustar) tar files
    DIR/seg-00000001.tar.part  the segment being written; never read

A segment holds, for each frame in order, ``NNNNNNNN.json`` (the frame's record: its number,
capture time, source seq, targets and TARGETS packet) followed by the images it names
(``NNNNNNNN.left.png`` or ``.jpg``, ``.right.png``/``.jpg``, ``.depth.npy`` or ``.depth.png``).
Only segments listed in the index and present on disk are read: a segment deleted by the ring, or
the torn one a killed recorder left, is skipped; so is a torn last index line.

:class:`ReplaySource` delivers every recorded frame, in order, none dropped, stamped with its
recorded capture time; at ``speed=recorded`` no sooner than it was captured (relative to the
first frame), at ``speed=max`` as fast as the loop reads.
"""

from __future__ import annotations

import io
import json
import logging
import tarfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import CameraError
from edge.lazy import cv2
from edge.types import Frame
from edge.urls import parse_url

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "INDEX", "MANIFEST", "RecordedFrame", "Recording", "ReplaySource",
           "recording_dir", "segment_name"]

log = logging.getLogger(__name__)

FORMAT_NAME = "edgerange-recording"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
INDEX = "index.jsonl"
PART_SUFFIX = ".part"
SPEEDS = ("recorded", "max")


def segment_name(number: int) -> str:
    """The file name of segment ``number`` (``seg-00000003.tar``)."""
    return f"seg-{number:08d}.tar"


def frame_stem(n: int) -> str:
    """The member name stem of recorded frame ``n`` inside its segment (``00000042``)."""
    return f"{n:08d}"


def recording_dir(url: str) -> Path:
    """The folder of a ``replay://DIR`` URL (``replay:///abs/dir``, or relative to the working
    directory)."""
    target = parse_url(url, error=CameraError).target
    if not target:
        raise CameraError(f"{url}: no recording folder; use replay://DIR")
    return Path(target)


@dataclass(frozen=True)
class RecordedFrame:
    """One recorded frame: its number in the recording (``n``), what the source gave (images,
    capture time, seq, name) and what the live loop made of it (``record["result"]``: the
    TARGETS packet's seq and t_ms and the targets at full precision; ``record["packet"]``: the
    packet's bytes in hex)."""

    n: int
    frame: Frame
    record: dict


def _decode_image(data: bytes, name: str, where: str) -> np.ndarray:
    if name.endswith(".npy"):
        return np.load(io.BytesIO(data), allow_pickle=False)
    flags = cv2().IMREAD_UNCHANGED
    img = cv2().imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise CameraError(f"{where}: {name}: cannot be decoded")
    if name.endswith(".depth.png"):  # uint16 millimetres, 0 unknown
        depth = img.astype(np.float32) / np.float32(1000.0)
        depth[img == 0] = np.nan
        return depth
    return img


class Recording:
    """A recording folder, read: its manifest, its closed segments and their frames."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        path = self.folder / MANIFEST
        if not self.folder.is_dir():
            raise CameraError(f"{self.folder}: no such recording folder")
        try:
            self.manifest = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CameraError(f"{self.folder}: not a recording ({MANIFEST} is missing)") from None
        except (OSError, ValueError) as exc:
            raise CameraError(f"{path}: cannot be read: {exc}") from None
        if not isinstance(self.manifest, dict) or self.manifest.get("format") != FORMAT_NAME:
            raise CameraError(f"{path}: not an {FORMAT_NAME} manifest")
        if self.manifest.get("version") != FORMAT_VERSION:
            raise CameraError(f"{path}: format version {self.manifest.get('version')!r}; this edge reads {FORMAT_VERSION}")

    @property
    def t0_ns(self) -> int:
        """The live loop's time origin: a frame's ``t_ms`` is its capture time minus this."""
        return int(self.manifest["t0_ns"])

    @property
    def camera(self) -> Optional[CameraModel]:
        data = self.manifest.get("camera")
        return None if data is None else CameraModel.from_dict(data, where=str(self.folder / MANIFEST))

    def segments(self) -> list[dict]:
        """The closed segments still on disk, oldest first (index lines; a torn last line, a
        segment the ring deleted and one whose size differs from its line are left out)."""
        try:
            text = (self.folder / INDEX).read_text(encoding="utf-8")
        except FileNotFoundError:
            return []
        out = []
        lines = text.split("\n")
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
            except ValueError:
                if i != len(lines) - 1:  # (a torn last line is what a killed recorder leaves)
                    log.warning("%s:%d: not a JSON line: skipped", self.folder / INDEX, i + 1)
                continue
            path = self.folder / str(entry.get("segment", ""))
            try:
                size = path.stat().st_size
            except FileNotFoundError:
                continue  # deleted by the ring
            if size != entry.get("bytes"):
                log.warning("%s: %d bytes, the index says %s: skipped", path, size, entry.get("bytes"))
                continue
            out.append(entry)
        return sorted(out, key=lambda e: e["first_n"])

    def frames(self) -> Iterator[RecordedFrame]:
        """Every frame of the closed segments, in recorded order."""
        for entry in self.segments():
            yield from self._segment_frames(self.folder / entry["segment"])

    def _segment_frames(self, path: Path) -> Iterator[RecordedFrame]:
        try:
            tar = tarfile.open(path, "r:")
        except (OSError, tarfile.TarError) as exc:
            raise CameraError(f"{path}: not a readable segment: {exc}") from None
        with tar:
            record: Optional[dict] = None
            images: dict[str, np.ndarray] = {}
            for member in tar:
                data = tar.extractfile(member).read()
                if member.name.endswith(".json"):
                    if record is not None:
                        yield self._frame(record, images, path)
                    record, images = json.loads(data), {}
                    continue
                if record is None:
                    raise CameraError(f"{path}: {member.name} comes before any frame record")
                kind = member.name.split(".")[1]
                images[kind] = _decode_image(data, member.name, str(path))
            if record is not None:
                yield self._frame(record, images, path)

    @staticmethod
    def _frame(record: dict, images: dict, path: Path) -> RecordedFrame:
        if "left" not in images:
            raise CameraError(f"{path}: frame {record.get('n')} has no left image")
        frame = Frame(image=images["left"], t_mono_ns=int(record["t_mono_ns"]), seq=int(record["seq"]),
                      right=images.get("right"), depth_m=images.get("depth"), source=str(record.get("source", "")))
        return RecordedFrame(int(record["n"]), frame, record)


def manifest_of(url: str) -> Optional[dict]:
    """The manifest of a ``replay://DIR`` URL, None when it cannot be read (``check`` says why)."""
    try:
        return Recording(recording_dir(url)).manifest
    except CameraError:
        return None


def check_url(url: str) -> Optional[str]:
    """What is wrong with a ``replay://DIR[?speed=recorded|max]`` URL as written, or None (the
    folder itself is read when the source opens, as a video file is)."""
    try:
        _speed(url)
        recording_dir(url)
    except CameraError as exc:
        return str(exc)
    return None


def _speed(url: str) -> str:
    options = parse_url(url, error=CameraError).options.check(("speed",), "a replay:// source")
    speed = options.get("speed", "recorded")
    if speed not in SPEEDS:
        raise CameraError(f"{url}: speed={speed!r} is not one of {', '.join(SPEEDS)}")
    return speed


class ReplaySource:
    """The frames of a recording as a frame source (``replay://DIR?speed=recorded|max``): every
    frame, none dropped, each with its recorded capture time, images and source name. ``camera``
    is the camera model the recording was made with."""

    synchronous = True  # read() decodes the frame itself
    finite = True  # a recording ends: a run on it ends with it

    def __init__(self, url: str) -> None:
        self.name = url
        self.speed = _speed(url)
        self.recording = Recording(recording_dir(url))
        self.camera = self.recording.camera
        self._frames: Optional[Iterator[RecordedFrame]] = None
        self._next: Optional[RecordedFrame] = None
        self._state = "new"
        self._start: Optional[tuple[float, int]] = None  # (monotonic s, recorded ns) of the first frame
        self._delivered = 0
        self._wake = threading.Event()

    def open(self) -> None:
        if self._state == "closed":
            raise CameraError(f"{self.name}: source was closed; make a new one")
        self._frames = self.recording.frames()
        self._next = next(self._frames, None)
        if self._next is None:
            raise CameraError(f"{self.name}: the recording has no closed segment with frames")
        self._state = "running"

    def read(self, timeout_s: float) -> Optional[Frame]:
        if self._state == "new":
            raise CameraError(f"{self.name}: read() before open()")
        if self._state != "running":
            return None
        got = self._next
        if self.speed == "recorded":
            if self._start is None:
                self._start = (time.monotonic(), got.frame.t_mono_ns)
            due = self._start[0] + (got.frame.t_mono_ns - self._start[1]) / 1e9
            wait = due - time.monotonic()
            if wait > max(0.0, timeout_s):
                self._wake.wait(max(0.0, timeout_s))
                return None
            if wait > 0:
                self._wake.wait(wait)
        try:
            self._next = next(self._frames, None)
        except (CameraError, OSError, ValueError, KeyError, tarfile.TarError) as exc:  # a damaged segment
            log.error("%s: %s; the replay ends here", self.name, exc)
            self._next = None
        if self._next is None:
            self._state = "ended"
        self._delivered += 1
        return got.frame

    def close(self) -> None:
        self._state = "closed"
        self._wake.set()
        self._frames = None

    @property
    def ended(self) -> bool:
        return self._state == "ended"

    @property
    def stats(self):
        from drivers.source import SourceStats

        return SourceStats(self._delivered, 0, self._delivered)

    @property
    def state(self) -> str:
        return self._state

    def __enter__(self) -> "ReplaySource":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_replay(url: str, **_request) -> ReplaySource:
    """The ``replay://`` scheme's opener (size, fps and camera requests do not apply)."""
    return ReplaySource(url)
