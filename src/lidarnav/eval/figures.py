"""Summary figures of drive results, the plots a person looks at instead of the tables.

    lane_rates          interventions per km per controller and failure setting, with the 95 %
                        bootstrap intervals of the tables (one bar chart for the lane suite)
    recovery_rates      recovery success per start angle, clockwise and counter-clockwise, per
                        controller, with 95 % Wilson intervals
    intersection_rates  passage success per town and per maneuver, per controller, Wilson intervals
    failure_roc         how well the per-frame variance tells LiDAR-failure frames from the others:
                        the ROC curve and its AUROC per controller (frames of evidential runs)
    calibration         of `lidarnav evaluate`'s figures (open loop, against a log's labels): the
                        reliability diagram and the interval coverage

Each takes the `results` of `lidarnav drive --json`, writes a PNG and returns its path, or None
where the results hold nothing for it. `summary_figures` writes every one that applies.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from lidarnav.eval import metrics
from lidarnav.files import save_figure
from lidarnav.train.validation import auroc


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _bars(ax, labels: list[str], series: dict[str, list[tuple[float, float, float]]], ylabel: str) -> None:
    """Grouped bars: one group per label, one bar per series; each value (value, low, high)."""
    width = 0.8 / max(1, len(series))
    x = np.arange(len(labels))
    for i, (name, values) in enumerate(series.items()):
        v = np.array(values, dtype=np.float64).reshape(-1, 3)
        ax.bar(x + (i - (len(series) - 1) / 2) * width, v[:, 0], width,
               yerr=np.abs(np.vstack([v[:, 0] - v[:, 1], v[:, 2] - v[:, 0]])), capsize=3, label=name)
    ax.set_xticks(x, labels, rotation=20, ha="right")
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)


def _wilson(successes: list[bool]) -> tuple[float, float, float]:
    if not successes:
        return (np.nan, np.nan, np.nan)
    k, n = sum(map(bool, successes)), len(successes)
    return (k / n, *metrics.wilson_interval(k, n))


def lane_rates(results: list[dict], out: Path) -> Path | None:
    groups: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        if r["suite"] == "lane":
            groups[r["failures"]][r["controller"]].append(r)
    if not groups:
        return None
    controllers = sorted({c for by in groups.values() for c in by})
    series = {}
    for failures, by in sorted(groups.items()):
        values = []
        for ctrl in controllers:
            group = by.get(ctrl, [])
            counts = [len(g["interventions"]) for g in group]
            distances = [g["metrics"]["distance_m"] for g in group]
            rate = metrics.interventions_per_km(sum(counts), sum(distances)) if group else np.nan
            lo, hi = metrics.bootstrap_rate_interval(counts, distances) if group else (np.nan, np.nan)
            values.append((rate, lo, hi))
        series[f"failures: {failures}"] = values
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(controllers) + 2), 4))
    _bars(ax, controllers, series, "interventions / km (95 % bootstrap interval)")
    ax.set_title("Lane-stable: interventions per km")
    return save_figure(fig, out)


def recovery_rates(results: list[dict], out: Path) -> Path | None:
    records = [r for r in results if r["suite"] == "recovery"]
    if not records:
        return None
    controllers = sorted({r["controller"] for r in records})
    angles = sorted({r["angle_deg"] for r in records})
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 2.2 * len(angles) + 4), 4), sharey=True)
    for ax, direction in zip(axes, ("cw", "ccw")):
        series = {ctrl: [_wilson([r["recovery"]["success"] for r in records if r["controller"] == ctrl
                                  and r["direction"] == direction and r["angle_deg"] == a]) for a in angles]
                  for ctrl in controllers}
        _bars(ax, [f"{a:g} deg" for a in angles], series, "success rate (95 % Wilson interval)")
        ax.set_title({"cw": "clockwise", "ccw": "counter-clockwise"}[direction])
        ax.set_ylim(0, 1.05)
    fig.suptitle("Recovery from rotated starts")
    return save_figure(fig, out)


def intersection_rates(results: list[dict], out: Path) -> Path | None:
    records = [r for r in results if r["suite"] == "intersections"]
    if not records:
        return None
    controllers = sorted({r["controller"] for r in records})
    towns = sorted({str(r["town"]) for r in records})
    maneuvers = sorted({j["maneuver"] for r in records for j in r["junctions"]})
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(max(10, 1.2 * (len(towns) + len(maneuvers)) + 4), 4), sharey=True)
    for ax, (key, names, title) in zip(axes, (("town", towns, "per town"), ("maneuver", maneuvers, "per maneuver"))):
        series = {ctrl: [_wilson([j["success"] for r in records if r["controller"] == ctrl for j in r["junctions"]
                                  if (str(r["town"]) if key == "town" else j["maneuver"]) == name]) for name in names]
                  for ctrl in controllers}
        _bars(ax, names, series, "passages passed (95 % Wilson interval)")
        ax.set_title(title)
        ax.set_ylim(0, 1.05)
    fig.suptitle("Intersections")
    return save_figure(fig, out)


def roc_curve(scores: np.ndarray, positive: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """False and true positive rates of `scores` (higher: more likely positive) at every threshold,
    and the area under the curve (train.validation.auroc: a positive outscores a negative, ties half)."""
    scores, positive = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    if positive.all() or not positive.any():
        raise ValueError("a ROC curve needs positives and negatives")
    order = np.argsort(-scores, kind="stable")
    s, p = scores[order], positive[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # the last of each run of equal scores
    tpr = np.r_[0.0, np.cumsum(p)[last] / p.sum()]
    fpr = np.r_[0.0, np.cumsum(~p)[last] / (~p).sum()]
    return fpr, tpr, auroc(scores[positive], scores[~positive])


def failure_roc(results: list[dict], out: Path) -> Path | None:
    curves = {}
    by_controller: dict[str, list[dict]] = defaultdict(list)
    for r in results:
        if r.get("fusion") == "evidential" and "fault" in r["trace"]:
            by_controller[r["controller"]].append(r)
    for ctrl, group in sorted(by_controller.items()):
        variance = np.concatenate([np.asarray(g["trace"]["variance"], dtype=np.float64) for g in group])
        fault = np.concatenate([np.asarray(g["trace"]["fault"], dtype=bool) for g in group])
        keep = np.isfinite(variance)
        if fault[keep].any() and not fault[keep].all():
            curves[ctrl] = roc_curve(variance[keep], fault[keep])
    if not curves:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5))
    for ctrl, (fpr, tpr, area) in curves.items():
        ax.plot(fpr, tpr, label=f"{ctrl} (AUROC {area:.3f})")
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
    ax.set_xlabel("false positive rate (frames without a failure)")
    ax.set_ylabel("true positive rate (LiDAR-failure frames)")
    ax.set_title("The predicted variance as a failure detector")
    ax.legend(fontsize=8)
    return save_figure(fig, out)


def calibration(result: dict, out: Path) -> Path | None:
    """The reliability diagram of `lidarnav evaluate` figures (eval.openloop): per source and frame
    group, the mean squared error against the mean predicted variance in bins of predicted variance
    (calibrated on the diagonal), and the interval coverage against the nominal level."""
    groups = [(f"{source} / {group}", f) for source, by in [*result["sources"].items(), ("all", result["all"])]
              for group, f in by.items() if "reliability" in f]
    if not groups:
        return None
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.5))
    low, high = np.inf, 0.0
    for name, f in groups:
        var = np.array([b["predicted_var"] for b in f["reliability"]])
        err = np.array([b["squared_error"] for b in f["reliability"]])
        left.loglog(var, err, "o-", label=name)
        levels = sorted(f["coverage"], key=float)
        right.plot([float(p) for p in levels], [f["coverage"][p] for p in levels], "o-", label=f"{name} (ECE {f['ece']:.3f})")
        low, high = min(low, var.min(), err.min()), max(high, var.max(), err.max())
    left.loglog([low, high], [low, high], color="grey", lw=0.8, ls="--")
    left.set_xlabel("predicted variance (NIG predictive, (1/m)^2)")
    left.set_ylabel("mean squared error ((1/m)^2)")
    left.set_title("Reliability")
    right.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
    right.set_xlabel("nominal level of the central interval")
    right.set_ylabel("share of labels inside")
    right.set_title("Interval coverage")
    for ax in (left, right):
        ax.legend(fontsize=7)
    fig.suptitle(f"Calibration of {result['checkpoint']}")
    return save_figure(fig, out)


FIGURES = (("lane", lane_rates), ("recovery", recovery_rates), ("intersections", intersection_rates),
           ("failure-roc", failure_roc))


def summary_figures(results: list[dict], folder: Path) -> dict[str, Path]:
    """Every figure that the results hold data for, as folder/<name>.png: name -> path."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    written = {}
    for name, figure in FIGURES:
        path = figure(results, Path(folder) / f"{name}.png")
        if path is not None:
            written[name] = path
    return written
