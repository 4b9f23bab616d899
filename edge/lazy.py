"""Lazy OpenCV import for modules that need ``cv2`` in only some functions.

Importing OpenCV costs start-up time and memory; pure-numpy users of a module (metrics, camera
geometry, configuration checks) should not pay for it. Such modules call :func:`cv2` where they
need it. A vocabulary module: ``drivers/``, ``detectors/`` and ``sim/`` may import it.
"""

from __future__ import annotations

from types import ModuleType

# The distribution that provides ``cv2`` (pyproject's dependency).
OPENCV_PACKAGE = "opencv-python-headless"


def cv2() -> ModuleType:
    """The imported ``cv2`` module; :class:`ImportError` naming the package when it is missing."""
    try:
        import cv2 as module
    except ImportError as exc:
        raise ImportError(f"OpenCV (cv2) is not installed: pip install {OPENCV_PACKAGE}") from exc
    return module
