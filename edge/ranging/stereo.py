"""``stereo``: range a box from a rectified stereo pair by matching only the band of the image
the box needs (the stereo set-up of Buribayev et al., "Calculating Distance to Tomato Using
Stereo Vision for Automatic Harvesting", with ROI matching instead of a full-frame disparity).

Per box:

1. **Search window.** A coarse pass finds the object's disparity cheaply: the box's band (its
   rows plus a margin, the columns the full disparity range can reach) is downscaled by 4 (2 for
   small boxes) and matched over the whole range ``[0, max_disparity_px)``; the near cluster of
   the box's inner region gives the object's disparity span. A known-size ``prior`` ranger, when
   given, replaces the coarse pass (its range ± 3 sigma). Boxes too small for a coarse look are
   matched over the full range directly (they are cheap).
2. **Fine pass.** SGBM at full resolution on the band only, with the search shifted to the
   object's window ``[d_lo, d_lo + n)`` (n a multiple of 16, usually 16 or 32, instead of 128):
   the right crop starts ``d_lo`` columns further left. A left-right consistency check matches
   again with the right view as reference (both crops mirrored) and keeps pixels whose two
   disparities agree within 1 px; SGBM's speckle filter and uniqueness test drop the rest.
   Values at the ends of the window (a match that wanted to go further) are dropped.
3. **Statistic on the object.** The dominant near cluster of the histogram of the inner region's
   disparities (``disparity.near_cluster``): objects stand in front of their background, so of
   the clusters holding a fair share of the pixels the nearest one wins; its median (of SGBM's
   1/16-px sub-pixel values) is the object's disparity d.
4. **Geometry.** Z = f·B/(d - doffs) (doffs: the rectified principal-point offset, 0 with
   CALIB_ZERO_DISPARITY), X = Z(u-cx)/fx, Y = Z(v-cy)/fy from the box centre,
   sigma_Z = sqrt((Z²·sigma_d/(f·B))² + (Z·calibration_sigma_rel)²) with sigma_d = max(0.2 px,
   1.4826·MAD·block/sqrt(n)) (n pixels, correlated over a block; the floor is SGBM's sub-pixel
   pull towards whole pixels, the same over a box, measured on Middlebury); the second term is
   the calibration's relative spread of f·B, to which Z is proportional. For a **sphere of known diameter** (``shape``), every cluster pixel
   votes for the centre: the point P on the surface and the centre's ray c give the centre range
   t = P·c + sqrt(r² - |P - (P·c)c|²); the median vote is reported, so the stereo ranger reports
   the sphere's CENTRE like ``known_size`` does. Without a known shape it reports the surface.

An object nearer than the search reaches (disparity beyond ``max_disparity_px``: the minimum
range f·B / max_disparity_px) has no true match in the window, and a textured or repeating
surface then matches somewhere inside it with a confident, wrong disparity. The coarse pass
therefore looks ``NEAR_GUARD`` times as far: an object whose disparities all lie beyond the
window is ``too_near`` (as is one whose known-size prior puts it there), not ranged.

Reasons for failing: ``no_stereo_pair`` (the frame has no right image), ``degenerate`` (no box
inside the image), ``box_at_border`` (the object's match would lie outside the right image),
``too_near`` (nearer than the minimum range), ``no_valid_disparity`` (too few pixels passed the
checks).
"""

from __future__ import annotations

import logging
import math
from typing import Optional

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import CalibrationError, ConfigError
from edge.interfaces import Ranger
from edge.ranging.base import check_frame, cut_edges, parse_box
from edge.ranging.disparity import LR_CHECKS, BandMatcher, MatchParams, near_cluster, round_up16, to_gray
from edge.ranging.outline import ObjectShape
from edge.types import Frame, RangeResult

log = logging.getLogger(__name__)

COARSE_MIN_CELLS = 12  # a coarse look needs the box to span at least this many coarse pixels
ALIGN_MAX_PX = 600  # pixels of a sphere's disc used to align the two views
RIM_MARGIN_PX = 2.0  # interior samples of a sphere lie at least this far inside both views' outlines
SPAN_MOVES = 2  # times the alignment's search span may move on when its best step is at an end
EDGE_HALF_PX = 3  # silhouette profiles of a sphere reach this far either side of the outline
NEAR_GUARD = 2  # the coarse pass searches this many times max_disparity_px (objects too near)


class _TooNear(Exception):
    """The object's disparity lies beyond the search window: nearer than the minimum range."""


class StereoRanger:
    """Ranges boxes on rectified stereo frames (``Frame(image=left, right=right)``); see the
    module docstring. ``camera_left`` is the rectified left camera (no distortion)."""

    method = "stereo"
    estimate_many = None  # one box at a time

    def __init__(
        self,
        camera_left: CameraModel,
        baseline_m: float,
        *,
        max_disparity_px: int = 128,
        block_size: int = 5,
        mode: str = "sgbm_3way",
        min_valid_fraction: float = 0.1,
        min_valid_px: int = 12,
        prior: Optional[Ranger] = None,
        shape: Optional[ObjectShape] = None,
        lr_check: str = "auto",
        coarse: bool = True,
        inner_fraction: float = 0.8,
        margin_px: int = 6,
        sigma_floor_px: float = 0.2,
        disparity_offset_px: float = 0.0,
        params: Optional[MatchParams] = None,
        colour: bool = False,
        refine: bool = True,
        disc_fraction: float = 1.0,
        calibration_sigma_rel: float = 0.0,
    ) -> None:
        if not baseline_m > 0:
            raise ValueError(f"stereo: baseline_m must be > 0, got {baseline_m!r}")
        if max_disparity_px < 16 or max_disparity_px % 16:
            raise ValueError(f"stereo: max_disparity_px must be a multiple of 16 >= 16, got {max_disparity_px!r}")
        if not 0 < inner_fraction <= 1:
            raise ValueError(f"stereo: inner_fraction must be in (0, 1], got {inner_fraction!r}")
        if not 0 <= min_valid_fraction <= 1:
            raise ValueError(f"stereo: min_valid_fraction must be in [0, 1], got {min_valid_fraction!r}")
        if lr_check not in LR_CHECKS + ("auto",):
            raise ValueError(f"stereo: lr_check {lr_check!r}: choose from {LR_CHECKS + ('auto',)}")
        if not sigma_floor_px > 0:
            raise ValueError(f"stereo: sigma_floor_px must be > 0, got {sigma_floor_px!r}")
        if camera_left.has_distortion:
            raise CalibrationError("stereo: camera_left must be the rectified (distortion-free) left camera; rectify the pair first")
        self.camera = camera_left
        self.baseline_m = float(baseline_m)
        self.max_disparity_px = int(max_disparity_px)
        self.min_valid_fraction = float(min_valid_fraction)
        self.min_valid_px = int(min_valid_px)
        self.prior = prior
        self.shape = shape
        self.lr_check = lr_check
        self.coarse = bool(coarse)
        self.inner_fraction = float(inner_fraction)
        self.margin_px = int(margin_px)
        self.sigma_floor_px = float(sigma_floor_px)
        if not calibration_sigma_rel >= 0:
            raise ValueError(f"stereo: calibration_sigma_rel must be >= 0, got {calibration_sigma_rel!r}")
        self.calibration_sigma_rel = float(calibration_sigma_rel)  # of f·B: Z = f·B/d scales with it
        self.disparity_offset_px = float(disparity_offset_px)
        self.params = params if params is not None else MatchParams(block_size=int(block_size), mode=mode, colour=bool(colour))
        self._matcher = BandMatcher(self.params)
        self.fb_px_m = camera_left.fx * self.baseline_m
        self.refine = bool(refine)
        self.disc_fraction = float(disc_fraction)

    # ----- public ---------------------------------------------------------------------------------
    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame]) -> RangeResult:
        if frame is None or frame.right is None:
            return RangeResult.fail(self.method, "no_stereo_pair")
        check_frame(self.camera, frame)
        if frame.right.shape[:2] != frame.image.shape[:2]:
            raise CalibrationError(
                f"stereo: left image is {frame.image.shape[1]}x{frame.image.shape[0]} but the right one is "
                f"{frame.right.shape[1]}x{frame.right.shape[0]}"
            )
        box = parse_box(box_xyxy)
        if box is None:
            return RangeResult.fail(self.method, "degenerate")
        px = self._pixel_box(box)
        if px is None:
            return RangeResult.fail(self.method, "degenerate")
        try:
            disp, window = self.box_disparity(px, frame)
        except _TooNear:
            return RangeResult.fail(self.method, "too_near")
        inner = self._inner(px)
        vals = disp[inner[1] - px[1]:inner[3] - px[1], inner[0] - px[0]:inner[2] - px[0]]
        area = vals.size
        n_valid = int(np.count_nonzero(np.isfinite(vals)))
        needed = max(self.min_valid_px, int(math.ceil(self.min_valid_fraction * area)))
        d_expect = window[0] + window[1] / 2.0
        if n_valid < needed:
            return RangeResult.fail(self.method, self._why_invalid(px, d_expect))
        cl = near_cluster(vals, bin_px=0.5, min_fraction=0.2, min_count=self.min_valid_px)
        if cl is None:
            return RangeResult.fail(self.method, "no_valid_disparity")
        d = cl.median_px - self.disparity_offset_px
        if not d > 0:
            return RangeResult.fail(self.method, "no_valid_disparity")
        sigma_d = max(self.sigma_floor_px, cl.spread_px * self.params.block_size / math.sqrt(cl.count))
        u = 0.5 * (box[0] + box[2])
        v = 0.5 * (box[1] + box[3])
        ray = np.array([(u - self.camera.cx) / self.camera.fx, (v - self.camera.cy) / self.camera.fy, 1.0])
        z = self.fb_px_m / d
        if self.shape is not None and self.shape.shape == "sphere":
            centre = self._sphere_centre(box, vals, cl, inner)
            if centre is not None:
                ray, z = centre
                geo = self._sphere_direction(box)
                if geo is not None and self.refine:
                    t0 = z * float(np.linalg.norm(ray))
                    t = self._align_sphere(frame, px, disp, geo[0], geo[1], t0)
                    if t is not None:
                        z = t / float(np.linalg.norm(ray))
        sigma_z = math.hypot(z * z * sigma_d / self.fb_px_m, z * self.calibration_sigma_rel)
        xyz = ray * z
        sigma_range = sigma_z * float(np.linalg.norm(ray))
        return RangeResult(self.method, "ok", (float(xyz[0]), float(xyz[1]), float(xyz[2])), float(sigma_range))

    def box_disparity(self, px: tuple[int, int, int, int], frame: Frame) -> tuple[np.ndarray, tuple[int, int]]:
        """Disparities (float32 px, NaN unknown) of the pixel box ``px`` = (x0, y0, x1, y1)
        (half-open) and the search window (d_lo, n) it was matched over; raises :class:`_TooNear`
        where the object lies beyond the window."""
        d_lo, n = self._window(px, frame)
        lr = self.lr_check
        if lr == "auto":  # the full cross check where the search runs off the right image's left edge
            lr = "cross" if px[0] - (d_lo + n) - self.params.block_size // 2 < 0 else "sgbm"
        disp = self._matcher.match_band(
            frame.image, frame.right, (px[1], px[3]), (px[0], px[2]), d_lo, n,
            lr_check=lr, context_px=self.margin_px,
        )
        # values at the window's ends wanted to go further: not trustworthy
        with np.errstate(invalid="ignore"):
            edge = (disp < d_lo + 0.5) & (d_lo > 0) | (disp > d_lo + n - 1.5)
        disp[edge] = np.nan
        return disp, (d_lo, n)

    # ----- search window --------------------------------------------------------------------------
    def _window(self, px, frame: Frame) -> tuple[int, int]:
        """The search window (d_lo, n): from the prior's span, else (or where the prior's is too
        wide to search) the coarse pass's, else the full range. An object whose span lies wholly
        beyond ``max_disparity_px``, or whose coarse span is too wide to search and reaches
        past it, is :class:`_TooNear`."""
        spans = ((self._prior_span, "prior"), (self._coarse_span if self.coarse else None, "coarse"))
        for find, kind in spans:
            span = None if find is None else find(px, frame)
            if span is None:
                continue
            lo, hi = span
            if lo > self.max_disparity_px:
                raise _TooNear
            lo = max(0, int(math.floor(lo)))
            hi = min(NEAR_GUARD * self.max_disparity_px, int(math.ceil(hi)))
            if hi <= lo:
                break
            n = round_up16(hi - lo + 1)
            if n < self.max_disparity_px:
                return lo, n
            if kind == "coarse" and hi > self.max_disparity_px:  # too wide to search, reaching past the window
                raise _TooNear
        return 0, self.max_disparity_px

    def _prior_span(self, px, frame: Frame) -> Optional[tuple[float, float]]:
        if self.prior is None:
            return None
        box = np.array([px[0] - 0.5, px[1] - 0.5, px[2] - 0.5, px[3] - 0.5], dtype=np.float64)
        res = self.prior.estimate(box, frame)
        if not res.ok or res.sigma_m is None:
            return None
        z = float(res.xyz_cam_m[2])
        dz = 3.0 * float(res.sigma_m) * z / max(float(res.range_m), 1e-9)
        z_far, z_near = z + dz, max(z - dz, 1e-6)
        return self.fb_px_m / z_far + self.disparity_offset_px - 1.0, self.fb_px_m / z_near + self.disparity_offset_px + 1.0

    def _coarse_span(self, px, frame: Frame) -> Optional[tuple[float, float]]:
        w, h = px[2] - px[0], px[3] - px[1]
        scale = 4 if min(w, h) >= 4 * COARSE_MIN_CELLS else 2 if min(w, h) >= 2 * COARSE_MIN_CELLS else 0
        if not scale:
            return None
        cd = self._matcher.match_coarse(
            frame.image, frame.right, (px[1], px[3]), (px[0], px[2]), NEAR_GUARD * self.max_disparity_px, scale,
            context_px=self.margin_px * scale,
        )
        inner = self._inner(px)
        i0, i1 = (inner[1] - px[1]) // scale, -(-(inner[3] - px[1]) // scale)
        j0, j1 = (inner[0] - px[0]) // scale, -(-(inner[2] - px[0]) // scale)
        vals = cd[i0:i1, j0:j1]
        cl = near_cluster(vals, bin_px=scale * 0.5, min_fraction=0.2, min_count=4)
        if cl is None:
            return None
        pad = 1.5 * scale + 1.0
        return cl.lo_px - pad, cl.hi_px + pad

    # ----- helpers --------------------------------------------------------------------------------
    def _pixel_box(self, box: np.ndarray) -> Optional[tuple[int, int, int, int]]:
        """The pixels whose centres lie inside the box, clipped to the image: (x0, y0, x1, y1)."""
        w, h = self.camera.image_size_wh
        x0 = max(0, int(math.ceil(box[0])))
        y0 = max(0, int(math.ceil(box[1])))
        x1 = min(w, int(math.floor(box[2])) + 1)
        y1 = min(h, int(math.floor(box[3])) + 1)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        return x0, y0, x1, y1

    def _inner(self, px) -> tuple[int, int, int, int]:
        x0, y0, x1, y1 = px
        k = (1.0 - self.inner_fraction) / 2.0
        dx, dy = int(round((x1 - x0) * k)), int(round((y1 - y0) * k))
        return x0 + dx, y0 + dy, max(x0 + dx + 1, x1 - dx), max(y0 + dy + 1, y1 - dy)

    def _why_invalid(self, px, d_expect: float) -> str:
        """``box_at_border`` when the box's centre would match outside the right image."""
        if (px[0] + px[2]) / 2.0 - d_expect - self.params.block_size // 2 < 0:
            return "box_at_border"
        return "no_valid_disparity"

    def _sphere_direction(self, box: np.ndarray) -> Optional[tuple[np.ndarray, float]]:
        """The sphere centre's unit direction c and the ratio k = |C|/r from the box alone: each
        uncut box edge is a plane through the optical centre tangent to the sphere (n·C = r), so
        three or four of them fix (C, r) up to scale. ``None`` with fewer than three edges."""
        cam = self.camera
        cut = cut_edges(box, cam.image_size_wh)
        x1n, x2n = (box[0] - cam.cx) / cam.fx, (box[2] - cam.cx) / cam.fx
        y1n, y2n = (box[1] - cam.cy) / cam.fy, (box[3] - cam.cy) / cam.fy
        planes = [(1.0, 0.0, -x1n), (0.0, 1.0, -y1n), (-1.0, 0.0, x2n), (0.0, -1.0, y2n)]  # order x1 y1 x2 y2
        rows = [np.append(np.array(n) / np.linalg.norm(n), -1.0) for n, c in zip(planes, cut) if not c]
        if len(rows) < 3:
            return None
        _, _, vt = np.linalg.svd(np.array(rows))
        sol = vt[-1]
        if sol[3] < 0:
            sol = -sol
        C, r = sol[:3], sol[3]
        if not (r > 0 and C[2] > 0):
            return None
        k = float(np.linalg.norm(C) / r)
        return C / np.linalg.norm(C), k

    def _sphere_centre(self, box, vals, cl, inner) -> Optional[tuple[np.ndarray, float]]:
        """(ray to the centre with z = 1, centre depth Z) of a sphere whose visible surface the
        cluster's pixels sample: the box gives the direction and |C|/r, each surface pixel P then
        votes for the centre range t solving |P - t·c| = t/k (the far root: P is on the front);
        the median vote wins. With a cut box the configured diameter and the box centre are
        used instead."""
        cam = self.camera
        with np.errstate(invalid="ignore"):
            member = np.isfinite(vals) & (vals >= cl.lo_px) & (vals < cl.hi_px) & (vals > self.disparity_offset_px)
        iy, ix = np.nonzero(member)
        if iy.size < self.min_valid_px:
            return None
        zs = self.fb_px_m / (vals[iy, ix].astype(np.float64) - self.disparity_offset_px)
        u, v = ix + inner[0], iy + inner[1]
        P = np.column_stack([zs * (u - cam.cx) / cam.fx, zs * (v - cam.cy) / cam.fy, zs])
        geo = self._sphere_direction(box)
        if geo is not None:
            c, k = geo
            along = P @ c
            a = 1.0 - 1.0 / (k * k)
            pp = np.einsum("ij,ij->i", P, P)
            disc = along * along - a * pp
            r0 = float(np.median(along)) / (k - 1.0)  # the radius if the median pixel were the front point
            ok = (disc >= 0) & (pp - along * along < (0.9 * r0) ** 2)
            t = (along[ok] + np.sqrt(disc[ok])) / a
        else:
            d = self.shape.width_m if self.shape.width_m is not None else self.shape.height_m
            if d is None:
                return None
            radius = 0.5 * float(d)
            uc, vc = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
            c = np.array([(uc - cam.cx) / cam.fx, (vc - cam.cy) / cam.fy, 1.0])
            c /= np.linalg.norm(c)
            along = P @ c
            perp2 = np.einsum("ij,ij->i", P, P) - along * along
            ok = perp2 < (0.9 * radius) ** 2
            t = along[ok] + np.sqrt(radius * radius - perp2[ok])
        if t.size < self.min_valid_px:
            return None
        t_med = float(np.median(t))
        return c / c[2], t_med * float(c[2])


    @staticmethod
    def _glints(grey: np.ndarray, region: np.ndarray) -> np.ndarray:
        """Pixels of ``region`` much brighter than the region's typical (specular highlights)."""
        vals = grey[region].astype(np.float32)
        if vals.size == 0:
            return np.zeros(grey.shape, bool)
        med = float(np.median(vals))
        mad = float(np.median(np.abs(vals - med))) * 1.4826
        return region & (grey.astype(np.float32) > med + max(25.0, 4.0 * mad))

    def _align_sphere(self, frame: Frame, px, disp: np.ndarray, c: np.ndarray, k: float, t0: float,
                      rel_span: float = 0.06, steps: int = 9) -> Optional[float]:
        """Refine the centre range t of a sphere (direction c, |C|/r = k) by aligning the two
        views: a sphere of that direction and angular size at range t fixes, in both views, its
        disparity field (f·B/t)·w(u, v) and its silhouette, so one scale is searched (around t0,
        ±rel_span) for the best zero-mean normalized correlation of two sets of sample pairs:

        * **interior**: left pixels of the disc against the right image at u - d(u, v), only
          where both samples (with their interpolation footprints) lie at least
          ``RIM_MARGIN_PX`` inside their own view's silhouette, away from nearer surfaces and
          specular glints;
        * **silhouette profiles**: on the rows where the outline is steep, ``±EDGE_HALF_PX``
          across the left view's left and right silhouette crossings against the same offsets
          across the right view's crossings predicted for the scale.

        Near the outline the two views do not foreshorten alike (each camera sees the far-side
        limb more obliquely), so the same surface points lie nearer the silhouette in one view
        than in the other; whatever blurs the outline (optics, demosaicing, JPEG chroma) blends
        background into one view's samples more than the other's, and a disc-only match is
        pulled towards far. The profiles instead compare the two blurred outlines with each
        other, which blur alike. A parabola through the best three steps gives the sub-step
        minimum. ``None`` when there is too little to match or the best scale lies at the end of
        the span."""
        import cv2
        cam = self.camera
        x0, y0, x1, y1 = px
        doffs = self.disparity_offset_px
        uu, vv = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
        e = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], axis=-1)
        e /= np.linalg.norm(e, axis=-1, keepdims=True)
        ec = e @ c
        a = 1.0 - 1.0 / (k * k)
        disc = ec * ec - a
        inside = disc > 0
        g = np.where(inside, ec - np.sqrt(np.where(inside, disc, 0.0)), np.nan)  # range along the ray / t
        w = np.where(inside, 1.0 / (g * e[..., 2]), 0.0)  # disparity = (f·B/t)·w
        d0 = self.fb_px_m / t0
        with np.errstate(invalid="ignore"):
            hidden = np.isfinite(disp) & (disp - doffs > d0 * w + 1.5)
        xr0 = uu - d0 * w - doffs
        # specular highlights move with the viewpoint (their image lies behind the surface):
        # leave out the left view's and, mapped at t0, the right view's, with a rim around them
        glint = self._glints(to_gray(frame.image[y0:y1, x0:x1]), inside)
        rg = to_gray(cv2.remap(frame.right, xr0.astype(np.float32), vv.astype(np.float32), cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_REPLICATE))
        glint |= self._glints(rg, inside)
        if glint.any():
            glint = cv2.dilate(glint.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        core = ec * ec > 1.0 - (self.disc_fraction / k) ** 2  # within disc_fraction of the disc's angular radius
        c_right = t0 * c - np.array([self.baseline_m, 0.0, 0.0])
        k_right = float(np.linalg.norm(c_right)) * k / t0
        c_right /= np.linalg.norm(c_right)
        iy, ix = np.nonzero(core & ~hidden & ~glint)
        pure = (_footprint_depth_px(uu[iy, ix], vv[iy, ix], cam, c, k, 0.0) >= RIM_MARGIN_PX) & \
            (_footprint_depth_px(xr0[iy, ix], vv[iy, ix], cam, c_right, k_right, doffs) >= RIM_MARGIN_PX)
        iy, ix = iy[pure], ix[pure]
        if iy.size > ALIGN_MAX_PX:  # an even subsample keeps the cost bounded on big discs
            keep = np.linspace(0, iy.size - 1, ALIGN_MAX_PX).astype(np.intp)
            iy, ix = iy[keep], ix[keep]
        wm, um, vm = w[iy, ix], uu[iy, ix], vv[iy, ix]
        prof = self._silhouette_profiles(disp, w, px, c, k, t0, d0)
        if iy.size + (0 if prof is None else prof[1].size) < max(self.min_valid_px, 16):
            return None
        img_l, img_r = frame.image, frame.right

        def costs_at(scales: np.ndarray) -> np.ndarray:
            xl = [np.broadcast_to(um, (scales.size, um.size))]
            xr = [um - ((d0 / scales[:, None]) * wm[None, :] + doffs)]
            yy = [np.broadcast_to(vm, xl[0].shape)]
            if prof is not None:
                rows, xl_e, offs = prof
                lo_r, hi_r = _silhouette_x(cam, scales[:, None] * (t0 * c) - np.array([self.baseline_m, 0.0, 0.0]),
                                           scales * (t0 / k), rows, doffs)
                xr_e = np.concatenate([lo_r, hi_r], axis=1)
                xr.append((xr_e[:, :, None] + offs[None, None, :]).reshape(scales.size, -1))
                xl.append(np.broadcast_to(xl_e, xr[-1].shape))
                yy.append(np.broadcast_to(np.repeat(np.concatenate([rows, rows]), offs.size), xr[-1].shape))
            my = np.concatenate(yy, axis=1).astype(np.float32)
            lv = _features(cv2.remap(img_l, np.concatenate(xl, axis=1).astype(np.float32), my, cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE))
            rv = _features(cv2.remap(img_r, np.concatenate(xr, axis=1).astype(np.float32), my, cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE))
            num = np.einsum("snc,snc->s", lv, rv)
            den = np.sqrt(np.einsum("snc,snc->s", lv, lv) * np.einsum("snc,snc->s", rv, rv))
            return np.where(den > 0, 1.0 - num / np.where(den > 0, den, 1.0), 2.0)

        # coarse steps over the span, then fine steps around the best coarse one; the seed can
        # be off by more than the span (the votes overshoot by up to a radius on near fruit), so
        # a best step at an end moves the span on (a few times, then gives up)
        centre = 1.0
        for _ in range(SPAN_MOVES + 1):
            coarse = np.linspace(centre - rel_span, centre + rel_span, steps)
            c_coarse = costs_at(coarse)
            i = int(np.argmin(c_coarse))
            if 0 < i < steps - 1:
                break
            centre = float(coarse[i])
        else:
            return None
        step = coarse[1] - coarse[0]
        fine = coarse[i] + np.linspace(-step, step, 5)
        c_fine = costs_at(fine)
        j = int(np.argmin(c_fine))
        if j == 0 or j == fine.size - 1:
            return float(t0 * fine[j])
        c_m, c_0, c_p = c_fine[j - 1], c_fine[j], c_fine[j + 1]
        den = c_m - 2 * c_0 + c_p
        off = 0.5 * (c_m - c_p) / den if den > 0 else 0.0
        return float(t0 * (fine[j] + off * (fine[1] - fine[0])))

    def _silhouette_profiles(self, disp: np.ndarray, w: np.ndarray, px, c: np.ndarray, k: float, t0: float,
                             d0: float) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The left view's silhouette samples for :meth:`_align_sphere`: (rows, left x of every
        sample, offsets) with the samples ordered [left crossings, right crossings] x rows x
        offsets. Rows are those where the outline is steep (the chord at least 60 % of the
        diameter) and where no nearer surface covers either profile: no band disparity there
        exceeds by 1.5 px what the sphere (``d0·w`` on its disc, its rim's value outside) would
        give. ``None`` when no row qualifies."""
        x0, y0, x1, y1 = px
        rows = np.arange(y0, y1, dtype=np.float64)
        lo, hi = _silhouette_x(self.camera, t0 * c, t0 / k, rows, 0.0)
        finite = np.isfinite(lo) & np.isfinite(hi)
        if not finite.any():
            return None
        half = np.where(finite, 0.5 * (hi - lo), 0.0)
        steep = finite & (half > 0.6 * float(half.max()))
        offs = np.arange(-EDGE_HALF_PX, EDGE_HALF_PX + 1, dtype=np.float64)
        rim_d = d0 * k / math.sqrt(k * k - 1.0)  # about the outline's disparity
        expect = np.where(w > 0, d0 * w, rim_d) + self.disparity_offset_px
        ri = np.repeat((rows - y0).astype(np.intp)[:, None], offs.size, axis=1)
        ok = steep.copy()
        xs = []
        for crossing in (lo, hi):
            xe = np.where(finite, crossing, 0.0)[:, None] + offs[None, :]
            ci = np.rint(xe).astype(np.intp) - x0
            inb = (ci >= 0) & (ci < x1 - x0)
            cc = np.clip(ci, 0, x1 - x0 - 1)
            with np.errstate(invalid="ignore"):
                covered = inb & (disp[ri, cc] > np.where(inb, expect[ri, cc], rim_d) + 1.5)
            ok &= ~covered.any(axis=1)
            xs.append(xe)
        if not ok.any():
            return None
        return rows[ok], np.concatenate([xs[0][ok], xs[1][ok]], axis=0).ravel(), offs


def _silhouette_x(cam: CameraModel, centre: np.ndarray, radius, rows: np.ndarray,
                  cx_offset_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right x (px) where the rows ``rows`` (R,) cross the outline of spheres (camera-
    frame centres (..., 3), radii (...)) seen by a camera like ``cam`` at the origin whose
    principal point is ``cx_offset_px`` further left: two (..., R) arrays, NaN where a row misses
    it. A ray p = (x, y, 1) touches a sphere where (p·C)² = (|C|² - r²)|p|², a quadratic in x."""
    centre = np.asarray(centre, dtype=np.float64)
    cx_, cy_, cz_ = (centre[..., i, None] for i in range(3))
    q = np.sum(centre * centre, axis=-1)[..., None] - np.square(np.asarray(radius, dtype=np.float64))[..., None]
    yn = (rows - cam.cy) / cam.fy
    lin = yn * cy_ + cz_
    qa = cx_ * cx_ - q
    qb = 2.0 * cx_ * lin
    qc = lin * lin - q * (yn * yn + 1.0)
    disc = qb * qb - 4.0 * qa * qc
    with np.errstate(invalid="ignore"):
        sq = np.sqrt(np.where(disc > 0, disc, np.nan))
    r1, r2 = (-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)
    cx = cam.cx - cx_offset_px
    return np.minimum(r1, r2) * cam.fx + cx, np.maximum(r1, r2) * cam.fx + cx


def _footprint_depth_px(x: np.ndarray, y: np.ndarray, cam: CameraModel, c: np.ndarray, k: float,
                        cx_offset_px: float) -> np.ndarray:
    """How far (px, first order; negative outside) the linear-interpolation footprint of the
    samples at (x, y) (the pixels floor(x) and ceil(x) of row y) lies inside the silhouette of a
    sphere with centre direction c and |C|/r = k, seen by a camera like ``cam`` whose principal
    point is ``cx_offset_px`` further left."""
    return np.minimum(_disc_depth_px(np.floor(x), y, cam, c, k, cx_offset_px),
                      _disc_depth_px(np.ceil(x), y, cam, c, k, cx_offset_px))


def _disc_depth_px(x: np.ndarray, y: np.ndarray, cam: CameraModel, c: np.ndarray, k: float, cx_offset_px: float) -> np.ndarray:
    """F/|grad F| with F = (e·c)² - (1 - 1/k²) for the unit ray e of pixel (x, y): the signed
    image distance (px) inside the silhouette of the sphere, to first order."""
    a = 1.0 - 1.0 / (k * k)
    cx = cam.cx - cx_offset_px

    def f(xx, yy):
        ex, ey = (xx - cx) / cam.fx, (yy - cam.cy) / cam.fy
        return (ex * c[0] + ey * c[1] + c[2]) ** 2 / (ex * ex + ey * ey + 1.0) - a

    gx = f(x + 0.5, y) - f(x - 0.5, y)
    gy = f(x, y + 0.5) - f(x, y - 0.5)
    return f(x, y) / np.maximum(np.hypot(gx, gy), 1e-12)


def _features(bgr: np.ndarray) -> np.ndarray:
    """Zero-mean highlight-free features (S, N, 2) of remapped samples (S, N, 3) or grey (S, N)."""
    f = bgr.astype(np.float32)
    if f.ndim == 3 and f.shape[2] == 3:
        f = np.stack([f[..., 1] - f[..., 0], f[..., 2] - f[..., 1]], axis=-1)
    elif f.ndim == 2:
        f = f[..., None]
    return f - f.mean(axis=1, keepdims=True)


def build_stereo_ranger(entry, camera: CameraModel, mount, stereo_cfg, *, baseline_m: Optional[float] = None,
                        disparity_offset_px: float = 0.0, prior: Optional[Ranger] = None) -> StereoRanger:
    """The stereo ranger for one per-class config entry. ``camera`` is the rectified left camera
    at the source resolution; ``stereo_cfg`` is ``camera.stereo`` (max_disparity_px, block_size,
    mode, baseline_m); ``baseline_m`` overrides it (a ``Rectifier``'s). A sphere of known
    diameter (entry.shape, entry.width_m) makes the ranger report the sphere's centre.
    ``mount`` is unused (ranges are in the camera frame) and kept for the builders' signature."""
    if stereo_cfg is None:
        raise ConfigError("ranging: method stereo needs camera.stereo (a calibration, or rectified: true with baseline_m)")
    b = baseline_m if baseline_m is not None else getattr(stereo_cfg, "baseline_m", None)
    if b is None:
        raise ConfigError("ranging: method stereo needs the baseline: camera.stereo.baseline_m or a stereo calibration")
    shape = None
    if getattr(entry, "shape", None) == "sphere" and (getattr(entry, "width_m", None) or getattr(entry, "height_m", None)):
        try:
            shape = ObjectShape(shape="sphere", width_m=getattr(entry, "width_m", None), height_m=getattr(entry, "height_m", None))
        except ValueError as exc:
            raise ConfigError(f"ranging: {exc}") from exc
    try:
        return StereoRanger(
            camera, float(b), max_disparity_px=int(stereo_cfg.max_disparity_px), block_size=int(stereo_cfg.block_size),
            mode=str(stereo_cfg.mode), shape=shape, prior=prior, disparity_offset_px=disparity_offset_px,
            calibration_sigma_rel=float(getattr(stereo_cfg, "calibration_sigma_rel", 0.0)),
        )
    except (ValueError, CalibrationError) as exc:
        raise ConfigError(f"ranging: stereo: {exc}") from exc
