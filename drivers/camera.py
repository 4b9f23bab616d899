"""Capture drivers: OpenCV VideoCapture (V4L2 devices, camera indices, video files, RTSP/HTTP
streams, GStreamer pipelines), image folders, and :func:`open_source`, which picks the driver
from a URL.

Every driver captures in its own thread and hands over only the newest frame (see
:mod:`drivers.source`).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any, Callable, Optional
from urllib.parse import parse_qs

import cv2
import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.errors import CameraError
from drivers.source import Pacer, ThreadedSource

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mjpg", ".mjpeg", ".h264", ".ts")

ACCEPTED_FORMS = (
    "sim://greenhouse | sim://warehouse (with ?seed=&fps=&stereo=&loop=), "
    "a camera index (0), /dev/videoN, a video file, an image folder, rtsp://... or http(s)://..., "
    "a GStreamer pipeline (contains '!')"
)


class VideoCaptureSource(ThreadedSource):
    """An OpenCV ``VideoCapture``: a device (index or /dev/videoN, through V4L2 on Linux), a video
    file, an ``rtsp://``/``http://`` stream or a GStreamer pipeline. Requested ``width``,
    ``height``, ``fps`` and ``fourcc`` are applied before the first frame and the values the
    device actually took are read back and logged (``actual``). Files are paced at ``fps`` when
    it is given (else at the file's own rate when ``pace_files``), so a file plays like a camera.
    ``capture_factory(target, api)`` makes the capture (default ``cv2.VideoCapture``); tests pass
    fakes.
    """

    def __init__(self, url: str, *, width: Optional[int] = None, height: Optional[int] = None,
                 fps: Optional[float] = None, fourcc: Optional[str] = None, pace_files: bool = True,
                 capture_factory: Optional[Callable[..., Any]] = None) -> None:
        super().__init__(url)
        self._new_capture = capture_factory or cv2.VideoCapture
        self.url = url
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self.pace_files = pace_files
        self.actual: dict = {}
        self._cap = None
        self._pacer: Optional[Pacer] = None
        if fourcc is not None and len(fourcc) != 4:
            raise CameraError(f"{url}: fourcc must be 4 characters (e.g. MJPG, YUYV), got {fourcc!r}")

    def _target(self):
        url = self.url
        if "!" in url:
            return url, cv2.CAP_GSTREAMER, "gstreamer"
        if url.isdigit():
            return int(url), (cv2.CAP_V4L2 if os.name == "posix" and Path("/dev").is_dir() else cv2.CAP_ANY), "device"
        if re.fullmatch(r"/dev/video\d+", url):
            return url, cv2.CAP_V4L2, "device"
        if re.match(r"^(rtsp|rtsps|http|https)://", url):
            return url, cv2.CAP_FFMPEG, "stream"
        return url, cv2.CAP_ANY, "file"

    def _open_device(self) -> None:
        target, api, self.kind = self._target()
        if self.kind == "file" and not Path(self.url).is_file():
            raise CameraError(f"{self.url}: no such video file")
        try:
            cap = self._new_capture(target, api)
        except cv2.error as exc:
            raise CameraError(f"{self.url}: OpenCV cannot open it: {exc}") from exc
        if not cap.isOpened() and api not in (cv2.CAP_ANY, cv2.CAP_GSTREAMER):
            cap.release()
            cap = self._new_capture(target, cv2.CAP_ANY)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{self.url}: cannot open ({self.kind}; is it connected, readable and "
                              f"supported by this OpenCV build?)")
        if self.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
        if self.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(self.width))
        if self.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(self.height))
        if self.fps and self.kind != "file":
            cap.set(cv2.CAP_PROP_FPS, float(self.fps))
        if self.kind in ("device", "stream"):
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # drivers that honour it queue less
        code = int(cap.get(cv2.CAP_PROP_FOURCC)) & 0xFFFFFFFF
        self.actual = {
            "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": float(cap.get(cv2.CAP_PROP_FPS)),
            "fourcc": "".join(chr((code >> (8 * k)) & 0xFF) for k in range(4)) if code else "",
            "backend": cap.getBackendName() if hasattr(cap, "getBackendName") else "",
        }
        log.info("%s: opened (%s) at %dx%d %.1f fps fourcc=%r backend=%s (asked %sx%s %s fps %s)",
                 self.url, self.kind, self.actual["width"], self.actual["height"], self.actual["fps"],
                 self.actual["fourcc"], self.actual["backend"], self.width, self.height, self.fps, self.fourcc)
        for key, want in (("width", self.width), ("height", self.height)):
            if want and self.actual[key] and self.actual[key] != want:
                log.warning("%s: asked %s=%s, the device gives %s", self.url, key, want, self.actual[key])
        pace = 0.0
        if self.kind == "file":
            pace = float(self.fps or (self.actual["fps"] if self.pace_files else 0.0) or 0.0)
        self._pacer = Pacer(pace, self._stop)
        self._cap = cap

    def _grab(self):
        self._pacer.wait()
        ok, image = self._cap.read()
        if not ok or image is None:
            if self.kind == "file":
                return None  # end of file: the source turns "ended"
            raise CameraError(f"{self.url}: the device stopped delivering frames")
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return image, {}

    def _close_device(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ImageFolderSource(ThreadedSource):
    """The image files of a folder (jpg, jpeg, png, bmp; sorted by name), at ``fps`` (0 = as fast
    as the consumer reads: nothing is dropped), once or in a ``loop``. A file that cannot be
    decoded is skipped with a warning and counted in ``skipped`` (the folder goes on with the next
    file); only a whole pass without one decodable image fails the source."""

    def __init__(self, folder: str | Path, *, fps: Optional[float] = None, loop: bool = False) -> None:
        super().__init__(str(folder))
        self.folder = Path(folder)
        self.fps = float(fps or 0.0)
        self.loop = loop
        self.files: list[Path] = []
        self.skipped = 0
        self._i = 0
        self._pacer: Optional[Pacer] = None

    def _open_device(self) -> None:
        if not self.folder.is_dir():
            raise CameraError(f"{self.folder}: not a folder")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self.files:
            raise CameraError(f"{self.folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        self._i = 0
        self._pacer = Pacer(self.fps, self._stop)
        self.synchronous = self.fps <= 0  # as fast as the consumer reads: nothing dropped
        log.info("%s: %d images, fps=%s, loop=%s", self.folder, len(self.files), self.fps or "max", self.loop)

    def _next_image(self) -> Optional[np.ndarray]:
        for _ in range(len(self.files)):  # at most one pass over the folder per frame
            if self._i >= len(self.files):
                if not self.loop:
                    return None
                self._i = 0
            path = self.files[self._i]
            self._i += 1
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is not None:
                return image
            self.skipped += 1
            log.warning("%s: cannot decode the image; skipped (%d skipped so far)", path, self.skipped)
        if self._i >= len(self.files) and not self.loop:
            return None
        raise CameraError(f"{self.folder}: none of its {len(self.files)} image files can be decoded")

    def _grab(self):
        self._pacer.wait()
        image = self._next_image()
        return None if image is None else (image, {})

    def _close_device(self) -> None:
        pass


def open_source(url: str, *, width: Optional[int] = None, height: Optional[int] = None,
                fps: Optional[float] = None, fourcc: Optional[str] = None,
                camera: Optional[CameraModel] = None, mount: Optional[MountPose] = None,
                right_url: Optional[str] = None) -> ThreadedSource:
    """The frame source for ``url`` (not opened yet):

    - ``sim://greenhouse``, ``sim://warehouse`` (needs ``camera``; ``mount`` defaults to the
      scene's own): simulated scenes, see :class:`drivers.sim.SimSource`;
    - an existing folder: :class:`ImageFolderSource` (``fps``; ``FOLDER?loop=1`` loops it);
    - an existing file: a video file through :class:`VideoCaptureSource`;
    - digits or ``/dev/videoN``: a V4L2 device; ``rtsp://``, ``http(s)://``: a stream;
      anything containing ``!``: a GStreamer pipeline.

    - ``oak://[device]?...``: a Luxonis OAK with depth aligned to RGB (:mod:`drivers.oak`);
    - ``URL?sbs=1`` (one side-by-side stereo device) or ``right_url`` given (two devices, two
      folders or two files): a stereo pair (:mod:`drivers.stereo`).

    Anything else raises :class:`CameraError` naming the URL and the accepted forms.
    """
    if not isinstance(url, str) or not url.strip():
        raise CameraError(f"source url {url!r}: empty; accepted: {ACCEPTED_FORMS}")
    url = url.strip()
    if url.startswith("sim://"):
        if camera is None:
            raise CameraError(f"{url}: a sim:// source needs the camera model (camera.intrinsics)")
        from drivers.sim import SimSource  # the simulator is only imported when asked for

        if width or height:
            w, h = camera.image_size_wh
            camera = camera.scaled_to(int(width or w * (height or h) // h), int(height or h * (width or w) // w))
        src = SimSource(url, camera, mount)
        if fps is not None and "fps=" not in url:
            src.fps = float(fps)
        return src
    if url.startswith("oak://"):
        from drivers.oak import open_oak_source  # depthai itself is imported only on open()

        return open_oak_source(url, width=width, height=height, fps=fps)
    if right_url is not None or re.search(r"[?&]sbs=", url):
        from drivers.stereo import open_stereo_source

        return open_stereo_source(url, right_url, width=width, height=height, fps=fps, fourcc=fourcc)
    if "!" in url:
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    if re.match(r"^(rtsp|rtsps|http|https)://", url):
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    if url.isdigit() or re.fullmatch(r"/dev/video\d+", url):
        if url.startswith("/dev/") and not Path(url).exists():
            raise CameraError(f"{url}: no such video device")
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    if "://" in url:
        raise CameraError(f"{url}: unknown scheme {url.split('://', 1)[0]!r}; accepted: {ACCEPTED_FORMS}")
    p = Path(url)
    if p.is_dir():
        return ImageFolderSource(p, fps=fps)
    if "?" in url and Path(url.split("?", 1)[0]).is_dir():
        folder, query = url.split("?", 1)
        q = {k: v[-1] for k, v in parse_qs(query).items()}
        unknown = sorted(set(q) - {"loop", "fps"})
        if unknown:
            raise CameraError(f"{url}: unknown option(s) {unknown} for an image folder; accepted: loop, fps")
        try:
            return ImageFolderSource(folder, fps=float(q.get("fps", fps or 0)), loop=bool(int(q.get("loop", 0))))
        except ValueError as exc:
            raise CameraError(f"{url}: bad option value: {exc}") from exc
    if p.is_file():
        if p.suffix.lower() in IMAGE_SUFFIXES:
            raise CameraError(f"{url}: a single image is not a frame source; give its folder "
                              "(or use `edge measure` for single images)")
        return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)
    raise CameraError(f"{url}: no such file, folder or device; accepted: {ACCEPTED_FORMS}")
