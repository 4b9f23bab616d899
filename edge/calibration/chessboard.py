"""Chessboard boards and their detection in images: the shared first step of every calibration.

A board is named by its *inner* corners, ``cols x rows`` (OpenCV's ``patternSize``), and the side
of one square in metres (or any unit: the results come out in the same unit). Board coordinates:
x along a row of corners, y down the columns, z = 0 on the board (z points into the board, away
from a camera that sees its printed face).

A ChArUco board (``edge.calibration.charuco.CharucoBoard``) has the same interface (``detect``,
``object_points``, ``to_dict``, ``kind``); its views carry the ids of the corners found, since a
partial view sees only some of them. ``view_object_points`` and ``matched_corners`` hide the
difference from the calibration code.
"""

from __future__ import annotations

import glob as _glob
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from edge.errors import CalibrationError, ConfigError
from edge.lazy import cv2 as _cv2
from edge.progress import Progress

log = logging.getLogger(__name__)

#: Default blur threshold: variance of the Laplacian inside the board, with the board's contrast
#: stretched to 0..255. Sharp 640x480 photos of a 9x6 board give 400-1000; a Gaussian blur of
#: sigma 1.5 px brings them to 60-90; sigma 2.5 px to about 20.
DEFAULT_MIN_SHARPNESS = 50.0

#: cornerSubPix half window as a share of the distance from a corner to its nearest neighbouring
#: corner in the image (:func:`corner_spacing_px`): each corner gets its own window, so a tilted
#: board's near and far ends both fit. A larger window holds more of the corner's two edges and
#: averages more noise and blur away, but takes in more of the edges' curvature (lens distortion)
#: and of the neighbouring squares: on sharp real photos a third of the spacing fits best, on
#: blurred and noisy ones half of it. So a view carries its corners refined with
#: ``_SUBPIX_STEP_SHARE`` and, as alternatives for the calibration to choose from by RMS, with
#: each of ``_SUBPIX_ALT_SHARES``.
_SUBPIX_STEP_SHARE = 0.3
_SUBPIX_ALT_SHARES = (0.2, 0.5)
_SUBPIX_HALF_MIN, _SUBPIX_HALF_MAX = 2, 30
PRIMARY_REFINEMENT = f"cornerSubPix, window {_SUBPIX_STEP_SHARE:g} of the square"


@dataclass(frozen=True)
class Board:
    """A chessboard with ``cols x rows`` inner corners and squares of ``square_m``."""

    cols: int
    rows: int
    square_m: float

    kind = "chessboard"

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 2:
            raise ConfigError(f"--board: needs at least 2x2 inner corners, got {self.cols}x{self.rows}")
        if not (self.square_m > 0 and np.isfinite(self.square_m)):
            raise ConfigError(f"--square: must be a positive length, got {self.square_m}")

    @classmethod
    def parse(cls, spec: str, square_m: float) -> "Board":
        """``"9x6"`` (inner corners, columns x rows) and a square size."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", str(spec))
        if not m:
            raise ConfigError(f"--board: expected inner corners as COLSxROWS like 9x6, got {spec!r}")
        return cls(int(m.group(1)), int(m.group(2)), float(square_m))

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def corner_box_m(self) -> tuple[float, float]:
        """Width and height of the box through the outer inner corners."""
        return ((self.cols - 1) * self.square_m, (self.rows - 1) * self.square_m)

    def object_points(self) -> np.ndarray:
        """(N, 3) float32 corner positions on the board, row by row, as OpenCV orders them."""
        ys, xs = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(self.n_corners)]) * self.square_m
        return pts.astype(np.float32)

    def to_dict(self) -> dict:
        return {"inner_corners_cols_rows": [self.cols, self.rows], "square_m": float(self.square_m)}

    def detect(
        self, image: "ImageLike", name: str = "", min_sharpness: float = DEFAULT_MIN_SHARPNESS, sb_alternative: bool = False
    ) -> Union["BoardView", "RejectedView"]:
        """:func:`detect_board` on this board."""
        return detect_board(image, self, name, min_sharpness, sb_alternative)


@dataclass(frozen=True, eq=False)
class BoardView:
    """One image in which the board was found: refined corners (N, 2) in OpenCV order, or, for a
    board whose corners carry ids (ChArUco), the corners found and their ``ids`` (N,), ascending.
    ``alternatives``: other estimates of the same corners, ``(how, corners (N, 2))``, see
    :func:`detect_board`; ``corners_px`` is the one named ``PRIMARY_REFINEMENT``."""

    name: str
    corners_px: np.ndarray
    image_size_wh: tuple[int, int]
    sharpness: float
    ids: Optional[np.ndarray] = None
    alternatives: tuple[tuple[str, np.ndarray], ...] = ()


@dataclass(frozen=True)
class RejectedView:
    """An image not used, and why."""

    name: str
    reason: str


ImageLike = Union[str, Path, np.ndarray]


def expand_images(pattern: Union[str, Sequence[str]], what: str = "--images") -> list[str]:
    """A glob (or a folder, or a list of files/globs) to a sorted list of existing files."""
    items = [pattern] if isinstance(pattern, (str, Path)) else list(pattern)
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            hits = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"))
        else:
            hits = sorted(_glob.glob(str(item)))
        out.extend(hits)
    if not out:
        raise ConfigError(f"{what}: no image files match {pattern!r}")
    return out


def load_gray(image: ImageLike, name: str = "") -> np.ndarray:
    """An image file or array as 8-bit grayscale (a new array; the caller's is not touched)."""
    cv2 = _cv2()
    if isinstance(image, np.ndarray):
        img = image
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        else:
            img = img.copy()
        if img.dtype != np.uint8:
            raise CalibrationError(f"{name or 'image'}: expected 8-bit pixels, got {img.dtype}")
        return img
    img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"{image}: cannot read the image file")
    return img


def board_sharpness(gray: np.ndarray, corners_px: np.ndarray) -> float:
    """Variance of the Laplacian inside the board's hull, with the board's contrast (5th-95th
    percentile) stretched to 0..255, so dim boards are not called blurred."""
    cv2 = _cv2()
    mask = np.zeros(gray.shape, np.uint8)
    hull = cv2.convexHull(np.round(corners_px).astype(np.int32).reshape(-1, 1, 2))
    cv2.fillConvexPoly(mask, hull, 1)
    inside = mask > 0
    if np.count_nonzero(inside) < 16:
        return 0.0
    lap = cv2.Laplacian(gray, cv2.CV_64F)[inside]
    lo, hi = np.percentile(gray[inside], [5, 95])
    contrast = max(float(hi - lo), 1.0) / 255.0
    return float(lap.var() / contrast**2)


def corner_spacing_px(corners_px: np.ndarray, board: Board) -> np.ndarray:
    """(N,) distance in pixels from each corner to its nearest neighbour along the board's rows
    and columns (the square size in the image, where that corner is)."""
    grid = np.asarray(corners_px, dtype=np.float64).reshape(board.rows, board.cols, 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    near = np.full((board.rows, board.cols), np.inf)
    near[:, :-1] = np.minimum(near[:, :-1], dx)
    near[:, 1:] = np.minimum(near[:, 1:], dx)
    near[:-1, :] = np.minimum(near[:-1, :], dy)
    near[1:, :] = np.minimum(near[1:, :], dy)
    return near.ravel()


def refine_corners(gray: np.ndarray, corners_px: np.ndarray, board: Board, share: float = _SUBPIX_STEP_SHARE) -> np.ndarray:
    """cornerSubPix on each corner with a half window of ``share`` of its spacing
    (:func:`corner_spacing_px`), corners of one window size refined together."""
    cv2 = _cv2()
    corners = np.asarray(corners_px, dtype=np.float32).reshape(-1, 2)
    half = np.clip(np.floor(share * corner_spacing_px(corners, board)), _SUBPIX_HALF_MIN, _SUBPIX_HALF_MAX).astype(int)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    out = corners.copy()
    for hw in np.unique(half):
        sel = np.flatnonzero(half == hw)
        pts = corners[sel].reshape(-1, 1, 2).copy()
        out[sel] = cv2.cornerSubPix(gray, pts, (int(hw), int(hw)), (-1, -1), crit).reshape(-1, 2)
    return out


def _accurate_sb_corners(gray: np.ndarray, board: Board, corners_px: np.ndarray) -> Optional[np.ndarray]:
    """The sector-based detector's own sub-pixel corners (``CALIB_CB_ACCURACY``), put in the order
    of ``corners_px``; ``None`` where it does not find the board or its corners do not pair one
    to one with ``corners_px`` (each within a third of the local square size)."""
    cv2 = _cv2()
    # Only the board and a margin of two squares round it are searched: the detector's time
    # grows with the image area, and nothing outside that margin changes its corners.
    spacing = corner_spacing_px(corners_px, board)
    pad = 2.0 * float(np.max(spacing))
    h, w = gray.shape[:2]
    x0, y0 = (int(max(0, np.floor(v - pad))) for v in corners_px.min(axis=0))
    x1, y1 = int(min(w, np.ceil(corners_px[:, 0].max() + pad))), int(min(h, np.ceil(corners_px[:, 1].max() + pad)))
    found, sb = cv2.findChessboardCornersSB(np.ascontiguousarray(gray[y0:y1, x0:x1]), board.pattern_size, flags=cv2.CALIB_CB_ACCURACY)
    if not found or sb is None or len(sb) != board.n_corners:
        return None
    sb = sb.reshape(-1, 2).astype(np.float32) + np.array([x0, y0], np.float32)
    d = np.linalg.norm(corners_px[:, None, :] - sb[None, :, :], axis=2)
    nearest = np.argmin(d, axis=1)
    ok = len(set(nearest.tolist())) == len(nearest)
    ok = ok and bool(np.all(d[np.arange(len(nearest)), nearest] < spacing / 3.0))
    return sb[nearest] if ok else None


def detect_board(
    image: ImageLike,
    board: Board,
    name: str = "",
    min_sharpness: float = DEFAULT_MIN_SHARPNESS,
    sb_alternative: bool = False,
) -> Union[BoardView, RejectedView]:
    """Find the board's inner corners and refine them (:func:`refine_corners`: cornerSubPix with
    a window that follows the square size); a :class:`RejectedView` with the reason when the
    board is not found, too few corners are found, or the board is blurred. With
    ``sb_alternative`` the view also carries other estimates of the same corners, in the same
    order (``alternatives``): cornerSubPix with each of ``_SUBPIX_ALT_SHARES``, and the
    sector-based detector's accuracy mode where it finds the board; the intrinsic calibration
    keeps the set of lowest RMS."""
    cv2 = _cv2()
    name = name or (str(image) if not isinstance(image, np.ndarray) else "image")
    gray = load_gray(image, name)
    h, w = gray.shape[:2]
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, board.pattern_size, flags=flags)
    if not found:
        # The sector-based detector copes better with blur and strong distortion.
        found, corners = cv2.findChessboardCornersSB(gray, board.pattern_size, flags=cv2.CALIB_CB_EXHAUSTIVE)
    if not found or corners is None:
        whole = float(cv2.Laplacian(gray, cv2.CV_64F).var())
        n = 0 if corners is None else len(corners)
        if 0 < n < board.n_corners:
            return RejectedView(name, f"too few corners ({n} of {board.n_corners})")
        if whole < min_sharpness / 10.0:
            return RejectedView(name, f"board not found; the image looks blurred (variance of Laplacian {whole:.1f})")
        return RejectedView(name, f"board not found ({board.cols}x{board.rows} inner corners)")
    corners = corners.reshape(-1, 2).astype(np.float32)
    if len(corners) != board.n_corners:
        return RejectedView(name, f"too few corners ({len(corners)} of {board.n_corners})")
    refined = refine_corners(gray, corners, board)
    sharp = board_sharpness(gray, refined)
    if sharp < min_sharpness:
        return RejectedView(
            name, f"blurred (variance of Laplacian on the board {sharp:.0f} < {min_sharpness:.0f}): hold still or add light"
        )
    alternatives: list[tuple[str, np.ndarray]] = []
    if sb_alternative:
        for share in _SUBPIX_ALT_SHARES:
            alternatives.append((f"cornerSubPix, window {share:g} of the square", refine_corners(gray, corners, board, share)))
        sb = _accurate_sb_corners(gray, board, refined)
        if sb is not None:
            alternatives.append(("findChessboardCornersSB accuracy mode", sb))
    return BoardView(name, refined, (w, h), sharp, alternatives=tuple(alternatives))


def detect_views(
    images: Iterable[ImageLike],
    board: Board,
    names: Optional[Sequence[str]] = None,
    min_sharpness: float = DEFAULT_MIN_SHARPNESS,
    sb_alternative: bool = False,
) -> tuple[list[Optional[BoardView]], list[RejectedView]]:
    """Detect the board in each image. Returns one entry per image (``None`` where rejected) and
    the rejections; views whose size differs from the first found view's are rejected too.
    ``sb_alternative``: see :func:`detect_board` (chessboards only)."""
    views: list[Optional[BoardView]] = []
    rejected: list[RejectedView] = []
    size: Optional[tuple[int, int]] = None
    progress = Progress("board search", len(images) if hasattr(images, "__len__") else None)
    for i, img in enumerate(images):
        nm = names[i] if names is not None else (Path(img).name if not isinstance(img, np.ndarray) else f"image{i}")
        try:
            res = board.detect(img, nm, min_sharpness, sb_alternative=True) if sb_alternative else board.detect(img, nm, min_sharpness)
        except CalibrationError as exc:  # a file that does not decode is rejected, as one without a board is
            if isinstance(img, np.ndarray):
                raise
            res = RejectedView(nm, str(exc).removeprefix(f"{img}: "))
        if isinstance(res, BoardView):
            if size is None:
                size = res.image_size_wh
            elif res.image_size_wh != size:
                res = RejectedView(nm, f"different image size {res.image_size_wh[0]}x{res.image_size_wh[1]} (others are {size[0]}x{size[1]})")
        if isinstance(res, RejectedView):
            log.info("%s: rejected: %s", nm, res.reason)
            rejected.append(res)
            views.append(None)
        else:
            views.append(res)
        progress.step(f"{nm}: {'found' if views[-1] is not None else 'no board'}")
    progress.close()
    return views, rejected


def view_object_points(board, view: BoardView) -> np.ndarray:
    """(N, 3) float32 board positions of the corners of ``view``, in its order."""
    obj = board.object_points()
    return obj if view.ids is None else obj[view.ids]


def matched_corners(board, a: BoardView, b: BoardView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The corners two views (a stereo pair) both see: board points (N, 3) and their pixels in
    ``a`` and in ``b`` (N, 2), by corner id (all corners, in order, for a plain chessboard)."""
    if a.ids is None and b.ids is None:
        return board.object_points(), a.corners_px, b.corners_px
    ids_a = np.arange(len(a.corners_px)) if a.ids is None else a.ids
    ids_b = np.arange(len(b.corners_px)) if b.ids is None else b.ids
    common, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    return board.object_points()[common], a.corners_px[ia], b.corners_px[ib]


# ----- coverage ---------------------------------------------------------------------------------

_REGION_NAMES = (
    ("top-left corner", "top edge", "top-right corner"),
    ("left edge", "centre", "right edge"),
    ("bottom-left corner", "bottom edge", "bottom-right corner"),
)


@dataclass(frozen=True)
class Coverage:
    """How much of the image the corners of all views cover. ``hits`` is a (rows, cols) grid
    of corner counts; ``fraction`` the share of cells hit; ``missing`` the 3x3 regions (names)
    in which under a third of the cells hold a corner."""

    hits: np.ndarray
    fraction: float
    missing: tuple[str, ...]

    def advice(self) -> Optional[str]:
        if not self.missing:
            return None
        return "views cover the image poorly: move the board to the " + ", the ".join(self.missing)

    def to_dict(self) -> dict:
        return {"cells_hit_fraction": round(self.fraction, 3), "grid_rows_cols": list(self.hits.shape), "missing_regions": list(self.missing)}


def corner_coverage(
    corner_sets: Sequence[np.ndarray], image_size_wh: tuple[int, int], grid_cols_rows: tuple[int, int] = (12, 9)
) -> Coverage:
    """Count corners per cell of a grid over the image, and list the 3x3 regions left empty."""
    w, h = image_size_wh
    gc, gr = grid_cols_rows
    hits = np.zeros((gr, gc), np.int64)
    for c in corner_sets:
        c = np.asarray(c, dtype=np.float64).reshape(-1, 2)
        ix = np.clip((c[:, 0] + 0.5) / w * gc, 0, gc - 1).astype(int)
        iy = np.clip((c[:, 1] + 0.5) / h * gr, 0, gr - 1).astype(int)
        np.add.at(hits, (iy, ix), 1)
    # A 3x3 region is poorly covered when under a third of its grid cells hold a corner.
    cell_r = np.minimum((np.arange(gr) + 0.5) * 3 // gr, 2).astype(int)
    cell_c = np.minimum((np.arange(gc) + 0.5) * 3 // gc, 2).astype(int)
    hit_share = np.zeros((3, 3))
    for r in range(3):
        for q in range(3):
            block = hits[np.ix_(cell_r == r, cell_c == q)]
            hit_share[r, q] = np.count_nonzero(block) / max(block.size, 1)
    missing = tuple(_REGION_NAMES[r][q] for r in range(3) for q in range(3) if hit_share[r, q] < 1.0 / 3.0)
    hits.flags.writeable = False
    return Coverage(hits, float(np.count_nonzero(hits)) / hits.size, missing)
