"""``ground_plane`` (seeds 002, 003): where the ray through the box's floor contact meets the floor.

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

1-sigma of the range: the contact pixel's noise (sigma_px on the bottom edge, sigma_px/sqrt(2)
on the horizontal centre) through the geometry, plus the pitch uncertainty ``pitch_sigma_deg``
and the height uncertainty ``height_sigma_m``, in quadrature.
"""

from __future__ import annotations

import dataclasses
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
)
from edge.ranging.outline import ObjectShape, OutlineModel
from edge.types import Frame, RangeResult

log = logging.getLogger(__name__)

_MIN_DOWN = 1e-9  # n·r must be below -this for the ray to go down to the floor
_PITCH_STEP_DEG = 0.05
_HEIGHT_STEP_M = 1e-3


def floor_hit(rays: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Points (N, 3) where rays (N, 3) from the optical centre meet the plane n·p = d; NaN rows
    where a ray does not go down to it (n·r >= 0 for a floor below the camera)."""
    rays = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    down = rays @ n
    ok = down < -_MIN_DOWN if d < 0 else down > _MIN_DOWN
    t = np.where(ok, d / np.where(ok, down, 1.0), np.nan)
    return rays * t[:, None]


class GroundPlaneRanger:
    """Ranges boxes of objects resting on a flat floor (see the module docstring)."""

    method = "ground_plane"

    def __init__(
        self,
        camera: CameraModel,
        mount: MountPose,
        shape: Optional[ObjectShape] = None,
        sigma_px: float = DEFAULT_SIGMA_PX,
        pitch_sigma_deg: float = 0.2,
        height_sigma_m: float = 0.0,
        max_range_m: float = 50.0,
        border_margin_px: float = BORDER_MARGIN_PX,
        min_box_px: float = MIN_BOX_PX,
    ) -> None:
        if not mount.z_m > 0:
            raise ValueError(f"ground_plane: the camera must be above the floor (mount z_m > 0), got {mount.z_m!r}")
        if not sigma_px > 0 or not pitch_sigma_deg >= 0 or not height_sigma_m >= 0 or not max_range_m > 0:
            raise ValueError(
                "ground_plane: sigma_px and max_range_m must be > 0, pitch_sigma_deg and height_sigma_m >= 0; "
                f"got {sigma_px!r}, {max_range_m!r}, {pitch_sigma_deg!r}, {height_sigma_m!r}"
            )
        self.camera = camera
        self.mount = mount
        self.shape = shape
        self.sigma_px = float(sigma_px)
        self.pitch_sigma_deg = float(pitch_sigma_deg)
        self.height_sigma_m = float(height_sigma_m)
        self.max_range_m = float(max_range_m)
        self.border_margin_px = float(border_margin_px)
        self.min_box_px = float(min_box_px)
        self._n, self._d = mount.floor_in_cam()
        self._centre_height = shape.centre_height_m if shape is not None else None
        # an object resting on the floor stands upright: its faces are modelled facing the robot
        upright = dataclasses.replace(shape, facing="robot") if shape is not None else None
        self._outline = OutlineModel(camera, upright, mount) if upright is not None and upright.fully_known else None
        # Floors of slightly different mounts, for the pitch and height terms of sigma.
        self._perturbed = []
        for name, step, sigma in (("pitch_deg", _PITCH_STEP_DEG, pitch_sigma_deg), ("z_m", _HEIGHT_STEP_M, height_sigma_m)):
            if sigma > 0:
                planes = [dataclasses.replace(mount, **{name: getattr(mount, name) + s * step}).floor_in_cam() for s in (1, -1)]
                self._perturbed.append((planes, step, sigma))

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame] = None) -> RangeResult:
        check_frame(self.camera, frame)
        box = parse_box(box_xyxy)
        if box is None:
            return RangeResult.fail(self.method, "degenerate")
        if box[2] - box[0] < self.min_box_px or box[3] - box[1] < self.min_box_px:
            return RangeResult.fail(self.method, "box_too_small")
        cut = cut_edges(box, self.camera.image_size_wh, self.border_margin_px)
        if cut[3]:
            return RangeResult.fail(self.method, "box_at_border")
        x1, _, x2, y2 = box
        uc = (x1 + x2) / 2.0
        # q: normalized coordinates of the contact ray; dq_dobs: its sensitivity to (u, v)
        xy = self.camera.undistort_normalized(np.array([[uc, y2], [uc + 0.5, y2], [uc, y2 + 0.5]]))
        if not np.all(np.isfinite(xy)):
            return RangeResult.fail(self.method, "degenerate")
        q = xy[0]
        if not np.all(np.isfinite(floor_hit(np.r_[q, 1.0], self._n, self._d))):
            return RangeResult.fail(self.method, "above_horizon")
        obs_var = np.array([self.sigma_px**2 / 2.0, self.sigma_px**2])  # centre column, bottom row
        if self._outline is not None:
            fitted = self._fit_contact(box, cut, q)
            if fitted is None:
                return RangeResult.fail(self.method, "degenerate")
            q, J, x_is_edge = fitted
            dq_dobs = np.linalg.inv(J)
            if x_is_edge:
                obs_var[0] = self.sigma_px**2
        else:
            dq_dobs = ((xy[1:] - xy[0]) / 0.5).T  # columns: d q / d u, d q / d v
        point = self._point(q[None, :], self._n, self._d)[0]
        if not np.all(np.isfinite(point)):
            return RangeResult.fail(self.method, "above_horizon")
        contact = point - (self._centre_height or 0.0) * self._n
        if np.linalg.norm(contact - (contact @ self._n) * self._n) > self.max_range_m:
            return RangeResult.fail(self.method, "above_horizon")
        range_m = float(np.linalg.norm(point))
        var = self._pixel_variance(q, dq_dobs, obs_var)
        for planes, step, sigma in self._perturbed:
            r_pm = [float(np.linalg.norm(self._point(q[None, :], n, d)[0])) for n, d in planes]
            slope = (r_pm[0] - r_pm[1]) / (2.0 * step)
            var += (slope * sigma) ** 2 if np.isfinite(slope) else range_m**2
        return RangeResult(self.method, "ok", tuple(float(v) for v in point), float(np.sqrt(var)))

    # ----- pieces -------------------------------------------------------------------------
    def _point(self, q: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
        """Reported points (K, 3) for contact rays with normalized coordinates q (K, 2)."""
        contact = floor_hit(np.column_stack([q, np.ones(len(q))]), n, d)
        return contact + (self._centre_height or 0.0) * n

    def _pixel_variance(self, q: np.ndarray, dq_dobs: np.ndarray, obs_var: np.ndarray) -> float:
        eps = 1e-7
        cand = q[None, :] + np.array([[eps, 0.0], [-eps, 0.0], [0.0, eps], [0.0, -eps]])
        r = np.linalg.norm(self._point(cand, self._n, self._d), axis=1)
        grad_q = np.array([r[0] - r[1], r[2] - r[3]]) / (2 * eps)
        grad_obs = grad_q @ dq_dobs
        return float(np.sum(grad_obs**2 * obs_var))

    def _fit_contact(self, box: np.ndarray, cut: np.ndarray, q0: np.ndarray):
        """Fit the contact ray q so the outline resting on the floor there has the observed
        horizontal position and bottom edge. Returns (q, J (2x2) d(obs)/d(q), x_is_edge)."""
        x1, _, x2, y2 = box
        if cut[0] != cut[2]:
            x_col = 2 if cut[0] else 0  # the side that is seen
            obs = np.array([box[x_col], y2])
        else:
            x_col = None
            obs = np.array([(x1 + x2) / 2.0, y2])
        w, h = self.shape.size_wh_m

        def predict(Q: np.ndarray) -> np.ndarray:
            centres = self._point(Q, self._n, self._d)
            centres[~np.isfinite(centres)] = np.nan
            bx = self._outline.boxes(centres, np.full(len(Q), w), np.full(len(Q), h))
            x = bx[:, x_col] if x_col is not None else (bx[:, 0] + bx[:, 2]) / 2.0
            return np.column_stack([x, bx[:, 3]])

        def valid(q: np.ndarray) -> bool:
            return bool(np.r_[q, 1.0] @ self._n < -_MIN_DOWN)

        fit = gauss_newton(predict, q0, obs, steps=lambda q: np.full(2, 1e-7), valid=valid)
        if fit is None:
            return None
        q, J, _ = fit
        if abs(np.linalg.det(J)) < 1e-12:
            return None
        return q, J, x_col is not None
