"""edge.lazy.cv2: the imported OpenCV module, or an ImportError that names the package."""

from __future__ import annotations

import sys

import pytest

from edge.lazy import OPENCV_PACKAGE, cv2


def test_cv2_returns_the_opencv_module() -> None:
    module = cv2()
    assert module is sys.modules["cv2"]
    assert callable(module.resize)


def test_missing_opencv_names_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "cv2", None)  # makes `import cv2` raise ImportError
    with pytest.raises(ImportError, match=OPENCV_PACKAGE):
        cv2()
