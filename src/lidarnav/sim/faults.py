"""LiDAR failures for closed-loop evaluation, injected by travelled distance.

Each time the car passes another `every_m` metres, a failure of one of `kinds` (drawn from the
seeded generator) takes over the next `frames` scans:
  blackout  no returns at all;
  frozen    the last scan before the failure, repeated (a stalled driver or network link);
  noise     ranges perturbed along their rays plus spurious returns;
  sector    no returns within one azimuth sector (a blocked window), in place for the whole failure.
What a single corrupted scan looks like is defined once, in lidarnav.data.faults, so training-time
validation and the closed loop corrupt scans the same way.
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
