"""Fixtures of the calibration tests: the real OpenCV stereo sample, calibrated once."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge.calibration.chessboard import Board
from tests.data_paths import SHARED_DATA

OPENCV_SAMPLE = SHARED_DATA / "calibration" / "opencv-stereo-9x6"


@pytest.fixture(scope="session")
def opencv_sample() -> Path:
    if not OPENCV_SAMPLE.is_dir():
        pytest.skip(f"real calibration data {OPENCV_SAMPLE} is absent")
    return OPENCV_SAMPLE


@pytest.fixture(scope="session")
def sample_files(opencv_sample) -> tuple[list[str], list[str]]:
    left = sorted(str(p) for p in opencv_sample.glob("left*.jpg"))
    right = sorted(str(p) for p in opencv_sample.glob("right*.jpg"))
    return left, right


@pytest.fixture(scope="session")
def sample_board() -> Board:
    return Board(9, 6, 1.0)  # the square size is not published: calibrate in squares


@pytest.fixture(scope="session")
def real_stereo(sample_files, sample_board):
    from edge.calibration.stereo import calibrate_stereo

    left, right = sample_files
    return calibrate_stereo(left, right, sample_board)
