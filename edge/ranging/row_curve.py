"""``row_curve``: the floor distance as a fitted function of the contact row (after Said,
Sundaraj and Wahab, "Depth Estimation for a Mobile Platform Using Monocular Vision", 2012).

d(v) = a·e^(b·v) + c·e^(f·v) (``exp2``, the paper's eq. 7) or a cubic in v (``poly3``), where v is
the box's bottom edge (the object's base) in pixel rows of the (distorted) image, as the paper
measures it. The curve is fitted from calibration samples (``fit_row_curve``) placed along the
image's centre line, where the row of a floor point depends only on its forward distance. So d is
read as the forward distance along the floor, from the point below the optical centre, in the
camera's heading (the optical axis projected on the floor); XYZ is the point at that forward
distance on the ray through the box's bottom-centre (exact undistorted ray). Like
``ground_plane`` it reports the object's reference point (contact + centre height · up) when the
centre height is known, else the contact point.

1-sigma: the curve's residual ``rms_m``, the bottom edge's pixel noise and the row shift of the
camera's pitch spread (``pitch_sigma_deg``: a ray at angle a below the axis is seen at row
cy + fy·tan(a), so a pitch change moves it by fy·(1 + ((v - cy)/fy)²) px per radian) through the
curve's slope, and the camera height's spread (``height_sigma_m``: at a fixed row the floor distance
scales with the height, d·sigma_h/h), in quadrature, carried from forward distance to range along
the ray.

``estimate_many`` ranges all boxes of a frame in one pass of numpy; ``estimate`` is one box of it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.errors import CalibrationError
from edge.ranging.base import BatchedRanger, BORDER_MARGIN_PX, DEFAULT_SIGMA_PX, Lens, check_frame, cut_edges, parse_boxes
from edge.types import Frame, RangeResult

log = logging.getLogger(__name__)

MODELS = ("exp2", "poly3")
_N_COEFFS = {"exp2": 4, "poly3": 4}
_MAX_EXPONENT = 700.0  # keeps np.exp finite


@dataclass(frozen=True)
class RowCurve:
    """A fitted row curve: ``model`` (exp2: coeffs (a, b, c, f) of a·e^(b·v) + c·e^(f·v); poly3:
    coeffs (c0, c1, c2, c3) of c0 + c1·v + c2·v² + c3·v³, as in the config), the rows it was
    fitted on ``valid_rows`` (v_min, v_max), the residual ``rms_m`` (sqrt of SSE / (n - 4)), and
    the image size it was fitted at (``image_size_wh``; rows are rescaled for other resolutions;
    None: the camera's)."""

    model: str
    coeffs: tuple[float, ...]
    valid_rows: tuple[float, float]
    rms_m: float
    image_size_wh: Optional[tuple[int, int]] = None

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise CalibrationError(f"row_curve.model: expected one of {MODELS}, got {self.model!r}")
        coeffs = tuple(float(c) for c in self.coeffs)
        if len(coeffs) != _N_COEFFS[self.model] or not all(np.isfinite(coeffs)):
            raise CalibrationError(
                f"row_curve.coeffs: {self.model} needs {_N_COEFFS[self.model]} finite numbers, got {list(self.coeffs)}"
            )
        rows = tuple(float(v) for v in self.valid_rows)
        if len(rows) != 2 or not rows[0] < rows[1]:
            raise CalibrationError(f"row_curve.valid_rows: expected [v_min, v_max] with v_min < v_max, got {self.valid_rows}")
        if not (np.isfinite(self.rms_m) and self.rms_m >= 0):
            raise CalibrationError(f"row_curve.rms_m: must be >= 0, got {self.rms_m!r}")
        object.__setattr__(self, "coeffs", coeffs)
        object.__setattr__(self, "valid_rows", rows)
        object.__setattr__(self, "rms_m", float(self.rms_m))
        if self.image_size_wh is not None:
            object.__setattr__(self, "image_size_wh", (int(self.image_size_wh[0]), int(self.image_size_wh[1])))

    def distance_m(self, rows_px) -> np.ndarray:
        """Floor distance at rows v (scalar or array)."""
        v = np.asarray(rows_px, dtype=np.float64)
        if self.model == "poly3":
            return np.polynomial.polynomial.polyval(v, self.coeffs)
        a, b, c, f = self.coeffs
        return a * _exp(b * v) + c * _exp(f * v)

    def slope_m_per_px(self, rows_px) -> np.ndarray:
        """d distance / d row at rows v."""
        v = np.asarray(rows_px, dtype=np.float64)
        if self.model == "poly3":
            return np.polynomial.polynomial.polyval(v, np.polynomial.polynomial.polyder(self.coeffs))
        a, b, c, f = self.coeffs
        return a * b * _exp(b * v) + c * f * _exp(f * v)

    # ----- files ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"model": self.model, "coeffs": list(self.coeffs), "valid_rows": list(self.valid_rows), "rms_m": self.rms_m}
        if self.image_size_wh is not None:
            d["image_size_wh"] = list(self.image_size_wh)
        return d

    @classmethod
    def from_dict(cls, data: dict, where: str = "row_curve") -> "RowCurve":
        if not isinstance(data, dict):
            raise CalibrationError(f"{where}: expected a mapping with model, coeffs, valid_rows, rms_m")
        try:
            return cls(
                model=data["model"],
                coeffs=tuple(data["coeffs"]),
                valid_rows=tuple(data["valid_rows"]),
                rms_m=float(data["rms_m"]),
                image_size_wh=tuple(data["image_size_wh"]) if data.get("image_size_wh") else None,
            )
        except KeyError as exc:
            raise CalibrationError(f"{where}: missing key {exc.args[0]!r} (needs model, coeffs, valid_rows, rms_m)") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: {exc}") from exc
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: {exc}") from exc

    @classmethod
    def from_yaml(cls, path: str | Path) -> "RowCurve":
        from edge.camera_model import read_calibration_yaml

        data = read_calibration_yaml(path, "row curve file", "edge calibrate row-curve")
        return cls.from_dict(data, where=str(path))

    @classmethod
    def coerce(cls, obj) -> "RowCurve":
        """A RowCurve from a RowCurve, a mapping, or any object with the same attributes."""
        if isinstance(obj, RowCurve):
            return obj
        if isinstance(obj, dict):
            return cls.from_dict(obj)
        return cls(
            model=obj.model,
            coeffs=tuple(obj.coeffs),
            valid_rows=tuple(obj.valid_rows),
            rms_m=float(obj.rms_m),
            image_size_wh=getattr(obj, "image_size_wh", None),
        )


def _exp(x: np.ndarray) -> np.ndarray:
    return np.exp(np.clip(x, -_MAX_EXPONENT, _MAX_EXPONENT))


# ----- fitting ----------------------------------------------------------------------------------
def fit_row_curve(
    rows_px: Sequence[float],
    distances_m: Sequence[float],
    model: str = "exp2",
    image_size_wh: Optional[tuple[int, int]] = None,
) -> RowCurve:
    """Fit a row curve to calibration samples (contact rows, measured floor distances).

    ``exp2``: for each pair of rates (b, f) on a grid the amplitudes (a, c) are a linear least
    squares; the best pair starts a Levenberg-Marquardt fit of all four. ``poly3``: a cubic least
    squares. Rows are centred and scaled inside the fit for conditioning. Raises
    ``CalibrationError`` for too few or bad samples."""
    if model not in MODELS:
        raise CalibrationError(f"fit_row_curve: model must be one of {MODELS}, got {model!r}")
    v = np.asarray(rows_px, dtype=np.float64).ravel()
    d = np.asarray(distances_m, dtype=np.float64).ravel()
    if v.shape != d.shape:
        raise CalibrationError(f"fit_row_curve: {v.size} rows but {d.size} distances")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(d))):
        raise CalibrationError("fit_row_curve: rows and distances must be finite numbers")
    n_par = _N_COEFFS[model]
    if np.unique(v).size <= n_par:
        raise CalibrationError(
            f"fit_row_curve: {model} needs more than {n_par} distinct rows, got {np.unique(v).size} "
            "(place the object at more distances)"
        )
    centre = float((v.max() + v.min()) / 2.0)
    scale = float((v.max() - v.min()) / 2.0)
    s = (v - centre) / scale
    if model == "poly3":
        p = np.polynomial.Polynomial.fit(s, d, 3, domain=[-1, 1], window=[-1, 1])
        # back to raw rows: compose with s = (v - centre)/scale
        raw = p(np.polynomial.Polynomial([-centre / scale, 1.0 / scale]))
        coeffs = tuple(float(c) for c in raw.coef) + (0.0,) * (4 - len(raw.coef))
    else:
        a, beta, c, phi = _fit_exp2_scaled(s, d)
        # a·e^(β s) = a·e^(-β centre/scale)·e^((β/scale) v)
        coeffs = (a * float(np.exp(-beta * centre / scale)), beta / scale, c * float(np.exp(-phi * centre / scale)), phi / scale)
    curve = RowCurve(model, coeffs, (float(v.min()), float(v.max())), 0.0, image_size_wh)
    resid = curve.distance_m(v) - d
    rms = float(np.sqrt(resid @ resid / (v.size - n_par)))
    if not np.isfinite(rms):
        raise CalibrationError("fit_row_curve: the fit did not converge to finite values")
    return RowCurve(model, coeffs, curve.valid_rows, rms, image_size_wh)


def _exp2_design(s: np.ndarray, beta: np.ndarray, phi: np.ndarray):
    return _exp(beta[..., None] * s), _exp(phi[..., None] * s)


def _fit_exp2_scaled(s: np.ndarray, d: np.ndarray) -> tuple[float, float, float, float]:
    """exp2 on scaled rows s in [-1, 1]: grid over the rates (variable projection), then LM."""
    grid = np.linspace(-8.0, 8.0, 33)
    B, F = np.meshgrid(grid, grid, indexing="ij")
    keep = B < F - 1e-9
    beta, phi = B[keep], F[keep]
    e1, e2 = _exp2_design(s, beta, phi)  # (K, n)
    # 2x2 normal equations per candidate pair
    s11, s12, s22 = np.sum(e1 * e1, 1), np.sum(e1 * e2, 1), np.sum(e2 * e2, 1)
    t1, t2 = e1 @ d, e2 @ d
    det = s11 * s22 - s12**2
    good = det > 1e-12 * s11 * s22
    det = np.where(good, det, 1.0)
    a = (s22 * t1 - s12 * t2) / det
    c = (s11 * t2 - s12 * t1) / det
    sse = np.sum((a[:, None] * e1 + c[:, None] * e2 - d) ** 2, axis=1)
    sse = np.where(good, sse, np.inf)
    k = int(np.argmin(sse))
    p = np.array([a[k], beta[k], c[k], phi[k]])
    return tuple(float(x) for x in _levenberg_marquardt_exp2(s, d, p))


def _levenberg_marquardt_exp2(s: np.ndarray, d: np.ndarray, p: np.ndarray, iters: int = 200) -> np.ndarray:
    def resid_jac(p):
        a, b, c, f = p
        eb, ef = _exp(b * s), _exp(f * s)
        r = a * eb + c * ef - d
        J = np.column_stack([eb, a * s * eb, ef, c * s * ef])
        return r, J

    lam = 1e-3
    r, J = resid_jac(p)
    cost = float(r @ r)
    for _ in range(iters):
        JtJ = J.T @ J
        g = J.T @ r
        A = JtJ + lam * np.diag(np.maximum(np.diag(JtJ), 1e-12))
        try:
            step = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            lam *= 10.0
            continue
        trial = p + step
        trial[[1, 3]] = np.clip(trial[[1, 3]], -50.0, 50.0)
        r_t, J_t = resid_jac(trial)
        cost_t = float(r_t @ r_t)
        if np.isfinite(cost_t) and cost_t < cost:
            done = cost - cost_t <= 1e-15 * max(cost, 1e-30)
            p, r, J, cost = trial, r_t, J_t, cost_t
            lam = max(lam / 3.0, 1e-12)
            if done:
                break
        else:
            lam *= 4.0
            if lam > 1e12:
                break
    return p


# ----- the ranger --------------------------------------------------------------------------------
class RowCurveRanger(BatchedRanger):
    """Ranges boxes from their bottom row through a fitted ``RowCurve`` (module docstring)."""

    method = "row_curve"

    def __init__(
        self,
        camera: CameraModel,
        mount: MountPose,
        curve: RowCurve,
        centre_height_m: Optional[float] = None,
        sigma_px: float = DEFAULT_SIGMA_PX,
        border_margin_px: float = BORDER_MARGIN_PX,
        pitch_sigma_deg: float = 0.0,
        height_sigma_m: float = 0.0,
    ) -> None:
        if not sigma_px > 0 or not pitch_sigma_deg >= 0 or not height_sigma_m >= 0:
            raise ValueError(f"row_curve: sigma_px must be > 0, pitch_sigma_deg and height_sigma_m >= 0, got "
                             f"{sigma_px!r}, {pitch_sigma_deg!r}, {height_sigma_m!r}")
        self.pitch_sigma_rad = float(np.radians(pitch_sigma_deg))
        # the height term needs the height the curve was measured at: the mount's
        self.height_sigma_rel = float(height_sigma_m) / mount.z_m if mount.z_m > 0 else 0.0
        self.camera = camera
        self.mount = mount
        self.curve = RowCurve.coerce(curve)
        self.centre_height_m = centre_height_m
        self.sigma_px = float(sigma_px)
        self.border_margin_px = float(border_margin_px)
        self._lens = Lens(camera)
        R = mount.R_robot_cam
        self._up_cam = R.T @ np.array([0.0, 0.0, 1.0])
        heading = R[:, 2] * np.array([1.0, 1.0, 0.0])  # optical axis in the robot frame, on the floor
        if np.linalg.norm(heading) < 1e-6:
            raise ValueError("row_curve: the camera looks straight down; its heading on the floor is undefined")
        self._heading_cam = R.T @ (heading / np.linalg.norm(heading))
        size = self.curve.image_size_wh
        w, h = camera.image_size_wh
        self._row_scale = 1.0 if size is None else size[1] / h
        if size is not None and abs(size[0] / w - self._row_scale) > 1e-3 * self._row_scale:
            raise CalibrationError(
                f"row_curve: fitted at {size[0]}x{size[1]} but the camera runs at {w}x{h}: not the same aspect"
            )

    def estimate_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        """Results for all boxes (N, 4) of a frame, the same as ``estimate`` box by box."""
        check_frame(self.camera, frame)
        boxes, good = parse_boxes(boxes_xyxy)
        reason = np.full(len(boxes), "", dtype=object)
        v_cal = (boxes[:, 3] + 0.5) * self._row_scale - 0.5
        lo, hi = self.curve.valid_rows
        with np.errstate(invalid="ignore", over="ignore"):
            dist = self.curve.distance_m(v_cal)
            reason[~((v_cal >= lo) & (v_cal <= hi) & (dist > 0))] = "outside_curve_range"
            reason[cut_edges(boxes, self.camera.image_size_wh, self.border_margin_px)[:, 3]] = "box_at_border"
        reason[~good] = "degenerate"
        todo = reason == ""
        xyz = np.full((len(boxes), 3), np.nan)
        sigma = np.full(len(boxes), np.nan)
        if np.any(todo):
            b, d, v = boxes[todo], dist[todo], v_cal[todo]
            qx, qy = self._lens.undistort((b[:, 0] + b[:, 2]) / 2.0, b[:, 3])
            ray = np.column_stack([qx, qy, np.ones(len(b))])
            ray /= np.linalg.norm(ray, axis=1)[:, None]
            forward = ray @ self._heading_cam  # forward distance per metre along the ray
            with np.errstate(invalid="ignore"):
                bad = ~(forward > 1e-6)
                point = (d / forward)[:, None] * ray + (self.centre_height_m or 0.0) * self._up_cam
                fy, cy = self.camera.fy, self.camera.cy
                row_px = np.hypot(self.sigma_px, fy * (1.0 + ((b[:, 3] - cy) / fy) ** 2) * self.pitch_sigma_rad)
                sigma_d = np.sqrt(self.curve.rms_m**2 + (self.curve.slope_m_per_px(v) * self._row_scale * row_px) ** 2
                                  + (d * self.height_sigma_rel) ** 2)
                # the range of the reported point moves with t along the ray
                dr_dt = np.einsum("ij,ij->i", point, ray) / np.maximum(np.linalg.norm(point, axis=1), 1e-12)
                sig = np.abs(dr_dt) * sigma_d / forward
            idx = np.nonzero(todo)[0]
            reason[idx[bad]] = "degenerate"
            xyz[idx[~bad]], sigma[idx[~bad]] = point[~bad], sig[~bad]
        return [RangeResult(self.method, "ok", tuple(float(v) for v in xyz[i]), float(sigma[i])) if not reason[i]
                else RangeResult.fail(self.method, reason[i]) for i in range(len(boxes))]
