"""The car's own sensors as a real car logs them: an OXTS-like INS, a coarse GPS, wheel odometry.

Downstream code sees only these readings (the drive log's OXTS packets, the runtime's odometry and
GPS), never the simulator's state, so the control labels wz / vf carry realistic IMU noise and
bias. The packets follow KITTI's 30 OXTS fields (`lidarnav.data.drive.OXTS_FIELDS`): the
position is the coarse GPS fix (lat/lon through the world's `LocalProjection`), the attitude,
velocities, accelerations (specific force, gravity included, as an IMU measures) and angular
rates come from the vehicle state with white noise, and the gyro has a slowly walking bias.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lidarnav.data.drive import OXTS_DTYPE
from lidarnav.data.osm import LocalProjection
from lidarnav.sim.vehicle import VehicleState

GRAVITY = 9.81
# Stationary 1-sigma error (m per axis) of the coarse GPS: a consumer GNSS receiver's few metres,
# the map position noise the paper's augmentation models (N(0, 3 m)).
GPS_SIGMA_M = 3.0


class CoarseGps:
    """A consumer GPS whose error wanders slowly: an Ornstein-Uhlenbeck process per axis.

    The error has stationary standard deviation `sigma` (m) per axis and correlation time `tau`
    (s), is held inside a disc of radius `max_error` (m; the paper's +-30 m), and each fix adds
    white `jitter` (m). sigma = jitter = 0 gives an exact fix.
    """

    def __init__(self, rng: np.random.Generator, sigma: float = GPS_SIGMA_M, tau: float = 60.0,
                 max_error: float = 30.0, jitter: float = 0.3) -> None:
        if sigma < 0 or tau <= 0 or max_error < 0 or jitter < 0:
            raise ValueError("GPS noise parameters must be non-negative (tau positive)")
        self.rng, self.sigma, self.tau, self.max_error, self.jitter = rng, sigma, tau, max_error, jitter
        self.error = self._clip(rng.normal(0.0, sigma, 2))
        self._t: float | None = None

    @property
    def accuracy(self) -> float:
        """Nominal horizontal 1-sigma accuracy (m), as a receiver reports it."""
        return math.hypot(self.sigma, self.jitter) or 0.02

    def _clip(self, e: np.ndarray) -> np.ndarray:
        r = float(np.hypot(*e))
        return e * (self.max_error / r) if r > self.max_error else e

    def fix(self, x: float, y: float, t: float) -> np.ndarray:
        """The GPS position (m) at time t of a car truly at (x, y)."""
        if self._t is not None:
            if t < self._t:
                raise ValueError(f"GPS time went back: {t} after {self._t}")
            keep = math.exp(-(t - self._t) / self.tau)  # exact OU transition over the gap
            step = self.sigma * math.sqrt(1.0 - keep * keep)
            self.error = self._clip(keep * self.error + self.rng.normal(0.0, step, 2))
        self._t = t
        return np.array([x, y]) + self.error + self.rng.normal(0.0, self.jitter, 2)


class WheelOdometry:
    """Wheel-speed sensor: a per-car scale error (tyre radius) and white noise, never negative."""

    def __init__(self, rng: np.random.Generator, scale_std: float = 0.005, noise_std: float = 0.03) -> None:
        self.rng = rng
        self.scale = 1.0 + rng.normal(0.0, scale_std)
        self.noise_std = noise_std

    def measure(self, speed: float) -> float:
        return max(0.0, speed * self.scale + self.rng.normal(0.0, self.noise_std))


@dataclass(frozen=True)
class ImuNoise:
    """White-noise standard deviations per packet, and the gyro bias (rad/s) and its walk."""

    gyro_std: float = 0.003
    gyro_bias_std: float = 0.002
    gyro_bias_walk: float = 1e-4  # rad/s per sqrt(s)
    accel_std: float = 0.05
    velocity_std: float = 0.02
    attitude_std: float = 0.002


class OxtsSensor:
    """Makes one OXTS packet (a numpy record of OXTS_DTYPE) per frame from the vehicle state."""

    def __init__(self, projection: LocalProjection, rng: np.random.Generator,
                 gps: CoarseGps | None = None, noise: ImuNoise = ImuNoise(),
                 altitude: float = 0.0) -> None:
        self.projection, self.rng, self.noise, self.altitude = projection, rng, noise, altitude
        self.gps = gps if gps is not None else CoarseGps(rng)
        self.gyro_bias = rng.normal(0.0, noise.gyro_bias_std, 3)
        self._t: float | None = None

    def packet(self, state: VehicleState, z: float = 0.0, roll: float = 0.0,
               pitch: float = 0.0) -> np.void:
        """The packet at state.t; z, roll and pitch (KITTI signs: roll left side up, pitch front
        down) come from the ground under the car, which the planar vehicle model does not know."""
        values = (state.x, state.y, state.yaw, state.speed, state.curvature, state.accel, z, roll, pitch)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"non-finite vehicle state {state}")
        n, rng = self.noise, self.rng
        if self._t is not None:
            self.gyro_bias += rng.normal(0.0, n.gyro_bias_walk * math.sqrt(max(state.t - self._t, 0.0)), 3)
        self._t = state.t
        gx, gy = self.gps.fix(state.x, state.y, state.t)
        lat, lon = self.projection.to_latlon(gx, gy)
        v, yaw = state.speed, state.yaw
        lateral = v * v * state.curvature  # centripetal acceleration to the left
        att = rng.normal(0.0, n.attitude_std, 3)
        vel = rng.normal(0.0, n.velocity_std, 5)
        acc = rng.normal(0.0, n.accel_std, 3)
        gyro = rng.normal(0.0, n.gyro_std, 3) + self.gyro_bias
        wz = state.yaw_rate + gyro[2]
        rec = np.zeros((), dtype=OXTS_DTYPE)
        for name, value in (
            ("lat", lat), ("lon", lon), ("alt", self.altitude + z + rng.normal(0.0, self.gps.accuracy)),
            ("roll", roll + att[0]), ("pitch", pitch + att[1]),
            ("yaw", math.remainder(yaw + att[2], 2.0 * math.pi)),
            ("vn", v * math.sin(yaw) + vel[0]), ("ve", v * math.cos(yaw) + vel[1]),
            ("vf", v + vel[2]), ("vl", vel[3]), ("vu", vel[4]),
            # specific force: gravity appears as +g up; pitch (front down) and roll (left up)
            # tilt it into the forward and leftward axes
            ("ax", state.accel - GRAVITY * math.sin(pitch) + acc[0]),
            ("ay", lateral + GRAVITY * math.sin(roll) + acc[1]),
            ("az", GRAVITY * math.cos(pitch) * math.cos(roll) + acc[2]),
            ("af", state.accel + acc[0]), ("al", lateral + acc[1]), ("au", GRAVITY + acc[2]),
            ("wx", gyro[0]), ("wy", gyro[1]), ("wz", wz),
            ("wf", gyro[0]), ("wl", gyro[1]), ("wu", wz),
            ("posacc", self.gps.accuracy), ("velacc", n.velocity_std), ("navstat", 4.0),
            ("numsats", 9.0), ("posmode", 4.0), ("velmode", 4.0), ("orimode", 4.0),
        ):
            rec[name] = value
        return rec[()]
