"""How stale a past prediction is by the time the car gets there, per lookahead.

Fusion (`deploy.fusion`, Algorithm 1) commands at distance d a mix of the x_k made k lookahead
spacings back, each weighted by the variance the head gave when it made it. Whether that is
sound depends on two things measured here, per lookahead k, from a trace of frames (distance d_i,
the K predictions and their variances, the curvature the car then drove):

  error      e_k = x_k(d_i) - kappa(d_i + k spacing): x_k made at d_i against the curvature driven
             where it aimed (kappa interpolated in distance); its mean square (MSE) grows with k
             as the car's own corrections and turn-ins are not yet in a prediction made earlier;
  turn       whether the car turned on the way: its heading change over those k spacings (the
             integral of kappa over distance) against `turn_curvature` times the distance (for
             k = 0, |kappa(d_i)| against it); the MSE on straight road and in turns apart;
  variance   the mean variance the head gave x_k, beside its MSE: a variance that tracks the
             error grows with k as the MSE does; reliability bins (the pairs of one k split, by
             rank of predicted variance, into `bins` equal parts) show whether a larger variance
             means a larger error.

`process_noise` turns the tables into the process noise q (curvature variance per metre) that
`deploy.fusion`'s "evidential-aged" adds to a prediction per metre since it was made: the
least-squares slope, over k, of the MSE minus the mean variance against the distance k spacing,
i.e. the growth of the squared error that the variance does not account for.

Frames pair only within a segment (`segment` ids: an episode, the stretch between two safety
driver takeovers), whose distances must not decrease. `python -m lidarnav.eval.staleness
RESULTS.json [KEY]` prints the tables for the policies' episodes of `lidarnav drive --json`
results (their traces hold all K predictions and variances per frame, `predictions` and
`variances`), the target being the trace column KEY (default "curvature", the command the car
drove).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_TURN_CURVATURE = 0.01  # 1/m: a mean curvature of a 100 m radius or tighter counts as a turn


@dataclass(frozen=True)
class Bin:
    """One reliability bin: the pairs of one lookahead with the n next larger predicted variances."""

    n: int
    mean_variance: float
    mse: float


@dataclass(frozen=True)
class Lookahead:
    """The staleness of x_k: pairs n, their MSE (and of those in straight road and in turns, NaN
    where none), mean predicted variance, mean |heading change| (rad) over the k spacings, and
    the reliability bins by predicted variance."""

    k: int
    distance_m: float
    n: int
    mse: float
    mean_variance: float
    n_turn: int
    mse_straight: float
    mse_turn: float
    mean_abs_heading: float
    bins: tuple[Bin, ...]


def _mean(a: np.ndarray) -> float:
    return float(a.mean()) if len(a) else math.nan


def staleness(distance, prediction, variance, target, spacing: float = 1.0, segment=None, bins: int = 5,
              turn_curvature: float = DEFAULT_TURN_CURVATURE) -> list[Lookahead]:
    """The per-lookahead tables of one trace (module docstring).

    distance (N,) m; prediction and variance (N, K), x_k aiming k spacings ahead; target (N,) the
    curvature driven at each frame's distance; segment (N,) ids (default: all one), pairs never
    crossing from one to another. Frames with a non-finite prediction or variance (a deterministic
    head) give no pairs.
    """
    d = np.asarray(distance, dtype=np.float64)
    x = np.asarray(prediction, dtype=np.float64)
    v = np.asarray(variance, dtype=np.float64)
    kappa = np.asarray(target, dtype=np.float64)
    seg = np.zeros(len(d), dtype=np.int64) if segment is None else np.asarray(segment)
    if x.ndim != 2 or v.shape != x.shape or not d.shape == kappa.shape == seg.shape == (len(x),):
        raise ValueError(f"need distance, target and segment (N,) and prediction, variance (N, K); got "
                         f"{d.shape}, {kappa.shape}, {seg.shape}, {x.shape}, {v.shape}")
    if not spacing > 0 or bins < 1:
        raise ValueError(f"need spacing > 0 and bins >= 1, got {spacing}, {bins}")
    if not (np.isfinite(d).all() and np.isfinite(kappa).all()):
        raise ValueError("non-finite distance or target")
    lookaheads = x.shape[1]
    err, var, turned, rate = ([[] for _ in range(lookaheads)] for _ in range(4))
    for s in np.unique(seg):
        idx = np.flatnonzero(seg == s)
        ds, ks = d[idx], kappa[idx]
        if (np.diff(ds) < 0).any():
            raise ValueError(f"distance decreases within segment {s}")
        heading = np.concatenate([[0.0], np.cumsum(np.diff(ds) * (ks[1:] + ks[:-1]) / 2.0)])  # integral of kappa
        for k in range(lookaheads):
            aim = ds + k * spacing
            ok = (aim <= ds[-1] + 1e-9) & np.isfinite(x[idx, k]) & np.isfinite(v[idx, k])
            err[k].append(x[idx, k][ok] - np.interp(aim[ok], ds, ks))
            var[k].append(v[idx, k][ok])
            turned[k].append(np.abs(np.interp(aim[ok], ds, heading) - heading[ok]))
            rate[k].append(turned[k][-1] / (k * spacing) if k else np.abs(ks[ok]))
    tables = []
    for k in range(lookaheads):
        e, vk, tk, rk = (np.concatenate(a) for a in (err[k], var[k], turned[k], rate[k]))
        sq, is_turn = e * e, rk >= turn_curvature
        parts = [p for p in np.array_split(np.argsort(vk, kind="stable"), bins) if len(p)]
        tables.append(Lookahead(
            k, k * spacing, len(e), _mean(sq), _mean(vk), int(is_turn.sum()), _mean(sq[~is_turn]), _mean(sq[is_turn]),
            _mean(tk), tuple(Bin(len(p), float(vk[p].mean()), float(sq[p].mean())) for p in parts)))
    return tables


def process_noise(tables: list[Lookahead]) -> float:
    """q, curvature variance per metre: the least-squares slope of MSE - mean variance against
    the distance k spacing, over the lookaheads with pairs (module docstring)."""
    rows = [(t.distance_m, t.mse - t.mean_variance) for t in tables if t.n]
    if len(rows) < 2:
        raise ValueError("need pairs at two lookaheads or more to fit a slope")
    dist, excess = np.array(rows).T
    return float(np.polyfit(dist, excess, 1)[0])


def format_tables(tables: list[Lookahead]) -> str:
    """The per-k table and the reliability bins as markdown."""
    lines = ["| k | m | pairs | MSE | mean Var | MSE / Var | MSE straight | turns | MSE turn "
             "| mean abs heading change (deg) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for t in tables:
        ratio = t.mse / t.mean_variance if t.mean_variance > 0 else math.nan
        lines.append(f"| {t.k} | {t.distance_m:g} | {t.n} | {t.mse:.3g} | {t.mean_variance:.3g} | {ratio:.3g} | "
                     f"{t.mse_straight:.3g} | {t.n_turn} | {t.mse_turn:.3g} | {math.degrees(t.mean_abs_heading):.2f} |")
    lines += ["", "reliability, per k: (mean Var, MSE) per bin of predicted variance, smallest first", ""]
    for t in tables:
        lines.append(f"k={t.k}: " + "  ".join(f"({b.mean_variance:.2g}, {b.mse:.2g})" for b in t.bins))
    return "\n".join(lines)


def traces(results: dict, key: str = "curvature", spacing: float = 1.0, **kwargs) -> list[Lookahead]:
    """The tables over all episodes of `lidarnav drive --json` results, from their traces' (N, K)
    `predictions` and `variances` (every lookahead), the target the trace column `key`; one
    segment per episode and takeover (the safety driver moves the car)."""
    columns = {name: [] for name in ("distance", "prediction", "variance", "target", "segment")}
    for i, rec in enumerate(results["results"]):
        trace = rec["trace"]
        prediction = np.asarray(trace.get("predictions", trace["prediction"]), dtype=np.float64)
        if prediction.ndim != 2 or prediction.shape[1] == 0:
            continue  # x_0 only (or the expert's): nothing to pair across lookaheads
        if key not in trace:
            raise ValueError(f"the traces have no column {key!r}; they have {sorted(trace)}")
        takeovers = np.sort([iv[0] for iv in rec["interventions"]])
        columns["distance"].append(np.asarray(trace["distance"], dtype=np.float64))
        columns["prediction"].append(prediction)
        columns["variance"].append(np.asarray(trace.get("variances", trace["variance"]), dtype=np.float64))
        columns["target"].append(np.asarray(trace[key], dtype=np.float64))
        columns["segment"].append(i * 10_000 + np.searchsorted(takeovers, trace["t"], side="right"))
    if not columns["distance"]:
        raise ValueError("no episode's trace holds all K predictions per frame (results of a policy "
                         "driven by lidarnav drive do; the reference's do not)")
    merged = {name: np.concatenate(parts) for name, parts in columns.items()}
    return staleness(merged["distance"], merged["prediction"], merged["variance"], merged["target"],
                     spacing, merged["segment"], **kwargs)


def main(argv: list[str]) -> int:
    if len(argv) not in (1, 2):
        print("usage: python -m lidarnav.eval.staleness RESULTS.json [TARGET_KEY]", file=sys.stderr)
        return 2
    try:
        tables = traces(json.loads(Path(argv[0]).read_text()), *argv[1:])
    except ValueError as e:
        print(f"staleness: {e}", file=sys.stderr)
        return 1
    print(format_tables(tables))
    print(f"\nprocess noise q = {process_noise(tables):.3g} (1/m)^2 per m")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
