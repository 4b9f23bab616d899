"""Stereo frame sources: two cameras captured as a synchronized pair, one side-by-side stereo
device split into halves, and pairs of image files. Every frame is
``Frame(image=left, right=right)``; rectification is not done here (see edge/ranging/stereo.py).

URL forms (:func:`open_stereo_source`):

- ``LEFT`` + ``right_url=RIGHT`` with two devices (``/dev/video0`` + ``/dev/video2``, camera
  indices ``0`` + ``1``, two video files, two stream URLs): :class:`StereoPairSource`;
- ``LEFT`` + ``right_url=RIGHT`` with two image folders, two globs (``left/*.png``) or two image
  files: :class:`ImagePairSource`;
- ``/dev/video0?sbs=1`` (or ``0?sbs=1``, a video file ``pair.mp4?sbs=1``): one device whose frames
  hold the left view in the left half and the right view in the right half,
  :class:`SideBySideSource`; ``sbs=swap`` when the device puts the right view first.

``sim://...?stereo=B`` scenes are rendered as pairs by :class:`drivers.sim.SimSource`.

``width`` and ``height`` are always the size of ONE view (what the intrinsics are scaled to): each
of two devices is asked for it, a side-by-side device for ``2·width`` x ``height``.

Synchronization of two devices: one capture thread calls ``grab()`` on both (which only latches
the newest frame of each, quickly, so the two exposures are as close as the devices allow) and then
``retrieve()`` on both (the slow decode). The pair's skew is the difference of the two grab
timestamps: the devices' own buffer timestamps (``CAP_PROP_POS_MSEC``, the V4L2 buffer time; for
two files their positions) when both report one, else the host's monotonic clock when each ``grab()`` returned. ``stats`` then
carries the skew median (over the last 256 pairs) and maximum (since open) in nanoseconds.
"""

from __future__ import annotations

import dataclasses
import glob
import logging
import os
import re
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Protocol, Sequence, Union

import cv2
import numpy as np

from edge.errors import CameraError, CameraUnavailableError
from edge.types import Frame
from edge.urls import parse_url, split_query
from drivers.source import Pacer, SourceStats, ThreadedSource

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff", ".webp")
SKEW_WINDOW = 256


# ------------------------------------------------------------------------------------------------
# pairs of image files
# ------------------------------------------------------------------------------------------------
def load_image(path: Union[str, Path]) -> np.ndarray:
    """An image file as BGR uint8 (grey images are expanded to 3 channels); CameraError naming
    the file when it is missing or cannot be decoded."""
    p = Path(path)
    if not p.is_file():
        raise CameraError(f"{p}: no such image file")
    image = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if image is None:
        raise CameraError(f"{p}: cannot decode the image")
    return image


def load_pair(left_path: Union[str, Path], right_path: Union[str, Path], *, seq: int = 0) -> Frame:
    """One stereo pair from two image files (``edge measure LEFT --right RIGHT``), as a Frame with
    ``right`` set; the two images must have the same size."""
    left, right = load_image(left_path), load_image(right_path)
    if left.shape != right.shape:
        raise CameraError(
            f"{left_path} is {left.shape[1]}x{left.shape[0]} but {right_path} is {right.shape[1]}x{right.shape[0]}: "
            "the two views of a stereo pair must have the same size"
        )
    return Frame(image=left, right=right, t_mono_ns=time.monotonic_ns(), seq=seq, source=f"{left_path}|{right_path}")


def _natural_key(p: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _image_files(spec: str) -> list[Path]:
    """The image files a folder, a glob pattern or a single file names, in natural order."""
    if any(c in spec for c in "*?["):
        files = [Path(f) for f in glob.glob(spec)]
    elif Path(spec).is_dir():
        files = list(Path(spec).iterdir())
    else:
        files = [Path(spec)] if Path(spec).is_file() else []
    return sorted((f for f in files if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)


def is_image_spec(spec: str) -> bool:
    """True for an image folder, a glob pattern or an image file (what :class:`ImagePairSource`
    reads), False for devices, video files and streams."""
    if any(c in spec for c in "*?[") and "://" not in spec:
        return True
    p = Path(spec)
    return p.is_dir() or (p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def pair_image_files(left: str, right: str) -> list[tuple[Path, Path]]:
    """Pairs of (left, right) files: by identical file name when both sides hold the same names
    (KITTI's image_2/ image_3/), else by natural sort order when both hold as many files
    (left0001.png / right0001.png); CameraError otherwise."""
    lf, rf = _image_files(left), _image_files(right)
    if not lf or not rf:
        empty = left if not lf else right
        raise CameraError(f"{empty}: no image files ({', '.join(IMAGE_SUFFIXES)})")
    lnames, rnames = [p.name for p in lf], [p.name for p in rf]
    if len(lf) > 1 and set(lnames) == set(rnames):
        by_name = {p.name: p for p in rf}
        return [(p, by_name[p.name]) for p in lf]
    if len(lf) != len(rf):
        raise CameraError(f"{left} holds {len(lf)} images but {right} holds {len(rf)}, with different names: "
                          "cannot pair them (give the same names or the same number of files)")
    return list(zip(lf, rf))


class ImagePairSource(ThreadedSource):
    """Stereo pairs from two image folders, two globs or two files (see :func:`pair_image_files`),
    at ``fps`` (0: as fast as the consumer reads, nothing dropped), once or in a ``loop``. A pair
    that cannot be loaded (a file that does not decode, two sizes) is skipped with a warning and
    counted in ``skipped``; only a whole pass without one good pair fails the source."""

    def __init__(self, left: Union[str, Path], right: Union[str, Path], *, fps: Optional[float] = None,
                 loop: bool = False) -> None:
        super().__init__(f"{left}|{right}")
        self.left_spec, self.right_spec = str(left), str(right)
        self.fps = float(fps or 0.0)
        self.loop = loop
        self.pairs: list[tuple[Path, Path]] = []
        self.skipped = 0
        self._i = 0
        self._pacer: Optional[Pacer] = None

    def _open_device(self) -> None:
        self.pairs = pair_image_files(self.left_spec, self.right_spec)
        self._i = 0
        self._pacer = Pacer(self.fps, self._stop)
        self.synchronous = self.fps <= 0
        log.info("%s: %d stereo pairs, fps=%s, loop=%s", self.name, len(self.pairs), self.fps or "max", self.loop)

    @property
    def finite(self) -> bool:
        return not self.loop

    def _grab(self):
        self._pacer.wait()
        for _ in range(len(self.pairs)):  # at most one pass per frame
            if self._i >= len(self.pairs):
                if not self.loop:
                    return None
                self._i = 0
            lp, rp = self.pairs[self._i]
            self._i += 1
            try:
                frame = load_pair(lp, rp)
            except CameraError as exc:
                self.skipped += 1
                log.warning("%s; pair skipped (%d skipped so far)", exc, self.skipped)
                continue
            return frame.image, {"right": frame.right, "source": frame.source}  # each frame names its files
        if self._i >= len(self.pairs) and not self.loop:
            return None
        raise CameraError(f"{self.name}: none of its {len(self.pairs)} stereo pairs can be loaded")

    def _close_device(self) -> None:
        pass


# ------------------------------------------------------------------------------------------------
# devices
# ------------------------------------------------------------------------------------------------
class VideoCaptureLike(Protocol):
    """What the stereo drivers use of ``cv2.VideoCapture`` (fakes implement the same)."""

    def grab(self) -> bool: ...

    def retrieve(self) -> tuple[bool, Optional[np.ndarray]]: ...

    def read(self) -> tuple[bool, Optional[np.ndarray]]: ...

    def set(self, prop: int, value: float) -> bool: ...

    def get(self, prop: int) -> float: ...

    def release(self) -> None: ...


CaptureFactory = Callable[[str], VideoCaptureLike]


def _is_file(url: str) -> bool:
    return "://" not in url and "!" not in url and Path(url).is_file()


def default_capture_factory(url: str) -> VideoCaptureLike:
    """``cv2.VideoCapture`` for a camera index, ``/dev/videoN`` (V4L2 on Linux), a video file, a
    stream URL or a GStreamer pipeline."""
    if "!" in url:
        return cv2.VideoCapture(url, cv2.CAP_GSTREAMER)
    v4l2 = cv2.CAP_V4L2 if os.name == "posix" and Path("/dev").is_dir() else cv2.CAP_ANY
    if url.isdigit():
        return cv2.VideoCapture(int(url), v4l2)
    if re.fullmatch(r"/dev/video\d+", url):
        return cv2.VideoCapture(url, v4l2)
    return cv2.VideoCapture(url, cv2.CAP_ANY)


def open_capture(url: str, factory: CaptureFactory, *, width: Optional[int] = None, height: Optional[int] = None,
                 fps: Optional[float] = None, fourcc: Optional[str] = None) -> VideoCaptureLike:
    """Open one capture and apply the requested format (fourcc first: two USB cameras on one bus
    usually need MJPG). CameraError naming the URL when it does not open."""
    if not _is_file(url) and url.startswith("/dev/") and not Path(url).exists():
        raise CameraUnavailableError(f"{url}: no such video device")
    try:
        cap = factory(url)
    except cv2.error as exc:
        raise CameraError(f"{url}: OpenCV cannot open it: {exc}") from exc
    is_opened = getattr(cap, "isOpened", None)
    if is_opened is not None and not is_opened():
        cap.release()
        raise CameraError(f"{url}: cannot open (is it connected, readable and supported by this OpenCV build?)")
    if fourcc:
        cap.set(cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter_fourcc(*fourcc)))
    if width:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(width))
    if height:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(height))
    if not _is_file(url):
        if fps:
            cap.set(cv2.CAP_PROP_FPS, float(fps))
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1.0)  # latch the newest frame, not a queued one
    return cap


def _check_fourcc(url: str, fourcc: Optional[str]) -> None:
    if fourcc is not None and len(fourcc) != 4:
        raise CameraError(f"{url}: fourcc must be 4 characters (e.g. MJPG, YUYV), got {fourcc!r}")


def _as_bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image


@dataclass(frozen=True)
class StereoSourceStats(SourceStats):
    """SourceStats plus the left/right time skew of the pairs (right grab minus left grab, in
    nanoseconds; None before the first pair or for a single side-by-side device) and where the
    timestamps came from (``device`` or ``host``)."""

    pairs: int = 0
    skew_median_ns: Optional[int] = None
    skew_max_ns: Optional[int] = None
    skew_source: str = ""


class SkewMeter:
    """Collects pair skews: the median of the last ``window`` and the largest magnitude seen."""

    def __init__(self, window: int = SKEW_WINDOW) -> None:
        self._recent: deque[int] = deque(maxlen=window)
        self.n = 0
        self.max_abs_ns: Optional[int] = None
        self.source = ""

    def add(self, skew_ns: int, source: str) -> None:
        self._recent.append(int(skew_ns))
        self.n += 1
        self.source = source
        if self.max_abs_ns is None or abs(skew_ns) > self.max_abs_ns:
            self.max_abs_ns = abs(int(skew_ns))

    @property
    def median_ns(self) -> Optional[int]:
        return int(np.median(np.fromiter(self._recent, np.int64))) if self._recent else None


class StampedSource(ThreadedSource):
    """A ThreadedSource whose frames carry the grab time the driver measured (``t_mono_ns`` in the
    extras) instead of the time the frame was handed over."""

    def _make_frame(self, image: np.ndarray, extras: dict) -> Frame:
        extras = dict(extras)
        t_ns = extras.pop("t_mono_ns", None)
        frame = super()._make_frame(image, extras)
        return frame if t_ns is None else dataclasses.replace(frame, t_mono_ns=int(t_ns))


class StereoPairSource(StampedSource):
    """Two devices (or two video files) captured as one synchronized pair; see the module
    docstring. ``capture_factory(url)`` makes the captures (default ``cv2.VideoCapture``); pass
    fakes in tests. A device that stops delivering for ``max_failures`` grabs in a row fails the
    source (CameraError); two files end it at the shorter one's end. ``t_mono_ns`` of a frame is
    the host time of the left grab."""

    def __init__(self, left_url: str, right_url: str, *, width: Optional[int] = None, height: Optional[int] = None,
                 fps: Optional[float] = None, fourcc: Optional[str] = None,
                 capture_factory: Optional[CaptureFactory] = None, max_failures: int = 5) -> None:
        super().__init__(f"{left_url}|{right_url}")
        _check_fourcc(self.name, fourcc)
        self.left_url, self.right_url = str(left_url), str(right_url)
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self._factory = capture_factory or default_capture_factory
        self.max_failures = int(max_failures)
        self._caps: Optional[tuple[VideoCaptureLike, VideoCaptureLike]] = None
        self._files = False
        self._failures = 0
        self._skew = SkewMeter()
        self._pacer: Optional[Pacer] = None

    def _open_device(self) -> None:
        kw = dict(width=self.width, height=self.height, fps=self.fps, fourcc=self.fourcc)
        left = open_capture(self.left_url, self._factory, **kw)
        try:
            right = open_capture(self.right_url, self._factory, **kw)
        except CameraError:
            left.release()
            raise
        self._caps = (left, right)
        self._files = _is_file(self.left_url) and _is_file(self.right_url)
        self._failures = 0
        self._pacer = Pacer(float(self.fps or 0.0) if self._files else 0.0, self._stop)
        self.synchronous = self._files and not self.fps  # unpaced files: nothing dropped
        log.info("%s: stereo pair opened (%s)", self.name, "files" if self._files else "devices")

    @property
    def finite(self) -> bool:
        return bool(getattr(self, "_files", False))

    def _grab(self):
        left, right = self._caps
        while True:
            self._pacer.wait()
            ok_l = left.grab()
            t_l = time.monotonic_ns()
            ok_r = right.grab()
            t_r = time.monotonic_ns()
            if ok_l and ok_r:
                pair = self._retrieve(left, right)
                if pair is not None:
                    break
            if self._files:
                return None  # the shorter file ended
            self._failures += 1
            side = "left" if not ok_l else "right"
            if self._failures >= self.max_failures:
                raise CameraError(f"{self.name}: the {side} camera stopped delivering frames "
                                  f"({self._failures} failed grabs in a row)")
            if self._stop.wait(0.01):
                return None
        self._failures = 0
        dev_l, dev_r = left.get(cv2.CAP_PROP_POS_MSEC), right.get(cv2.CAP_PROP_POS_MSEC)
        # files: their positions (0 at the start); devices: buffer times (0 = not reported)
        if (dev_l >= 0 and dev_r >= 0) if self._files else (dev_l > 0 and dev_r > 0):
            self._skew.add(int(round((dev_r - dev_l) * 1e6)), "device")
        else:
            self._skew.add(t_r - t_l, "host")
        img_l, img_r = pair
        return img_l, {"right": img_r, "t_mono_ns": t_l}

    def _retrieve(self, left: VideoCaptureLike, right: VideoCaptureLike) -> Optional[tuple[np.ndarray, np.ndarray]]:
        ok_l, img_l = left.retrieve()
        ok_r, img_r = right.retrieve()
        if not (ok_l and ok_r) or img_l is None or img_r is None:
            return None
        img_l, img_r = _as_bgr(img_l), _as_bgr(img_r)
        if img_l.shape != img_r.shape:
            raise CameraError(
                f"{self.name}: the left camera gives {img_l.shape[1]}x{img_l.shape[0]} but the right one "
                f"{img_r.shape[1]}x{img_r.shape[0]}; set the same width and height for both"
            )
        return img_l, img_r

    def _close_device(self) -> None:
        if self._caps is not None:
            for cap in self._caps:
                cap.release()
            self._caps = None

    @property
    def stats(self) -> StereoSourceStats:
        base = super().stats
        return StereoSourceStats(base.captured, base.dropped, base.delivered, self._skew.n,
                                 self._skew.median_ns, self._skew.max_abs_ns, self._skew.source)


def split_side_by_side(image: np.ndarray, swap: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) halves of a side-by-side frame (copies, so the halves are contiguous);
    ``swap`` when the right view comes first. CameraError for an odd width."""
    h, w = image.shape[:2]
    if w % 2:
        raise CameraError(f"side-by-side frame is {w} px wide: an odd width cannot be split into two equal views")
    a, b = image[:, : w // 2].copy(), image[:, w // 2:].copy()
    return (b, a) if swap else (a, b)


def parse_sbs_url(url: str) -> Optional[tuple[str, bool]]:
    """``(device, swap)`` for ``DEVICE?sbs=1`` / ``DEVICE?sbs=swap``, None when the URL has no
    ``sbs`` option; CameraError for a bad value or other options."""
    base, query = split_query(url)
    if not query:
        return None
    q = parse_url(url, error=CameraError).options
    if "sbs" not in q:
        return None
    q.check(("sbs",), "a side-by-side device")
    value = q["sbs"].strip().lower()
    if value in ("1", "true", "yes", "lr"):
        return base, False
    if value in ("swap", "rl"):
        return base, True
    raise CameraError(f"{url}: sbs={q['sbs']!r}; use sbs=1 (left view in the left half) or sbs=swap")


class SideBySideSource(StampedSource):
    """One device whose frames hold both views side by side (many USB stereo cameras); each frame
    is split in the middle. ``width`` and ``height`` are the size of ONE view, as for every stereo
    source (the size the intrinsics are scaled to): the device is asked for ``2·width`` x
    ``height``. The two views are exposed together by the device, so there is no skew to measure."""

    def __init__(self, url: str, *, width: Optional[int] = None, height: Optional[int] = None,
                 fps: Optional[float] = None, fourcc: Optional[str] = None, swap: bool = False,
                 capture_factory: Optional[CaptureFactory] = None, max_failures: int = 5) -> None:
        super().__init__(url)
        _check_fourcc(url, fourcc)
        self.url = str(url)
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self.swap = swap
        self._factory = capture_factory or default_capture_factory
        self.max_failures = int(max_failures)
        self._cap: Optional[VideoCaptureLike] = None
        self._file = False
        self._failures = 0
        self._pacer: Optional[Pacer] = None
        self._size_checked = False

    def _open_device(self) -> None:
        self._cap = open_capture(self.url, self._factory, width=2 * int(self.width) if self.width else None,
                                 height=self.height, fps=self.fps, fourcc=self.fourcc)
        self._size_checked = False
        self._file = _is_file(self.url)
        self._failures = 0
        self._pacer = Pacer(float(self.fps or 0.0) if self._file else 0.0, self._stop)
        self.synchronous = self._file and not self.fps

    @property
    def finite(self) -> bool:
        return self._file

    def _grab(self):
        while True:
            self._pacer.wait()
            ok = self._cap.grab()
            t_ns = time.monotonic_ns()
            if ok:
                ok, image = self._cap.retrieve()
                if ok and image is not None:
                    break
            if self._file:
                return None
            self._failures += 1
            if self._failures >= self.max_failures:
                raise CameraError(f"{self.url}: the device stopped delivering frames ({self._failures} failed grabs in a row)")
            if self._stop.wait(0.01):
                return None
        self._failures = 0
        left, right = split_side_by_side(_as_bgr(image), self.swap)
        if not self._size_checked:
            self._size_checked = True
            got_wh = (left.shape[1], left.shape[0])
            want_wh = (self.width or got_wh[0], self.height or got_wh[1])
            if got_wh != want_wh:
                log.warning("%s: asked for %dx%d per view (%dx%d side by side), the device gives %dx%d per view",
                            self.url, want_wh[0], want_wh[1], 2 * want_wh[0], want_wh[1], *got_wh)
        return left, {"right": right, "t_mono_ns": t_ns}

    def _close_device(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def stats(self) -> StereoSourceStats:
        base = super().stats
        return StereoSourceStats(base.captured, base.dropped, base.delivered, base.captured, None, None, "")


# ------------------------------------------------------------------------------------------------
# dispatch
# ------------------------------------------------------------------------------------------------
STEREO_FORMS = (
    "LEFT with right_url RIGHT (two devices /dev/videoN or indices, two video files, two image folders, "
    "two globs or two image files), or one side-by-side device DEVICE?sbs=1 (sbs=swap: right view first)"
)


def open_stereo_source(url: str, right_url: Optional[str] = None, *, width: Optional[int] = None,
                       height: Optional[int] = None, fps: Optional[float] = None, fourcc: Optional[str] = None,
                       capture_factory: Optional[CaptureFactory] = None) -> ThreadedSource:
    """The stereo source for ``url`` (+ ``right_url``), not opened yet (see the module docstring);
    CameraError naming the URL and the accepted forms otherwise."""
    if not isinstance(url, str) or not url.strip():
        raise CameraError(f"stereo source url {url!r}: empty; accepted: {STEREO_FORMS}")
    url = url.strip()
    if right_url is not None:
        right_url = str(right_url).strip()
        if parse_sbs_url(url) is not None:
            raise CameraError(f"{url}: a side-by-side device carries both views; do not also give right_url {right_url}")
        left_img, right_img = is_image_spec(url), is_image_spec(right_url)
        if left_img and right_img:
            return ImagePairSource(url, right_url, fps=fps)
        if left_img != right_img:
            raise CameraError(f"{url} and {right_url}: one is an image folder/file and the other is not; "
                              f"give two of the same kind ({STEREO_FORMS})")
        return StereoPairSource(url, right_url, width=width, height=height, fps=fps, fourcc=fourcc,
                                capture_factory=capture_factory)
    sbs = parse_sbs_url(url)
    if sbs is not None:
        device, swap = sbs
        return SideBySideSource(device, width=width, height=height, fps=fps, fourcc=fourcc, swap=swap,
                                capture_factory=capture_factory)
    raise CameraError(f"{url}: not a stereo source on its own; accepted: {STEREO_FORMS}")


__all__: Sequence[str] = (
    "CaptureFactory", "ImagePairSource", "SideBySideSource", "StampedSource", "SkewMeter", "StereoPairSource", "StereoSourceStats",
    "VideoCaptureLike", "default_capture_factory", "is_image_spec", "load_image", "load_pair", "open_capture",
    "open_stereo_source", "pair_image_files", "parse_sbs_url", "split_side_by_side",
)
