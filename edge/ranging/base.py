"""What every ranger shares: box checks, a vectorised lens model and a batched Gauss-Newton solver
(the ``Ranger`` protocol itself is in :mod:`edge.interfaces`).

A ranger turns one detection box (xyxy, pixels of the original image) into a ``RangeResult``:
an XYZ in the OpenCV camera frame and the 1-sigma uncertainty of its range (the distance from the
optical centre), or ``RangeResult.fail(method, reason)``. The mono rangers also have
``estimate_many(boxes_xyxy (N, 4), frame) -> list[RangeResult]``, which ranges all boxes of a
frame at once (the same results as ``estimate`` box by box, computed in one pass of numpy);
``estimate_boxes`` calls it where a ranger has one (``estimate_many`` not None). Reasons used by
the mono methods:

- ``box_at_border``: the box is cut by the image border where the method needs that edge;
- ``above_horizon``: the contact ray does not meet the floor ahead (or only beyond max range);
- ``outside_curve_range``: the contact row is outside the rows a row curve was fitted on;
- ``box_too_small``: the box is too small to measure;
- ``no_size``: the object's real size is not configured;
- ``degenerate``: the box or the geometry cannot be solved (empty box, singular fit).
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import CalibrationError
from edge.interfaces import Ranger
from edge.lazy import cv2 as _cv2
from edge.types import Frame, RangeResult

BORDER_MARGIN_PX = 1.0
MIN_BOX_PX = 2.0
DEFAULT_SIGMA_PX = 2.0


class BatchedRanger:
    """Base of the rangers whose real work is ``estimate_many`` (all boxes of a frame at once):
    ``estimate`` is that on one box. Subclasses set ``method`` and ``camera``."""

    method: str
    camera: CameraModel

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame] = None) -> RangeResult:
        box = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
        if box.shape != (4,):
            check_frame(self.camera, frame)
            return RangeResult.fail(self.method, "degenerate")
        return self.estimate_many(box[None, :], frame)[0]

    def estimate_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        raise NotImplementedError


def estimate_boxes(ranger: Ranger, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
    """Results for all boxes (N, 4) of a frame: the ranger's ``estimate_many`` where it has one,
    else ``estimate`` box by box."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    if ranger.estimate_many is not None:
        return ranger.estimate_many(boxes, frame)
    return [ranger.estimate(b, frame) for b in boxes]


def check_frame(camera: CameraModel, frame: Optional[Frame]) -> None:
    """Raise when the frame is not the resolution the camera model was scaled to."""
    if frame is None:
        return
    h, w = frame.shape_hw
    if (w, h) != tuple(camera.image_size_wh):
        cw, ch = camera.image_size_wh
        raise CalibrationError(
            f"ranging: frame is {w}x{h} but the camera model is for {cw}x{ch}; "
            "scale it with CameraModel.scaled_to(width, height)"
        )


def parse_box(box_xyxy) -> Optional[np.ndarray]:
    """The box as float64 (4,), or ``None`` when it is not a finite box with x2 > x1, y2 > y1."""
    b = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
        return None
    return b


def parse_boxes(boxes_xyxy) -> tuple[np.ndarray, np.ndarray]:
    """Boxes as a float64 (N, 4) copy and a (N,) mask of those that are finite with x2 > x1 and
    y2 > y1 (the others are left as they are; callers fail them as ``degenerate``)."""
    b = np.array(boxes_xyxy, dtype=np.float64, copy=True).reshape(-1, 4)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(b).all(axis=1) & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    return b, good


def cut_edges(box_xyxy: np.ndarray, image_size_wh: tuple[int, int], margin_px: float = BORDER_MARGIN_PX) -> np.ndarray:
    """Which of the edges x1, y1, x2, y2 lie within ``margin_px`` of the image border (the image
    spans -0.5 .. w-0.5 in the pixel-centre convention), as a bool array of the box's shape
    ((4,) for one box, (N, 4) for N)."""
    w, h = image_size_wh
    b = np.asarray(box_xyxy, dtype=np.float64)
    lo = -0.5 + margin_px
    hi = np.array([lo, lo, w - 0.5 - margin_px, h - 0.5 - margin_px])
    sign = np.array([-1.0, -1.0, 1.0, 1.0])  # x1, y1 are cut below lo, x2, y2 above w/h - ...
    return sign * b >= sign * hi


def fail_all(method: str, n: int, reason: str) -> list[RangeResult]:
    return [RangeResult.fail(method, reason) for _ in range(n)]


# ----- the lens ------------------------------------------------------------------------------------
_FOLD_SEARCH_R = 20.0  # normalized radius up to which the lens is searched for a fold (87 deg)
_OPENCV_CRITERIA = (3, 200, 1e-14)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps


class Lens:
    """``CameraModel.project`` and ``undistort_normalized`` on arrays of any shape, in numpy.

    It evaluates OpenCV's distortion model itself (the formulas of ``cv2.projectPoints``: radial
    k1..k6 as a rational function, tangential p1 p2, thin prism s1..s4; like OpenCV it uses fx,
    fy, cx, cy of K), so it agrees with ``cv2.projectPoints`` to rounding (~1e-13 px) and has an
    analytic Jacobian. A model with a tilted sensor (14 coefficients with tau_x or tau_y != 0)
    goes through ``CameraModel`` itself. ``undistort`` is Newton's method on that forward model
    from OpenCV's own undistortion, to 1e-13 in normalized coordinates; a pixel where it does not converge
    inside the lens's monotonic radius goes to ``CameraModel.undistort_normalized`` (which gives
    NaN where the model cannot be inverted), so both always agree."""

    def __init__(self, camera: CameraModel) -> None:
        self.camera = camera
        d = np.zeros(14)
        d[: camera.dist.size] = camera.dist
        self._fx, self._fy, self._cx, self._cy = camera.fx, camera.fy, camera.cx, camera.cy
        (self._k1, self._k2, self._p1, self._p2, self._k3, self._k4, self._k5, self._k6,
         self._s1, self._s2, self._s3, self._s4) = (float(v) for v in d[:12])
        self._tilted = bool(d[12] != 0.0 or d[13] != 0.0)
        self._rational = bool(np.any(d[5:8] != 0.0))
        self._prism = bool(np.any(d[8:12] != 0.0))
        self._distorted = camera.has_distortion
        self._fold_r2 = self._fold_radius_sq()

    def _radial(self, r2):
        """The radial factor g(r²) and its derivative dg/d(r²)."""
        num = 1.0 + r2 * (self._k1 + r2 * (self._k2 + r2 * self._k3))
        dnum = self._k1 + r2 * (2.0 * self._k2 + 3.0 * r2 * self._k3)
        if not self._rational:
            return num, dnum
        den = 1.0 + r2 * (self._k4 + r2 * (self._k5 + r2 * self._k6))
        dden = self._k4 + r2 * (2.0 * self._k5 + 3.0 * r2 * self._k6)
        g = num / den
        return g, (dnum - g * dden) / den

    def _fold_radius_sq(self) -> float:
        """r² below which the radial map r -> r·g(r²) rises (where the lens can be inverted)."""
        r = np.linspace(0.0, _FOLD_SEARCH_R, 20001)[1:]
        g, dg = self._radial(r * r)
        slope = g + 2.0 * r * r * dg  # d(r·g)/dr
        bad = np.nonzero(~(slope > 0) | ~(g > 0))[0]
        return float(r[bad[0] - 1] ** 2) if bad.size else float(_FOLD_SEARCH_R**2)

    def distort(self, x, y, jacobian: bool = False):
        """Ideal normalized coordinates (arrays of one shape) to distorted pixels (u, v); with
        ``jacobian`` also du/dx, du/dy, dv/dx, dv/dy."""
        if self._tilted:
            xy = np.stack(np.broadcast_arrays(x, y), axis=-1)
            uv = self.camera.distort_normalized(xy.reshape(-1, 2)).reshape(xy.shape)
            if jacobian:
                raise NotImplementedError("Lens: no analytic Jacobian for a tilted sensor")
            return uv[..., 0], uv[..., 1]
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        g, dg = self._radial(r2)
        p1, p2 = self._p1, self._p2
        xd = x * g + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd = y * g + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        if self._prism:
            xd = xd + r2 * (self._s1 + self._s2 * r2)
            yd = yd + r2 * (self._s3 + self._s4 * r2)
        u = self._fx * xd + self._cx
        v = self._fy * yd + self._cy
        if not jacobian:
            return u, v
        cross = 2.0 * xy * dg + 2.0 * p1 * x + 2.0 * p2 * y  # dxd/dy = dyd/dx without the prism
        dxd_dx = g + 2.0 * xx * dg + 2.0 * p1 * y + 6.0 * p2 * x
        dyd_dy = g + 2.0 * yy * dg + 6.0 * p1 * y + 2.0 * p2 * x
        dxd_dy = dyd_dx = cross
        if self._prism:
            sx = 2.0 * (self._s1 + 2.0 * self._s2 * r2)
            sy = 2.0 * (self._s3 + 2.0 * self._s4 * r2)
            dxd_dx, dxd_dy = dxd_dx + sx * x, dxd_dy + sx * y
            dyd_dx, dyd_dy = dyd_dx + sy * x, dyd_dy + sy * y
        return u, v, self._fx * dxd_dx, self._fx * dxd_dy, self._fy * dyd_dx, self._fy * dyd_dy

    def project(self, X, Y, Z):
        """Camera-frame coordinates (arrays of one shape, Z > 0) to distorted pixels (u, v)."""
        return self.distort(X / Z, Y / Z)

    def undistort(self, u, v, tol: float = 1e-13):
        """Distorted pixels (arrays of one shape) to ideal normalized coordinates (x, y), to
        ``tol``; NaN where the lens model cannot be inverted (as
        ``CameraModel.undistort_normalized``)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if not self._distorted or u.size == 0:
            return (u - self._cx) / self._fx, (v - self._cy) / self._fy
        if self._tilted:
            return self._undistort_by_camera(u, v)
        x, y = self._opencv_guess(u, v)
        converged = np.zeros(x.shape, dtype=bool)
        with np.errstate(all="ignore"):
            for _ in range(30):
                ud, vd, a, b, c, d = self.distort(x, y, jacobian=True)
                eu, ev = ud - u, vd - v
                det = a * d - b * c
                dx = (d * eu - b * ev) / det
                dy = (a * ev - c * eu) / det
                x, y = x - dx, y - dy
                step = np.maximum(np.abs(dx), np.abs(dy))
                if np.all(step < tol):  # also False for NaN
                    converged = np.ones(x.shape, dtype=bool)
                    break
            else:
                converged = step < tol
            # the last residual was measured before the (tiny) last step; it bounds the error
            converged &= (np.maximum(np.abs(eu), np.abs(ev)) < 1e-6) & (x * x + y * y < self._fold_r2)
        if not np.all(converged):
            bad = ~converged
            xb, yb = self._undistort_by_camera(u[bad], v[bad])
            x, y = np.array(x, copy=True), np.array(y, copy=True)
            x[bad], y[bad] = xb, yb
        return x, y

    def _opencv_guess(self, u, v):
        """OpenCV's fixed-point undistortion (C++, fast for few points), the start for Newton."""
        cv2 = _cv2()
        src = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            xy = cv2.undistortPointsIter(src, self.camera.K, self.camera.dist, None, None, _OPENCV_CRITERIA)
        else:  # OpenCV 5: undistortPoints takes the criteria itself
            xy = cv2.undistortPoints(src, self.camera.K, self.camera.dist, R=None, P=None, criteria=_OPENCV_CRITERIA)
        xy = xy.reshape(*np.shape(u), 2)
        return xy[..., 0], xy[..., 1]

    def _undistort_by_camera(self, u, v):
        uv = np.stack([u, v], axis=-1)
        xy = self.camera.undistort_normalized(uv.reshape(-1, 2)).reshape(uv.shape)
        return xy[..., 0], xy[..., 1]


# ----- least squares -------------------------------------------------------------------------------
def ray_points(P: np.ndarray) -> np.ndarray:
    """Camera-frame points (M, 3) of fit parameter rows (M, >= 3) that start with the undistorted
    ray and depth of a reference point, (x_n, y_n, Z): Z·(x_n, y_n, 1)."""
    return P[:, 2:3] * np.column_stack([P[:, 0], P[:, 1], np.ones(len(P))])


def range_gradient(P: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """d range / d (x_n, y_n, Z) (M, 3) at parameter rows ``P`` as in :func:`ray_points`, their
    ranges ``range_m`` (M,): range = Z·sqrt(x_n² + y_n² + 1)."""
    z2 = P[:, 2] ** 2
    return np.column_stack([z2 * P[:, 0] / range_m, z2 * P[:, 1] / range_m, range_m / P[:, 2]])


def range_sigma_from_jacobian(J: np.ndarray, sigma_px, grad_range: np.ndarray):
    """1-sigma of the range for least-squares fits with residual Jacobians ``J`` (N, R, P) in
    pixels and i.i.d. pixel noise ``sigma_px`` (scalar or (N,)): sqrt(g^T (J^T J)^-1 g)·sigma_px
    for the range gradients ``grad_range`` (N, P), as (N,); NaN where J^T J is singular (2-norm
    condition number above 1e14). One fit (R, P) with (P,) gives a float."""
    J = np.asarray(J, dtype=np.float64)
    single = J.ndim == 2
    J = J.reshape(-1, *J.shape[-2:])
    g = np.asarray(grad_range, dtype=np.float64).reshape(len(J), -1)
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (len(J),))
    JtJ = np.swapaxes(J, 1, 2) @ J
    out = np.full(len(J), np.nan)
    ok = np.isfinite(JtJ).all(axis=(1, 2))
    if np.any(ok):
        eig = np.linalg.eigvalsh(JtJ[ok])  # ascending; J^T J is symmetric
        ok[ok] = eig[:, -1] * 1e-14 < eig[:, 0]
    if np.any(ok):
        gk = g[ok]
        var = np.einsum("ip,ip->i", gk, np.linalg.solve(JtJ[ok], gk[..., None])[..., 0])
        out[ok] = np.where(var >= 0, np.sqrt(np.abs(var)), np.nan) * sig[ok]
    return float(out[0]) if single else out


def gauss_newton_many(
    predict: Callable[[np.ndarray], np.ndarray],
    p0: np.ndarray,
    observed: np.ndarray,
    steps: Callable[[np.ndarray], np.ndarray],
    valid: Optional[Callable[[np.ndarray], np.ndarray]] = None,
    max_iter: int = 12,
    tol_px: float = 1e-3,
    exact_px: float = 1e-7,
    weights: Optional[np.ndarray] = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Minimise |predict(p_i) - observed_i|² for N independent problems at once, by Gauss-Newton
    with forward-difference Jacobians.

    ``predict`` maps parameter rows (K, P) to predictions (K, R) (NaN where a row is invalid);
    each iteration sends every unfinished problem's point and its P difference neighbours through
    it in one call. ``steps(p)`` gives the difference steps (M, P) for points (M, P); ``valid(p)``
    (M,) bool says which parameter vectors are admissible (a step into an inadmissible one is
    halved). A step that raises the cost is halved. A problem is done when its residual is below
    ``exact_px``, or when the next step moves its prediction by less than ``tol_px``: that step is
    then taken without another evaluation (the error left after it is second order in the step,
    ~1e-7 px for boxes of 20 px and more; its residual is updated to first order), which saves an iteration.

    ``weights`` (N, R), 0 or 1, leaves residuals out of problem i's fit (problems with different
    sets of usable residuals share one call); the returned J and residual are weighted (zero rows
    where left out).

    Returns (p (N, P), J (N, R, P), residual (N, R), ok (N,)): the solution, the Jacobian and
    residual there, and whether a finite fit was found (rows with ok False are NaN)."""
    p = np.array(p0, dtype=np.float64).reshape(len(p0), -1)
    obs = np.asarray(observed, dtype=np.float64)
    n, n_par = p.shape
    n_res = obs.shape[1]
    w = None if weights is None else np.asarray(weights, dtype=np.float64).reshape(n, n_res)
    used = np.full(n, float(n_res)) if w is None else np.count_nonzero(w, axis=1).astype(np.float64)
    eye = np.eye(n_par)
    best_p = np.full_like(p, np.nan)
    best_J = np.full((n, n_res, n_par), np.nan)
    best_r = np.full((n, n_res), np.nan)
    best_cost = np.full(n, np.inf)
    dp = np.zeros_like(p)
    halvings = np.zeros(n, dtype=int)
    iters = np.zeros(n, dtype=int)
    active = np.ones(n, dtype=bool)
    for _ in range(3 * max_iter):
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            break
        pa = p[idx]
        h = steps(pa)
        rows = pa[:, None, :] + np.concatenate([np.zeros((1, n_par)), eye])[None] * h[:, None, :]
        pred = predict(rows.reshape(-1, n_par)).reshape(idx.size, n_par + 1, n_res)
        finite = np.isfinite(pred).all(axis=(1, 2))
        r = pred[:, 0] - obs[idx]
        J = np.swapaxes((pred[:, 1:] - pred[:, :1]) / h[:, :, None], 1, 2)  # (k, R, P)
        if w is not None:
            wi = w[idx]
            r = r * wi
            J = J * wi[:, :, None]
        cost = np.where(finite, np.einsum("ij,ij->i", r, r), np.inf)
        # rejected: no better than the best point so far -> halve the step from there
        rej = cost > best_cost[idx]
        if np.any(rej):
            ri = idx[rej]
            dp[ri] *= 0.5
            halvings[ri] += 1
            moved = np.abs(np.einsum("irp,ip->ir", best_J[ri], dp[ri])).max(axis=1)
            stop = (halvings[ri] > 8) | (moved < tol_px)
            active[ri[stop]] = False
            go = ri[~stop]
            p[go] = best_p[go] + dp[go]
        acc = ~rej & finite
        active[idx[~rej & ~finite]] = False  # no finite start: failed
        if not np.any(acc):
            continue
        ai = idx[acc]
        best_p[ai], best_J[ai], best_r[ai], best_cost[ai] = pa[acc], J[acc], r[acc], cost[acc]
        iters[ai] += 1
        halvings[ai] = 0
        exact = cost[acc] <= exact_px**2 * used[ai]
        out = iters[ai] > max_iter
        active[ai[exact | out]] = False
        si = ai[~(exact | out)]
        if si.size == 0:
            continue
        step = _gauss_newton_steps(best_J[si], best_r[si])
        bad = ~np.isfinite(step).all(axis=1)
        active[si[bad]] = False
        si, step = si[~bad], step[~bad]
        if valid is not None:
            for _v in range(30):
                inval = ~valid(best_p[si] + step)
                if not np.any(inval):
                    break
                step[inval] *= 0.5
        lin = np.einsum("irp,ip->ir", best_J[si], step)
        small = np.abs(lin).max(axis=1) < tol_px
        if np.any(small):  # converged: take the last, tiny step without evaluating it
            fi = si[small]
            best_p[fi] += step[small]
            best_r[fi] += lin[small]
            active[fi] = False
        go = si[~small]
        dp[go] = step[~small]
        p[go] = best_p[go] + dp[go]
    ok = np.isfinite(best_cost)
    return best_p, best_J, best_r, ok


def _gauss_newton_steps(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Least-squares steps (M, P) solving J·dp = -r for Jacobians (M, R, P) and residuals (M, R):
    normal equations on Jacobi-scaled columns (so parameters of different units condition well),
    NaN rows where they are singular."""
    scale = np.sqrt(np.einsum("mrp,mrp->mp", J, J))
    scale = np.where(scale > 0, scale, 1.0)
    Js = J / scale[:, None, :]
    A = np.swapaxes(Js, 1, 2) @ Js
    b = -np.einsum("mrp,mr->mp", Js, r)
    try:
        x = np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        x = np.full_like(b, np.nan)
        for i in range(len(A)):
            try:
                x[i] = np.linalg.solve(A[i], b[i])
            except np.linalg.LinAlgError:
                pass
    return x / scale
