"""A constant-velocity Kalman filter of one target's position in the robot frame.

State ``[x, y, z, vx, vy, vz]`` (m, m/s, robot frame, REP-103). The motion model is the
discrete white-noise acceleration model of Bar-Shalom, Li and Kirubarajan ("Estimation with
Applications to Tracking and Navigation"): between two frames the target's acceleration is a
constant drawn from N(0, accel_sigma_mps2^2) on each axis, so over dt the process noise is
``accel_sigma^2 * G G^T`` with ``G = [dt^2/2, dt]`` per axis.

Each measurement brings its own covariance (:func:`measurement_covariance`): the ranger's
``sigma_m`` along the line of sight from the camera to the point, and a lateral sigma across it
of ``range * tan(bearing_sigma)``, the box centre's pixel error seen as an angle
(``bearing_sigma ~ sigma_px / focal_px``, plus the camera's attitude jitter).

A measurement whose squared Mahalanobis distance to the prediction exceeds the gate (chi-square,
3 degrees of freedom) is not fused (:meth:`CVFilter3D.update` returns False): a box cut by an
occluder gives a range far from the track and must not move it. The gate applies once the filter
has fused ``gate_after`` measurements (3 by default): before that its velocity rests on one
difference of two noisy positions, and gating against it would reject the object itself.

Pure numpy; no state outside the objects.
"""

from __future__ import annotations

import functools
import math
from typing import Optional, Sequence

import numpy as np

#: chi-square 3 dof quantiles: P(d2 <= q) for a consistent measurement
CHI2_3DOF_99 = 11.345
CHI2_3DOF_999 = 16.266
RESTART_SIGMA_RATIO = 3.0  # see CVFilter3D.could_replace


def kf_predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman prediction ``x' = F x``, ``P' = F P F^T + Q`` (new arrays)."""
    return F @ x, F @ P @ F.T + Q


def kf_innovation(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray,
                  R: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The innovation ``y = z - H x``, its covariance ``S = H P H^T + R`` and ``y^T S^-1 y``
    (the squared Mahalanobis distance of the measurement to the prediction)."""
    y = z - H @ x
    S = H @ P @ H.T + R
    d2 = float(y @ np.linalg.solve(S, y))
    return y, S, d2


def kf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray,
              R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman update with measurement ``z ~ N(H x, R)`` (new arrays). The covariance uses
    the Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, which stays symmetric and positive."""
    y, S, _ = kf_innovation(x, P, z, H, R)
    return _fuse(x, P, y, S, H, R)


def _fuse(x: np.ndarray, P: np.ndarray, y: np.ndarray, S: np.ndarray, H: np.ndarray,
          R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The update of :func:`kf_update` from the innovation ``y`` and its covariance ``S``."""
    K = np.linalg.solve(S, H @ P).T  # P H^T S^-1, with S and P symmetric
    I_KH = np.eye(P.shape[0]) - K @ H
    return x + K @ y, I_KH @ P @ I_KH.T + K @ R @ K.T


def cv_transition(dt_s: float, accel_sigma_mps2: float, dims: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """``F`` and ``Q`` of the constant-velocity model over ``dt_s`` for state ``[p(dims), v(dims)]``."""
    n = 2 * dims
    F = np.eye(n)
    q = accel_sigma_mps2 ** 2
    g_p, g_v = dt_s * dt_s / 2.0, dt_s
    Q = np.zeros((n, n))
    for i in range(dims):
        F[i, dims + i] = dt_s
        Q[i, i] = q * g_p * g_p
        Q[i, dims + i] = Q[dims + i, i] = q * g_p * g_v
        Q[dims + i, dims + i] = q * g_v * g_v
    return F, Q


@functools.lru_cache(maxsize=64)
def _cv_transition_ns(dt_ns: int, accel_sigma_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cv_transition` in 3D by the ns interval, cached: the tracks of a frame share it."""
    F, Q = cv_transition(dt_ns / 1e9, accel_sigma_mps2)
    F.flags.writeable = False
    Q.flags.writeable = False
    return F, Q


def line_of_sight(xyz_robot_m: Sequence[float], camera_robot_m: Sequence[float]) -> tuple[np.ndarray, float]:
    """The unit vector from the camera's optical centre to the point (robot frame) and the
    distance between them (the range)."""
    d = np.asarray(xyz_robot_m, dtype=np.float64) - np.asarray(camera_robot_m, dtype=np.float64)
    r = float(np.linalg.norm(d))
    if not r > 0.0:
        raise ValueError("line_of_sight: the point is at the camera's optical centre")
    return d / r, r


def measurement_covariance(xyz_robot_m: Sequence[float], camera_robot_m: Sequence[float], sigma_range_m: float,
                           bearing_sigma_rad: float) -> np.ndarray:
    """The 3x3 covariance of a measured point: ``sigma_range_m`` along the line of sight and
    ``range * tan(bearing_sigma_rad)`` in both directions across it."""
    u, r = line_of_sight(xyz_robot_m, camera_robot_m)
    sigma_lat = r * math.tan(bearing_sigma_rad)
    along = np.outer(u, u)
    return sigma_range_m ** 2 * along + sigma_lat ** 2 * (np.eye(3) - along)


_H = np.hstack([np.eye(3), np.zeros((3, 3))])


class CVFilter3D:
    """The filter of one track. Make it from the first measurement (position and its 3x3
    covariance) with a velocity prior of ``speed_sigma_mps`` per axis around zero, or around
    ``velocity_mps`` with the per-axis variances ``velocity_var`` where both are given."""

    def __init__(self, xyz_m: Sequence[float], R: np.ndarray, t_ns: int, *, accel_sigma_mps2: float,
                 speed_sigma_mps: float, gate_chi2: float = CHI2_3DOF_99, gate_after: int = 3,
                 velocity_mps: Optional[Sequence[float]] = None,
                 velocity_var: Optional[Sequence[float]] = None) -> None:
        self.accel_sigma_mps2 = float(accel_sigma_mps2)
        self.gate_chi2 = float(gate_chi2)
        self.gate_after = int(gate_after)
        self.n_fused = 1  # measurements fused, the first one included
        self.x = np.concatenate([np.asarray(xyz_m, dtype=np.float64), np.zeros(3)])
        self.P = np.zeros((6, 6))
        self.P[:3, :3] = np.asarray(R, dtype=np.float64)
        self.last_R = self.P[:3, :3].copy()  # the last fused measurement's covariance
        self.P[3:, 3:] = np.eye(3) * float(speed_sigma_mps) ** 2
        if velocity_mps is not None and velocity_var is not None:
            self.x[3:] = np.asarray(velocity_mps, dtype=np.float64)
            self.P[3:, 3:] = np.diag(np.asarray(velocity_var, dtype=np.float64))
        self.t_ns = int(t_ns)

    @property
    def position_m(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def position_cov(self) -> np.ndarray:
        return self.P[:3, :3].copy()

    def predicted(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance predicted to ``t_ns`` (the filter itself is not changed)."""
        dt_ns = max(0, int(t_ns) - self.t_ns)
        if dt_ns == 0:
            return self.x.copy(), self.P.copy()
        F, Q = _cv_transition_ns(dt_ns, self.accel_sigma_mps2)
        return kf_predict(self.x, self.P, F, Q)

    def predict(self, t_ns: int) -> None:
        """Move the filter to ``t_ns`` (a time before the filter's is taken as the filter's)."""
        self.x, self.P = self.predicted(t_ns)
        self.t_ns = max(self.t_ns, int(t_ns))

    def mahalanobis2(self, z_m: Sequence[float], R: np.ndarray) -> float:
        """Squared Mahalanobis distance of a measurement to the current state."""
        return kf_innovation(self.x, self.P, np.asarray(z_m, dtype=np.float64), _H, R)[2]

    def update(self, z_m: Sequence[float], R: np.ndarray, t_ns: int) -> bool:
        """Predict to ``t_ns`` and fuse the measurement ``z_m`` (robot frame, m) with covariance
        ``R``; returns False (nothing fused) when it falls outside the gate."""
        self.predict(t_ns)
        R = np.asarray(R, dtype=np.float64)
        y, S, d2 = kf_innovation(self.x, self.P, np.asarray(z_m, dtype=np.float64), _H, R)
        if self.n_fused >= self.gate_after and d2 > self.gate_chi2:
            return False
        self.x, self.P = _fuse(self.x, self.P, y, S, _H, R)
        self.n_fused += 1
        self.last_R = R
        return True

    def could_replace(self, z_m: Sequence[float], R: np.ndarray, camera_robot_m: Sequence[float]) -> bool:
        """Whether a measurement is sure enough to start over from: its sigma along its line of
        sight at most ``RESTART_SIGMA_RATIO`` times the larger of the state's and the last fused
        measurement's there. A gated measurement far less sure than those the track was built on
        (a half-hidden box, whose range the ranger knows to be poor) shows nothing about whether
        the prediction lost the object."""
        u, _ = line_of_sight(z_m, camera_robot_m)
        ref = max(float(u @ self.P[:3, :3] @ u), float(u @ self.last_R @ u))
        return float(u @ np.asarray(R, dtype=np.float64) @ u) <= RESTART_SIGMA_RATIO ** 2 * ref


def range_sigma_m(position_m: np.ndarray, position_cov: np.ndarray, camera_robot_m: Sequence[float]) -> tuple[float, float]:
    """The range of a position from the camera and its 1-sigma uncertainty, propagated from the
    position covariance to first order: ``sqrt(u^T C u)`` with ``u`` the line of sight."""
    u, r = line_of_sight(position_m, camera_robot_m)
    return r, math.sqrt(max(0.0, float(u @ position_cov @ u)))


def as_point(v: Optional[Sequence[float]]) -> Optional[np.ndarray]:
    """A finite 3-vector as an array, else None."""
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    return a if a.shape == (3,) and np.isfinite(a).all() else None
