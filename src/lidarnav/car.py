"""The car's physical limits, in one place for the simulator's car and the runtime that drives one.

`sim.vehicle.VehicleParams` takes its limits from here (the simulated car cannot do more), and
`deploy.runtime.Runtime` judges its inputs by them (a wheel speed or yaw rate the car cannot
reach is a bad reading) and keeps its command within them. It lies below both, which may not
import each other (tests/test_layering.py).
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass


@dataclass(frozen=True)
class CarLimits:
    """What the car can do (SI units): speed (m/s, either way), path curvature (1/m, the steering
    lock) and longitudinal acceleration and deceleration (m/s^2, what its speed controller asks
    of it)."""

    max_speed: float = 60.0  # about 216 km/h, the top speed of a mid-size car like KITTI's VW Passat
    max_curvature: float = 0.2  # a 5 m turning radius
    max_accel: float = 2.0
    max_decel: float = 4.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) and v > 0 for v in astuple(self)):
            raise ValueError(f"car limits must be finite and positive: {self}")

    @property
    def max_speed_change(self) -> float:
        """The fastest the speed changes either way (m/s^2)."""
        return max(self.max_accel, self.max_decel)

    def max_yaw_rate(self, speed: float) -> float:
        """The largest yaw rate (rad/s) at a speed (m/s): the steering lock driven at that speed."""
        return self.max_curvature * abs(speed)
