"""The simulated car: a kinematic bicycle model commanded by curvature and speed.

The front-wheel angle delta gives the path curvature kappa = tan(delta) / wheelbase. A command
takes effect after `latency_frames` frames (actuation latency); the wheel angle then moves
towards it no faster than `max_steer_rate`, and kappa is clipped to +-`max_curvature`. Speed
follows its command (at most `max_speed`) within the acceleration limits. The limits are the
car's (`lidarnav.car.CarLimits`), which the deployment runtime judges its sensors by. Each frame
is split into `substeps`; within one the wheel angle and the acceleration are held, so the car
moves along an exact circular arc (exact for constant curvature whatever the step).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from lidarnav.car import CarLimits

_LIMITS = CarLimits()  # the defaults of the limits below


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and actuator limits (SI units; wheel angle in rad, rates per second); `limits`
    gives the car's limits among them as the runtime reads them."""

    wheelbase: float = 2.7
    max_curvature: float = _LIMITS.max_curvature
    max_steer_rate: float = 0.6  # front-wheel rad/s, about 400 deg/s at the steering wheel
    max_accel: float = _LIMITS.max_accel
    max_decel: float = _LIMITS.max_decel
    dt: float = 0.1  # one frame, the LiDAR's 10 Hz
    latency_frames: int = 1
    substeps: int = 10
    max_speed: float = _LIMITS.max_speed

    def __post_init__(self) -> None:
        positive = (self.wheelbase, self.max_curvature, self.max_steer_rate, self.max_accel,
                    self.max_decel, self.dt, self.max_speed)
        if not all(v > 0 for v in positive) or self.latency_frames < 0 or self.substeps < 1:
            raise ValueError(f"invalid vehicle parameters: {self}")

    @property
    def limits(self) -> CarLimits:
        """The car's speed, curvature and acceleration limits."""
        return CarLimits(self.max_speed, self.max_curvature, self.max_accel, self.max_decel)


@dataclass(frozen=True)
class VehicleState:
    """Pose of the rear-axle centre, x/y east/north (m), yaw (rad, from east, counter-clockwise).

    speed (m/s), curvature being driven (1/m), longitudinal acceleration (m/s^2) of the last
    substep, time t (s) and distance travelled (m).
    """

    x: float
    y: float
    yaw: float
    speed: float
    curvature: float
    accel: float
    t: float
    distance: float

    @property
    def yaw_rate(self) -> float:
        return self.speed * self.curvature


def arc_pose(x: float, y: float, yaw: float, curvature: float, s: float) -> tuple[float, float, float]:
    """Pose after driving arc length s at constant curvature (exact; straight for curvature 0)."""
    phi = curvature * s
    chord = s * np.sinc(phi / (2.0 * math.pi))  # s sin(phi/2) / (phi/2)
    mid = yaw + phi / 2.0
    return x + chord * math.cos(mid), y + chord * math.sin(mid), yaw + phi


class Vehicle:
    """Kinematic bicycle; `step(curvature, speed)` advances one frame and returns the new state."""

    def __init__(self, params: VehicleParams = VehicleParams(), x: float = 0.0, y: float = 0.0,
                 yaw: float = 0.0, speed: float = 0.0, curvature: float = 0.0) -> None:
        self.params = params
        self.state = VehicleState(x, y, yaw, speed, 0.0, 0.0, 0.0, 0.0)
        self.place(x, y, yaw, speed, curvature)

    def place(self, x: float, y: float, yaw: float, speed: float | None = None,
              curvature: float = 0.0) -> VehicleState:
        """Put the car at a pose (start, or the safety driver's reset), wheels at `curvature`.

        Pending commands are replaced by this curvature at the given (or current) speed; time and
        distance run on.
        """
        if not all(math.isfinite(v) for v in (x, y, yaw, curvature)):
            raise ValueError("non-finite pose")
        speed = self.state.speed if speed is None else speed
        kappa = self._clip_curvature(curvature)
        self._delta = math.atan(kappa * self.params.wheelbase)
        self._pending = deque([(kappa, speed)] * self.params.latency_frames)
        self.state = replace(self.state, x=x, y=y, yaw=yaw, speed=max(speed, 0.0),
                             curvature=kappa, accel=0.0)
        return self.state

    def _clip_curvature(self, kappa: float) -> float:
        return max(-self.params.max_curvature, min(self.params.max_curvature, kappa))

    def step(self, curvature: float, speed: float) -> VehicleState:
        """Command a curvature (1/m) and a speed (m/s); advance one frame."""
        if not (math.isfinite(curvature) and math.isfinite(speed)):
            raise ValueError(f"non-finite command ({curvature}, {speed})")
        p = self.params
        self._pending.append((self._clip_curvature(curvature), min(max(speed, 0.0), p.max_speed)))
        kappa_cmd, v_cmd = self._pending.popleft()
        delta_cmd = math.atan(kappa_cmd * p.wheelbase)
        h = p.dt / p.substeps
        s = self.state
        x, y, yaw, v, dist, a, kappa = s.x, s.y, s.yaw, s.speed, s.distance, 0.0, s.curvature
        for _ in range(p.substeps):
            step = p.max_steer_rate * h
            self._delta += max(-step, min(step, delta_cmd - self._delta))
            kappa = math.tan(self._delta) / p.wheelbase
            a = max(-p.max_decel, min(p.max_accel, (v_cmd - v) / h))
            if v + a * h < 0.0:  # stop rather than reverse
                a = -v / h
            ds = v * h + 0.5 * a * h * h
            x, y, yaw = arc_pose(x, y, yaw, kappa, ds)
            v += a * h
            dist += ds
        self.state = VehicleState(x, y, yaw, v, kappa, a, s.t + p.dt, dist)
        return self.state
