"""LiDAR failures applied to a single scan: what a corrupted frame looks like, whoever injects it.

Stateless kinds only (one scan in, one scan out), so that training-time validation and the
closed-loop simulator corrupt scans the same way:
  blackout  no returns at all;
  noise     every range perturbed by `noise_std` m along its ray, plus spurious returns
            (`clutter` times as many as real points) scattered within `clutter_range` m;
  sector    no returns within one azimuth sector of `sector_deg` degrees (a blocked window).
A frozen sensor (the last scan repeated) needs the stream's history and so is not here: a single
repeated scan is a clean-looking frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SCAN_FAULT_KINDS = ("blackout", "noise", "sector")


@dataclass(frozen=True)
class ScanFaultConfig:
    """Strengths of the single-scan failures."""

    noise_std: float = 0.5
    clutter: float = 0.2
    clutter_range: float = 30.0
    sector_deg: float = 90.0

    def __post_init__(self) -> None:
        if self.noise_std < 0 or self.clutter < 0 or not self.clutter_range > 0 or not 0 < self.sector_deg <= 360:
            raise ValueError(f"invalid scan fault configuration: {self}")


def corrupt_scan(scan: np.ndarray, kind: str, rng: np.random.Generator,
                 config: ScanFaultConfig = ScanFaultConfig(), sector_centre: float | None = None) -> np.ndarray:
    """The scan [N, 4] (x y z reflectance, sensor frame) as a `kind` failure shows it; float32.

    The noise is drawn from `rng`, and so is the sector's direction (rad) unless `sector_centre`
    holds it (a blocked window stays put over the frames of one failure).
    """
    scan = np.asarray(scan, dtype=np.float32)
    if scan.ndim != 2 or scan.shape[1] != 4:
        raise ValueError(f"a scan is [N, 4] (x y z reflectance), got shape {scan.shape}")
    if kind not in SCAN_FAULT_KINDS:
        raise ValueError(f"scan fault kind must be one of {SCAN_FAULT_KINDS}, got {kind!r}")
    if kind == "blackout":
        return np.zeros((0, 4), np.float32)
    if kind == "sector":
        centre = rng.uniform(-math.pi, math.pi) if sector_centre is None else sector_centre
        az = np.arctan2(scan[:, 1], scan[:, 0])
        off = np.abs(np.remainder(az - centre + math.pi, 2 * math.pi) - math.pi)
        return scan[off > math.radians(config.sector_deg) / 2]
    ranges = np.linalg.norm(scan[:, :3], axis=1, keepdims=True)
    rays = scan[:, :3] / np.maximum(ranges, 1e-6)
    noisy = scan.copy()
    noisy[:, :3] += rays * rng.normal(0.0, config.noise_std, (len(scan), 1))
    n = int(round(config.clutter * len(scan)))
    r = config.clutter_range * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(-math.pi, math.pi, n)
    spurious = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.7, 2.0, n),
                         rng.uniform(0.0, 1.0, n)], axis=1).astype(np.float32)
    return np.vstack([noisy, spurious])
