"""The row-curve command: CSV samples in, fit (edge.ranging.row_curve.fit_row_curve), residuals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.calibration.rowcurve import fit_samples, read_samples
from edge.errors import CalibrationError, ConfigError


def projection_samples(h_m=0.5, pitch_deg=20.0, f_px=500.0, cy=239.5, dists=np.linspace(0.6, 3.0, 12)):
    """Seed 002's projection model by hand: a floor point d ahead is seen at angle atan(h/d)
    below the horizon, pitch_deg of which the tilt takes up."""
    rows = [cy + f_px * math.tan(math.atan2(h_m, d) - math.radians(pitch_deg)) for d in dists]
    return np.array(rows), np.asarray(dists)


# Seed 002 reports ±1.56 % for its exp2 fit over 10-155 cm; the cubic fits such curves worse.
@pytest.mark.parametrize("model, tol_rel", [("exp2", 0.02), ("poly3", 0.10)])
def test_fit_follows_the_projection_model(model, tol_rel):
    rows, dist = projection_samples()
    res = fit_samples(rows, dist, model=model)
    assert np.max(np.abs(res.residuals_m) / dist) < tol_rel
    assert res.valid_rows == (pytest.approx(rows.min()), pytest.approx(rows.max()))
    d = res.to_dict()
    assert d["model"] == model and len(d["coeffs"]) == 4 and len(d["samples"]) == len(rows)
    # the file loads as the config's curve_file
    from edge.config import RowCurve

    RowCurve.model_validate({k: d[k] for k in ("model", "coeffs", "valid_rows", "rms_m")})


def test_exp2_beats_the_cubic_on_a_projection_curve():
    rows, dist = projection_samples()
    worst = {m: np.max(np.abs(fit_samples(rows, dist, m).residuals_m)) for m in ("exp2", "poly3")}
    assert worst["exp2"] < worst["poly3"]


def test_exact_exp2_samples_give_zero_residual():
    rows = np.linspace(250, 470, 10)
    dist = 900.0 * np.exp(-0.025 * rows) + 5.0 * np.exp(-0.004 * rows)
    res = fit_samples(rows, dist, "exp2")
    assert np.max(np.abs(res.residuals_m)) < 1e-4


def test_read_samples(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("row_px,distance_m\n# comment\n470, 0.62\n\n430,0.75\n")
    rows, dist = read_samples(p)
    np.testing.assert_allclose(rows, [470, 430])
    np.testing.assert_allclose(dist, [0.62, 0.75])


@pytest.mark.parametrize(
    "text, match",
    [("row_px,distance_m\n", "no samples"), ("470,0.6\n430,abc\n", ":2:"), ("470\n", "expected row_px"), ("470,-1\n", "distance_m > 0")],
)
def test_read_samples_rejects(tmp_path, text, match):
    p = tmp_path / "s.csv"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_samples(p)


def test_too_few_samples():
    with pytest.raises(CalibrationError):
        fit_samples([400, 410, 420], [1.0, 0.9, 0.8])
