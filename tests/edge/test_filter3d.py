"""The constant-velocity 3D Kalman filter: hand-computed predict/update steps, the measurement
covariance, and noisy constant-velocity sequences whose truth is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.filter3d import (
    CHI2_3DOF_99,
    CVFilter3D,
    cv_transition,
    kf_innovation,
    kf_predict,
    kf_update,
    line_of_sight,
    measurement_covariance,
    range_sigma_m,
)

CAMERA_M = np.array([0.2, 0.0, 1.0])  # the camera's optical centre in the robot frame
FRAME_S = 1 / 30


# ----- hand-computed steps -------------------------------------------------------------------------
def test_scalar_predict_and_update_hand_computed():
    # x = 0, P = 4; predict with F = 1, Q = 1 -> P = 5; measure z = 3 with R = 5 -> K = 1/2.
    x, P = kf_predict(np.array([0.0]), np.array([[4.0]]), np.array([[1.0]]), np.array([[1.0]]))
    assert P[0, 0] == pytest.approx(5.0)
    y, S, d2 = kf_innovation(x, P, np.array([3.0]), np.array([[1.0]]), np.array([[5.0]]))
    assert (y[0], S[0, 0], d2) == pytest.approx((3.0, 10.0, 0.9))
    x, P = kf_update(x, P, np.array([3.0]), np.array([[1.0]]), np.array([[5.0]]))
    assert x[0] == pytest.approx(1.5)
    assert P[0, 0] == pytest.approx(2.5)


def test_constant_velocity_model_along_one_axis_hand_computed():
    # dt = 1 s, accel sigma 1: F = [[1, 1], [0, 1]], Q = [[1/4, 1/2], [1/2, 1]].
    F, Q = cv_transition(1.0, 1.0, dims=1)
    np.testing.assert_allclose(F, [[1, 1], [0, 1]])
    np.testing.assert_allclose(Q, [[0.25, 0.5], [0.5, 1.0]])
    # The 3D filter starts at the origin (P = I for position and velocity), measures (2, 0, 0)
    # one second later with R = diag(0.75, 1, 1). Along x: P- = F I F^T + Q = [[2.25, 1.5],
    # [1.5, 2]]; S = 3; K = [0.75, 0.5]; x = K * 2 = [1.5, 1.0];
    # P = (I - K H) P- = [[0.5625, 0.375], [0.375, 1.25]].
    kf = CVFilter3D([0.0, 0.0, 0.0], np.eye(3), 0, accel_sigma_mps2=1.0, speed_sigma_mps=1.0, gate_chi2=100.0)
    assert kf.update([2.0, 0.0, 0.0], np.diag([0.75, 1.0, 1.0]), 1_000_000_000)
    assert kf.x[[0, 3]] == pytest.approx([1.5, 1.0])
    np.testing.assert_allclose(kf.P[np.ix_([0, 3], [0, 3])], [[0.5625, 0.375], [0.375, 1.25]], atol=1e-12)
    assert kf.x[[1, 2, 4, 5]] == pytest.approx([0, 0, 0, 0])  # y and z measured where predicted


def test_prediction_moves_with_the_velocity_and_leaves_the_filter_alone():
    kf = CVFilter3D([1.0, 2.0, 3.0], np.eye(3) * 0.01, 0, accel_sigma_mps2=1.0, speed_sigma_mps=1.0)
    kf.x[3:] = [1.0, -2.0, 0.5]
    x, P = kf.predicted(500_000_000)
    assert x[:3] == pytest.approx([1.5, 1.0, 3.25])
    assert kf.x[:3] == pytest.approx([1.0, 2.0, 3.0]) and kf.t_ns == 0
    # Position variance grows by dt^2 * speed variance + dt^4/4 * accel variance.
    assert P[0, 0] == pytest.approx(0.01 + 0.25 + 0.0625 / 4)


# ----- the measurement covariance -------------------------------------------------------------------
def test_measurement_covariance_along_and_across_the_line_of_sight():
    # Camera at the origin, point 5 m ahead: range sigma on x, 5 * tan(1 deg) on y and z.
    R = measurement_covariance([5.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.1, math.radians(1.0))
    lat = 5.0 * math.tan(math.radians(1.0))
    np.testing.assert_allclose(R, np.diag([0.01, lat ** 2, lat ** 2]), atol=1e-15)


def test_measurement_covariance_on_an_oblique_line_of_sight():
    p = CAMERA_M + np.array([3.0, 4.0, 0.0])  # 5 m away along (0.6, 0.8, 0)
    R = measurement_covariance(p, CAMERA_M, 0.2, math.radians(2.0))
    u, r = line_of_sight(p, CAMERA_M)
    assert r == pytest.approx(5.0) and u == pytest.approx([0.6, 0.8, 0.0])
    assert u @ R @ u == pytest.approx(0.04)
    across = np.array([-0.8, 0.6, 0.0])
    assert across @ R @ across == pytest.approx((5.0 * math.tan(math.radians(2.0))) ** 2)
    assert range_sigma_m(p, R, CAMERA_M) == pytest.approx((5.0, 0.2))


# ----- sequences of known answers --------------------------------------------------------------------
def _constant_velocity_run(seed: int, n: int = 90, sigma_range_m: float = 0.2, bearing_deg: float = 0.3,
                           accel_sigma_mps2: float = 0.5):
    """A target from (10, 2, 0.5) m at (-1, 0.3, 0) m/s seen at 30 fps, each measurement drawn
    from N(truth, R) with R the measurement covariance; returns the raw and filtered range errors
    and the filter's range sigmas."""
    rng = np.random.default_rng(seed)
    p0, v = np.array([10.0, 2.0, 0.5]), np.array([-1.0, 0.3, 0.0])
    bearing = math.radians(bearing_deg)
    raw, err, sig = [], [], []
    kf = None
    for k in range(n):
        t_ns = round(k * FRAME_S * 1e9)
        truth = p0 + v * k * FRAME_S
        z = rng.multivariate_normal(truth, measurement_covariance(truth, CAMERA_M, sigma_range_m, bearing))
        R = measurement_covariance(z, CAMERA_M, sigma_range_m, bearing)  # what a ranger knows
        if kf is None:
            kf = CVFilter3D(z, R, t_ns, accel_sigma_mps2=accel_sigma_mps2, speed_sigma_mps=2.0)
        else:
            kf.update(z, R, t_ns)
        r_true = float(np.linalg.norm(truth - CAMERA_M))
        r_f, s_f = range_sigma_m(kf.position_m, kf.position_cov, CAMERA_M)
        raw.append(float(np.linalg.norm(z - CAMERA_M)) - r_true)
        err.append(r_f - r_true)
        sig.append(s_f)
    return np.array(raw), np.array(err), np.array(sig)


def test_filtered_range_error_is_well_below_the_raw_and_its_sigma_is_honest():
    runs = [_constant_velocity_run(seed) for seed in range(200)]
    raw = np.concatenate([r[0] for r in runs])
    err = np.concatenate([r[1] for r in runs])
    sig = np.concatenate([r[2] for r in runs])
    raw_rms, filt_rms = math.sqrt(np.mean(raw ** 2)), math.sqrt(np.mean(err ** 2))
    assert raw_rms == pytest.approx(0.2, rel=0.05)  # the noise is what it was drawn with
    assert filt_rms < 0.5 * raw_rms
    within1, within2 = np.mean(np.abs(err) <= sig), np.mean(np.abs(err) <= 2 * sig)
    assert 0.60 <= within1 <= 0.76
    assert 0.90 <= within2 <= 0.98


def test_gross_outlier_is_gated_and_does_not_move_the_estimate():
    # A converged track at 6 m; a box cut in half by an occluder doubles the known-size range.
    rng = np.random.default_rng(3)
    truth = CAMERA_M + np.array([6.0, 0.0, 0.0])
    bearing = math.radians(0.3)
    R = measurement_covariance(truth, CAMERA_M, 0.1, bearing)
    kf = CVFilter3D(rng.multivariate_normal(truth, R), R, 0, accel_sigma_mps2=0.5, speed_sigma_mps=2.0)
    fused = [kf.update(rng.multivariate_normal(truth, R), R, round(k * FRAME_S * 1e9)) for k in range(1, 30)]
    assert sum(fused) >= 27  # consistent measurements pass the gate (1 % do not)
    before_x, before_t = kf.position_m, kf.t_ns
    outlier = CAMERA_M + np.array([12.0, 0.0, 0.0])
    R = measurement_covariance(outlier, CAMERA_M, 0.2, bearing)
    t_ns = before_t + round(FRAME_S * 1e9)
    assert kf.mahalanobis2(outlier, R) > CHI2_3DOF_99
    assert kf.update(outlier, R, t_ns) is False
    # Only predicted (the velocity is near zero), never pulled towards 12 m.
    assert np.linalg.norm(kf.position_m - before_x) < 0.01
    assert abs(kf.position_m[0] - truth[0]) < 0.1


def test_the_gate_passes_consistent_measurements_at_its_chi2_rate():
    # Measurements drawn from the filter's own predictive distribution: d2 ~ chi2(3), so
    # 1 % fall outside 11.345.
    rng = np.random.default_rng(11)
    kf = CVFilter3D([5.0, 1.0, 0.5], np.eye(3) * 0.04, 0, accel_sigma_mps2=0.5, speed_sigma_mps=1.0)
    R = np.diag([0.04, 0.01, 0.01])
    S = kf.P[:3, :3] + R
    d2 = [kf.mahalanobis2(rng.multivariate_normal(kf.x[:3], S), R) for _ in range(20000)]
    assert np.mean(np.array(d2) > CHI2_3DOF_99) == pytest.approx(0.01, abs=0.003)


def test_a_young_filter_fuses_everything_then_gates():
    # Two measurements 5 cm apart (sigma 1 cm) make a wild velocity; the third, back where the
    # first was, is fused anyway (the gate waits for 3 fused measurements), and a later outlier
    # is gated.
    R = np.eye(3) * 1e-4
    kf = CVFilter3D([0.54, 0.0, 0.0], R, 0, accel_sigma_mps2=1.0, speed_sigma_mps=2.0)
    assert kf.update([0.49, 0.0, 0.0], R, 66_666_667)
    assert kf.mahalanobis2([0.55, 0.0, 0.0], R) > CHI2_3DOF_99  # outside the gate it does not apply yet
    assert kf.update([0.55, 0.0, 0.0], R, 133_333_333) and kf.n_fused == 3
    assert kf.update([0.70, 0.0, 0.0], R, 200_000_000) is False


def test_could_replace_compares_the_line_of_sight_sigma_with_the_tracks_own():
    # A filter started from one measurement: state and last measurement both have a 0.5 m range
    # sigma along x (the line of sight from CAMERA_M) and 0.05 m across it.
    z0 = CAMERA_M + np.array([8.0, 0.0, 0.0])
    R0 = measurement_covariance(z0, CAMERA_M, 0.5, math.radians(0.36))
    kf = CVFilter3D(z0, R0, 0, accel_sigma_mps2=0.5, speed_sigma_mps=1.0)
    # up to 3 x 0.5 = 1.5 m along the line of sight may replace it, whatever its width across
    assert kf.could_replace(z0, measurement_covariance(z0, CAMERA_M, 1.49, math.radians(5.0)), CAMERA_M)
    assert not kf.could_replace(z0, measurement_covariance(z0, CAMERA_M, 1.51, math.radians(0.1)), CAMERA_M)
    # the line of sight is the new measurement's: 0.5 m along y is 0.5 m across x
    side = CAMERA_M + np.array([0.0, 8.0, 0.0])
    R_side = measurement_covariance(side, CAMERA_M, 1.0, math.radians(0.36))
    assert not kf.could_replace(side, R_side, CAMERA_M)  # 1.0 > 3 x 0.05
    # after many precise measurements the state is far surer than one of them; the last fused
    # measurement's own sigma is then the reference, so an object that really jumped can restart
    rng = np.random.default_rng(5)
    R = measurement_covariance(z0, CAMERA_M, 0.1, math.radians(0.3))
    for k in range(1, 60):
        kf.update(rng.multivariate_normal(z0, R), R, round(k * FRAME_S * 1e9))
    u, _ = line_of_sight(z0, CAMERA_M)
    assert math.sqrt(u @ kf.position_cov @ u) < 0.05
    assert kf.could_replace(z0 * 1.5, measurement_covariance(z0 * 1.5, CAMERA_M, 0.29, math.radians(0.3)), CAMERA_M)
    assert not kf.could_replace(z0, measurement_covariance(z0, CAMERA_M, 0.31, math.radians(0.3)), CAMERA_M)
