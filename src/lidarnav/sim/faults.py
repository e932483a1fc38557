"""LiDAR and odometry failures for closed-loop evaluation, injected by travelled distance.

Each time the car passes another `every_m` metres, a failure of one of `kinds` (drawn from the
seeded generator) takes over the next `frames` scans:
  blackout  no returns at all;
  frozen    the last scan before the failure, repeated (a stalled driver or network link);
  noise     ranges perturbed along their rays plus spurious returns;
  sector    no returns within one azimuth sector (a blocked window), in place for the whole failure.
What a single corrupted scan looks like is defined once, in lidarnav.data.faults, so training-time
validation and the closed loop corrupt scans the same way.

Odometry failures (`OdometryFaultInjector`) work the same way on the wheel speed and the time
stamp of each frame, half a spacing apart from the LiDAR's so that the two do not coincide:
  dropout   no wheel speed (a dropped message);
  clock     the time stamp reads `clock_step_s` early (a clock step back, or a replayed stamp);
  spike     the wheel speed reads `spike_factor` times what it is (a corrupted message).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lidarnav.data.faults import ScanFaultConfig, corrupt_scan

FAULT_KINDS = ("blackout", "frozen", "noise", "sector")


@dataclass(frozen=True)
class FaultConfig:
    """Which failures, how often (m) and for how long (frames), and how strong (`scan`).

    `kinds` is a set: it is kept in FAULT_KINDS order (the failures are drawn by index), so equal
    sets give the same failures and the same scenario tag.
    """

    kinds: tuple[str, ...] = FAULT_KINDS
    every_m: float = 50.0
    frames: int = 5
    scan: ScanFaultConfig = ScanFaultConfig()

    def __post_init__(self) -> None:
        unknown = set(self.kinds) - set(FAULT_KINDS)
        if not self.kinds or unknown:
            raise ValueError(f"fault kinds must be a non-empty subset of {FAULT_KINDS}, got {self.kinds}")
        object.__setattr__(self, "kinds", tuple(k for k in FAULT_KINDS if k in self.kinds))
        if not self.every_m > 0 or self.frames < 1:
            raise ValueError(f"invalid fault configuration: {self}")


class FaultInjector:
    """Applies the configured failures to a stream of scans; `apply(scan, d)` once per frame."""

    def __init__(self, config: FaultConfig = FaultConfig(), seed: int = 0) -> None:
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Start a new drive: no failure active, the next one at `every_m` metres."""
        self._next_m = self.config.every_m
        self._left = 0
        self._kind: str | None = None
        self._sector = 0.0
        self._last_clean = np.zeros((0, 4), np.float32)

    def apply(self, scan: np.ndarray, d: float) -> tuple[np.ndarray, str | None]:
        """The scan the car sees at travelled distance d (m), and the active failure (or None)."""
        scan = np.asarray(scan, dtype=np.float32)
        if scan.ndim != 2 or scan.shape[1] != 4:
            raise ValueError(f"a scan is [N, 4] (x y z reflectance), got shape {scan.shape}")
        if not math.isfinite(d):
            raise ValueError("travelled distance must be finite")
        if self._left == 0 and d >= self._next_m:
            cfg = self.config
            self._kind = cfg.kinds[int(self.rng.integers(len(cfg.kinds)))]
            self._sector = float(self.rng.uniform(-math.pi, math.pi))
            self._left = cfg.frames
            self._next_m += cfg.every_m * (math.floor((d - self._next_m) / cfg.every_m) + 1)
        if self._left == 0:
            self._last_clean = scan
            return scan, None
        self._left -= 1
        return self._corrupt(scan), self._kind

    def _corrupt(self, scan: np.ndarray) -> np.ndarray:
        if self._kind == "frozen":
            return self._last_clean.copy()
        return corrupt_scan(scan, self._kind, self.rng, self.config.scan, sector_centre=self._sector)


ODOMETRY_FAULT_KINDS = ("dropout", "clock", "spike")


@dataclass(frozen=True)
class OdometryFaultConfig:
    """Which odometry failures, how often (m, the first at `every_m` / 2) and for how long
    (frames), and how strong: the clock's step back (s) and the spike's factor."""

    kinds: tuple[str, ...] = ODOMETRY_FAULT_KINDS
    every_m: float = 50.0
    frames: int = 5
    clock_step_s: float = 1.0
    spike_factor: float = 10.0

    def __post_init__(self) -> None:
        unknown = set(self.kinds) - set(ODOMETRY_FAULT_KINDS)
        if not self.kinds or unknown:
            raise ValueError(f"odometry fault kinds must be a non-empty subset of {ODOMETRY_FAULT_KINDS}, "
                             f"got {self.kinds}")
        object.__setattr__(self, "kinds", tuple(k for k in ODOMETRY_FAULT_KINDS if k in self.kinds))
        if not (self.every_m > 0 and self.frames >= 1 and self.clock_step_s > 0 and self.spike_factor > 1):
            raise ValueError(f"invalid odometry fault configuration: {self}")


class OdometryFaultInjector:
    """Applies the configured odometry failures to a stream of readings; `apply(t, speed, d)` once per frame."""

    def __init__(self, config: OdometryFaultConfig = OdometryFaultConfig(), seed: int = 0) -> None:
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Start a new drive: no failure active, the first at half a spacing."""
        self._next_m = self.config.every_m / 2.0
        self._left = 0
        self._kind: str | None = None

    def apply(self, t: float, speed: float, d: float) -> tuple[float, float | None, str | None]:
        """The time stamp and wheel speed (None: not received) the car's odometry gives at
        travelled distance d (m), and the active failure (or None)."""
        if not math.isfinite(d):
            raise ValueError("travelled distance must be finite")
        if self._left == 0 and d >= self._next_m:
            cfg = self.config
            self._kind = cfg.kinds[int(self.rng.integers(len(cfg.kinds)))]
            self._left = cfg.frames
            self._next_m += cfg.every_m * (math.floor((d - self._next_m) / cfg.every_m) + 1)
        if self._left == 0:
            return t, speed, None
        self._left -= 1
        if self._kind == "dropout":
            return t, None, self._kind
        if self._kind == "clock":
            return t - self.config.clock_step_s, speed, self._kind
        return t, speed * self.config.spike_factor, self._kind
