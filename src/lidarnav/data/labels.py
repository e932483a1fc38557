"""Control labels from the logged IMU/OXTS: curvature now and at k metres ahead.

The control is the curvature y = wz / vf (1/m): yaw rate over forward speed. The label of a frame
is y_k for k = 0..K-1, the curvature the car drove k * spacing metres further on, found by linear
interpolation over travelled distance (trapezoid rule on the forward speed over the timestamps).
Frames slower than `min_speed` are removed (wz / vf is meaningless near standstill), and so are
frames too near the end of the drive to have the full lookahead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidarnav.data.drive import MANEUVERS


@dataclass(frozen=True)
class LabelConfig:
    """Lookahead K and spacing (m), and the speed (m/s) under which frames are removed."""

    k: int = 10
    spacing: float = 1.0
    min_speed: float = 1.0

    def __post_init__(self) -> None:
        if self.k < 1 or self.spacing <= 0 or self.min_speed <= 0:
            raise ValueError(f"LabelConfig needs k >= 1, spacing > 0, min_speed > 0: {self}")

    @property
    def offsets(self) -> np.ndarray:
        """Lookahead distances [K] in metres."""
        return np.arange(self.k) * self.spacing


@dataclass(frozen=True)
class Labels:
    """Labels of the frames that have them: frame index [M], travelled distance [M] (m), y [M, K] (1/m)."""

    frames: np.ndarray
    distance: np.ndarray
    y: np.ndarray


def curvature(wz: np.ndarray, vf: np.ndarray) -> np.ndarray:
    """Curvature (1/m) = yaw rate (rad/s) / forward speed (m/s)."""
    return np.asarray(wz, dtype=np.float64) / np.asarray(vf, dtype=np.float64)


def travelled_distance(timestamps: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Distance (m) from the first sample, by the trapezoid rule on speed over time."""
    t = np.asarray(timestamps, dtype=np.float64)
    v = np.asarray(speed, dtype=np.float64)
    if t.shape != v.shape or t.ndim != 1:
        raise ValueError(f"timestamps and speed must be equal 1-D arrays, got {t.shape} and {v.shape}")
    if np.any(np.diff(t) <= 0):
        raise ValueError("timestamps must increase strictly")
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])


def lookahead_labels(
    timestamps: np.ndarray, wz: np.ndarray, vf: np.ndarray, config: LabelConfig = LabelConfig()
) -> Labels:
    """Per-frame lookahead curvature labels; see the module docstring.

    Frames whose wz, vf or time is not finite (bad OXTS lines) are dropped first; the distance
    runs on over them. Returns only the frames that have a full lookahead.
    """
    t, wz, vf = (np.asarray(a, dtype=np.float64) for a in (timestamps, wz, vf))
    if not t.shape == wz.shape == vf.shape:
        raise ValueError(f"timestamps, wz and vf differ in shape: {t.shape}, {wz.shape}, {vf.shape}")
    good = np.flatnonzero(np.isfinite(t) & np.isfinite(wz) & np.isfinite(vf))
    if len(good) < 2:
        return Labels(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, config.k)))
    distance = travelled_distance(t[good], np.abs(vf[good]))
    fast = vf[good] >= config.min_speed
    frames, d = good[fast], distance[fast]
    y_now = curvature(wz[frames], vf[frames])
    ahead = d[:, None] + config.offsets[None, :]
    keep = ahead[:, -1] <= (d[-1] if len(d) else -np.inf)
    # d is strictly increasing over moving frames, as np.interp needs.
    y = np.interp(ahead[keep], d, y_now) if keep.any() else np.zeros((0, config.k))
    return Labels(frames[keep], d[keep], y.reshape(-1, config.k))


def derive_maneuvers(y: np.ndarray, turn_curvature: float = 1.0 / 30.0) -> np.ndarray:
    """Maneuver codes (indices into drive.MANEUVERS) for drives without maneuvers.txt.

    A frame is a turn when any lookahead label bends more than `turn_curvature` (default a
    30 m radius, sharper than any lane-keeping curve of a town street), else lane-stable.
    Junk cannot be told from the IMU; only a drive's own labels mark it.
    """
    turn = np.abs(np.asarray(y)).max(axis=1) > turn_curvature if len(y) else np.zeros(0, bool)
    return np.where(turn, MANEUVERS.index("turn"), MANEUVERS.index("lane_stable")).astype(np.int8)
