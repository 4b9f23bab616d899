"""What every ranger shares: the ``Ranger`` protocol, box checks, and a small Gauss-Newton solver.

A ranger turns one detection box (xyxy, pixels of the original image) into a ``RangeResult``:
an XYZ in the OpenCV camera frame and the 1-sigma uncertainty of its range (the distance from the
optical centre), or ``RangeResult.fail(method, reason)``. Reasons used by the mono methods:

- ``box_at_border``: the box is cut by the image border where the method needs that edge;
- ``above_horizon``: the contact ray does not meet the floor ahead (or only beyond max range);
- ``outside_curve_range``: the contact row is outside the rows a row curve was fitted on;
- ``box_too_small``: the box is too small to measure;
- ``no_size``: the object's real size is not configured;
- ``degenerate``: the box or the geometry cannot be solved (empty box, singular fit).
"""

from __future__ import annotations

from typing import Callable, Optional, Protocol, runtime_checkable

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import CalibrationError
from edge.types import Frame, RangeResult

BORDER_MARGIN_PX = 1.0
MIN_BOX_PX = 2.0
DEFAULT_SIGMA_PX = 2.0


@runtime_checkable
class Ranger(Protocol):
    """Ranges one box in one frame. Everything else arrives in the constructor."""

    method: str

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame]) -> RangeResult: ...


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


def cut_edges(box_xyxy: np.ndarray, image_size_wh: tuple[int, int], margin_px: float = BORDER_MARGIN_PX) -> np.ndarray:
    """Which of the edges x1, y1, x2, y2 lie within ``margin_px`` of the image border (the image
    spans -0.5 .. w-0.5 in the pixel-centre convention), as a (4,) bool array."""
    w, h = image_size_wh
    x1, y1, x2, y2 = box_xyxy
    lo = -0.5 + margin_px
    return np.array([x1 <= lo, y1 <= lo, x2 >= w - 0.5 - margin_px, y2 >= h - 0.5 - margin_px])


def range_sigma_from_jacobian(J: np.ndarray, sigma_px: float, grad_range: np.ndarray) -> Optional[float]:
    """1-sigma of the range for a least-squares fit with residual Jacobian ``J`` (R, P) in pixels
    and i.i.d. pixel noise ``sigma_px``: sqrt(g^T (J^T J)^-1 g) * sigma_px. ``None`` if singular."""
    JtJ = J.T @ J
    if not np.all(np.isfinite(JtJ)) or np.linalg.cond(JtJ) > 1e14:
        return None
    cov = np.linalg.inv(JtJ) * sigma_px**2
    var = float(grad_range @ cov @ grad_range)
    return float(np.sqrt(var)) if var >= 0 and np.isfinite(var) else None


def gauss_newton(
    predict: Callable[[np.ndarray], np.ndarray],
    p0: np.ndarray,
    observed: np.ndarray,
    steps: Callable[[np.ndarray], np.ndarray],
    valid: Callable[[np.ndarray], bool] = lambda p: True,
    max_iter: int = 12,
    step_px: float = 1e-6,
    exact_px: float = 1e-7,
) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Minimise |predict(p) - observed|^2 by Gauss-Newton with forward-difference Jacobians.

    ``predict`` maps candidate parameter rows (K, P) to predictions (K, R) (NaN where a
    candidate is invalid); each iteration sends the point and its finite-difference neighbours
    through it in one call. ``steps(p)`` gives the (P,) difference steps; ``valid(p)`` says
    whether a parameter vector is admissible. A step that raises the cost is halved. It stops
    when a step would move the prediction by less than ``step_px`` or the residual is below
    ``exact_px``. Returns (p, J (R, P), residual (R,)) at the solution, or ``None`` when no
    finite fit is found."""
    p = np.array(p0, dtype=np.float64)
    best: Optional[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = None
    dp = np.zeros_like(p)
    halvings = 0
    for _ in range(3 * max_iter):
        h = steps(p)
        pred = predict(np.vstack([p, p + np.diag(h)]))
        finite = bool(np.all(np.isfinite(pred)))
        if finite:
            r = pred[0] - observed
            J = ((pred[1:] - pred[0]) / h[:, None]).T  # (R, P)
            cost = float(r @ r)
        if best is not None and (not finite or cost > best[3]):
            # reject: halve the step, unless it is already below what matters
            dp = dp * 0.5
            halvings += 1
            if halvings > 8 or np.max(np.abs(best[1] @ dp)) < step_px:
                break
            p = best[0] + dp
            continue
        if not finite:
            return None
        best = (p, J, r, cost)
        if cost <= exact_px**2 * r.size:
            break  # the prediction matches the observation to numerical precision
        max_iter -= 1
        if max_iter < 0:
            break
        halvings = 0
        dp, *_ = np.linalg.lstsq(J, -r, rcond=None)
        if not np.all(np.isfinite(dp)):
            break
        for _v in range(30):
            if valid(p + dp):
                break
            dp = dp * 0.5
        if np.max(np.abs(J @ dp)) < step_px:
            break  # the next step would move the prediction by less than step_px: converged
        p = p + dp
    if best is None:
        return None
    return best[0], best[1], best[2]
