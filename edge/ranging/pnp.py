"""``pnp``: range a printed label (a barcode or QR code region of known ``width_m`` x
``height_m``) from the pose of its four corners.

A label seen at an angle has a box wider or narrower than the plate model of ``known_size``
assumes; its four corners fix the whole pose instead. Per box:

1. **Quad** (edge/ranging/label_quad.py). The box crop (with a margin) is thresholded between
   ink and paper (Otsu), the ink inside the box closed into one blob, its convex hull reduced to
   four vertices (``cv2.approxPolyDP``). Each side is then refined to sub-pixel: intensity profiles across
   it, 1.5 per pixel along it, give the outermost ink edge (``_profile_edge``: the first dark
   feature met from the paper side, by its half-depth crossing when wide, by its area when thin);
   points outside the detection box belong to another edge; the rest are undistorted (the lens
   bends the straight sides) and a line is fitted to the outer cluster of each side
   (``_fit_line``); the corners are the intersections of adjacent lines. Where that quad gives
   no pose, a QR code's own quad (OpenCV's ``QRCodeDetector``: three finder patterns and the
   fourth corner) is refined the same way: a code turned in the image with print or background
   in the box's corners, which the blob takes in. That quad is a whole symbol, so a detection box
   padded around it (its quiet zone) does not reject it (``_box_mismatch``).
2. **Pose.** ``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE`` (T. Collins, A. Bartoli,
   "Infinitesimal Plane-Based Pose Estimation", IJCV 2014) on the undistorted corners against
   the W x H rectangle. Corner order: clockwise from the top-left of the image quad, matched to
   the label's top-left, so the quad's top side is the label's width (labels stand upright, as
   ``width_m`` is defined for plates); the label turned a quarter in its plane is tried when that
   fits badly. Of IPPE's two solutions the one with the smaller reprojection error is kept.
   The reported point is the label's centre (the plate's reference point, as for
   ``known_size``); the range is its distance from the optical centre.
3. **Sigma.** The corner noise is the largest of: the line fits' own scatter carried to the
   corners (2.5·s/sqrt(n) per side: the extrapolation of a line fitted on the middle 76 % of a
   side to its ends), the PnP residual (sqrt(sum r² / 2), its 2 degrees of freedom) and a floor
   ``CORNER_SIGMA_FLOOR_PX``. That noise goes through the pose's Jacobian
   (``cv2.projectPoints``): sigma_R² = s²·gᵀ(JᵀJ)⁻¹g, g = dR/d(pose). A relative size spread
   (``size_sigma_rel``) adds R·size_sigma_rel in quadrature.

**Fallback.** Where no image is given, no quad is found (a box outside the image, a blank or
low-contrast box, a box too small, a quad that does not fill the box: for a QR symbol's own quad, a side
outside the box or a quad under half of it) or the fit is bad (reprojection error over
``MAX_REPROJ_PX``, a degenerate pose), the box is ranged by ``known_size`` as a plate of
``width_m`` x ``height_m`` (the entry's ``facing``, ``sigma_px`` and ``size_sigma_rel``) and the
result says so: its ``method`` is ``known_size`` (wire code 1), not ``pnp`` (6). A label box
narrower than that facing plate's (its aspect below the plate's by more than ``TURN_TOL_SIGMAS``
of the noise ``sigma_px`` puts on it) is a label turned about its height axis (the vertical, for ``facing: robot``): the plate is
then refitted with an unknown yaw, its outline's box through the lens matched to the four box
edges by Gauss-Newton over (x_n, y_n, Z, yaw), started from both turns (+-acos of the aspect
ratio) and a grid of turns. Four edges, four unknowns: the box tells how far the label is
turned, barely which way (off the optical axis two turns that are not mirror images can match
it), so the range is the mean of the distinct poses that match the box; half their spread is
part of its sigma and stays with the label (not in ``sigma_frame_m``, which is the Jacobian's
with ``sigma_px``), as does ``size_sigma_rel``. A box cut by the image border keeps the facing
fit (its plan leaves the cut edge out), and so does a box wider than the facing plate's (a label
off the axis turned towards the camera: not told from the box).
:meth:`PnPRanger.solve` gives the full pose, the corners and the reason of a fallback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.lazy import cv2 as _cv2
from edge.ranging.base import (DEFAULT_SIGMA_PX, BatchedRanger, check_frame, cut_edges, gauss_newton_many,
                               parse_boxes, range_gradient, range_sigma_from_jacobian, ray_points)
from edge.ranging.known_size import KnownSizeRanger
from edge.ranging.label_quad import (_MIN_EDGE_POINTS, BLANK, NO_QUAD, OUTSIDE, TOO_SMALL, _gray,  # noqa: F401 (reasons)
                                     find_label_quad)
from edge.ranging.outline import ObjectShape
from edge.types import Frame, RangeResult

METHOD = "pnp"
MAX_REPROJ_PX = 1.0  # the PnP's RMS reprojection error above which the fit is bad ...
MAX_REPROJ_REL = 0.01  # ... or this share of the quad's size, whichever is larger
BOX_MISMATCH_REL = 0.06  # the quad's box may differ from the detection box by this share of its size ...
BOX_MISMATCH_PX = 1.5  # ... or this many pixels, whichever is larger
SEED_DRIFT_REL = 0.05  # a symbol's refined corners may lie this share of the box from its detector's
WHOLE_MIN_FILL = 0.5  # a whole QR symbol's quad spans at least this share of the box (its quiet zone may pad the box)
CORNER_SIGMA_FLOOR_PX = 0.5  # corner noise never assumed below this (blur, JPEG, ink spread; see docs/ranging.md)
TURN_TOL_SIGMAS = 2.0  # a fallback box this many noise sigmas narrower than the facing plate's is fitted turned
FIT_PX = 0.05  # a turned plate's fit must match the box to this (4 edges, 4 unknowns: exactly)
_YAW_GRID = np.radians(np.arange(-80.0, 81.0, 10.0))  # the turned fit's other starts
_SAME_POSE_REL = 1e-5  # turned fits whose ranges differ by less than this share are one pose
_SQUARE_TOL = 0.15  # a label this close to square may be a QR code: its symbol's own quad is tried
_OUTER_TOL_PX = 0.6  # edge points this near the outer edge line belong to it
_OUTER_PCT = 80  # the outer edge line starts at this percentile of the outward offsets

# Fallback reasons (``PnPOutcome.fallback``).
NO_IMAGE, BOX_MISMATCH, BAD_FIT = "no_image", "box_mismatch", "bad_fit"
_REASON_RANK = {NO_QUAD: 0, BOX_MISMATCH: 1, BAD_FIT: 2}  # how far a candidate quad got


@dataclass(frozen=True)
class LabelPose:
    """The label's pose in the camera frame: ``rvec`` (Rodrigues) and ``tvec`` (its centre, m)
    take label coordinates (x along the width to the right, y along the height down, z into the
    label) to the camera frame; ``corners_px`` the fitted corners (4, 2) in the distorted image,
    clockwise from the top-left; ``reproj_rms_px`` the PnP's RMS residual; ``corner_sigma_px``
    the corner noise used; ``sigma_m`` the range's 1-sigma, ``sigma_frame_m`` its corner-noise
    part (new in every frame; the size spread stays with the label)."""

    rvec: tuple[float, float, float]
    tvec: tuple[float, float, float]
    corners_px: np.ndarray
    reproj_rms_px: float
    corner_sigma_px: float
    sigma_m: float
    sigma_frame_m: float

    @property
    def range_m(self) -> float:
        return float(np.linalg.norm(self.tvec))

    @property
    def normal_cam(self) -> tuple[float, float, float]:
        """The label's outward normal (toward the camera side) in the camera frame."""
        R = _cv2().Rodrigues(np.asarray(self.rvec, np.float64))[0]
        return tuple(float(v) for v in -R[:, 2])


@dataclass(frozen=True)
class PnPOutcome:
    """One box: the result sent (``pnp``, or ``known_size`` on a fallback), the pose when PnP
    succeeded, and why it fell back (None when it did not)."""

    result: RangeResult
    pose: Optional[LabelPose] = None
    fallback: Optional[str] = None


class PnPRanger(BatchedRanger):
    """Ranges label boxes of ``width_m`` x ``height_m`` from their corners (module docstring)."""

    method = METHOD

    def __init__(self, camera: CameraModel, width_m: float, height_m: float, mount: Optional[MountPose] = None,
                 sigma_px: float = DEFAULT_SIGMA_PX, size_sigma_rel: float = 0.05, facing: str = "robot") -> None:
        if not (width_m > 0 and height_m > 0):
            raise ValueError(f"pnp: width_m and height_m must be > 0, got {width_m!r}, {height_m!r}")
        if not size_sigma_rel >= 0:
            raise ValueError(f"pnp: size_sigma_rel must be >= 0, got {size_sigma_rel!r}")
        self.camera = camera
        self.width_m, self.height_m = float(width_m), float(height_m)
        self.size_sigma_rel = float(size_sigma_rel)
        self.fallback = KnownSizeRanger(camera, ObjectShape("plate", width_m, height_m, facing=facing), mount,
                                        sigma_px=sigma_px, size_sigma_rel=size_sigma_rel)
        self._square = abs(self.width_m / self.height_m - 1.0) <= _SQUARE_TOL  # may be a QR code

    def estimate_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        return [o.result for o in self.solve_many(boxes_xyxy, frame)]

    def solve(self, box_xyxy: np.ndarray, frame: Optional[Frame] = None) -> PnPOutcome:
        """The outcome for one box: result, pose, fallback reason."""
        return self.solve_many(np.asarray(box_xyxy, np.float64).reshape(1, 4), frame)[0]

    def solve_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[PnPOutcome]:
        """Outcomes for all boxes (N, 4) of a frame; the fallbacks are ranged together."""
        check_frame(self.camera, frame)
        boxes, good = parse_boxes(boxes_xyxy)
        gray = None if frame is None else _gray(frame.image)
        poses: list[Optional[LabelPose]] = []
        reasons: list[Optional[str]] = []
        for box, ok in zip(boxes, good):
            pose, why = (None, NO_IMAGE) if gray is None else self._pose(gray, box) if ok else (None, NO_QUAD)
            poses.append(pose)
            reasons.append(why)
        back = [i for i, p in enumerate(poses) if p is None]
        fallback = dict(zip(back, self._turned(boxes[back], self.fallback.estimate_many(boxes[back], frame)))) if back else {}
        out = []
        for i, pose in enumerate(poses):
            if pose is None:
                out.append(PnPOutcome(fallback[i], None, reasons[i]))
            else:
                out.append(PnPOutcome(RangeResult(METHOD, "ok", pose.tvec, pose.sigma_m, sigma_frame_m=pose.sigma_frame_m), pose, None))
        return out

    def _turned(self, boxes: np.ndarray, results: list[RangeResult]) -> list[RangeResult]:
        """The fallback's results for boxes (K, 4), each box narrower than the facing plate's
        (its aspect below the plate's by more than ``TURN_TOL_SIGMAS`` of the edges' noise)
        refitted as the plate turned about its height axis by an unknown yaw (module docstring)."""
        idx = [i for i, r in enumerate(results) if r.ok]
        if not idx:
            return results
        b = boxes[idx]
        c0 = np.array([results[i].xyz_cam_m for i in idx], np.float64)
        w, h = self.width_m, self.height_m
        facing = self.fallback.outline.boxes(c0, w, h)
        bw, bh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
        fw, fh = facing[:, 2] - facing[:, 0], facing[:, 3] - facing[:, 1]
        ratio = (bw / bh) / (fw / fh)
        tol = TURN_TOL_SIGMAS * math.sqrt(2.0) * self.fallback.sigma_px * np.hypot(1.0 / bw, 1.0 / bh)
        # four unknowns need four edges: a box cut by the image border keeps the fallback's plan
        whole = ~cut_edges(b, self.camera.image_size_wh, self.fallback.border_margin_px).any(axis=1)
        sel = np.nonzero(np.isfinite(ratio) & (ratio < 1.0 - tol) & whole)[0]
        if len(sel) == 0:
            return results
        # starts: both turns the aspect suggests, and a grid of turns (away from the optical
        # axis a box may match a plate at two turns that are not each other's mirror)
        yaw0 = np.arccos(np.clip(ratio[sel], 0.05, 1.0))
        yaws = np.concatenate([yaw0[:, None], -yaw0[:, None], np.broadcast_to(_YAW_GRID, (len(sel), len(_YAW_GRID)))],
                              axis=1)
        n_start = yaws.shape[1]
        z0 = c0[sel, 2] * fh[sel] / bh[sel]  # the depth whose facing plate has the box's height
        start = np.repeat(np.column_stack([c0[sel, 0] / c0[sel, 2], c0[sel, 1] / c0[sel, 2], z0]), n_start, axis=0)
        start = np.column_stack([start, yaws.ravel()])
        obs = np.repeat(b[sel], n_start, axis=0)

        p, J, r, ok = gauss_newton_many(
            lambda P: self.fallback.outline.boxes(ray_points(P), w, h, P[:, 3]), start, obs,
            steps=lambda P: 1e-6 * np.column_stack([np.ones(len(P)), np.ones(len(P)), P[:, 2], np.ones(len(P))]),
            valid=lambda P: (P[:, 2] > 0) & (np.abs(P[:, 3]) < math.pi / 2 - 1e-3))
        centres = ray_points(p)
        rng = np.linalg.norm(centres, axis=1)
        grad = np.column_stack([range_gradient(p, rng), np.zeros(len(p))])  # the yaw does not move the range
        with np.errstate(invalid="ignore"):
            sig = range_sigma_from_jacobian(J, self.fallback.sigma_px, grad)
        match = ok & (np.einsum("ij,ij->i", r, r) <= FIT_PX ** 2) & np.isfinite(sig)
        out = list(results)
        for k, j in enumerate(sel):
            rows = k * n_start + np.nonzero(match[k * n_start:(k + 1) * n_start])[0]
            if len(rows) == 0:
                continue
            # the distinct poses that match the box (starts that met at one pose count once):
            # the range is their mean, half their spread stays with the label (not per frame)
            _, first = np.unique(np.round(rng[rows] / (_SAME_POSE_REL * rng[rows[0]])), return_index=True)
            rows = rows[first]
            xyz = centres[rows].mean(axis=0)
            spread = float(np.ptp(rng[rows])) / 2.0
            frame_m = float(np.max(sig[rows]))
            sigma = float(np.sqrt(frame_m ** 2 + spread ** 2 + (self.size_sigma_rel * float(np.linalg.norm(xyz))) ** 2))
            out[idx[j]] = RangeResult(results[idx[j]].method, "ok", tuple(float(v) for v in xyz), sigma,
                                      sigma_frame_m=frame_m)
        return out

    # ----- one box ------------------------------------------------------------------------
    def _pose(self, gray: np.ndarray, box: np.ndarray) -> tuple[Optional[LabelPose], Optional[str]]:
        found = find_label_quad(gray, box, qr=self._square)
        if isinstance(found, str):
            return None, found
        why = NO_QUAD
        for sides, seed in found:
            pose, got = (None, sides) if isinstance(sides, str) else self._pose_of(sides, box, seed)
            if pose is not None:
                return pose, None
            why = max(why, got, key=lambda r: _REASON_RANK.get(r, 0))  # the candidate that got furthest says why
        return None, why

    def _pose_of(self, found: list, box: np.ndarray, seed: Optional[np.ndarray]) -> tuple[Optional[LabelPose], Optional[str]]:
        """The pose from one candidate quad's sides. ``seed``: the corners (distorted pixels) of a
        quad that is a whole symbol by its structure (a QR code's three finder patterns), so that
        a detection box larger than it is a loose box (its quiet zone), not a sign of a part of
        the code; the refined corners must stay near them (the refinement has not run onto print
        or background beside a small or blurred symbol)."""
        lines = [_fit_line(self._undistort_px(pts), outward, per_px) for pts, outward, per_px in found]
        if any(ln is None for ln in lines):
            return None, NO_QUAD
        corners = _intersections([ln[0] for ln in lines])
        if corners is None:
            return None, NO_QUAD
        corners_dist = self.camera.distort_normalized((corners - self.camera.K[:2, 2]) / np.diag(self.camera.K)[:2])
        if seed is not None:
            drift = np.linalg.norm(corners_dist[:, None, :] - seed[None, :, :], axis=2).min(axis=1).max()
            if drift > SEED_DRIFT_REL * max(box[2] - box[0], box[3] - box[1]):
                return None, NO_QUAD
        if _box_mismatch(corners_dist, box, seed is not None):
            return None, BOX_MISMATCH
        line_sigma = max(2.5 * s / math.sqrt(n) for _, s, n in lines)
        fit = None
        for w, h, turn in ((self.width_m, self.height_m, 0), (self.height_m, self.width_m, 1)):
            got = self._solve(corners, w, h)
            if got is not None and (fit is None or got[2] < fit[2]):
                fit = (*got, turn)
            if fit is not None and fit[2] <= self._max_reproj(corners):
                break
        if fit is None or fit[2] > self._max_reproj(corners):
            return None, BAD_FIT
        rvec, tvec, rms, J, dof_rms, _turn = fit
        s = max(CORNER_SIGMA_FLOOR_PX, line_sigma, dof_rms)
        t = np.asarray(tvec)
        g = np.concatenate([np.zeros(3), t / np.linalg.norm(t)])
        try:
            cov = np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            return None, BAD_FIT
        var = float(g @ cov @ g)
        if not (var >= 0 and np.isfinite(var)):
            return None, BAD_FIT
        r_m = float(np.linalg.norm(t))
        sigma_frame = s * math.sqrt(var)
        sigma = math.hypot(sigma_frame, self.size_sigma_rel * r_m)
        return LabelPose(tuple(float(v) for v in rvec), tuple(float(v) for v in t), corners_dist, float(rms), float(s),
                         sigma, sigma_frame), None

    def _solve(self, corners: np.ndarray, w: float, h: float):
        """IPPE on undistorted corners (4, 2) against a w x h rectangle: (rvec, tvec, rms,
        J (8, 6), residual scale with 2 dof), or None when no pose faces the camera."""
        cv2 = _cv2()
        obj = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]], np.float64)
        K = np.asarray(self.camera.K, np.float64)
        try:
            n, rvecs, tvecs, _errs = cv2.solvePnPGeneric(obj, corners.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            return None
        best = None
        for rv, tv in zip(rvecs[:n], tvecs[:n]):
            rv, tv = rv.ravel(), tv.ravel()
            R = cv2.Rodrigues(rv)[0]
            if not (tv[2] > 0 and R[:, 2] @ tv > 0):  # in front, its face toward the camera
                continue
            uv, jac = cv2.projectPoints(obj, rv, tv, K, None)
            r = (uv.reshape(4, 2) - corners).ravel()
            rms = float(np.sqrt(np.mean(r**2)))
            if best is None or rms < best[2]:
                best = (rv, tv, rms, jac[:, :6], float(np.sqrt(np.sum(r**2) / 2.0)))
        return best

    def _max_reproj(self, corners: np.ndarray) -> float:
        size = math.sqrt(abs(_cv2().contourArea(corners.astype(np.float32))))
        return max(MAX_REPROJ_PX, MAX_REPROJ_REL * size)

    def _undistort_px(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted pixels (the pinhole image of K), finite rows."""
        xy = self.camera.undistort_normalized(uv)
        px = xy * np.diag(self.camera.K)[:2] + self.camera.K[:2, 2]
        return px[np.isfinite(px).all(axis=1)]


def _fit_line(pts: np.ndarray, outward: np.ndarray, per_px: float = 1.0):
    """The outer edge line through points (N, 2): a side's edge points lie on the true edge or
    inside it (an inner bar or module met where the outer one has a gap), so the line is fitted
    (total least squares) to the outer cluster: the points within ``_OUTER_TOL_PX`` of the 75th
    percentile of the outward residual, refitted until the set settles. Returns ((a, b, c) with
    a·x + b·y = c, a² + b² = 1), the residual RMS of the points used and their independent number
    (points over ``per_px``, the profiles per pixel of side); None if too few."""
    r = (pts - pts.mean(axis=0)) @ outward
    keep = np.abs(r - np.percentile(r, _OUTER_PCT)) <= _OUTER_TOL_PX
    for _ in range(6):
        if keep.sum() < _MIN_EDGE_POINTS:
            return None
        q = pts[keep]
        c = q.mean(axis=0)
        _, _, vt = np.linalg.svd(q - c)
        nrm = vt[1] if vt[1] @ outward >= 0 else -vt[1]
        r = (pts - c) @ nrm
        level = np.percentile(r[keep], _OUTER_PCT)
        new = np.abs(r - level) <= _OUTER_TOL_PX
        if np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < _MIN_EDGE_POINTS:
        return None
    q = pts[keep]
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c)
    nrm = vt[1]
    r = (q - c) @ nrm
    dof = max(len(q) - 2, 1)
    return (np.array([nrm[0], nrm[1], float(nrm @ c)]), float(np.sqrt(np.sum(r**2) / dof)), max(len(q) / per_px, 2.0))


def _intersections(lines: list) -> Optional[np.ndarray]:
    """Corners (4, 2): corner k is where side k-1 meets side k (top side first, clockwise), so
    corner 0 is the top-left."""
    out = []
    for k in range(4):
        l1, l2 = lines[k - 1], lines[k]
        A = np.array([l1[:2], l2[:2]])
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        out.append(np.linalg.solve(A, np.array([l1[2], l2[2]])))
    corners = np.array(out)
    if not np.isfinite(corners).all() or not _cv2().isContourConvex(corners.astype(np.float32).reshape(-1, 1, 2)):
        return None
    return corners


def _box_mismatch(corners_px: np.ndarray, box: np.ndarray, whole: bool = False) -> bool:
    """True when a side of the fitted corners' box lies farther from the detection box's than
    ``BOX_MISMATCH_REL`` of the box's extent along that axis (at least ``BOX_MISMATCH_PX``): the
    quad found is not the whole code region (the bars of a barcode without its digits, one
    finder pattern of a QR code). For a ``whole`` symbol only a side outside the box counts, and
    a quad under ``WHOLE_MIN_FILL`` of the box's extent on either axis (another symbol)."""
    got = np.array([*corners_px.min(axis=0), *corners_px.max(axis=0)])
    extent = np.array([box[2] - box[0], box[3] - box[1]] * 2)
    tol = np.maximum(BOX_MISMATCH_PX, BOX_MISMATCH_REL * extent)
    if not whole:
        return bool(np.any(np.abs(got - box) > tol))
    outside = np.array([-1.0, -1.0, 1.0, 1.0]) * (got - box)
    fill = (got[2:] - got[:2]) / extent[:2]
    return bool(np.any(outside > tol) or np.any(fill < WHOLE_MIN_FILL))
