"""OpenCV ``VideoCapture`` as a frame source: V4L2 devices, camera indices, video files, network
streams and GStreamer pipelines. :func:`drivers.camera.open_source` picks it from a URL."""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any, Callable, Optional

import cv2

from edge.errors import CameraError
from drivers.source import Pacer, ThreadedSource

log = logging.getLogger(__name__)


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
        if "://" in url:  # the stream schemes of drivers.schemes; the others never get here
            return url, cv2.CAP_FFMPEG, "stream"
        return url, cv2.CAP_ANY, "file"

    def probe_kind(self) -> str:
        """What the URL names: ``device``, ``stream``, ``gstreamer`` or ``file``."""
        return self._target()[2]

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

    @property
    def finite(self) -> bool:
        return getattr(self, "kind", None) == "file"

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
