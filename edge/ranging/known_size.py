"""``known_size`` (seed 000): range an object of known real size from the size of its box.

Pinhole closed form (no distortion, a face parallel to the image): Z = fx·W/w_px (or fy·H/h_px),
X = Z(u-cx)/fx, Y = Z(v-cy)/fy, sigma_Z = Z·sigma_w/w_px.

Exact version used here: the object's outline (``outline.OutlineModel``: a sphere's tangent-cone
silhouette, a plate's rectangle, a cuboid's 12 edges) is projected through the distorted lens and
its tight box is fitted to the observed box edges by Gauss-Newton over the reference point
C = Z·(x_n, y_n, 1) (the undistorted ray of the centre and the depth), starting from the closed
form. So a perfect box gives the true centre whatever the distortion and the position in the
image. A dimension that is not configured (or whose two edges are both cut by the border) is
fitted as a nuisance parameter; edges cut by the border are left out of the fit.

The range's 1-sigma comes from the box edges' pixel noise through the fit's Jacobian
(sigma_px, raised to the fit's residual RMS when the box does not match the shape), plus an
optional relative size uncertainty (real objects vary: ``size_sigma_rel``).
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.ranging.base import (
    BORDER_MARGIN_PX,
    DEFAULT_SIGMA_PX,
    MIN_BOX_PX,
    check_frame,
    cut_edges,
    gauss_newton,
    parse_box,
    range_sigma_from_jacobian,
)
from edge.ranging.outline import ObjectShape, OutlineModel
from edge.types import Frame, RangeResult

log = logging.getLogger(__name__)

_FD_REL = 1e-6


class KnownSizeRanger:
    """Ranges boxes of one object class of known size and shape (see the module docstring)."""

    method = "known_size"

    def __init__(
        self,
        camera: CameraModel,
        shape: ObjectShape,
        mount: Optional[MountPose] = None,
        sigma_px: float = DEFAULT_SIGMA_PX,
        size_sigma_rel: float = 0.0,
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
        self._outline = OutlineModel(camera, shape, mount)

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame] = None) -> RangeResult:
        check_frame(self.camera, frame)
        box = parse_box(box_xyxy)
        if box is None:
            return RangeResult.fail(self.method, "degenerate")
        if not self.shape.has_size:
            return RangeResult.fail(self.method, "no_size")
        if box[2] - box[0] < self.min_box_px or box[3] - box[1] < self.min_box_px:
            return RangeResult.fail(self.method, "box_too_small")
        cut = cut_edges(box, self.camera.image_size_wh, self.border_margin_px)
        plan = self._plan(cut)
        if plan is None:
            return RangeResult.fail(self.method, "box_at_border")
        fixed_wh, use = plan
        p0 = self._initial(box, fixed_wh, cut)
        if p0 is None:
            return RangeResult.fail(self.method, "degenerate")
        fit = gauss_newton(
            lambda P: self._predict(P, fixed_wh)[:, use],
            p0,
            box[use],
            steps=lambda p: _FD_REL * np.r_[1.0, 1.0, p[2:]],
            valid=lambda p: bool(p[2] > 0 and np.all(p[3:] > 0)),
        )
        if fit is None:
            return RangeResult.fail(self.method, "degenerate")
        p, J, r = fit
        centre = p[2] * np.array([p[0], p[1], 1.0])
        range_m = float(np.linalg.norm(centre))
        dof = r.size - p.size
        sigma_eff = self.sigma_px
        if dof > 0:
            sigma_eff = max(sigma_eff, float(np.sqrt(r @ r / dof)))
        grad = np.zeros(p.size)
        grad[0] = p[2] ** 2 * p[0] / range_m
        grad[1] = p[2] ** 2 * p[1] / range_m
        grad[2] = range_m / p[2]
        sigma = range_sigma_from_jacobian(J, sigma_eff, grad)
        if sigma is None:
            return RangeResult.fail(self.method, "degenerate")
        sigma = float(np.hypot(sigma, self.size_sigma_rel * range_m))
        return RangeResult(self.method, "ok", tuple(float(v) for v in centre), sigma)

    # ----- pieces -------------------------------------------------------------------------
    def _plan(self, cut: np.ndarray) -> Optional[tuple[tuple[Optional[float], Optional[float]], np.ndarray]]:
        """Which sizes are held fixed (None: fitted) and which box edges enter the fit, or None
        when no configured dimension is seen whole."""
        w, h = self.shape.size_wh_m
        usable_w = w is not None and not (cut[0] or cut[2])
        usable_h = h is not None and not (cut[1] or cut[3])
        if not (usable_w or usable_h):
            return None
        use = ~cut
        if self.shape.shape == "sphere":
            fixed = (w, h)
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
        n_params = 3 + sum(v is None for v in fixed)
        if int(use.sum()) < n_params:
            return None
        return fixed, use

    def _initial(self, box: np.ndarray, fixed_wh, cut: np.ndarray) -> Optional[np.ndarray]:
        """Pinhole closed form on undistorted edge midpoints: the centre's ray and Z = W/Δx_n."""
        x1, y1, x2, y2 = box
        uc, vc = (x1 + x2) / 2.0, (y1 + y2) / 2.0
        xy = self.camera.undistort_normalized(np.array([[uc, vc], [x1, vc], [x2, vc], [uc, y1], [uc, y2]]))
        if not np.all(np.isfinite(xy)):
            return None
        dx = abs(xy[2, 0] - xy[1, 0])
        dy = abs(xy[4, 1] - xy[3, 1])
        if not (dx > 0 and dy > 0):
            return None
        fw, fh = fixed_wh
        if fw is not None and not (cut[0] or cut[2]):
            z = fw / dx
        elif fh is not None and not (cut[1] or cut[3]):
            z = fh / dy
        else:
            return None
        p = [xy[0, 0], xy[0, 1], z]
        if self.shape.shape != "sphere":
            if fw is None:
                p.append(z * dx)
            if fh is None:
                p.append(z * dy)
        return np.array(p, dtype=np.float64)

    def _predict(self, P: np.ndarray, fixed_wh) -> np.ndarray:
        """Boxes (K, 4) for parameter rows (K, 3 + nuisance)."""
        centres = P[:, 2:3] * np.column_stack([P[:, 0], P[:, 1], np.ones(len(P))])
        k = 3
        fw, fh = fixed_wh
        if fw is None:
            wv, k = P[:, k], k + 1
        else:
            wv = np.full(len(P), fw)
        hv = P[:, k] if fh is None else np.full(len(P), fh)
        return self._outline.boxes(centres, wv, hv)
