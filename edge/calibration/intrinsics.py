"""Camera intrinsics from chessboard or ChArUco photos (Zhang's method: Z. Zhang, "A Flexible New
Technique for Camera Calibration", IEEE TPAMI 2000), pinhole or fisheye. A ChArUco view may show only part of the board: its object points are the corners
found, by id.

``calibrate_intrinsics`` finds the board in each image (sub-pixel corners), rejects the views it
cannot use with a reason, calibrates, and reports the RMS, per-view reprojection errors and
residual vectors, and how well the views cover the image. A chessboard's corners are estimated
several ways (cornerSubPix with windows that follow the square size in the image, and the
sector-based detector's accuracy mode); the camera is calibrated from each set and the set of
lowest RMS is kept. ``IntrinsicsResult.to_dict()`` is the calibration YAML that
``camera.intrinsics`` reads (``image_size_wh``, ``camera_matrix``, ``dist_coeffs``, ``rms_px``)
with the diagnostics beside it.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from edge.calibration.chessboard import (
    DEFAULT_MIN_SHARPNESS,
    PRIMARY_REFINEMENT,
    Board,
    BoardView,
    Coverage,
    ImageLike,
    RejectedView,
    corner_coverage,
    detect_views,
    view_object_points,
)
from edge.camera_model import CameraModel
from edge.errors import CalibrationError
from edge.lazy import cv2 as _cv2

if TYPE_CHECKING:
    from edge.calibration.charuco import CharucoBoard

log = logging.getLogger(__name__)

MIN_VIEWS = 3


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """A finished intrinsic calibration. ``model`` is ``pinhole`` (OpenCV's k1 k2 p1 p2 k3
    distortion) or ``fisheye`` (OpenCV's equidistant k1..k4, held in ``dist``). ``board`` is a
    chessboard ``Board`` or a ``CharucoBoard``. ``residuals_px[i]`` (N, 2): view i's detected
    corners minus their reprojection through the result; ``corner_refinement`` names the corner
    set the result was calibrated from (see ``edge.calibration.chessboard.detect_board``)."""

    board: "Board | CharucoBoard"
    model: str
    K: np.ndarray
    dist: np.ndarray
    image_size_wh: tuple[int, int]
    rms_px: float
    views: tuple[BoardView, ...]
    per_view_errors_px: tuple[float, ...]
    rvecs: tuple[np.ndarray, ...]
    tvecs: tuple[np.ndarray, ...]
    rejected: tuple[RejectedView, ...]
    coverage: Coverage
    warnings: tuple[str, ...]
    residuals_px: tuple[np.ndarray, ...] = ()
    corner_refinement: str = PRIMARY_REFINEMENT

    @property
    def camera(self) -> CameraModel:
        """The runtime camera model (pinhole with distortion only)."""
        if self.model != "pinhole":
            raise CalibrationError(
                "a fisheye calibration has no pinhole CameraModel: the runtime handles only the "
                "pinhole+distortion model for now (calibrate without --fisheye)"
            )
        return CameraModel(self.K, self.dist, self.image_size_wh, self.rms_px)

    def to_dict(self) -> dict:
        d: dict = {
            "model": self.model,
            "image_size_wh": [int(v) for v in self.image_size_wh],
            "camera_matrix": [[float(v) for v in row] for row in self.K],
            "dist_coeffs": [float(v) for v in self.dist],
            "rms_px": round(float(self.rms_px), 4),
            "source": self.board.kind,
            "board": self.board.to_dict(),
            "views_used": len(self.views),
            "per_view_errors_px": {v.name: round(float(e), 4) for v, e in zip(self.views, self.per_view_errors_px)},
            "per_view_residuals_px": {v.name: _residual_summary(r) for v, r in zip(self.views, self.residuals_px)},
            "corner_refinement": self.corner_refinement,
            "rejected": [{"view": r.name, "reason": r.reason} for r in self.rejected],
            "coverage": self.coverage.to_dict(),
            "warnings": list(self.warnings),
        }
        return d

    def summary(self) -> str:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        lines = [
            f"{self.model} intrinsics from {len(self.views)} views ({len(self.rejected)} rejected), "
            f"{self.image_size_wh[0]}x{self.image_size_wh[1]} px",
            f"  fx {fx:.2f}  fy {fy:.2f}  cx {cx:.2f}  cy {cy:.2f}  RMS {self.rms_px:.3f} px",
            "  dist " + " ".join(f"{v:+.5f}" for v in self.dist),
            f"  corners cover {self.coverage.fraction:.0%} of the image; corners from {self.corner_refinement}",
        ]
        order = sorted(range(len(self.views)), key=lambda i: -self.per_view_errors_px[i])
        for i in order[:3] if self.residuals_px else ():
            r = _residual_summary(self.residuals_px[i])
            lines.append(
                f"  view {self.views[i].name}: RMS {self.per_view_errors_px[i]:.3f} px, largest residual "
                f"({r['worst_dx_dy'][0]:+.3f}, {r['worst_dx_dy'][1]:+.3f}) px at corner {r['worst_corner']}"
            )
        lines += [f"  rejected {r.name}: {r.reason}" for r in self.rejected]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _check_enough(views: Sequence[BoardView], rejected: Sequence[RejectedView], what: str) -> None:
    if len(views) < MIN_VIEWS:
        why = "; ".join(f"{r.name}: {r.reason}" for r in rejected[:8])
        hint = ""
        sizes = {m.groups() for m in (re.fullmatch(r"board not found \((\d+)x(\d+) inner corners\)", r.reason)
                                      for r in rejected) if m}
        if not views and len(sizes) == 1 and all(r.reason.startswith("board not found (") for r in rejected):
            # the usual slip: the squares counted instead of the inner corners between them
            c, r = (int(v) for v in sizes.pop())
            hint = (f". --board counts the inner corners, where four squares meet: a board of {c}x{r} squares "
                    f"is --board {c - 1}x{r - 1}")
        raise CalibrationError(
            f"{what}: the board was usable in {len(views)} image(s), at least {MIN_VIEWS} are needed"
            + (f" ({why})" if why else "") + hint
        )


def _residual_summary(res: np.ndarray) -> dict:
    """A view's residual vectors in a few numbers: the largest, which corner (its index in the
    view's corner order) and its vector (dx, dy). The report PNG draws every vector."""
    res = np.asarray(res, dtype=np.float64).reshape(-1, 2)
    if not len(res):
        return {"max": 0.0, "worst_corner": -1, "worst_dx_dy": [0.0, 0.0]}
    norms = np.linalg.norm(res, axis=1)
    k = int(np.argmax(norms))
    return {"max": round(float(norms[k]), 4), "worst_corner": k, "worst_dx_dy": [round(float(v), 4) for v in res[k]]}


def _solve(cv2, objs, corner_sets, size, fisheye: bool):
    """One calibration: (rms, K, dist, rvecs, tvecs, per-view RMS, per-view residuals (N, 2))."""
    if fisheye:
        objp = [o.reshape(1, -1, 3).astype(np.float64) for o in objs]
        imgp = [c.reshape(1, -1, 2).astype(np.float64) for c in corner_sets]
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
        rms, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(objp, imgp, size, np.eye(3), np.zeros(4), flags=flags, criteria=crit)
        proj = [cv2.fisheye.projectPoints(o.reshape(-1, 1, 3), rv, tv, K, dist)[0] for o, rv, tv in zip(objp, rvecs, tvecs)]
    else:
        objp = [o.reshape(-1, 1, 3) for o in objs]
        imgp = [c.reshape(-1, 1, 2).astype(np.float32) for c in corner_sets]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objp, imgp, size, None, None)
        proj = [cv2.projectPoints(o, rv, tv, K, dist)[0] for o, rv, tv in zip(objp, rvecs, tvecs)]
    res = [np.asarray(c, dtype=np.float64).reshape(-1, 2) - p.reshape(-1, 2) for c, p in zip(corner_sets, proj)]
    errs = [float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) for r in res]
    return float(rms), np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64).ravel(), rvecs, tvecs, errs, res


#: Reprojection RMS above which a calibration is refused rather than written with a warning.
MAX_RMS_PX = 5.0


def calibrate_from_views(
    views: Sequence[BoardView],
    board: "Board | CharucoBoard",
    rejected: Sequence[RejectedView] = (),
    fisheye: bool = False,
    what: str = "intrinsics",
) -> IntrinsicsResult:
    """Calibrate from views whose corners are already found (all the same image size). Where
    views carry other estimates of their corners (``BoardView.alternatives``), the camera is
    calibrated from each set too (a view without that estimate keeps its ``corners_px``) and the
    calibration of lowest RMS is kept, with its views' corners."""
    cv2 = _cv2()
    views = list(views)
    _check_enough(views, rejected, what)
    size = views[0].image_size_wh
    objs = [view_object_points(board, v) for v in views]
    warnings: list[str] = []
    refinement = PRIMARY_REFINEMENT if all(v.ids is None for v in views) else "ChArUco"
    try:
        best = _solve(cv2, objs, [v.corners_px for v in views], size, fisheye)
        hows = list(dict.fromkeys(how for v in views for how, _ in v.alternatives))
        for how in hows:
            alt_views = [replace(v, corners_px=dict(v.alternatives).get(how, v.corners_px), alternatives=()) for v in views]
            try:
                alt = _solve(cv2, objs, [v.corners_px for v in alt_views], size, fisheye)
            except cv2.error as exc:  # an alternative that does not converge is left out
                log.info("%s: corners from %s not used: %s", what, how, exc)
                continue
            log.info("%s: RMS %.4f px with corners from %s", what, alt[0], how)
            if alt[0] < best[0]:
                best, best_views, refinement = alt, alt_views, how
        if refinement in hows:
            views = best_views
    except cv2.error as exc:
        raise CalibrationError(f"{what}: OpenCV could not calibrate from {len(views)} views: {exc.msg if hasattr(exc, 'msg') else exc}") from exc
    rms, K, dist, rvecs, tvecs, errs, residuals = best
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"{what}: calibration diverged (camera matrix {K.tolist()}); take more varied views")
    cov = corner_coverage([v.corners_px for v in views], size)
    advice = cov.advice()
    if advice:
        warnings.append(advice)
    med = float(np.median(errs))
    for v, e in zip(views, errs):
        if e > max(3.0 * med, 1.0):
            warnings.append(f"{v.name}: reprojection error {e:.2f} px is far above the median {med:.2f} px; consider dropping it")
    if rms > MAX_RMS_PX:
        # corners that do not fit one camera: a wrong --board (a part of the board found, in
        # another order in each view), or views of more than one camera
        raise CalibrationError(
            f"{what}: RMS {rms:.2f} px, over {MAX_RMS_PX:g} px: the corners fit no one camera. Does --board count "
            "the board's inner corners (a 10 x 7-square board is 9x6), and are all images from this camera?")
    if rms > 1.0:
        warnings.append(f"RMS {rms:.2f} px is high (expect under 0.5 px): check the board is flat and that --board "
                        "counts its inner corners (a 10 x 7-square board is 9x6)")
    if len(views) < 10:
        warnings.append(f"only {len(views)} views used: 10-20 views at varied tilts give a steadier result")
    K.flags.writeable = False
    dist.flags.writeable = False
    for r in residuals:
        r.flags.writeable = False
    return IntrinsicsResult(
        board=board,
        model="fisheye" if fisheye else "pinhole",
        K=K,
        dist=dist,
        image_size_wh=size,
        rms_px=float(rms),
        views=tuple(views),
        per_view_errors_px=tuple(errs),
        rvecs=tuple(np.asarray(r, dtype=np.float64).reshape(3) for r in rvecs),
        tvecs=tuple(np.asarray(t, dtype=np.float64).reshape(3) for t in tvecs),
        rejected=tuple(rejected),
        coverage=cov,
        warnings=tuple(warnings),
        residuals_px=tuple(residuals),
        corner_refinement=refinement,
    )


def mixed_cameras_warning(names: Sequence[str]) -> Optional[str]:
    """A warning when the image names mix ``left*`` and ``right*`` files (case-insensitive):
    a stereo rig's two cameras given to one intrinsic calibration."""
    low = [n.lower() for n in names]
    lefts = [n for n, lo in zip(names, low) if lo.startswith("left")]
    rights = [n for n, lo in zip(names, low) if lo.startswith("right")]
    if not (lefts and rights):
        return None
    return (f"the images mix left* and right* files ({len(lefts)} like {lefts[0]}, {len(rights)} like {rights[0]}): "
            "one calibration needs one camera's images; calibrate each camera on its own, or use `edge calibrate stereo`")


def calibrate_intrinsics(
    images: Sequence[ImageLike],
    board: "Board | CharucoBoard",
    fisheye: bool = False,
    names: Optional[Sequence[str]] = None,
    min_sharpness: float = DEFAULT_MIN_SHARPNESS,
) -> IntrinsicsResult:
    """Find the board (a chessboard ``Board`` or a ``CharucoBoard``) in each image (files or
    arrays) and calibrate the camera."""
    found, rejected = detect_views(images, board, names=names, min_sharpness=min_sharpness, sb_alternative=isinstance(board, Board))
    views = [v for v in found if v is not None]
    given = list(names) if names is not None else [str(i) for i in images if not isinstance(i, np.ndarray)]
    mixed = mixed_cameras_warning([Path(n).name for n in given])
    try:
        res = calibrate_from_views(views, board, rejected, fisheye=fisheye)
    except CalibrationError as exc:
        if mixed:
            raise CalibrationError(f"{exc}; {mixed}") from exc
        raise
    return replace(res, warnings=(mixed,) + res.warnings) if mixed else res
