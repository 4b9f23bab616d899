"""Stereo calibration: both intrinsics, the right camera's pose relative to the left, and the
rectification that makes the rows of the two images line up (the set-up of Buribayev et al.,
"Calculating Distance to Tomato Using Stereo Vision for Automatic Harvesting").

Pairs are matched by their sorted order (``left01.jpg`` with ``right01.jpg``). Each camera's
intrinsics are calibrated from every view in which that camera sees the board (or fixed from
files), then ``cv2.stereoCalibrate`` with ``CALIB_FIX_INTRINSIC`` uses the pairs in which both
see it. With a ChArUco board a pair counts when both views share at least ``min_corners``
corner ids, and only the shared corners are used. The epipolar error is the mean
``|y_left - y_right|`` of matched corners after rectification: it should be well under 1 px.
A result over ``MAX_RMS_PX`` or ``MAX_EPIPOLAR_PX`` (pairs mismatched or not taken at one
moment), or with the right camera to the left of the left one (images swapped), is refused.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from edge.calibration.chessboard import (
    DEFAULT_MIN_SHARPNESS,
    Board,
    BoardView,
    ImageLike,
    RejectedView,
    detect_views,
    matched_corners,
)
from edge.calibration.intrinsics import MAX_RMS_PX, MIN_VIEWS, IntrinsicsResult, calibrate_from_views
from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError
from edge.lazy import cv2 as _cv2

if TYPE_CHECKING:
    from edge.calibration.charuco import CharucoBoard

log = logging.getLogger(__name__)


def _mat(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=np.float64)
    return [[float(v) for v in row] for row in a] if a.ndim == 2 else [float(v) for v in a.ravel()]


@dataclass(frozen=True, eq=False)
class StereoResult:
    """A finished stereo calibration. ``R``, ``T`` take left-camera points into the right
    camera's frame (x_r = R·x_l + T); ``T`` is in the board's unit (metres when ``--square``
    is in metres). ``R1 R2 P1 P2 Q`` are ``cv2.stereoRectify``'s outputs."""

    board: "Board | CharucoBoard"
    left: CameraModel
    right: CameraModel
    image_size_wh: tuple[int, int]
    R: np.ndarray
    T: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rms_px: float
    epipolar_error_px: float
    epipolar_error_max_px: float
    pair_names: tuple[tuple[str, str], ...]
    rejected: tuple[RejectedView, ...]
    warnings: tuple[str, ...]
    left_intrinsics: Optional[IntrinsicsResult] = None
    right_intrinsics: Optional[IntrinsicsResult] = None

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def rotation_deg(self) -> float:
        """Angle of the relative rotation ``R``."""
        cv2 = _cv2()
        rvec, _ = cv2.Rodrigues(self.R)
        return float(np.degrees(np.linalg.norm(rvec)))

    def to_dict(self) -> dict:
        """The stereo YAML. Its top-level ``image_size_wh``/``camera_matrix``/``dist_coeffs``
        are the left camera's, so the same file also serves as the left intrinsics file."""
        left = self.left.to_dict()
        right = self.right.to_dict()
        return {
            "image_size_wh": left["image_size_wh"],
            "camera_matrix": left["camera_matrix"],
            "dist_coeffs": left["dist_coeffs"],
            "rms_px": round(float(self.rms_px), 4),
            "source": f"{self.board.kind}_stereo",
            "board": self.board.to_dict(),
            "left": left,
            "right": right,
            "R": _mat(self.R),
            "T": _mat(self.T),
            "baseline_m": round(self.baseline_m, 6),
            "rotation_deg": round(self.rotation_deg, 4),
            "R1": _mat(self.R1),
            "R2": _mat(self.R2),
            "P1": _mat(self.P1),
            "P2": _mat(self.P2),
            "Q": _mat(self.Q),
            "epipolar_error_px": round(float(self.epipolar_error_px), 4),
            "epipolar_error_max_px": round(float(self.epipolar_error_max_px), 4),
            "pairs_used": [list(p) for p in self.pair_names],
            "rejected": [{"view": r.name, "reason": r.reason} for r in self.rejected],
            "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        lines = [
            f"stereo from {len(self.pair_names)} pairs ({len(self.rejected)} views rejected), "
            f"{self.image_size_wh[0]}x{self.image_size_wh[1]} px",
            f"  left  fx {self.left.fx:.2f} fy {self.left.fy:.2f} cx {self.left.cx:.2f} cy {self.left.cy:.2f}",
            f"  right fx {self.right.fx:.2f} fy {self.right.fy:.2f} cx {self.right.cx:.2f} cy {self.right.cy:.2f}",
            f"  T {' '.join(f'{v:+.4f}' for v in self.T)}  baseline {self.baseline_m:.4f}  rotation {self.rotation_deg:.2f} deg",
            f"  stereo RMS {self.rms_px:.3f} px  epipolar error mean {self.epipolar_error_px:.3f} px "
            f"(max {self.epipolar_error_max_px:.3f})",
        ]
        lines += [f"  rejected {r.name}: {r.reason}" for r in self.rejected]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def rectify_maps(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """``cv2.remap`` maps (map1, map2) for the left and the right image."""
        cv2 = _cv2()
        size = self.image_size_wh
        ml = cv2.initUndistortRectifyMap(self.left.K, self.left.dist, self.R1, self.P1, size, cv2.CV_32FC1)
        mr = cv2.initUndistortRectifyMap(self.right.K, self.right.dist, self.R2, self.P2, size, cv2.CV_32FC1)
        return (ml[0], ml[1]), (mr[0], mr[1])


def rectified_points(camera: CameraModel, uv: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) of ``camera`` to pixels of the rectified image (R, P from
    stereoRectify)."""
    cv2 = _cv2()
    src = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        out = cv2.undistortPoints(src, camera.K, camera.dist, R=R, P=P, criteria=crit)
    except TypeError:  # OpenCV 4.x has no criteria argument on undistortPoints
        out = cv2.undistortPointsIter(src, camera.K, camera.dist, R, P, crit)
    return out.reshape(-1, 2)


def epipolar_errors(
    left: CameraModel, right: CameraModel, R1, R2, P1, P2, pairs: Sequence[tuple[np.ndarray, np.ndarray]]
) -> np.ndarray:
    """|y_left - y_right| (px) of every matched corner after rectification."""
    errs = []
    for cl, cr in pairs:
        yl = rectified_points(left, cl, R1, P1)[:, 1]
        yr = rectified_points(right, cr, R2, P2)[:, 1]
        errs.append(np.abs(yl - yr))
    return np.concatenate(errs) if errs else np.zeros(0)


#: Mean epipolar error above which a stereo calibration is refused rather than written with a
#: warning. The block matcher compares blocks of ``camera.stereo.block_size`` rows (5 by
#: default) along one rectified row: with the rows of the two images this far apart the blocks
#: it compares share no image row at all, and every disparity is noise.
MAX_EPIPOLAR_PX = 5.0


def _check_fit(rms: float, epipolar_px: float, pairs: Sequence[tuple[BoardView, BoardView]]) -> None:
    """Refuse a stereo result whose corners fit no one rig (``MAX_RMS_PX``, ``MAX_EPIPOLAR_PX``)."""
    if rms <= MAX_RMS_PX and epipolar_px <= MAX_EPIPOLAR_PX:  # NaN fails both and is refused
        return
    shown = ", ".join(f"{a.name} with {b.name}" for a, b in pairs[:2])
    raise CalibrationError(
        f"stereo: RMS {rms:.2f} px (limit {MAX_RMS_PX:g}) and epipolar error mean {epipolar_px:.2f} px "
        f"(limit {MAX_EPIPOLAR_PX:g}): the left and right corners fit no one rig. Most likely "
        f"the pairs are mismatched (images are paired in sorted order: {shown}, ...; a missing or extra "
        "image on one side shifts every pair after it) or the two images of a pair were not taken at the "
        "same moment while the board moved; else --board does not count the board's inner corners "
        "(a 10 x 7-square board is 9x6)")


def _check_left_right(T: np.ndarray) -> None:
    """Refuse a horizontal rig whose right camera lies to the left of its left camera: ``T`` (the
    left camera's origin in the right camera's frame) has T_x = -baseline for a correctly named
    pair. The disparity search runs over x_left - x_right >= 0 only, so such a file can range
    nothing. A vertical rig (|T_y| >= |T_x|) is left alone."""
    tx, ty = float(T[0]), float(T[1])
    if tx > 0 and abs(tx) > abs(ty):
        raise CalibrationError(
            f"stereo: the left and right images look swapped: T_x is {tx:+.4g} (> 0), so the camera given as "
            "--right lies to the left of the one given as --left (a correctly named horizontal rig has "
            "T_x < 0, minus the baseline). Swap --left and --right (and --left-intrinsics/--right-intrinsics)")


def _intrinsics_for(
    fixed: Optional[CameraModel], views: Sequence[Optional[BoardView]], board: Board, rejected, side: str
) -> tuple[CameraModel, Optional[IntrinsicsResult]]:
    if fixed is not None:
        return fixed, None
    res = calibrate_from_views([v for v in views if v is not None], board, rejected, what=f"{side} intrinsics")
    return res.camera, res


def calibrate_stereo(
    left_images: Sequence[ImageLike],
    right_images: Sequence[ImageLike],
    board: "Board | CharucoBoard",
    left_camera: Optional[CameraModel] = None,
    right_camera: Optional[CameraModel] = None,
    left_names: Optional[Sequence[str]] = None,
    right_names: Optional[Sequence[str]] = None,
    min_sharpness: float = DEFAULT_MIN_SHARPNESS,
    alpha: float = 0.0,
) -> StereoResult:
    """Calibrate a stereo pair from matched left/right images of the board.

    ``left_camera``/``right_camera`` fix the intrinsics (from files) instead of calibrating
    them. ``alpha`` is stereoRectify's free scaling (0: only valid pixels, 1: all pixels)."""
    cv2 = _cv2()
    if not 0.0 <= alpha <= 1.0:
        raise ConfigError(f"--alpha: must be in 0..1 (0: only valid pixels, 1: all pixels), got {alpha}")
    if len(left_images) != len(right_images):
        raise ConfigError(
            f"--left/--right: {len(left_images)} left images but {len(right_images)} right images; pairs must match"
        )
    lv, lrej = detect_views(left_images, board, names=left_names, min_sharpness=min_sharpness)
    rv, rrej = detect_views(right_images, board, names=right_names, min_sharpness=min_sharpness)
    sizes = {v.image_size_wh for v in lv + rv if v is not None}
    if len(sizes) > 1:
        raise CalibrationError(f"left and right images differ in size: {sorted(sizes)}; both cameras must run at one resolution")
    if not sizes:
        raise CalibrationError("stereo: the board was not found in any image")
    left, lres = _intrinsics_for(left_camera, lv, board, lrej, "left")
    right, rres = _intrinsics_for(right_camera, rv, board, rrej, "right")
    size = sizes.pop()
    for cam, side in ((left, "left"), (right, "right")):
        if cam.image_size_wh != size:
            cam_scaled = cam.scaled_to(*size)
            if side == "left":
                left = cam_scaled
            else:
                right = cam_scaled
    min_common = getattr(board, "min_corners", board.n_corners)
    pairs, matches = [], []
    for a, b in zip(lv, rv):
        if a is None or b is None:
            continue
        m = matched_corners(board, a, b)
        if len(m[0]) < min_common:
            log.info("%s / %s: only %d corners seen in both, skipped", a.name, b.name, len(m[0]))
            continue
        pairs.append((a, b))
        matches.append(m)
    if len(pairs) < MIN_VIEWS:
        raise CalibrationError(
            f"stereo: the board was found in both images of only {len(pairs)} pair(s), at least {MIN_VIEWS} are needed"
        )
    objp = [o.reshape(-1, 1, 3) for o, _, _ in matches]
    ipl = [pl.reshape(-1, 1, 2) for _, pl, _ in matches]
    ipr = [pr.reshape(-1, 1, 2) for _, _, pr in matches]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    try:
        out = cv2.stereoCalibrate(
            objp, ipl, ipr, left.K.copy(), left.dist.copy(), right.K.copy(), right.dist.copy(), size,
            flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit,
        )
        rms, R, T = out[0], out[5], out[6]
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            left.K, left.dist, right.K, right.dist, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
        )
    except cv2.error as exc:
        raise CalibrationError(f"stereo: OpenCV could not calibrate from {len(pairs)} pairs: {exc}") from exc
    T = np.asarray(T, dtype=np.float64).ravel()
    square = getattr(board, "square_m", None)
    if square and float(np.linalg.norm(T)) < 0.05 * float(square):
        raise CalibrationError(
            f"stereo: the baseline comes out {float(np.linalg.norm(T)):.4g}, under 5 % of a square ({square:g}): "
            "the left and right images see the board from one place (the same images on both sides?)")
    errs = epipolar_errors(left, right, R1, R2, P1, P2, [(pl, pr) for _, pl, pr in matches])
    _check_fit(float(rms), float(np.mean(errs)), pairs)
    _check_left_right(T)
    warnings: list[str] = []
    for res in (lres, rres):
        if res is not None:
            warnings += [f"{'left' if res is lres else 'right'}: {w}" for w in res.warnings]
    if float(np.mean(errs)) > 0.5:
        warnings.append(f"epipolar error {np.mean(errs):.2f} px is high (expect well under 1 px): check the pairs are synchronized")
    if rms > 1.0:
        warnings.append(f"stereo RMS {rms:.2f} px is high: are the left/right images paired correctly?")
    arrays = [np.array(a, dtype=np.float64) for a in (R, T, R1, R2, P1, P2, Q)]
    for a in arrays:
        a.flags.writeable = False
    return StereoResult(
        board=board,
        left=left,
        right=right,
        image_size_wh=size,
        R=arrays[0],
        T=arrays[1],
        R1=arrays[2],
        R2=arrays[3],
        P1=arrays[4],
        P2=arrays[5],
        Q=arrays[6],
        rms_px=float(rms),
        epipolar_error_px=float(np.mean(errs)),
        epipolar_error_max_px=float(np.max(errs)),
        pair_names=tuple((a.name, b.name) for a, b in pairs),
        rejected=tuple(lrej) + tuple(rrej),
        warnings=tuple(warnings),
        left_intrinsics=lres,
        right_intrinsics=rres,
    )
