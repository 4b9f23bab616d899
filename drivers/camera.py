"""Capture drivers: OpenCV VideoCapture (:mod:`drivers.capture`: V4L2 devices, camera indices,
video files, network streams, GStreamer pipelines), image folders, and :func:`open_source`, which
picks the driver from a URL (schemes from :data:`drivers.schemes.SCHEMES`).

Every driver captures in its own thread and hands over only the newest frame (see
:mod:`drivers.source`).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.errors import CameraError, CameraUnavailableError
from edge.urls import parse_url, split_query, url_scheme
from drivers.capture import VideoCaptureSource
from drivers.schemes import LOCAL_FORMS, SCHEMES
from drivers.source import Pacer, ThreadedSource

__all__ = ["ACCEPTED_FORMS", "ImageFolderSource", "VideoCaptureSource", "open_source"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mjpg", ".mjpeg", ".h264", ".ts")

ACCEPTED_FORMS = ", ".join(f"{name}://" for name in SCHEMES) + ", " + LOCAL_FORMS


#: How much of a JPEG's end is searched for its end-of-image marker.
_JPEG_TAIL_BYTES = 65536


def jpeg_truncated(path: str | Path) -> bool:
    """Whether a JPEG file ends before its image does: no end-of-image marker (FF D9) in its
    last 64 KB. Inside the compressed data every FF byte is followed by 00, so the marker cannot
    appear there by chance; data some cameras append after the marker stays within that tail.
    OpenCV decodes such a file with the missing rows grey (and only a libjpeg warning on
    stderr that names no file). False for anything that is not a JPEG, or cannot be read."""
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"\xff\xd8":
                return False
            size = f.seek(0, 2)
            f.seek(max(2, size - _JPEG_TAIL_BYTES))
            tail = f.read()
    except OSError:
        return False
    return b"\xff\xd9" not in tail


class ImageFolderSource(ThreadedSource):
    """The image files of a folder (jpg, jpeg, png, bmp; sorted by name), at ``fps`` (0 = as fast
    as the consumer reads: nothing is dropped), once or in a ``loop``; each frame's ``source`` is
    its file's path. A file that cannot be
    decoded is skipped with a warning and counted in ``skipped`` (the folder goes on with the next
    file); only a whole pass without one decodable image fails the source."""

    def __init__(self, folder: str | Path, *, fps: Optional[float] = None, loop: bool = False) -> None:
        super().__init__(str(folder))
        self.folder = Path(folder)
        self.fps = float(fps or 0.0)
        self.loop = loop
        self.files: list[Path] = []
        self.skipped = 0
        self.decoded = 0
        self._i = 0
        self._pacer: Optional[Pacer] = None

    def list_files(self) -> list[Path]:
        """The folder's image files; :class:`CameraError` when there is none that OpenCV can
        decode (the first bytes are checked, nothing is decoded)."""
        if not self.folder.is_dir():
            raise CameraError(f"{self.folder}: not a folder")
        try:
            files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        except OSError as exc:
            raise CameraError(f"{self.folder}: cannot list the folder: {exc.strerror or exc}") from None
        if not files:
            raise CameraError(f"{self.folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        # a folder of files that only carry an image suffix fails here, not frame after frame
        if not any(cv2.haveImageReader(str(f)) for f in files):
            raise CameraError(f"{self.folder}: none of its {len(files)} image files is an image OpenCV "
                              f"can decode (e.g. {files[0].name})")
        return files

    def _open_device(self) -> None:
        self.files = self.list_files()
        self._i = 0
        self._pacer = Pacer(self.fps, self._stop)
        self.synchronous = self.fps <= 0  # as fast as the consumer reads: nothing dropped
        log.info("%s: %d images, fps=%s, loop=%s", self.folder, len(self.files), self.fps or "max", self.loop)

    @property
    def finite(self) -> bool:
        return not self.loop

    def _next_image(self) -> Optional[tuple[np.ndarray, Path]]:
        for _ in range(len(self.files)):  # at most one pass over the folder per frame
            if self._i >= len(self.files):
                if not self.loop:
                    break
                self._i = 0
            path = self.files[self._i]
            self._i += 1
            image = None if jpeg_truncated(path) else cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is not None:
                self.decoded += 1
                return image, path
            self.skipped += 1
            log.warning("%s: cannot decode the image (or the file is truncated); skipped (%d skipped so far)",
                        path, self.skipped)
        if not self.loop and self.decoded:
            return None  # the end of a folder played once
        # a whole pass without a decodable file; played once, a folder that never gave a frame
        # fails too: a run must not end "successfully" without one
        raise CameraError(f"{self.folder}: none of its {len(self.files)} image files can be decoded")

    def _grab(self):
        self._pacer.wait()
        got = self._next_image()
        return None if got is None else (got[0], {"source": str(got[1])})  # each frame names its file

    def _close_device(self) -> None:
        pass


def open_source(url: str, *, width: Optional[int] = None, height: Optional[int] = None,
                fps: Optional[float] = None, fourcc: Optional[str] = None,
                camera: Optional[CameraModel] = None, mount: Optional[MountPose] = None,
                right_url: Optional[str] = None) -> ThreadedSource:
    """The frame source for ``url`` (not opened yet):

    - ``scheme://...``: the opener of that scheme in :data:`drivers.schemes.SCHEMES` (the
      simulator, an OAK, network streams);
    - ``URL?sbs=1`` (one side-by-side stereo device) or ``right_url`` given (two devices, two
      folders or two files): a stereo pair (:mod:`drivers.stereo`);
    - an existing folder: :class:`ImageFolderSource` (``fps``; ``FOLDER?loop=1`` loops it);
    - an existing file: a video file through :class:`VideoCaptureSource`;
    - digits or ``/dev/videoN``: a V4L2 device; anything containing ``!``: a GStreamer pipeline.

    Anything else raises :class:`CameraError` naming the URL and the accepted forms.
    """
    if not isinstance(url, str) or not url.strip():
        raise CameraError(f"source url {url!r}: empty; accepted: {ACCEPTED_FORMS}")
    url = url.strip()
    scheme = SCHEMES.get(url_scheme(url) or "")
    request = dict(width=width, height=height, fps=fps, fourcc=fourcc, camera=camera, mount=mount)
    if scheme is not None and scheme.pairs_itself:
        return scheme.open(url, **request)
    if right_url is not None or "sbs" in parse_url(url).options:
        from drivers.stereo import open_stereo_source

        return open_stereo_source(url, right_url, width=width, height=height, fps=fps, fourcc=fourcc)
    if scheme is not None:
        return scheme.open(url, **request)
    if "!" in url:
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    if _is_v4l2(url):
        if url.startswith("/dev/") and not Path(url).exists():
            raise CameraUnavailableError(f"{url}: no such video device")
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    if "://" in url:
        raise CameraError(f"{url}: unknown scheme {url.split('://', 1)[0]!r}; accepted: {ACCEPTED_FORMS}")
    p = Path(url)
    if p.is_dir():
        return ImageFolderSource(p, fps=fps)
    folder, query = split_query(url)
    if query and Path(folder).is_dir():
        q = parse_url(url, error=CameraError).options.check(("loop", "fps"), "an image folder")
        return ImageFolderSource(folder, fps=q.number("fps", fps or 0, empty=fps or 0),
                                 loop=q.flag("loop", False, empty=False))
    if p.is_file():
        if p.suffix.lower() in IMAGE_SUFFIXES:
            raise CameraError(f"{url}: a single image is not a frame source; give its folder "
                              "(or use `edge measure` for single images)")
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    raise CameraError(f"{url}: no such file, folder or device; accepted: {ACCEPTED_FORMS}")


def is_live_url(url: str, right_url: Optional[str] = None) -> bool:
    """True when ``url`` (and ``right_url``, for a pair) names a camera device or a stream: a V4L2
    device, a GStreamer pipeline, a scheme that is ``live`` (an OAK, a network stream). Such a
    source may come up after the service starts (a USB camera still enumerating at boot), unlike a
    file, a folder, a recording or the simulator."""
    return all(_is_live(u) for u in (url, right_url) if u is not None)


def _is_live(url: str) -> bool:
    url = url.strip()
    scheme = url_scheme(url)
    if scheme is not None:
        return bool(getattr(SCHEMES.get(scheme), "live", False))
    if "!" in url:
        return True
    return _is_v4l2(split_query(url)[0])


def _is_v4l2(url: str) -> bool:
    """A V4L2 device: a camera index or ``/dev/videoN``."""
    return url.isdigit() or re.fullmatch(r"/dev/video\d+", url) is not None


def probe_source(source: object) -> Optional[tuple[int, int]]:
    """Check, without starting it, what a source built by :func:`open_source` will find when it
    opens: an image folder's files (:meth:`ImageFolderSource.list_files`) and its first image, a
    video file's first frame, a stereo file source's first pair that loads. Devices and streams are left
    alone (they may come up later). Returns the first frame's size (width, height) where one was
    read, else None; raises :class:`CameraError` naming the file."""
    from drivers.stereo import ImagePairSource, load_pair, pair_image_files

    if isinstance(source, ImageFolderSource):
        files = source.list_files()
        first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)  # as the folder reads it (EXIF rotation applied)
        return None if first is None else (int(first.shape[1]), int(first.shape[0]))
    if isinstance(source, ImagePairSource):
        pairs = pair_image_files(source.left_spec, source.right_spec)
        if not pairs:
            return None
        first_error = None
        for lp, rp in pairs:  # until one loads (all of them only where none does, as run would find)
            try:
                h, w = load_pair(lp, rp).image.shape[:2]
                return int(w), int(h)
            except CameraError as exc:
                first_error = first_error or str(exc)
        raise CameraError(f"{source.name}: none of its {len(pairs)} stereo pairs can be loaded: {first_error}")
    if isinstance(source, VideoCaptureSource) and source.probe_kind() == "file":
        cap = cv2.VideoCapture(source.url)
        try:
            ok, image = cap.read() if cap.isOpened() else (False, None)
        finally:
            cap.release()
        if not ok or image is None:
            raise CameraError(f"{source.url}: not a video file OpenCV can read (no frame could be decoded)")
        return int(image.shape[1]), int(image.shape[0])
    return None

