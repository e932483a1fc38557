"""Closed-loop metrics: one definition each, used by the closed loop, the drive command and every report.

Conventions: lateral offset in metres from the lane centre (left positive), heading error in
radians (car yaw minus lane heading, wrapped to [-pi, pi]), curvature in 1/m, one sample per frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import numpy as np

MAX_OFFSET = 1.0  # m from the lane centre: the car has left its lane
MAX_HEADING = math.pi / 10  # rad: heading off the lane by more than this
STABLE_OFFSET = 0.5  # m: recovered, as far as the offset goes
STABLE_HEADING = math.radians(5.0)  # rad
STABLE_HOLD = 2.0  # s the stable state must last
RECOVERY_WITHIN = 10.0  # s to become stable
JUNCTION_REACH = 20.0  # m before and after a junction that belong to its passage
TURN_ANGLE = math.radians(30.0)  # a junction passage turning more than this is a left or right
TURN_IN_CURVATURE = 0.05  # 1/m into a turn's direction: the steering has turned in


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [-pi, pi)."""
    w = (np.asarray(a, dtype=float) + math.pi) % (2 * math.pi) - math.pi
    return float(w) if w.ndim == 0 else w


def needs_intervention(offset, heading_error, max_offset: float = MAX_OFFSET,
                       max_heading: float = MAX_HEADING):
    """True where the safety driver takes over: |offset| > max_offset or |heading error| > max_heading."""
    return (np.abs(offset) > max_offset) | (np.abs(wrap_angle(heading_error)) > max_heading)


def interventions_per_km(count: int, distance_m: float) -> float:
    """Interventions per kilometre driven (NaN for no distance)."""
    if count < 0 or distance_m < 0:
        raise ValueError(f"need count >= 0 and distance >= 0, got {count}, {distance_m}")
    return 1000.0 * count / distance_m if distance_m > 0 else math.nan


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """(low, high): the Wilson score interval of the proportion successes / trials at `confidence`
    (two-sided, normal quantile z): (p + z²/2n -+ z sqrt(p (1 - p) / n + z²/4n²)) / (1 + z²/n).
    Within [0, 1], and of nonzero width at 0 / n and n / n too. NaNs for no trials."""
    if not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes} of {trials}")
    _check_confidence(confidence)
    if trials == 0:
        return math.nan, math.nan
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)  # two-sided: 1.96 for 0.95
    n, p = trials, successes / trials
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # the ends are exact at 0 / n and n / n (no rounding just off 0 or 1)
    lo = 0.0 if successes == 0 else max(0.0, (centre - half) / (1 + z * z / n))
    hi = 1.0 if successes == n else min(1.0, (centre + half) / (1 + z * z / n))
    return lo, hi


def bootstrap_rate_interval(counts: Sequence[int], distances_m: Sequence[float], confidence: float = 0.95,
                            resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """(low, high) interventions per km: the percentile bootstrap interval at `confidence` of the
    pooled rate 1000 sum(counts) / sum(distances_m) over episodes (one count and distance in m each).

    Draw: `np.random.default_rng(seed).integers(0, n, (resamples, n))`, one row of episode indices
    (with replacement) per resample; the bounds are np.percentile (linear) of the resamples' rates
    at 50 -+ 50 confidence. Resamples without distance are left out. NaNs without episodes or distance.
    """
    c, d = np.asarray(counts, dtype=float), np.asarray(distances_m, dtype=float)
    if c.shape != d.shape or c.ndim != 1:
        raise ValueError(f"need one count and one distance per episode, got shapes {c.shape}, {d.shape}")
    if (c < 0).any() or (d < 0).any():
        raise ValueError("need counts >= 0 and distances >= 0")
    if resamples < 1:
        raise ValueError(f"need at least one resample, got {resamples}")
    _check_confidence(confidence)
    if c.size == 0 or d.sum() <= 0:
        return math.nan, math.nan
    idx = np.random.default_rng(seed).integers(0, c.size, (resamples, c.size))
    dist = d[idx].sum(axis=1)
    rates = 1000.0 * c[idx].sum(axis=1)[dist > 0] / dist[dist > 0]
    if rates.size == 0:
        return math.nan, math.nan
    lo, hi = np.percentile(rates, [50.0 * (1 - confidence), 50.0 * (1 + confidence)])
    return float(lo), float(hi)


def offset_stats(offset: np.ndarray) -> tuple[float, float]:
    """(mean |offset|, max |offset|) in metres; NaN for no samples."""
    a = np.abs(np.asarray(offset, dtype=float))
    return (float(a.mean()), float(a.max())) if a.size else (math.nan, math.nan)


def curvature_smoothness(curvature: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Root mean square of the frame-to-frame change of the commanded curvature (1/m per frame).

    Lower is smoother. `valid` [N - 1] masks the changes to count (False across an intervention,
    where the safety driver, not the controller, moved the wheel). NaN without any change.
    """
    dk = np.diff(np.asarray(curvature, dtype=float))
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != dk.shape:
            raise ValueError(f"valid must have {dk.shape} entries, got {valid.shape}")
        dk = dk[valid]
    return float(np.sqrt(np.mean(dk ** 2))) if dk.size else math.nan


def is_stable(offset, heading_error, stable_offset: float = STABLE_OFFSET,
              stable_heading: float = STABLE_HEADING):
    """Whether the car is stable: |offset| <= stable_offset (m) and |heading error| <= stable_heading."""
    return (np.abs(offset) <= stable_offset) & (np.abs(wrap_angle(heading_error)) <= stable_heading)


def recovery_time(t: np.ndarray, offset: np.ndarray, heading_error: np.ndarray,
                  stable_offset: float = STABLE_OFFSET, stable_heading: float = STABLE_HEADING,
                  hold: float = STABLE_HOLD) -> float:
    """When (s, from t[0]) the car first became stable and stayed so for `hold` s; NaN if never.

    Stable: |offset| <= stable_offset and |heading error| <= stable_heading. The hold must be
    seen in full in the samples (a stable stretch cut off by the end of the record does not count).
    """
    t = np.asarray(t, dtype=float)
    stable = is_stable(np.asarray(offset, float), np.asarray(heading_error, float), stable_offset, stable_heading)
    start = None
    for ti, ok in zip(t, stable):
        if not ok:
            start = None
            continue
        start = ti if start is None else start
        if ti - start >= hold - 1e-9:
            return float(start - t[0])
    return math.nan


def recovery_success(t: np.ndarray, offset: np.ndarray, heading_error: np.ndarray,
                     intervened: bool, within: float = RECOVERY_WITHIN, **stable) -> bool:
    """A recovery trial succeeds when the car became stable (held `hold` s) within `within` s
    of the start without an intervention. `intervened` says whether the safety driver took over
    during the record (a record ends at its first intervention)."""
    if intervened:
        return False
    return bool(recovery_time(t, offset, heading_error, **stable) <= within)


def maneuver_of(turn: float, turn_angle: float = TURN_ANGLE) -> str:
    """The maneuver of a junction passage turning by `turn` rad (left positive)."""
    return "left" if turn > turn_angle else "right" if turn < -turn_angle else "straight"


def turn_in(s: np.ndarray, curvature: np.ndarray, junction_s: float, turn: float, since: float = -math.inf,
            threshold: float = TURN_IN_CURVATURE, reach: float = JUNCTION_REACH) -> float:
    """Metres before the junction (route position `junction_s`, turning by `turn` rad, left +) at
    which the curvature first reaches `threshold` into the turn, searched from `reach` m before it
    (or from `since`, the previous junction) to `reach` m after; negative past the node, NaN when
    it never does."""
    s, k = np.asarray(s, dtype=float), np.asarray(curvature, dtype=float)
    inside = (s >= max(junction_s - reach, since)) & (s <= junction_s + reach) & (math.copysign(1.0, turn) * k >= threshold)
    hits = np.flatnonzero(inside)
    return float(junction_s - s[hits[0]]) if hits.size else math.nan


def turned(s: np.ndarray, curvature: np.ndarray, start: float, end: float) -> float:
    """The heading (rad, left +) that `curvature` (1/m, at route positions `s`) turns through
    between route positions `start` and `end`: its integral over distance (trapezoid rule over
    the samples in between); NaN where fewer than two samples lie there or any is NaN."""
    s, k = np.asarray(s, dtype=float), np.asarray(curvature, dtype=float)
    inside = (s >= start) & (s <= end)
    return float(np.trapezoid(k[inside], s[inside])) if inside.sum() >= 2 else math.nan


def junction_success(junction_s: Sequence[float], intervention_s: Sequence[float],
                     reach: float = JUNCTION_REACH) -> np.ndarray:
    """Per junction passage (route position s, m): no intervention within `reach` m of it."""
    j = np.asarray(junction_s, dtype=float)[:, None]
    i = np.asarray(intervention_s, dtype=float)[None, :]
    return ~(np.abs(j - i) <= reach).any(axis=1) if i.size else np.ones(len(j), dtype=bool)


def mean_spread(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample standard deviation, n) over the finite values (NaNs when none; std 0 for one)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)
