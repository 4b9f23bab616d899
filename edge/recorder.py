"""Recording the loop (``edge run --record DIR``, config ``record:``): every processed frame as the
source gave it (left image, right image and depth when present), its capture time, and what the
loop made of it (targets at full precision, the TARGETS packet), in the layout of
:mod:`drivers.replay` (docs/recording.md).

The loop hands each frame to :class:`Recorder` (one of the pipeline's sinks), which only queues
it: a writer thread encodes and writes, so recording never stalls the loop; a frame that finds
the queue full is dropped and counted. Segments are closed about every second of capture time
(or at a size cap): each is fsynced, renamed from ``.tar.part`` to ``.tar`` and then listed in
``index.jsonl`` by one appended line, so a killed process leaves every closed segment readable.

Disk use: the segments under the recording root stay below ``record.max_mb`` (the oldest closed
segment is deleted first, a ring), and the file system keeps ``record.min_free_mb`` free (the
oldest segments go first; with none left to delete, frames are dropped and counted until space
comes back).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import queue
import shutil
import tarfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from drivers.replay import FORMAT_NAME, FORMAT_VERSION, INDEX, MANIFEST, PART_SUFFIX, frame_stem, segment_name
from edge.errors import ConfigError
from edge.lazy import cv2
from edge.types import Frame

log = logging.getLogger(__name__)

__all__ = ["Recorder", "RecorderStats", "check_record_folder", "start_recorder"]

SEGMENT_S = 1.0  # capture time a segment spans before it is closed
QUEUE_MB = 64  # image bytes waiting for the writer before new frames are dropped (~70 VGA frames)
JPEG_QUALITY = 90  # format: mjpeg
PNG_COMPRESSION = 1  # zlib level of the lossless PNGs
WRITER_NICE = 10  # the writer thread's nice value above the process's: the loop comes first
MB = 1 << 20


@dataclass
class RecorderStats:
    """What the recorder did: frames written, dropped (queue full, no disk space, a write
    error), segments closed and deleted by the ring or for free space."""

    frames_written: int = 0
    dropped_queue: int = 0
    dropped_disk: int = 0
    dropped_error: int = 0
    segments_closed: int = 0
    segments_deleted: int = 0


def _utc_stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value by ``nice`` (Linux gives each thread its own), so
    that on a busy CPU the loop and the detector run first and the recorder drops frames (counted)
    rather than slowing them; a no-op where threads cannot be reniced."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except (AttributeError, OSError):
        pass


def _image_bytes(frame: Frame) -> int:
    return sum(a.nbytes for a in (frame.image, frame.right, frame.depth_m) if a is not None)


def _jsonable_target(t) -> dict:
    return dataclasses.asdict(t)


def source_facts(config) -> dict:
    """What a replay of this config's source needs to know: the URL, what its frames carry and
    the baseline of a pair the source renders."""
    from drivers.schemes import SCHEMES

    url = config.source.url
    scheme = SCHEMES.get(config.source.scheme or "")
    if scheme is not None:
        provides, baseline = sorted(scheme.provides(url)), scheme.baseline_m(url)
    else:
        pair = config.source.right_url is not None or "sbs=" in url
        provides, baseline = (["right"] if pair else []), None
    return {"url": url, "right_url": config.source.right_url, "provides": provides, "baseline_m": baseline}


def make_manifest(config, camera, t0_ns: int, image_format: str) -> dict:
    """The manifest of a recording made with ``config`` (docs/recording.md)."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "image_format": image_format,
        "t0_ns": int(t0_ns),
        "source": source_facts(config),
        "camera": None if camera is None else camera.to_dict(),
        "config_file": config.source_path,
        "config": config.to_dict(),
    }


class _Segment:
    """The segment being written: a tar file named ``.tar.part`` until it is closed."""

    def __init__(self, folder: Path, number: int, first_n: int) -> None:
        self.name = segment_name(number)
        self.path = folder / (self.name + PART_SUFFIX)
        self.file = open(self.path, "wb")
        self.tar = tarfile.open(fileobj=self.file, mode="w", format=tarfile.USTAR_FORMAT)
        self.first_n = first_n
        self.frames = 0
        self.t_first_ns: Optional[int] = None
        self.t_last_ns: Optional[int] = None

    def add(self, name: str, data: bytes, mtime: float) -> None:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        info.mtime = int(mtime)
        self.tar.addfile(info, io.BytesIO(data))

    @property
    def bytes(self) -> int:
        return self.file.tell()

    def close(self) -> tuple[Path, int]:
        """Finish the tar, fsync it and rename it to its final name; returns (path, size)."""
        self.tar.close()
        self.file.flush()
        os.fsync(self.file.fileno())
        size = self.file.tell()
        self.file.close()
        final = self.path.with_name(self.name)
        os.replace(self.path, final)
        return final, size


class Recorder:
    """Writes a recording into ``folder`` under the ring ``root`` (the same folder for ``edge
    run --record DIR``; ``record.dir`` holding one folder per run for the config). Call it as a
    pipeline sink with each processed frame and its result; :meth:`close` finishes the segment
    being written."""

    def __init__(self, folder: Path, manifest: dict, *, root: Optional[Path] = None, max_mb: float = 4096,
                 min_free_mb: float = 1024, image_format: str = "png", segment_s: float = SEGMENT_S,
                 queue_mb: float = QUEUE_MB, writer_nice: int = WRITER_NICE) -> None:
        self.folder = Path(folder)
        self.root = Path(root) if root is not None else self.folder
        self.max_bytes = int(max_mb * MB)
        self.min_free_bytes = int(min_free_mb * MB)
        self.segment_bytes = int(min(256 * MB, max(1 * MB, self.max_bytes / 8)))
        self.image_format = image_format
        self.segment_s = float(segment_s)
        self.manifest = manifest
        self.writer_nice = int(writer_nice)
        self.stats = RecorderStats()
        self._queue: queue.Queue = queue.Queue()
        self.max_queued_bytes = int(queue_mb * MB)
        self._queued_bytes = 0  # image bytes of the frames in the queue
        self._queued_lock = threading.Lock()
        self._segment: Optional[_Segment] = None
        self._next_segment = 0
        self._n = 0
        self._closed_bytes = 0  # closed segments under root
        self._low_disk = False
        self._thread: Optional[threading.Thread] = None
        self._index_fd: Optional[int] = None

    # ----- start and stop (loop thread) -----------------------------------------------------
    def open(self) -> None:
        """Create the folder and write the manifest; ConfigError naming the folder when it
        cannot be, or when it already holds a recording (:func:`check_record_folder`)."""
        check_record_folder(self.folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            _atomic_write(self.folder / MANIFEST, json.dumps(self.manifest, indent=1) + "\n")
            self._index_fd = os.open(self.folder / INDEX, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise ConfigError(f"{self.folder}: cannot record there: {exc}") from None
        _fsync_dir(self.folder)
        self._closed_bytes = sum(size for _, size in self._ring())
        self._thread = threading.Thread(target=self._run, name="edge-record", daemon=True)
        self._thread.start()
        log.info("recording to %s (%s, at most %g MB, keeping %g MB free)", self.folder, self.image_format,
                 self.max_bytes / MB, self.min_free_bytes / MB)

    def __call__(self, frame: Frame, result) -> None:
        """Queue one processed frame (the loop's thread); dropped and counted when the writer is
        behind. The images are not copied: frames are never written to after capture."""
        raw = frame.raw if frame.raw is not None else frame
        size = _image_bytes(raw)
        with self._queued_lock:
            if self._queued_bytes and self._queued_bytes + size > self.max_queued_bytes:
                self.stats.dropped_queue += 1
                return
            self._queued_bytes += size
        self._queue.put((raw, result, size))

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, close the segment being written; idempotent."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._queue.put(None)
        thread.join(timeout_s)
        if thread.is_alive():
            log.warning("%s: the recorder did not finish within %.0f s; its last segment stays open", self.folder, timeout_s)
            return
        if self._index_fd is not None:
            os.close(self._index_fd)
            self._index_fd = None
        s = self.stats
        log.info("recording %s: %d frames in %d segments; dropped %d (queue full) + %d (disk) + %d (errors); "
                 "%d segments deleted", self.folder, s.frames_written, s.segments_closed, s.dropped_queue,
                 s.dropped_disk, s.dropped_error, s.segments_deleted)

    # ----- the writer thread ----------------------------------------------------------------
    def _run(self) -> None:
        _lower_thread_priority(self.writer_nice)
        while True:
            item = self._queue.get()
            if item is None:
                break
            frame, result, size = item
            with self._queued_lock:
                self._queued_bytes -= size
            try:
                self._write(frame, result)
            except Exception as exc:  # noqa: BLE001 - a failed write never reaches the loop
                self.stats.dropped_error += 1
                log.error("%s: writing frame failed: %r", self.folder, exc)
                self._abandon_segment()
        try:
            self._close_segment()
        except Exception as exc:  # noqa: BLE001
            log.error("%s: closing the last segment failed: %r", self.folder, exc)

    def _encode(self, image: np.ndarray, kind: str) -> tuple[str, bytes]:
        c = cv2()
        if kind == "depth":
            if self.image_format == "png":
                buf = io.BytesIO()
                np.save(buf, np.ascontiguousarray(image, dtype=np.float32), allow_pickle=False)
                return "depth.npy", buf.getvalue()
            mm = np.nan_to_num(np.asarray(image, np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
            ok, data = c.imencode(".png", np.clip(np.rint(mm), 0, 65535).astype(np.uint16))
            return ("depth.png", data.tobytes()) if ok else ("", b"")
        if self.image_format == "png":
            # The "up" filter and run-length deflate: half the time of the default settings on
            # camera and simulator frames, for about 13 % more bytes.
            ok, data = c.imencode(".png", image, [c.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION,
                                                  c.IMWRITE_PNG_FILTER, c.IMWRITE_PNG_FILTER_UP,
                                                  c.IMWRITE_PNG_STRATEGY, c.IMWRITE_PNG_STRATEGY_RLE])
            ext = "png"
        else:
            ok, data = c.imencode(".jpg", image, [c.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            ext = "jpg"
        if not ok:
            raise ValueError(f"the {kind} image {image.shape} {image.dtype} cannot be encoded as {ext}")
        return f"{kind}.{ext}", data.tobytes()

    def _write(self, frame: Frame, result) -> None:
        if not self._room_for_more():
            self.stats.dropped_disk += 1
            return
        stem = frame_stem(self._n)
        members = []
        for kind, image in (("left", frame.image), ("right", frame.right), ("depth", frame.depth_m)):
            if image is not None:
                ext, data = self._encode(image, kind)
                members.append((f"{stem}.{ext}", data))
        record = {
            "n": self._n, "seq": int(frame.seq), "t_mono_ns": int(frame.t_mono_ns), "source": frame.source,
            "images": {name.split(".")[1]: name for name, _ in members},
            "result": {"seq": result.seq, "t_ms": result.t_ms, "targets": [_jsonable_target(t) for t in result.targets]},
            "packet": bytes(getattr(result, "packet", b"")).hex(),
        }
        seg = self._open_segment()
        now = time.time()
        seg.add(f"{stem}.json", json.dumps(record).encode("utf-8"), now)
        for name, data in members:
            seg.add(name, data, now)
        seg.frames += 1
        seg.t_last_ns = int(frame.t_mono_ns)
        if seg.t_first_ns is None:
            seg.t_first_ns = int(frame.t_mono_ns)
        self._n += 1
        self.stats.frames_written += 1
        if seg.bytes >= self.segment_bytes or (seg.t_last_ns - seg.t_first_ns) >= self.segment_s * 1e9:
            self._close_segment()

    def _open_segment(self) -> _Segment:
        """The segment being written, a new one when none is."""
        if self._segment is None:
            self._segment = _Segment(self.folder, self._next_segment, self._n)
            self._next_segment += 1
        return self._segment

    def _close_segment(self) -> None:
        seg, self._segment = self._segment, None
        if seg is None:
            return
        if seg.frames == 0:
            seg.tar.close()
            seg.file.close()
            os.unlink(seg.path)
            return
        final, size = seg.close()
        _fsync_dir(self.folder)
        line = {"segment": final.name, "frames": seg.frames, "first_n": seg.first_n, "t_first_ns": seg.t_first_ns,
                "t_last_ns": seg.t_last_ns, "bytes": size}
        os.write(self._index_fd, (json.dumps(line) + "\n").encode("utf-8"))  # one write: one whole line
        os.fsync(self._index_fd)
        self.stats.segments_closed += 1
        self._closed_bytes += size
        self._trim(self.max_bytes)

    def _abandon_segment(self) -> None:
        """After a failed write the segment being written may be torn: drop it."""
        seg, self._segment = self._segment, None
        if seg is None:
            return
        try:
            seg.file.close()
            os.unlink(seg.path)
        except OSError:
            pass

    # ----- disk use ----------------------------------------------------------------------------
    def _ring(self) -> list[tuple[Path, int]]:
        """The closed segments under the root, oldest first, with their sizes."""
        found = list(self.root.glob("seg-*.tar")) + list(self.root.glob("*/seg-*.tar"))
        out = []
        for p in sorted(found, key=lambda p: (p.parent != self.root, str(p.parent), p.name)):
            try:
                out.append((p, p.stat().st_size))
            except FileNotFoundError:
                pass
        return out

    def _delete_oldest(self) -> bool:
        """Delete the oldest closed segment under the root; False when there is none."""
        for path, size in self._ring():
            try:
                path.unlink()
            except OSError as exc:
                log.warning("%s: cannot delete: %s", path, exc)
                continue
            self._closed_bytes -= size
            self.stats.segments_deleted += 1
            self._drop_empty_recording(path.parent)
            return True
        return False

    def _trim(self, max_bytes: int) -> None:
        """Delete the oldest closed segments until they and the segment being written hold at
        most ``max_bytes``."""
        current = self._segment.bytes if self._segment is not None else 0
        while self._closed_bytes + current > max_bytes and self._delete_oldest():
            pass

    def _drop_empty_recording(self, folder: Path) -> None:
        """An older recording under the root whose last segment went: its folder goes too."""
        if folder == self.folder or folder == self.root or any(folder.glob("seg-*.tar")):
            return
        shutil.rmtree(folder, ignore_errors=True)

    def _room_for_more(self) -> bool:
        """Whether the next frame may be written: while the file system has less than the margin
        (plus a segment) free, the oldest closed segments are deleted; with none left, no."""
        need = self.min_free_bytes + self.segment_bytes
        free = shutil.disk_usage(self.folder).free
        while free < need and self._delete_oldest():
            free = shutil.disk_usage(self.folder).free
        ok = free >= need
        if ok == self._low_disk:  # the state changed
            self._low_disk = not ok
            if self._low_disk:
                log.warning("%s: less than %g MB free: frames are not recorded until space comes back",
                            self.folder, need / MB)
            else:
                log.info("%s: disk space is back: recording again", self.folder)
        return ok


class RecordAccessError(ConfigError):
    """A record folder this process's user may not enter or write (another user may)."""


def check_record_folder(folder: Path, new: bool = True, access: bool = True) -> None:
    """ConfigError naming ``folder`` when it cannot hold a recording: it (or the nearest of its
    parents that exists) is not a folder, or (``new``: ``edge run --record``) it already holds
    one. The service checks it before the camera and the model are opened, so that the run stops
    before any of their threads start; :meth:`Recorder.open` checks again when it creates the
    folder. ``access``: the nearest existing folder must also be writable by this process's
    user (off for ``check-config``, which may run as another user than the service)."""
    folder = Path(folder)
    try:
        if new and (folder / MANIFEST).exists():
            raise ConfigError(f"{folder}: already holds a recording; record into a new folder")
        near = folder
        while not near.exists() and near.parent != near:
            if near.is_symlink():
                raise ConfigError(f"{folder}: cannot record there: {near} is a broken link")
            near = near.parent
        is_dir = near.is_dir()
    except OSError as exc:  # a parent this user may not enter
        raise RecordAccessError(f"{folder}: cannot record there: {exc.strerror or exc}") from None
    if not is_dir:
        raise ConfigError(f"{folder}: cannot record there: {near} is not a folder")
    if access and not os.access(near, os.W_OK | os.X_OK):
        raise RecordAccessError(f"{folder}: cannot record there: {near} is not writable by this user")


def start_recorder(config, camera, pipeline, folder: Optional[Path] = None) -> Optional[Recorder]:
    """The recorder of ``config.record`` (``folder`` given: ``edge run --record FOLDER``, into that
    folder; else a new folder per run under ``record.dir``), opened and added to the pipeline's
    sinks; None when recording is off."""
    rc = config.record
    if folder is None and rc.dir is None:
        return None
    if folder is not None:
        folder, root = Path(folder), Path(folder)
    else:
        root = Path(rc.dir)
        folder = root / _utc_stamp()
        k = 1
        while folder.exists():
            folder, k = root / f"{_utc_stamp()}-{k}", k + 1
    image_format = "png" if rc.format == "lossless" else "jpeg"
    recorder = Recorder(folder, make_manifest(config, camera, pipeline.t0_ns, image_format), root=root,
                        max_mb=rc.max_mb, min_free_mb=rc.min_free_mb, image_format=image_format)
    recorder.open()
    pipeline.sinks.append(recorder)
    return recorder
