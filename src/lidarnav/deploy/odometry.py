"""Odometry: an extended Kalman filter over wheel speed, IMU yaw rate and (optionally) GPS.

It gives the travelled distance d that keys the fusion buffers and the planar pose that places
the route map. State [x, y, yaw, v, w, b] (metres, rad, m/s, rad/s, rad/s) with a
constant-speed, constant-yaw-rate motion model integrated exactly along the arc; v and w wander
as random walks (process noise from accel_std and yaw_accel_std), the gyro bias b more slowly.
Wheel speed measures v, the gyro measures w + b, GPS measures (x, y) in the same local metric
frame. Without GPS the bias is unobservable and stays at its prior; the yaw covariance then grows
honestly with it, and with GPS the bias is learnt, so heading stops drifting. d is the integral of the filtered |v|, kept
outside the filter so that it never decreases (a GPS fix moves the pose, not the distance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


# measurement matrices over the state [x, y, yaw, v, w, b]
_H_SPEED = np.array([[0.0, 0, 0, 1, 0, 0]])
_H_GYRO = np.array([[0.0, 0, 0, 0, 1, 1]])
_H_GPS = np.array([[1.0, 0, 0, 0, 0, 0], [0.0, 1, 0, 0, 0, 0]])


@dataclass(frozen=True)
class OdometryEstimate:
    """The filter's output at time t (seconds): distance d (m) and the planar pose."""

    t: float
    d: float
    x: float
    y: float
    yaw: float
    speed: float
    yaw_rate: float


def _sinc_and_derivative(u: float) -> tuple[float, float]:
    """sin(u)/u and its derivative, with series near 0 where the quotients lose precision."""
    if abs(u) < 1e-4:
        return 1.0 - u * u / 6.0, -u / 3.0
    s, c = math.sin(u), math.cos(u)
    return s / u, (u * c - s) / (u * u)


class OdometryEKF:
    """EKF dead reckoning; call `step` once per frame with whatever measurements arrived."""

    def __init__(self, speed_std: float = 0.05, yaw_rate_std: float = 0.005,
                 gps_std: float = 10.0, accel_std: float = 1.0, yaw_accel_std: float = 0.5,
                 slip_std: float = 0.02, bias_std: float = 0.01,
                 bias_walk_std: float = 1e-4) -> None:
        stds = (speed_std, yaw_rate_std, gps_std, accel_std, yaw_accel_std, slip_std, bias_std,
                bias_walk_std)
        if not all(s > 0 for s in stds):
            raise ValueError(f"noise levels must be positive, got {stds}")
        self.speed_var = speed_std ** 2
        self.yaw_rate_var = yaw_rate_std ** 2
        self.gps_var = gps_std ** 2
        self.accel_var = accel_std ** 2
        self.yaw_accel_var = yaw_accel_std ** 2
        self.slip_var = slip_std ** 2  # pose noise per metre of travel the model does not explain
        self.bias_var = bias_std ** 2
        self.bias_walk_var = bias_walk_std ** 2
        self.reset()

    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, pose_std: float = 1e-3,
              speed_std: float = 10.0) -> None:
        """Start again at a known pose with unknown speed and yaw rate; d restarts at 0."""
        self.state = np.array([x, y, yaw, 0.0, 0.0, 0.0])
        self.cov = np.diag([pose_std ** 2, pose_std ** 2, pose_std ** 2, speed_std ** 2, 1.0,
                            self.bias_var])
        self.t: float | None = None
        self.d = 0.0

    def _predict(self, dt: float) -> None:
        x, y, yaw, v, w, b = self.state
        s, phi = v * dt, w * dt
        sinc, dsinc = _sinc_and_derivative(phi / 2.0)
        mid = yaw + phi / 2.0
        c, n = math.cos(mid), math.sin(mid)
        dx, dy = s * c * sinc, s * n * sinc
        jac = np.eye(6)
        jac[0, 2], jac[1, 2] = -dy, dx
        jac[0, 3], jac[1, 3] = dt * c * sinc, dt * n * sinc
        # d(mid)/dw = dt/2 and d(sinc(phi/2))/dw = dsinc dt/2
        jac[0, 4] = s * (-n * sinc + c * dsinc) * dt / 2.0
        jac[1, 4] = s * (c * sinc + n * dsinc) * dt / 2.0
        jac[2, 4] = dt
        q = np.diag([self.slip_var * abs(s), self.slip_var * abs(s), 0.0,
                     self.accel_var * dt, self.yaw_accel_var * dt, self.bias_walk_var * dt])
        self.state = np.array([x + dx, y + dy, yaw + phi, v, w, b])
        self.cov = jac @ self.cov @ jac.T + q
        self.d += abs(s)

    def _update(self, z: np.ndarray, h: np.ndarray, var: float) -> None:
        innovation = z - h @ self.state
        s = h @ self.cov @ h.T + var * np.eye(len(z))
        gain = self.cov @ h.T @ np.linalg.inv(s)
        self.state = self.state + gain @ innovation
        # Joseph form keeps the covariance symmetric and positive under rounding
        a = np.eye(6) - gain @ h
        self.cov = a @ self.cov @ a.T + var * gain @ gain.T

    def step(self, t: float, speed: float | None = None, yaw_rate: float | None = None,
             gps_xy: tuple[float, float] | None = None) -> OdometryEstimate:
        """Advance to time t and fuse the given measurements (None: not measured this frame)."""
        given = [m for m in (speed, yaw_rate) if m is not None] + list(gps_xy or ())
        if not math.isfinite(t) or not all(math.isfinite(m) for m in given):
            raise ValueError(f"non-finite time or measurement at t={t}")
        if self.t is not None:
            if t < self.t:
                raise ValueError(f"time went back: {t} after {self.t}")
            self._predict(t - self.t)
        self.t = t
        if speed is not None:
            self._update(np.array([speed]), _H_SPEED, self.speed_var)
        if yaw_rate is not None:
            self._update(np.array([yaw_rate]), _H_GYRO, self.yaw_rate_var)
        if gps_xy is not None:
            self._update(np.asarray(gps_xy, dtype=float), _H_GPS, self.gps_var)
        return self.estimate()

    def estimate(self) -> OdometryEstimate:
        """The filter's output as of its last step (t NaN before the first)."""
        x, y, yaw, v, w, _ = self.state
        return OdometryEstimate(math.nan if self.t is None else self.t, self.d, x, y, yaw, v, w)
