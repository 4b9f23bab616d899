"""Annotated pictures written to disk: a video (``.mp4``, ``.avi``, ... through OpenCV's
``VideoWriter``) or a folder of PNGs, one image per frame, drawn by :func:`edge.annotate.annotate`.
``edge replay DIR --render out.mp4`` and ``edge measure --render DIR`` use it."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from edge.annotate import annotate
from edge.errors import ConfigError
from edge.lazy import cv2
from edge.types import Target

log = logging.getLogger(__name__)

__all__ = ["VIDEO_SUFFIXES", "FrameRenderer"]

#: Suffixes written as a video (mp4v); any other path is a folder of PNGs.
VIDEO_SUFFIXES = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "mp4v"}


class FrameRenderer:
    """Writes annotated frames to ``path``: a video at ``fps`` when the path has a video suffix,
    else PNGs ``NNNNNN.png`` (or the names given to :meth:`write`) in that folder."""

    def __init__(self, path: str | Path, fps: float = 15.0) -> None:
        self.path = Path(path)
        self.fps = float(fps) if fps and fps > 0 else 15.0
        self.fourcc = VIDEO_SUFFIXES.get(self.path.suffix.lower())
        self._writer = None
        self._size: Optional[tuple[int, int]] = None
        self.frames = 0
        try:
            if self.fourcc is None:
                self.path.mkdir(parents=True, exist_ok=True)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--render {self.path}: cannot write there: {exc}") from None

    def write(self, image_bgr: np.ndarray, targets: Iterable[Target], *, name: Optional[str] = None,
              fps: Optional[float] = None, status: Optional[str] = None) -> np.ndarray:
        """Annotate one frame and write it; returns the annotated image."""
        out = annotate(image_bgr, list(targets), fps=fps, status=status)
        if self.fourcc is None:
            target = self.path / (name or f"{self.frames:06d}.png")
            if not cv2().imwrite(str(target), out):
                raise ConfigError(f"--render {target}: cannot be written")
        else:
            self._write_video(out)
        self.frames += 1
        return out

    def _write_video(self, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        if self._writer is None:
            c = cv2()
            self._writer = c.VideoWriter(str(self.path), c.VideoWriter_fourcc(*self.fourcc), self.fps, (w, h))
            if not self._writer.isOpened():
                raise ConfigError(f"--render {self.path}: OpenCV cannot write {self.fourcc} video there")
            self._size = (w, h)
        if (w, h) != self._size:  # a video has one size: later frames are fitted to the first
            image = cv2().resize(image, self._size)
        self._writer.write(image)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self.frames:
            log.info("rendered %d frames to %s", self.frames, self.path)

