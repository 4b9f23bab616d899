"""row_curve: fitting (exp2 from a known curve, the projection model of Said, Sundaraj and Wahab (2012), poly3), the curve
file, and the ranger's conversion of a forward floor distance into camera-frame XYZ."""

from __future__ import annotations

import math

import numpy as np
import pytest
import ranging_truth as rt
import yaml

from edge.camera_model import MountPose
from edge.errors import CalibrationError
from edge.ranging import RowCurve, RowCurveRanger, fit_row_curve

# Said, Sundaraj and Wahab's fitted curve (2012, eq. 7, cm) in metres: d = 0.7721·e^(-0.02447 v) + 0.7556·e^(-0.003776 v)
SEED_EXP2 = (0.7721, -0.02447, 0.7556, -0.003776)


def _seed_curve(v):
    a, b, c, f = SEED_EXP2
    return a * np.exp(b * v) + c * np.exp(f * v)


def test_exp2_recovers_a_noise_free_curve():
    v = np.linspace(20.0, 470.0, 40)
    curve = fit_row_curve(v, _seed_curve(v), "exp2")
    probe = np.linspace(20.0, 470.0, 200)
    np.testing.assert_allclose(curve.distance_m(probe), _seed_curve(probe), atol=1e-8)
    assert curve.rms_m < 1e-8 and curve.valid_rows == (20.0, 470.0)


def test_exp2_on_noisy_samples():
    rng = np.random.default_rng(3)
    v = np.linspace(20.0, 470.0, 60)
    d = _seed_curve(v) + rng.normal(0.0, 0.002, v.size)
    curve = fit_row_curve(v, d, "exp2")
    probe = np.linspace(20.0, 470.0, 200)
    assert np.max(np.abs(curve.distance_m(probe) - _seed_curve(probe))) < 0.002
    # rms_m is the residual with 4 fitted parameters taken off the degrees of freedom
    resid = curve.distance_m(v) - d
    assert curve.rms_m == pytest.approx(math.sqrt(resid @ resid / (v.size - 4)), rel=1e-9)
    assert 0.0015 < curve.rms_m < 0.0025


def test_exp2_fits_seed_projection_model_far_better_than_poly3():
    # Said, Sundaraj and Wahab (2012) eq. 6: y = h·tan(beta + 2·alpha·(n-1-v)/(n-1)); its set-up: h = 11.5 cm, pitch
    # 24 deg, n = 480 rows; with a 40 deg vertical field of view beta = 90 - 24 - 20 = 46 deg.
    n, h = 480, 0.115
    alpha, beta = math.radians(20.0), math.radians(46.0)
    v = np.arange(0.0, n, 10.0)
    y = h * np.tan(beta + 2 * alpha * (n - 1 - v) / (n - 1))
    keep = y <= 1.55  # the paper's 10-155 cm
    v, y = v[keep], y[keep]
    exp2 = fit_row_curve(v, y, "exp2")
    poly3 = fit_row_curve(v, y, "poly3")
    assert exp2.rms_m < 0.01
    assert exp2.rms_m < poly3.rms_m / 3


def test_poly3_is_exact_on_a_cubic():
    v = np.linspace(100.0, 400.0, 12)
    coeffs = (5.0, -0.02, 2e-5, -1e-8)  # c0 + c1 v + c2 v² + c3 v³
    d = coeffs[0] + coeffs[1] * v + coeffs[2] * v**2 + coeffs[3] * v**3
    curve = fit_row_curve(v, d, "poly3")
    np.testing.assert_allclose(curve.coeffs, coeffs, rtol=1e-6, atol=1e-12)
    assert curve.slope_m_per_px(200.0) == pytest.approx(coeffs[1] + 2 * coeffs[2] * 200 + 3 * coeffs[3] * 200**2)


@pytest.mark.parametrize("rows, dists, match", [
    ([1, 2, 3, 4], [1, 2, 3, 4], "distinct rows"),
    ([1, 2, 3], [1, 2], "rows but"),
    ([1, 2, 3, 4, 5, np.nan], [1, 2, 3, 4, 5, 6], "finite"),
])
def test_fit_rejects_bad_samples(rows, dists, match):
    with pytest.raises(CalibrationError, match=match):
        fit_row_curve(rows, dists, "exp2")


def test_curve_file_round_trip(tmp_path):
    curve = RowCurve("exp2", SEED_EXP2, (20.0, 470.0), 0.004, (640, 480))
    path = tmp_path / "curve.yaml"
    path.write_text(yaml.safe_dump(curve.to_dict()))
    assert RowCurve.from_yaml(path) == curve


@pytest.mark.parametrize("data, match", [
    ({"model": "exp3", "coeffs": [1, 2, 3, 4], "valid_rows": [0, 10], "rms_m": 0.1}, "model"),
    ({"model": "exp2", "coeffs": [1, 2, 3], "valid_rows": [0, 10], "rms_m": 0.1}, "coeffs"),
    ({"model": "exp2", "coeffs": [1, 2, 3, 4], "valid_rows": [10, 0], "rms_m": 0.1}, "valid_rows"),
    ({"model": "exp2", "coeffs": [1, 2, 3, 4], "valid_rows": [0, 10]}, "rms_m"),
])
def test_bad_curve_data(data, match):
    with pytest.raises(CalibrationError, match=match):
        RowCurve.from_dict(data)


# ----- the ranger --------------------------------------------------------------------------------
LINEAR = RowCurve("poly3", (3.0, -0.005, 0.0, 0.0), (100.0, 470.0), 0.01)  # d = 3 - 0.005·v


def test_ranger_hand_case_level_camera():
    # Level camera 0.5 m up, pinhole. Bottom edge at row 300 -> d = 3 - 1.5 = 1.5 m forward. The
    # ray through (cx + 100, 300) is (0.2, 0.121, 1) in normalized coordinates, so the point at
    # 1.5 m forward (camera z) is (0.3, 0.1815, 1.5).
    r = RowCurveRanger(rt.pinhole(), MountPose(z_m=0.5), LINEAR, sigma_px=2.0)
    res = r.estimate(np.array([rt.CX + 80, 250.0, rt.CX + 120, 300.0]))
    assert res.ok
    np.testing.assert_allclose(res.xyz_cam_m, (0.3, 0.1815, 1.5), atol=1e-12)
    # sigma: hypot(rms, slope·sigma_px) in forward distance, times range/forward along the ray
    sigma_d = math.hypot(0.01, 0.005 * 2.0)
    assert res.sigma_m == pytest.approx(sigma_d * math.sqrt(0.3**2 + 0.1815**2 + 1.5**2) / 1.5, rel=1e-9)


@pytest.mark.parametrize("xy_robot", [(2.0, 0.0), (2.0, 0.8), (3.0, -1.1)])
def test_ranger_reads_the_curve_as_forward_distance(xy_robot):
    # Pitched pinhole camera, no roll or yaw: a floor point's row depends only on its forward
    # distance. A curve through (row of the point, its forward distance) must give the point back.
    mount = MountPose(z_m=0.9, pitch_deg=20.0)
    camera = rt.pinhole()
    floor_cam = mount.robot_to_cam(np.array([*xy_robot, 0.0]))
    u, v = camera.project(floor_cam[None, :])[0]
    slope = -0.01
    curve = RowCurve("poly3", (xy_robot[0] - slope * v, slope, 0.0, 0.0), (v - 50, v + 50), 0.02)
    res = RowCurveRanger(camera, mount, curve).estimate(np.array([u - 10, v - 30, u + 10, v]))
    np.testing.assert_allclose(res.xyz_cam_m, floor_cam, atol=1e-9)


def test_ranger_lifts_to_the_centre_when_its_height_is_known():
    mount = MountPose(z_m=0.5)
    box = np.array([rt.CX + 80, 250.0, rt.CX + 120, 300.0])
    low = RowCurveRanger(rt.pinhole(), mount, LINEAR).estimate(box)
    high = RowCurveRanger(rt.pinhole(), mount, LINEAR, centre_height_m=0.1).estimate(box)
    np.testing.assert_allclose(np.array(high.xyz_cam_m) - low.xyz_cam_m, (0.0, -0.1, 0.0), atol=1e-12)


def test_ranger_scales_rows_of_a_curve_fitted_at_another_resolution():
    # fitted at 1280x960: row 300 here is row (300 + 0.5)·2 - 0.5 = 600.5 there
    curve = RowCurve("poly3", (6.0, -0.005, 0.0, 0.0), (100.0, 940.0), 0.01, (1280, 960))
    res = RowCurveRanger(rt.pinhole(), MountPose(z_m=0.5), curve).estimate(np.array([rt.CX - 10, 250.0, rt.CX + 10, 300.0]))
    assert res.xyz_cam_m[2] == pytest.approx(6.0 - 0.005 * 600.5, rel=1e-12)


@pytest.mark.parametrize("bottom, status", [(90.0, "outside_curve_range"), (475.0, "outside_curve_range"),
                                            (479.0, "box_at_border"), (200.0, "ok")])
def test_ranger_failures(bottom, status):
    res = RowCurveRanger(rt.pinhole(), MountPose(z_m=0.5), LINEAR).estimate(np.array([300.0, bottom - 20, 340.0, bottom]))
    assert res.status == status
