"""``ground_plane``: where the ray through the box's floor contact meets the floor (after Said,
Sundaraj and Wahab, "Depth Estimation for a Mobile Platform Using Monocular Vision", 2012, and
"A Real-Time Object Distance Measurement Using a Monocular Camera").

The camera sits at the mount's height with its pitch and roll; ``MountPose.floor_in_cam`` gives
the floor as n·p = d in the camera frame (n up, d = -height). The contact pixel is the box's
bottom-centre; its exact (undistorted) ray r meets the floor at P = r·d/(n·r). The range is the
slant distance |P| from the optical centre (the height is in it).

Which point is reported: the object's reference point when its centre height is known (a sphere's
centre, r above the floor; an upright plate's or a cuboid's front-face centre, H/2 above it), the
same point ``known_size`` reports, so fused results agree; otherwise the floor contact point P.

The lowest point of a projected outline is not the image of the contact point (a sphere's
silhouette bottom grazes its front; a lens bends a box's bottom edge). When the whole shape is
known (``ObjectShape.fully_known``), the contact point is fitted so that the projected outline
of the object resting on the floor there has the observed bottom edge and horizontal centre
(2 unknowns, 2 equations, Gauss-Newton), which makes a perfect box exact. Without the shape the
bottom-centre ray is used as is; for a sphere of radius r seen from height h at horizontal
distance D that under-ranges the contact point: the grazing ray of the silhouette's bottom meets
the floor at h/tan(atan2(h-r, D) + asin(r/|C|)) instead of D (see docs/ranging.md).

``estimate_many`` ranges all boxes of a frame in one pass of numpy (undistortion by
``base.Lens``, the shape fits batched by ``base.gauss_newton_many``); ``estimate`` is one box of it.

1-sigma of the range, in quadrature: the contact pixel's noise (sigma_px on the bottom edge,
sigma_px/sqrt(2) on the horizontal centre) through the Jacobian of the floor intersection, and
the mount's spread on a moving robot (vibration, floor slope, load): pitch ``pitch_sigma_deg``,
roll ``roll_sigma_deg`` and height ``height_sigma_m``, each by evaluating the range on the floors
of the mount moved by +-1 sigma, (R(+s) - R(-s))/2 (the secant over the spread, not the tangent,
so the term is not understated where the range grows fast towards the horizon). A floor moved so
far that the ray misses it leaves the term at the distance to ``max_range_m`` (at least the range).
"""

from __future__ import annotations

import dataclasses
import logging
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
    gauss_newton_many,
    parse_boxes,
)
from edge.ranging.outline import ObjectShape, OutlineModel
from edge.types import Frame, RangeResult

log = logging.getLogger(__name__)

_MIN_DOWN = 1e-9  # n·r must be below -this for the ray to go down to the floor


def floor_hit(rays: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Points (N, 3) where rays (N, 3) from the optical centre meet the plane n·p = d; NaN rows
    where a ray does not go down to it (n·r >= 0 for a floor below the camera)."""
    rays = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    down = rays @ n
    ok = down < -_MIN_DOWN if d < 0 else down > _MIN_DOWN
    t = np.where(ok, d / np.where(ok, down, 1.0), np.nan)
    return rays * t[:, None]


class GroundPlaneRanger(BatchedRanger):
    """Ranges boxes of objects resting on a flat floor (see the module docstring)."""

    method = "ground_plane"

    def __init__(
        self,
        camera: CameraModel,
        mount: MountPose,
        shape: Optional[ObjectShape] = None,
        sigma_px: float = DEFAULT_SIGMA_PX,
        pitch_sigma_deg: float = 1.0,
        height_sigma_m: float = 0.03,
        max_range_m: float = 50.0,
        roll_sigma_deg: float = 1.0,
        border_margin_px: float = BORDER_MARGIN_PX,
        min_box_px: float = MIN_BOX_PX,
    ) -> None:
        if not mount.z_m > 0:
            raise ValueError(f"ground_plane: the camera must be above the floor (mount z_m > 0), got {mount.z_m!r}")
        if (not sigma_px > 0 or not pitch_sigma_deg >= 0 or not roll_sigma_deg >= 0 or not height_sigma_m >= 0
                or not max_range_m > 0):
            raise ValueError(
                "ground_plane: sigma_px and max_range_m must be > 0, pitch_sigma_deg, roll_sigma_deg and height_sigma_m "
                f">= 0; got {sigma_px!r}, {max_range_m!r}, {pitch_sigma_deg!r}, {roll_sigma_deg!r}, {height_sigma_m!r}"
            )
        self.camera = camera
        self.mount = mount
        self.shape = shape
        self.sigma_px = float(sigma_px)
        self.pitch_sigma_deg = float(pitch_sigma_deg)
        self.height_sigma_m = float(height_sigma_m)
        self.roll_sigma_deg = float(roll_sigma_deg)
        self.max_range_m = float(max_range_m)
        self.border_margin_px = float(border_margin_px)
        self.min_box_px = float(min_box_px)
        self._n, self._d = mount.floor_in_cam()
        self._centre_height = (shape.centre_height_m if shape is not None else None) or 0.0
        self._lens = Lens(camera)
        # an object resting on the floor stands upright: its faces are modelled facing the robot
        upright = dataclasses.replace(shape, facing="robot") if shape is not None else None
        self._outline = (OutlineModel(camera, upright, mount, self._lens)
                         if upright is not None and upright.fully_known else None)
        # The floors of the mount moved by +-1 sigma, for the pitch, roll and height terms of sigma.
        self._perturbed = []
        for name, sigma in (("pitch_deg", pitch_sigma_deg), ("roll_deg", roll_sigma_deg), ("z_m", height_sigma_m)):
            if sigma > 0:
                self._perturbed.append([dataclasses.replace(mount, **{name: getattr(mount, name) + s * sigma}).floor_in_cam()
                                        for s in (1, -1)])

    def estimate_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        """Results for all boxes (N, 4) of a frame, the same as ``estimate`` box by box."""
        check_frame(self.camera, frame)
        boxes, good = parse_boxes(boxes_xyxy)
        reason = np.full(len(boxes), "", dtype=object)
        with np.errstate(invalid="ignore"):
            small = (boxes[:, 2] - boxes[:, 0] < self.min_box_px) | (boxes[:, 3] - boxes[:, 1] < self.min_box_px)
        cut = cut_edges(boxes, self.camera.image_size_wh, self.border_margin_px)
        reason[cut[:, 3]] = "box_at_border"
        reason[small] = "box_too_small"
        reason[~good] = "degenerate"
        xyz = np.full((len(boxes), 3), np.nan)
        sigma = np.full(len(boxes), np.nan)
        sigma_frame = np.full(len(boxes), np.nan)
        todo = np.nonzero(reason == "")[0]
        if todo.size:
            self._range(boxes[todo], cut[todo], reason, xyz, (sigma, sigma_frame), todo)
        return [RangeResult(self.method, "ok", tuple(float(v) for v in xyz[i]), float(sigma[i]),
                            sigma_frame_m=float(sigma_frame[i])) if not reason[i]
                else RangeResult.fail(self.method, reason[i]) for i in range(len(boxes))]

    # ----- pieces -------------------------------------------------------------------------
    def _range(self, boxes, cut, reason, xyz, sigmas, rows) -> None:
        """Range boxes (K, 4) whose contact is visible; write into the caller's ``reason``,
        ``xyz`` and ``sigmas`` (the full sigma and its per-frame part: the contact pixel's noise;
        the mount's spread, slow vibration, slope and load, stays over many frames) at ``rows``."""
        sigma, sigma_frame = sigmas
        x1, _, x2, y2 = boxes.T
        uc = (x1 + x2) / 2.0
        qx, qy = self._lens.undistort(uc, y2)
        q = np.column_stack([qx, qy])
        fail = np.full(len(boxes), "", dtype=object)
        fail[~np.isfinite(q).all(axis=1)] = "degenerate"
        with np.errstate(invalid="ignore"):
            fail[(fail == "") & ~(np.column_stack([q, np.ones(len(q))]) @ self._n < -_MIN_DOWN)] = "above_horizon"
        # noise of the observations: the centre column, the bottom row
        obs_var = np.tile([self.sigma_px**2 / 2.0, self.sigma_px**2], (len(boxes), 1))
        ok = fail == ""
        if self._outline is not None:
            dq_dobs = np.full((len(boxes), 2, 2), np.nan)
            for x_col in (None, 0, 2):
                sel = ok & self._x_plan(cut, x_col)
                if not np.any(sel):
                    continue
                fitted = self._fit_contact(boxes[sel], q[sel], x_col)
                q[sel], dq_dobs[sel], fit_ok = fitted
                fail[np.nonzero(sel)[0][~fit_ok]] = "degenerate"
                if x_col is not None:
                    obs_var[sel, 0] = self.sigma_px**2
        else:
            _, _, a, b, c, d = self._lens.distort(qx, qy, jacobian=True)
            with np.errstate(invalid="ignore", divide="ignore"):
                dq_dobs = np.linalg.inv(np.stack([np.stack([a, b], -1), np.stack([c, d], -1)], -2))
        ok = fail == ""
        with np.errstate(invalid="ignore"):
            point = self._point(q, self._n, self._d)
            fail[ok & ~np.isfinite(point).all(axis=1)] = "above_horizon"
            contact = point - self._centre_height * self._n
            horizontal = contact - (contact @ self._n)[:, None] * self._n
            fail[(fail == "") & (np.sqrt(np.einsum("ij,ij->i", horizontal, horizontal)) > self.max_range_m)] = "above_horizon"
            range_m = np.sqrt(np.einsum("ij,ij->i", point, point))
            grad_obs = np.einsum("kq,kqo->ko", self._range_gradient(q, point), dq_dobs)
            var = np.sum(grad_obs**2 * obs_var, axis=1)
            var_frame = var
            missed = np.maximum(self.max_range_m - range_m, range_m)
            for planes in self._perturbed:
                r_pm = [np.linalg.norm(self._point(q, n, d), axis=1) for n, d in planes]
                term = np.abs(r_pm[0] - r_pm[1]) / 2.0
                var = var + np.where(np.isfinite(term), term, missed) ** 2
        done = fail == ""
        reason[rows[~done]] = fail[~done]
        xyz[rows[done]] = point[done]
        sigma[rows[done]] = np.sqrt(var[done])
        sigma_frame[rows[done]] = np.sqrt(var_frame[done])

    def _point(self, q: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
        """Reported points (K, 3) for contact rays with normalized coordinates q (K, 2)."""
        contact = floor_hit(np.column_stack([q, np.ones(len(q))]), n, d)
        return contact + self._centre_height * n

    def _range_gradient(self, q: np.ndarray, point: np.ndarray) -> np.ndarray:
        """d range / d q (K, 2) of the reported point P(q) = r·d/(n·r) + h_c·n, r = (q, 1):
        dP/dq_j = t·(e_j - (n_j/(n·r))·r) with t = d/(n·r), and d|P| = P·dP/|P|."""
        r = np.column_stack([q, np.ones(len(q))])
        nr = r @ self._n
        t = self._d / nr
        P_dot_r = np.einsum("ij,ij->i", point, r)
        grad = t[:, None] * (point[:, :2] - (self._n[:2][None, :] / nr[:, None]) * P_dot_r[:, None])
        return grad / np.linalg.norm(point, axis=1)[:, None]

    @staticmethod
    def _x_plan(cut: np.ndarray, x_col: Optional[int]) -> np.ndarray:
        """Boxes whose horizontal observation is the centre (x_col None: both sides seen or both
        cut) or the one side seen (x_col 0 or 2)."""
        if x_col is None:
            return cut[:, 0] == cut[:, 2]
        return (cut[:, 0] != cut[:, 2]) & ~cut[:, x_col]

    def _fit_contact(self, boxes: np.ndarray, q0: np.ndarray, x_col: Optional[int]):
        """Fit the contact rays q (K, 2) so the outline resting on the floor there has the
        observed horizontal position (the centre, or side ``x_col``) and bottom edge. Returns
        (q, dq/d(obs) (K, 2, 2), ok (K,))."""
        x_obs = (boxes[:, 0] + boxes[:, 2]) / 2.0 if x_col is None else boxes[:, x_col]
        obs = np.column_stack([x_obs, boxes[:, 3]])
        w, h = self.shape.size_wh_m

        def predict(Q: np.ndarray) -> np.ndarray:
            with np.errstate(invalid="ignore"):
                bx = self._outline.boxes(self._point(Q, self._n, self._d), np.full(len(Q), w), np.full(len(Q), h))
            x = bx[:, x_col] if x_col is not None else (bx[:, 0] + bx[:, 2]) / 2.0
            return np.column_stack([x, bx[:, 3]])

        def valid(Q: np.ndarray) -> np.ndarray:
            return np.column_stack([Q, np.ones(len(Q))]) @ self._n < -_MIN_DOWN

        q, J, _, ok = gauss_newton_many(predict, q0, obs, steps=lambda Q: np.full(Q.shape, 1e-7), valid=valid)
        with np.errstate(invalid="ignore"):
            det = np.linalg.det(J)
        ok &= np.abs(det) >= 1e-12
        inv = np.full_like(J, np.nan)
        if np.any(ok):
            inv[ok] = np.linalg.inv(J[ok])
        return q, inv, ok
