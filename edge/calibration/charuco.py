"""ChArUco boards: a chessboard with an ArUco marker in every white square, so each inner corner
is known by its id and a view that sees only part of the board still counts.

A board is named by its *squares* ``squares_x x squares_y`` (OpenCV's ``CharucoBoard`` size; it
has ``(squares_x - 1) x (squares_y - 1)`` inner corners), the side of a square and of a marker
(in metres or any unit, like the chessboard's), and the marker dictionary (``DICT_4X4_50``...).
Board coordinates are OpenCV's: the origin at the board's outer top-left corner, x along the
rows, y down, z = 0 on the board; inner corner ``id`` sits at
``((id % cols) + 1, (id // cols) + 1) * square_m``. OpenCV 4.6 changed the pattern of boards
with an even number of rows; ``legacy_pattern`` reads boards printed by older versions.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Union

import numpy as np

from edge.calibration.chessboard import (
    DEFAULT_MIN_SHARPNESS,
    BoardView,
    ImageLike,
    RejectedView,
    board_sharpness,
    load_gray,
)
from edge.errors import ConfigError
from edge.lazy import cv2 as _cv2

log = logging.getLogger(__name__)

#: Views with fewer corners than this are rejected: too little to pin a pose down.
MIN_CHARUCO_CORNERS = 6
DEFAULT_DICTIONARY = "DICT_4X4_50"


def _dictionary_key(name: str) -> str:
    """``"4x4_50"`` or ``"dict_4x4_50"`` to OpenCV's ``"DICT_4X4_50"``."""
    key = str(name).strip().upper()
    return key if key.startswith("DICT_") else "DICT_" + key


def _dictionary_id(name: str) -> int:
    cv2 = _cv2()
    key = _dictionary_key(name)
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        known = sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_"))
        raise ConfigError(f"--dict: unknown ArUco dictionary {name!r}; choose from {', '.join(known)}")
    return value


@lru_cache(maxsize=16)
def _cv_board(squares_xy: tuple[int, int], square_m: float, marker_m: float, dictionary: str, legacy: bool):
    cv2 = _cv2()
    d = cv2.aruco.getPredefinedDictionary(_dictionary_id(dictionary))
    board = cv2.aruco.CharucoBoard(squares_xy, square_m, marker_m, d)
    board.setLegacyPattern(bool(legacy))
    return board


@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board of ``squares_x x squares_y`` squares of ``square_m`` with markers of
    ``marker_m`` from ``dictionary``; views with under ``min_corners`` corners are rejected."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = DEFAULT_DICTIONARY
    legacy_pattern: bool = False
    min_corners: int = MIN_CHARUCO_CORNERS

    kind = "charuco"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError(f"--charuco: needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not (self.square_m > 0 and np.isfinite(self.square_m)):
            raise ConfigError(f"--square: must be a positive length, got {self.square_m}")
        if not (0 < self.marker_m < self.square_m):
            raise ConfigError(
                f"--marker: the marker side must be positive and smaller than the square ({self.square_m:g}), got {self.marker_m:g}"
            )
        if self.min_corners < 4:
            raise ConfigError(f"charuco: min_corners must be at least 4, got {self.min_corners}")
        _dictionary_id(self.dictionary)
        object.__setattr__(self, "dictionary", _dictionary_key(self.dictionary))
        n_markers = (self.squares_x * self.squares_y) // 2
        available = int(self.cv_board().getDictionary().bytesList.shape[0])
        if n_markers > available:
            raise ConfigError(
                f"--dict: a {self.squares_x}x{self.squares_y} board needs {n_markers} markers but "
                f"{self.dictionary} has only {available}; take a larger dictionary (e.g. DICT_4X4_100)"
            )

    @classmethod
    def parse(
        cls, spec: str, square_m: float, marker_m: float, dictionary: str = DEFAULT_DICTIONARY, legacy_pattern: bool = False
    ) -> "CharucoBoard":
        """``"10x7"`` (squares, across x down) and the square and marker sides."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", str(spec))
        if not m:
            raise ConfigError(f"--charuco: expected squares as SQUARES_XxSQUARES_Y like 10x7, got {spec!r}")
        return cls(int(m.group(1)), int(m.group(2)), float(square_m), float(marker_m), dictionary, bool(legacy_pattern))

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard`` (shared, cached: do not modify it)."""
        return _cv_board((self.squares_x, self.squares_y), float(self.square_m), float(self.marker_m), self.dictionary, self.legacy_pattern)

    @property
    def cols(self) -> int:
        """Inner corners along x."""
        return self.squares_x - 1

    @property
    def rows(self) -> int:
        """Inner corners along y."""
        return self.squares_y - 1

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the whole board (its squares)."""
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)

    def object_points(self) -> np.ndarray:
        """(N, 3) float32 positions of all inner corners, indexed by corner id."""
        ids = np.arange(self.n_corners)
        xy = np.column_stack([ids % self.cols + 1, ids // self.cols + 1]) * self.square_m
        return np.column_stack([xy, np.zeros(self.n_corners)]).astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "type": "charuco",
            "squares_x_y": [self.squares_x, self.squares_y],
            "square_m": float(self.square_m),
            "marker_m": float(self.marker_m),
            "dictionary": self.dictionary,
            "legacy_pattern": bool(self.legacy_pattern),
        }

    def image(self, px_per_square: int = 100, margin_px: int = 0) -> np.ndarray:
        """The board as a grey image to print (``squares * px_per_square`` plus margins)."""
        if px_per_square < 8:
            raise ConfigError(f"charuco image: px_per_square must be at least 8, got {px_per_square}")
        size = (self.squares_x * px_per_square + 2 * margin_px, self.squares_y * px_per_square + 2 * margin_px)
        return self.cv_board().generateImage(size, marginSize=int(margin_px), borderBits=1)

    def detect(self, image: ImageLike, name: str = "", min_sharpness: float = DEFAULT_MIN_SHARPNESS) -> Union[BoardView, RejectedView]:
        """:func:`detect_charuco` on this board."""
        return detect_charuco(image, self, name, min_sharpness)


def detect_charuco(
    image: ImageLike,
    board: CharucoBoard,
    name: str = "",
    min_sharpness: float = DEFAULT_MIN_SHARPNESS,
) -> Union[BoardView, RejectedView]:
    """Find the markers, then the inner corners between them (OpenCV's CharucoDetector, which
    refines them to sub-pixel), sorted by id. A :class:`RejectedView` with the reason when no
    marker is found, under ``board.min_corners`` corners are found, they lie on one line, or the
    board is blurred."""
    cv2 = _cv2()
    name = name or (str(image) if not isinstance(image, np.ndarray) else "image")
    gray = load_gray(image, name)
    h, w = gray.shape[:2]
    detector = cv2.aruco.CharucoDetector(board.cv_board())
    corners, ids, _marker_corners, marker_ids = detector.detectBoard(gray)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    n = 0 if ids is None else len(ids)
    if n_markers == 0:
        whole = float(cv2.Laplacian(gray, cv2.CV_64F).var())
        if whole < min_sharpness / 10.0:
            return RejectedView(name, f"board not found; the image looks blurred (variance of Laplacian {whole:.1f})")
        return RejectedView(name, f"board not found (no {board.dictionary} markers)")
    if n < board.min_corners:
        return RejectedView(
            name, f"too few corners ({n} of {board.n_corners} from {n_markers} markers; at least {board.min_corners} needed)"
        )
    ids = np.asarray(ids, dtype=np.int64).ravel()
    corners = np.asarray(corners, dtype=np.float32).reshape(-1, 2)
    order = np.argsort(ids, kind="stable")
    ids, corners = ids[order], corners[order]
    if board.cv_board().checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return RejectedView(name, f"the {n} corners found lie on one line: show more of the board")
    sharp = board_sharpness(gray, corners)
    if sharp < min_sharpness:
        return RejectedView(
            name, f"blurred (variance of Laplacian on the board {sharp:.0f} < {min_sharpness:.0f}): hold still or add light"
        )
    ids.flags.writeable = False
    return BoardView(name, corners, (w, h), sharp, ids)
