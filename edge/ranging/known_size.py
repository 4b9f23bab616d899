"""``known_size``: range an object of known real size from the size of its box (the method of
"Distance Estimation System by using Mono Camera for Warehouse Mobile Robot").

Pinhole closed form (no distortion, a face parallel to the image): Z = fx·W/w_px (or fy·H/h_px),
X = Z(u-cx)/fx, Y = Z(v-cy)/fy, sigma_Z = Z·sigma_w/w_px.

Exact version used here: the object's outline (``outline.OutlineModel``: a sphere's tangent-cone
silhouette, a plate's rectangle, a cuboid's 12 edges) is projected through the distorted lens and
its tight box is fitted to the observed box edges by Gauss-Newton over the reference point
C = Z·(x_n, y_n, 1) (the undistorted ray of the centre and the depth), starting from the closed
form. So a perfect box gives the true centre whatever the distortion and the position in the
image. A dimension that is not configured (or whose two edges are both cut by the border) is
fitted as a nuisance parameter; edges cut by the border are left out of the fit. A sphere's
box that an occluder cut back (narrower than its silhouette's aspect by more than the edges'
noise: a leaf across a tomato) is made whole about its centre from its long side before the fit,
so the range comes from the side seen whole (``_square_cut_spheres``).

``estimate_many`` ranges all boxes of a frame at once: boxes whose plans hold the same sizes
fixed (for a sphere: all of them) share one batched Gauss-Newton fit (``base.gauss_newton_many``),
each on its own usable edges (the others weighted out), and every iteration projects all their
candidate outlines in one numpy call. The fit starts from a closed form that is exact for a pinhole camera (tangent planes
through the box edges, ``_initial``) and stops when a step
would move the box by less than 1e-3 px (taking that step): a perfect box gives the centre to
~1e-8 relative, the outline sampling's limit.

The range's 1-sigma comes from the box edges' pixel noise through the fit's Jacobian
(sigma_px, raised to the fit's residual RMS when the box does not match the shape), plus the
class's relative size spread (real objects vary: ``size_sigma_rel``, R·size_sigma_rel, since the
range scales with the assumed size).

A cuboid of known W x H x D is seen at an unknown yaw: its box's width spans the silhouette of a
turned box, from min(W, D) to hypot(W, D), so a width taken as W contradicts the height whenever
the object is turned. The height is yaw-invariant: when it is seen whole it alone gives the scale
(the width is fitted as a nuisance parameter, the depth kept for the outline), and the fitted width
is only checked: the box's horizontal angle must be one the cuboid can subtend at the fitted range at
some yaw (``_yaw_terms``); an angle outside that span (widened by the size spread) means the box
does not match the object (merged with neighbours, cut by an occluder) and adds its relative
excess times the range to the sigma, as per-frame error (``sigma_frame_m``): it belongs to that
box, not to the object, and the next frame's box may match. When only the width can give the scale, its yaw
spread (uniform over that interval, against the W assumed) is added to the sigma.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.ranging.base import (
    BatchedRanger,
    BORDER_MARGIN_PX,
    DEFAULT_SIGMA_PX,
    MIN_BOX_PX,
    Lens,
    check_frame,
    cut_edges,
    fail_all,
    gauss_newton_many,
    parse_boxes,
    range_gradient,
    range_sigma_from_jacobian,
    ray_points,
)
from edge.ranging.outline import ObjectShape, OutlineModel
from edge.types import Frame, RangeResult

log = logging.getLogger(__name__)

_FD_REL = 1e-6
_EDGE_BITS = np.array([1, 2, 4, 8])  # x1, y1, x2, y2 -> a code of the cut edges
# A sphere's box whose aspect is off its silhouette's by more than this share (and more than its
# edges' noise explains) was cut by an occluder (``_square_cut_spheres``).
_SQUARE_MIN_REL = 0.05


@dataclass(frozen=True)
class _Plan:
    """How boxes with one set of cut edges are fitted: the sizes held fixed (None: fitted as a
    nuisance parameter), the box edges that enter the fit, and the dimension that gives the
    closed-form start."""

    fixed_wh: tuple[Optional[float], Optional[float]]
    use: np.ndarray
    scale_from: str  # "width" or "height"
    check_width: bool = False  # a yaw-free cuboid's fitted width is checked against its yaw span
    yaw_rel: float = 0.0  # the relative spread of a yaw-free cuboid's width when it gives the scale


class KnownSizeRanger(BatchedRanger):
    """Ranges boxes of one object class of known size and shape (see the module docstring)."""

    method = "known_size"

    def __init__(
        self,
        camera: CameraModel,
        shape: ObjectShape,
        mount: Optional[MountPose] = None,
        sigma_px: float = DEFAULT_SIGMA_PX,
        size_sigma_rel: float = 0.05,
        border_margin_px: float = BORDER_MARGIN_PX,
        min_box_px: float = MIN_BOX_PX,
    ) -> None:
        if not sigma_px > 0:
            raise ValueError(f"known_size: sigma_px must be > 0, got {sigma_px!r}")
        if not size_sigma_rel >= 0:
            raise ValueError(f"known_size: size_sigma_rel must be >= 0, got {size_sigma_rel!r}")
        self.camera = camera
        self.shape = shape
        self.sigma_px = float(sigma_px)
        self.size_sigma_rel = float(size_sigma_rel)
        self.border_margin_px = float(border_margin_px)
        self.min_box_px = float(min_box_px)
        self._lens = Lens(camera)
        self.outline = OutlineModel(camera, shape, mount, self._lens)
        # the fit plan for each of the 16 combinations of cut edges (None: box_at_border)
        self._plans = [self._plan(((code & _EDGE_BITS) > 0)) for code in range(16)]

    def estimate_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        """Results for all boxes (N, 4) of a frame, the same as ``estimate`` box by box."""
        check_frame(self.camera, frame)
        boxes, good = parse_boxes(boxes_xyxy)
        n = len(boxes)
        if not self.shape.has_size:
            return [RangeResult.fail(self.method, "no_size" if g else "degenerate") for g in good]
        results: list[Optional[RangeResult]] = [None] * n
        with np.errstate(invalid="ignore"):
            small = (boxes[:, 2] - boxes[:, 0] < self.min_box_px) | (boxes[:, 3] - boxes[:, 1] < self.min_box_px)
        codes = cut_edges(boxes, self.camera.image_size_wh, self.border_margin_px) @ _EDGE_BITS
        for i in range(n):
            if not good[i]:
                results[i] = RangeResult.fail(self.method, "degenerate")
            elif small[i]:
                results[i] = RangeResult.fail(self.method, "box_too_small")
            elif self._plans[codes[i]] is None:
                results[i] = RangeResult.fail(self.method, "box_at_border")
        pending = np.array([r is None for r in results], dtype=bool)
        squared = np.zeros(n, dtype=bool)
        whole = boxes
        if self.shape.shape == "sphere":
            whole, squared = self._square_cut_spheres(boxes, pending & (codes == 0))
        self._fit_pending(whole, pending, codes, results)
        if np.any(squared):
            # The same boxes as seen, to tell how much the widening moved the range.
            as_seen: list[Optional[RangeResult]] = [None] * n
            self._fit_pending(boxes, squared, codes, as_seen)
            for i in np.nonzero(squared)[0]:
                res, seen = results[i], as_seen[i]
                if res is None or not res.ok or res.sigma_frame_m is None:
                    continue
                # Two of the four edges were made from the other two: the scale rests on one
                # dimension's pair of edges, sqrt(2) times the noise of four. And a box too
                # wide for a sphere may be two fruit in one box rather than one cut back: half
                # the range the widening moved stays in the sigma.
                moved = abs(res.range_m - seen.range_m) / 2.0 if seen is not None and seen.ok else 0.0
                frame_m = float(np.hypot(res.sigma_frame_m * np.sqrt(2.0), moved))
                total = float(np.sqrt(max(res.sigma_m ** 2 - res.sigma_frame_m ** 2, 0.0) + frame_m ** 2))
                results[i] = dataclasses.replace(res, sigma_m=total, sigma_frame_m=frame_m)
        return results

    def _fit_pending(self, boxes: np.ndarray, pending: np.ndarray, codes: np.ndarray,
                     results: list) -> None:
        """Fit the ``pending`` boxes into ``results``: boxes whose plans hold the same sizes fixed
        share one fit, each with its own edges."""
        groups: dict[tuple, list[int]] = {}
        for i in np.nonzero(pending)[0]:
            groups.setdefault(self._plans[codes[i]].fixed_wh, []).append(int(i))
        for fixed_wh, sel in groups.items():
            plans = [self._plans[codes[i]] for i in sel]
            use = np.array([pl.use for pl in plans], dtype=bool)
            for i, res in zip(sel, self._fit(boxes[sel], fixed_wh, use, plans)):
                results[i] = res

    def _square_cut_spheres(self, boxes: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (N, 4) with each selected sphere box that an occluder cut back (a leaf across a
        tomato) made whole again, and which were (N,) bool.

        A sphere's box has the aspect of its silhouette (about 1; the lens's distortion and the
        viewing angle change it, so the expected aspect is the outline's at the closed-form
        position). An occluder only ever shrinks a box, so a box narrower than that by more
        than its edges' noise allows (3 sigma, at least ``_SQUARE_MIN_REL``) was cut across its
        short side: fitting all four edges then averages the true diameter with the cut one and
        ranges the object too far (by about half the cut share). The short side is widened,
        about its centre, to the length the long side implies; the scale then comes from the
        long side alone (the centre across the cut side is off by up to half the cut, a small
        bearing error). Boxes with an edge at the image border are not selected (the border's
        cut is handled by the fit plans). A box too wide may also be two fruit in one box:
        ``estimate_many`` keeps half of what the widening moved the range in its sigma."""
        out, squared = boxes.copy(), np.zeros(len(boxes), dtype=bool)
        idx = np.nonzero(sel)[0]
        if len(idx) == 0:
            return out, squared
        d = self.shape.size_wh_m[0]
        b = boxes[idx]
        p0 = self._initial(b, (d, d), np.ones((len(b), 4), dtype=bool))
        fine = np.isfinite(p0).all(axis=1)
        if not np.any(fine):
            return out, squared
        idx, b, p0 = idx[fine], b[fine], p0[fine]
        pred = self._predict(p0, (d, d))
        ow, oh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
        pw, ph = pred[:, 2] - pred[:, 0], pred[:, 3] - pred[:, 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            aspect_exp = pw / ph
            ratio = (ow / oh) / aspect_exp
            # the relative 1-sigma of the ratio from the edges' noise: sqrt(2)·sigma_px per side
            tol = np.maximum(_SQUARE_MIN_REL, 3.0 * np.sqrt(2.0) * self.sigma_px * np.hypot(1.0 / ow, 1.0 / oh))
        narrow = np.isfinite(ratio) & (ratio < 1.0 - tol)  # the width was cut
        flat = np.isfinite(ratio) & (ratio > 1.0 / (1.0 - tol))  # the height was cut
        uc, vc = (b[:, 0] + b[:, 2]) / 2.0, (b[:, 1] + b[:, 3]) / 2.0
        half_w, half_h = oh * aspect_exp / 2.0, ow / aspect_exp / 2.0
        rows = idx[narrow]
        out[rows, 0], out[rows, 2] = uc[narrow] - half_w[narrow], uc[narrow] + half_w[narrow]
        rows = idx[flat]
        out[rows, 1], out[rows, 3] = vc[flat] - half_h[flat], vc[flat] + half_h[flat]
        squared[idx[narrow | flat]] = True
        return out, squared

    # ----- pieces -------------------------------------------------------------------------
    def _plan(self, cut: np.ndarray) -> Optional[_Plan]:
        """Which sizes are held fixed and which box edges enter the fit, for boxes with the cut
        edges ``cut`` (4,), or None when no configured dimension is seen whole."""
        w, h = self.shape.size_wh_m
        usable_w = w is not None and not (cut[0] or cut[2])
        usable_h = h is not None and not (cut[1] or cut[3])
        if not (usable_w or usable_h):
            return None
        use = ~cut
        yaw_free = self.shape.shape == "cuboid" and bool(self.shape.depth_m) and w is not None and h is not None
        check_width, yaw_rel = False, 0.0
        if self.shape.shape == "sphere":
            fixed = (w, h)
        elif yaw_free and usable_h:
            # the height alone gives the scale; the width is fitted and checked (module docstring)
            use[[0, 2]] = True
            fixed = (None, h)
            check_width = not (cut[0] or cut[2])
        else:
            # A dimension stays fixed if it is known and at least one of its edges is seen;
            # otherwise it is fitted, with its cut edges taken where the border cuts them.
            fix_w = w if (w is not None and not (cut[0] and cut[2])) else None
            fix_h = h if (h is not None and not (cut[1] and cut[3])) else None
            if fix_w is None:
                use[[0, 2]] = True
            if fix_h is None:
                use[[1, 3]] = True
            fixed = (fix_w, fix_h)
            if yaw_free:
                lo, hi = self._width_span()
                yaw_rel = float(np.hypot((lo + hi) / 2.0 - w, (hi - lo) / np.sqrt(12.0)) / w)
        n_params = 3 + sum(v is None for v in fixed)
        if int(use.sum()) < n_params:
            return None
        return _Plan(fixed, use, "height" if fixed[0] is None or not usable_w else "width", check_width, yaw_rel)

    def _width_span(self) -> tuple[float, float]:
        """The apparent width of the cuboid over all yaws: [min(W, D), hypot(W, D)]."""
        w, d = float(self.shape.width_m), float(self.shape.depth_m)
        return min(w, d), float(np.hypot(w, d))

    def _fit(self, boxes: np.ndarray, fixed_wh, use: np.ndarray, plans: list[_Plan]) -> list[RangeResult]:
        """Fit boxes (K, 4) whose plans (``plans``) hold the sizes ``fixed_wh`` fixed, box k
        fitted on its edges ``use[k]`` (K, 4) bool; one result per box."""
        p0 = self._initial(boxes, fixed_wh, use)
        start_ok = np.isfinite(p0).all(axis=1)
        if not np.any(start_ok):
            return fail_all(self.method, len(boxes), "degenerate")
        use_ok = use[start_ok]
        p, J, r, ok = gauss_newton_many(
            lambda P: self._predict(P, fixed_wh),
            p0[start_ok],
            np.where(use_ok, boxes[start_ok], 0.0),
            steps=lambda P: _FD_REL * np.column_stack([np.ones(len(P)), np.ones(len(P)), P[:, 2:]]),
            valid=lambda P: (P[:, 2:] > 0).all(axis=1),
            weights=use_ok,
        )
        centres = ray_points(p)
        range_m = np.sqrt(np.einsum("ij,ij->i", centres, centres))
        n_par = J.shape[2]
        n_res = use_ok.sum(axis=1)
        sigma_eff = np.full(len(p), self.sigma_px)
        dof = n_res > n_par
        if np.any(dof):
            rms = np.sqrt(np.einsum("ij,ij->i", r, r) / np.maximum(n_res - n_par, 1))
            sigma_eff = np.where(dof, np.maximum(sigma_eff, rms), sigma_eff)
        # d range / d (x_n, y_n, Z); nuisance sizes do not enter
        grad = np.zeros((len(p), n_par))
        grad[:, :3] = range_gradient(p, range_m)
        with np.errstate(invalid="ignore"):
            sigma = range_sigma_from_jacobian(J, sigma_eff, grad)
            # The box edges' noise is new in every frame, and so is a box that does not match the
            # object (merged with a neighbour, cut by an occluder: the next frame's may match);
            # the size and the yaw spread stay with the object.
            yaw, mismatch = self._yaw_terms(boxes[start_ok], range_m, [pl for pl, s in zip(plans, start_ok) if s])
            sigma_frame = np.hypot(sigma, mismatch * range_m)
            sigma = np.hypot(np.hypot(sigma_frame, self.size_sigma_rel * range_m), yaw * range_m)
        fitted = iter(range(len(p)))
        out = []
        for started in start_ok:
            k = next(fitted) if started else None
            if k is None or not (ok[k] and np.isfinite(sigma[k]) and np.all(np.isfinite(centres[k]))):
                out.append(RangeResult.fail(self.method, "degenerate"))
            else:
                out.append(RangeResult(self.method, "ok", tuple(float(v) for v in centres[k]), float(sigma[k]),
                                       sigma_frame_m=float(sigma_frame[k])))
        return out

    def _yaw_terms(self, boxes: np.ndarray, range_m: np.ndarray, plans: list[_Plan]) -> tuple[np.ndarray, np.ndarray]:
        """Relative sigma terms of a yaw-free cuboid, two arrays (K,): the width's yaw spread
        where the width gives the scale (``yaw_rel``, 0 elsewhere), and where the height does,
        the relative excess of the box's horizontal angle over what the cuboid can subtend at the
        fitted range at any yaw (0 inside, and 0 elsewhere).

        Its footprint, a W x D rectangle, lies inside a circle of diameter hypot(W, D) whose centre
        is not nearer than the front face: the angle is at most 2·asin(hypot/2 / R). Its width
        across the line of sight is at least min(W, D), at most hypot(W, D) farther: the angle is
        at least 2·atan(min/2 / (R + hypot)). Both are widened by 2 size sigmas."""
        out = np.array([pl.yaw_rel for pl in plans], dtype=np.float64)
        check = np.array([pl.check_width for pl in plans], dtype=bool)
        if not np.any(check):
            return out, np.zeros_like(out)
        lo, hi = self._width_span()
        vc = (boxes[:, 1] + boxes[:, 3]) / 2.0
        xn, _ = self._lens.undistort(np.column_stack([boxes[:, 0], boxes[:, 2]]), np.column_stack([vc, vc]), tol=1e-10)
        angle = np.arctan(xn[:, 1]) - np.arctan(xn[:, 0])
        slack = 2.0 * self.size_sigma_rel
        with np.errstate(invalid="ignore", divide="ignore"):
            a_max = 2.0 * np.arcsin(np.minimum(hi / 2.0 / range_m, 1.0)) * (1.0 + slack)
            a_min = 2.0 * np.arctan(lo / 2.0 / (range_m + hi)) * (1.0 - slack)
            excess = np.maximum.reduce([angle / a_max - 1.0, 1.0 - angle / a_min, np.zeros_like(angle)])
        return np.where(check, 0.0, out), np.where(check, excess, 0.0)

    def _initial(self, boxes: np.ndarray, fixed_wh, use: np.ndarray) -> np.ndarray:
        """The start of the fit, per box (K, 4): the tangent-plane closed form, exact for a
        pinhole camera (NaN rows where it cannot be formed).

        Each box edge with the optical centre spans a plane that touches the object (the plane
        through the undistorted rays of the edge's two box corners; with distortion that is a
        chord of the curved undistorted edge, so only the start is approximate). With n the
        plane's unit normal pointing into the object, the object lies on one side of it:
        n·C = h(n), the support function of the shape about its reference point C: r for a
        sphere; (|n·e_w|·W + |n·e_h|·H)/2 for a plate, plus D·max(n·e_n, 0) for a cuboid (its
        extreme corner is fixed by the signs alone). That is linear in C and in the sizes, so
        the edges used give C (and a fitted width or height) by linear least squares (the
        edges box k does not use, ``use[k]`` False, get weight 0)."""
        x1, y1, x2, y2 = boxes.T
        uc, vc = (x1 + x2) / 2.0, (y1 + y2) / 2.0
        xn, yn = self._lens.undistort(np.stack([x1, x2, x2, x1, uc], axis=1), np.stack([y1, y1, y2, y2, vc], axis=1),
                                      tol=1e-10)
        rays = np.stack([xn, yn, np.ones_like(xn)], axis=2)  # (K, 5, 3): TL, TR, BR, BL, centre
        # edge planes in the order x1 (TL-BL), y1 (TL-TR), x2 (TR-BR), y2 (BL-BR)
        n = np.cross(rays[:, [0, 0, 1, 3]], rays[:, [3, 1, 2, 2]])
        with np.errstate(invalid="ignore", divide="ignore"):
            n /= np.sqrt(np.einsum("kij,kij->ki", n, n))[..., None]
            n *= np.sign(np.einsum("kij,kj->ki", n, rays[:, 4]))[..., None]
            fw, fh = fixed_wh
            if self.shape.shape == "sphere":
                cols, rhs = [n], np.full(n.shape[:2], fw / 2.0)
            else:
                axes = self.outline.face_axes(rays[:, 4])  # (K, 3, 3) rows e_w, e_h, e_n
                a, b = (np.abs(np.einsum("kri,ki->kr", n, axes[:, i])) for i in range(2))
                c = np.einsum("kri,ki->kr", n, axes[:, 2])
                rhs = float(self.shape.depth_m or 0.0) * np.maximum(c, 0.0) if self.shape.shape == "cuboid" else np.zeros_like(a)
                cols = [n]
                if fw is None:
                    cols.append(-a[..., None] / 2.0)
                else:
                    rhs = rhs + a * fw / 2.0
                if fh is None:
                    cols.append(-b[..., None] / 2.0)
                else:
                    rhs = rhs + b * fh / 2.0
            A = np.concatenate(cols, axis=2)  # (K, 4, U)
            A = np.where(use[..., None], A, 0.0)
            rhs = np.where(use, rhs, 0.0)
            sol = np.full((len(boxes), A.shape[2]), np.nan)
            AtA = np.swapaxes(A, 1, 2) @ A
            ok = np.isfinite(AtA).all(axis=(1, 2)) & np.isfinite(rhs).all(axis=1)
            ok[ok] = np.abs(np.linalg.det(AtA[ok])) > 1e-12
            if np.any(ok):
                sol[ok] = np.linalg.solve(AtA[ok], np.einsum("kru,kr->ku", A[ok], rhs[ok])[..., None])[..., 0]
            z = sol[:, 2]
            p = np.column_stack([sol[:, 0] / z, sol[:, 1] / z, z, sol[:, 3:]])
        p[~((z > 0) & (p[:, 3:] > 0).all(axis=1))] = np.nan
        return p

    def _predict(self, P: np.ndarray, fixed_wh) -> np.ndarray:
        """Boxes (K, 4) for parameter rows (K, 3 + nuisance)."""
        centres = ray_points(P)
        k = 3
        fw, fh = fixed_wh
        if fw is None:
            wv, k = P[:, k], k + 1
        else:
            wv = np.full(len(P), fw)
        hv = P[:, k] if fh is None else np.full(len(P), fh)
        return self.outline.boxes(centres, wv, hv)
