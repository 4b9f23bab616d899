"""``edge calibrate row-curve``: read (contact row, distance) samples, fit the curve of Said, Sundaraj
and Wahab ("Depth Estimation for a Mobile Platform Using Monocular Vision", 2012) with
:func:`edge.ranging.row_curve.fit_row_curve`, and report residuals and the valid row range.

The samples CSV has two columns, ``row_px,distance_m`` (a header line is optional; ``#`` starts
a comment): the pixel row of an object's base (the bottom edge of its box) and its measured
forward distance along the floor, with the object placed along the image's centre line.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from edge.errors import CalibrationError, ConfigError

log = logging.getLogger(__name__)


def read_samples(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Rows (px) and distances (m) from a ``row_px,distance_m`` CSV."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--samples: {p} not found")
    rows: list[float] = []
    dist: list[float] = []
    first = True
    with p.open(newline="") as fh:
        for lineno, rec in enumerate(csv.reader(fh), start=1):
            cells = [c.strip() for c in rec]
            if not cells or not cells[0] or cells[0].startswith("#"):
                continue
            if len(cells) < 2:
                raise ConfigError(f"{p}:{lineno}: expected row_px,distance_m, got {','.join(rec)!r}")
            try:
                v, d = float(cells[0]), float(cells[1])
            except ValueError:
                if first:  # a header line such as row_px,distance_m
                    first = False
                    continue
                raise ConfigError(f"{p}:{lineno}: row_px and distance_m must be numbers, got {','.join(rec)!r}") from None
            first = False
            if not (np.isfinite(v) and np.isfinite(d)) or d <= 0 or v < 0:
                raise ConfigError(f"{p}:{lineno}: need row_px >= 0 and distance_m > 0, got {v}, {d}")
            rows.append(v)
            dist.append(d)
    if not rows:
        raise ConfigError(f"{p}: no samples (expected lines of row_px,distance_m)")
    return np.array(rows), np.array(dist)


@dataclass(frozen=True, eq=False)
class RowCurveFit:
    """A fitted curve with its samples and residuals (measured - fitted)."""

    curve: object  # edge.ranging.row_curve.RowCurve
    rows_px: np.ndarray
    distances_m: np.ndarray
    residuals_m: np.ndarray

    @property
    def valid_rows(self) -> tuple[float, float]:
        return tuple(self.curve.valid_rows)  # type: ignore[attr-defined,return-value]

    def predict(self, rows_px) -> np.ndarray:
        return self.curve.distance_m(rows_px)  # type: ignore[attr-defined]

    def title(self) -> str:
        c = self.curve
        if c.model == "exp2":  # type: ignore[attr-defined]
            a, b, cc, f = c.coeffs  # type: ignore[attr-defined]
            eq = f"d = {a:.4g} e^({b:.4g} v) + {cc:.4g} e^({f:.4g} v)"
        else:
            eq = "d = " + " + ".join(f"{k:.4g} v^{i}" for i, k in enumerate(c.coeffs))  # type: ignore[attr-defined]
        return f"{eq}   rms {c.rms_m * 100:.2f} cm"  # type: ignore[attr-defined]

    def to_dict(self) -> dict:
        d = dict(self.curve.to_dict())  # type: ignore[attr-defined]
        d["rms_m"] = float(self.curve.rms_m)  # type: ignore[attr-defined]
        d["source"] = "row_curve_fit"
        d["max_abs_residual_m"] = round(float(np.max(np.abs(self.residuals_m))), 5)
        d["samples"] = [
            {"row_px": float(v), "distance_m": float(m), "residual_m": round(float(r), 5)}
            for v, m, r in zip(self.rows_px, self.distances_m, self.residuals_m)
        ]
        return d

    def summary(self) -> str:
        c = self.curve
        rel = np.abs(self.residuals_m) / self.distances_m
        lines = [
            f"{c.model} row curve from {len(self.rows_px)} samples: {self.title()}",  # type: ignore[attr-defined]
            f"  valid rows {self.valid_rows[0]:.0f}..{self.valid_rows[1]:.0f} px "
            f"(distances {self.distances_m.min():.3f}..{self.distances_m.max():.3f} m)",
            f"  residuals: max {np.max(np.abs(self.residuals_m)) * 100:.2f} cm, mean {np.mean(rel) * 100:.2f} % of the distance",
            "  outside the valid rows the curve is an extrapolation: add samples there",
        ]
        return "\n".join(lines)


def fit_samples(
    rows_px, distances_m, model: str = "exp2", image_size_wh: Optional[tuple[int, int]] = None
) -> RowCurveFit:
    """Fit the curve (the fitting itself is ``edge.ranging.row_curve.fit_row_curve``)."""
    from edge.ranging.row_curve import fit_row_curve

    rows = np.asarray(rows_px, dtype=np.float64).ravel()
    dist = np.asarray(distances_m, dtype=np.float64).ravel()
    if rows.shape != dist.shape:
        raise CalibrationError(f"row-curve: {rows.size} rows but {dist.size} distances")
    curve = fit_row_curve(rows, dist, model=model, image_size_wh=image_size_wh)
    resid = dist - np.asarray(curve.distance_m(rows), dtype=np.float64)
    rows.flags.writeable = False
    dist.flags.writeable = False
    return RowCurveFit(curve, rows, dist, resid)
