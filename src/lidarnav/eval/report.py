"""Evaluation reports: tables (markdown) and plots (PNG) from the results of `lidarnav drive`.

Results are the JSON the drive command writes: `results` (one record per episode, see
`lidarnav.eval.commands.episode_record`) and `towns` (road polylines per town, for the maps).
Every figure in the tables is a metrics.py definition. Success rates are successes / trials with
a 95 % Wilson interval (metrics.wilson_interval), interventions per km the rate pooled over the
episodes with a 95 % bootstrap interval over episodes (metrics.bootstrap_rate_interval), and the
other figures mean +- standard deviation over the episodes (metrics.mean_spread).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from lidarnav.eval import metrics
from lidarnav.eval.figures import summary_figures
from lidarnav.files import save_figure, write_atomic


NOTATION = ("rates: successes / trials with a 95 % Wilson interval; interventions per km: "
            "pooled over episodes with a 95 % bootstrap interval over episodes")


def _fmt(values, digits: int = 2) -> str:
    mean, std, n = metrics.mean_spread(values)
    return "n/a" if n == 0 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _rate(successes: list[bool]) -> str:
    """A success rate with its 95 % Wilson interval and counts, e.g. `0.93 [0.87, 0.96] (126/136)`;
    `-` for no trials."""
    if not successes:
        return "-"
    k, n = sum(map(bool, successes)), len(successes)
    lo, hi = metrics.wilson_interval(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})"


def _per_km(records: list[dict]) -> str:
    """Interventions per km pooled over the episodes `records`, with its 95 % bootstrap interval
    over them, e.g. `3.3 [1.2, 5.8]`; `n/a` without distance."""
    counts = [len(r["interventions"]) for r in records]
    distances = [r["metrics"]["distance_m"] for r in records]
    rate = metrics.interventions_per_km(sum(counts), sum(distances))
    if math.isnan(rate):  # no distance
        return "n/a"
    lo, hi = metrics.bootstrap_rate_interval(counts, distances)
    return f"{rate:.1f} [{lo:.1f}, {hi:.1f}]"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _groups(results: list[dict], suite: str, keys: tuple[str, ...]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in results:
        if r["suite"] == suite:
            out[tuple(r[k] for k in keys)].append(r)
    return dict(out)


def _degraded(m: list[dict]) -> str:
    """Frames per run in which the runtime dropped or replaced an input (mean +- std over the runs),
    and, where there were any, the frames in which its odometry failed, over all the runs; `n/a`
    for records from before the runtime counted them."""
    degraded = [x.get("degraded_frames", math.nan) for x in m]
    failed = sum(x.get("failed_frames", 0) for x in m)
    return _fmt(degraded, 1) + (f" ({failed} odometry failed)" if failed else "")


def lane_table(results: list[dict]) -> str:
    """Interventions per km (pooled, bootstrap interval), offsets, smoothness, speed and degraded
    frames (mean +- std over the runs) per controller and failure setting."""
    rows = []
    for (ctrl, failures), group in sorted(_groups(results, "lane", ("controller", "failures")).items()):
        m = [g["metrics"] for g in group]
        km = sum(x["distance_m"] for x in m) / 1000.0
        rows.append([ctrl, failures, str(len(group)), f"{km:.2f}",
                     _per_km(group),
                     _fmt([x["mean_offset_m"] for x in m]), _fmt([x["max_offset_m"] for x in m]),
                     _fmt([1000 * x["smoothness"] for x in m]), _fmt([x["realtime_factor"] for x in m]),
                     _fmt([x["latency_ms_median"] for x in m], 0), _degraded(m)])
    return _table(["controller", "LiDAR failures", "runs", "km", "interventions / km",
                   "mean offset (m)", "max offset (m)", "roughness (1e-3 /m per frame)",
                   "sim s / wall s", "step latency (ms)", "degraded frames / run"], rows)


def recovery_table(results: list[dict]) -> str:
    """Recovery success per controller and direction, overall and per start angle (Wilson intervals
    over the trials), and the time to stable (mean +- std over the trials that became stable)."""
    groups = _groups(results, "recovery", ("controller", "direction"))
    angles = sorted({g["angle_deg"] for group in groups.values() for g in group})
    rows = []
    for (ctrl, direction), group in sorted(groups.items()):
        rows.append([ctrl, direction, str(len(group)), _rate([g["recovery"]["success"] for g in group]),
                     _fmt([g["recovery"]["time_s"] for g in group], 1)]
                    + [_rate([g["recovery"]["success"] for g in group if g["angle_deg"] == a]) for a in angles])
    table = _table(["controller", "direction", "trials", "success rate", "time to stable (s)"]
                   + [f"{a:g} deg" for a in angles], rows)
    census = start_census_table(results)
    return f"{table}\n\n{census}" if census else table


def start_census_table(results: list[dict]) -> str:
    """Per town, the candidate recovery starts its seeds offered, kept and rejected, and why
    (scenarios.recovery_start); empty for records without a census."""
    seen: dict[str, dict[int, dict]] = defaultdict(dict)
    for r in results:
        if r["suite"] == "recovery" and r.get("start_census"):
            seen[r["town"]][r["seed"]] = r["start_census"]
    if not seen:
        return ""
    reasons = sorted({k for by_seed in seen.values() for c in by_seed.values() for k in c["rejected"]})
    rows = [[str(town), str(len(by_seed)), str(sum(c["offered"] for c in by_seed.values())),
             str(sum(c["kept"] for c in by_seed.values()))]
            + [str(sum(c["rejected"].get(k, 0) for c in by_seed.values())) for k in reasons]
            for town, by_seed in sorted(seen.items())]
    return ("Recovery starts per town (candidates offered over its seeds, kept, and rejected for: a junction "
            "near, a curved stretch, a narrow road, a route too short):\n\n"
            + _table(["town", "seeds", "offered", "kept"] + [f"rejected: {k}" for k in reasons], rows))


def _passages(group: list[dict]) -> list[dict]:
    return [j for r in group for j in r["junctions"]]


def _success_table(groups: dict[tuple, list[dict]], key: str, heading: str) -> str:
    """Passage success per controller, over all passages and per value of junction field `key`."""
    names = sorted({j[key] for g in groups.values() for j in _passages(g)})
    rows = []
    for (ctrl,), group in sorted(groups.items()):
        passes = _passages(group)
        rows.append([ctrl, _rate([j["success"] for j in passes])]
                    + [_rate([j["success"] for j in passes if j[key] == n]) for n in names])
    return f"{heading} (rate [95 % interval] (successes/passages)):\n\n" + _table(
        ["controller", "all"] + [str(n) for n in names], rows)


def _lost_table(groups: dict[tuple, list[dict]], heading: str) -> str:
    """The corners (node, maneuver) each controller lost passages at."""
    rows = []
    for (ctrl,), group in sorted(groups.items()):
        corners: dict[tuple, list[bool]] = defaultdict(list)
        for j in _passages(group):
            corners[j["node"], j["maneuver"]].append(j["success"])
        lost = [f"{node} {maneuver} {passes.count(False)} / {len(passes)}"
                for (node, maneuver), passes in sorted(corners.items()) if not all(passes)]
        rows.append([ctrl, ", ".join(lost) or "none"])
    return f"{heading} (node, maneuver: lost / passages):\n\n" + _table(["controller", "lost"], rows)


def intersection_tables(results: list[dict]) -> str:
    """Intersection success per maneuver and per intersection (node of the town), and the corners
    (node and maneuver) whose passages were lost. Results from more than one town: per maneuver
    over all towns, per town, then per node and lost corners in each town (node ids are a town's own)."""
    records = [r for r in results if r["suite"] == "intersections"]
    towns = sorted({r.get("town") for r in records}, key=str)
    groups = _groups(records, "intersections", ("controller",))
    if len(towns) <= 1:
        return "\n\n".join([_success_table(groups, "maneuver", "Success per maneuver"),
                             _success_table(groups, "node", "Success per node"),
                             _lost_table(groups, "Lost passages per corner")])
    out = [_success_table(groups, "maneuver", "Success per maneuver, all towns")]
    rows = [[ctrl] + [_rate([j["success"] for r in group if r.get("town") == t for j in r["junctions"]])
                      for t in towns] for (ctrl,), group in sorted(groups.items())]
    out.append("Success per town (rate [95 % interval] (successes/passages)):\n\n"
               + _table(["controller"] + [str(t) for t in towns], rows))
    for t in towns:
        in_town = _groups([r for r in records if r.get("town") == t], "intersections", ("controller",))
        out += [_success_table(in_town, "node", f"Success per node, town {t}"),
                _lost_table(in_town, f"Lost passages per corner, town {t}")]
    return "\n\n".join(out)


def plot_trajectory(record: dict, roads: list, out: Path) -> Path:
    """The driven path on the town's roads, coloured by the commanded curvature; interventions as crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    tr = record["trace"]
    xy = np.column_stack([tr["x"], tr["y"]])
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.add_collection(LineCollection([np.asarray(r) for r in roads], colors="#bbbbbb", linewidths=4))
    seg = np.stack([xy[:-1], xy[1:]], 1)
    kappa = np.asarray(tr["curvature"])
    lim = max(float(np.abs(kappa).max()), 1e-3)
    lc = LineCollection(seg, array=kappa[:-1], cmap="coolwarm", norm=plt.Normalize(-lim, lim), linewidths=2)
    ax.add_collection(lc)
    fig.colorbar(lc, ax=ax, shrink=0.7, label="curvature command (1/m)")
    if record["interventions"]:
        iv = np.asarray(record["interventions"])
        ax.scatter(iv[:, 2], iv[:, 3], marker="x", s=60, c="k", zorder=3, label="intervention")
        ax.legend(loc="upper right")
    pad = 40.0
    ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_title(f"{record['controller']}, failures {record['failures']}: {record['scenario']}", fontsize=9)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    return save_figure(fig, out)


def plot_uncertainty(record: dict, out: Path) -> Path:
    """Variance of the instantaneous prediction over distance, LiDAR failure windows shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = record["trace"]
    d = np.asarray(tr["distance"])
    var = np.asarray(tr["variance"], dtype=float)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    failing = np.asarray(tr["fault"], dtype=bool)
    for ax in (a1, a2):
        edges = np.flatnonzero(np.diff(np.r_[0, failing.astype(int), 0]))
        for lo, hi in zip(edges[::2], edges[1::2]):
            ax.axvspan(d[lo], d[min(hi, len(d) - 1)], color="#f4a582", alpha=0.6, lw=0)
    if np.isfinite(var).any():
        a1.semilogy(d, var, lw=1)
    a1.set_ylabel("Var[x_0] (1/m²)")
    a2.plot(d, tr["prediction"], lw=0.8, label="x_0 (instantaneous)")
    a2.plot(d, tr["curvature"], lw=1.2, label="command (fused)")
    a2.set_ylabel("curvature (1/m)")
    a2.set_xlabel("travelled distance (m); shaded: LiDAR failure")
    a2.legend(fontsize=8)
    a1.set_title(f"{record['controller']}: {record['scenario']}", fontsize=9)
    return save_figure(fig, out)


def plot_recovery(records: list[dict], out: Path) -> Path:
    """Lateral offset and heading error over time of one controller's recovery trials, one line
    each (solid: recovered, dashed: not), the stable band shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    angles = sorted({r["angle_deg"] for r in records})
    cmap = plt.get_cmap("viridis")
    colour = {a: cmap(i / max(len(angles) - 1, 1)) for i, a in enumerate(angles)}
    for r in records:
        tr = r["trace"]
        t = np.asarray(tr["t"]) - tr["t"][0]
        style = dict(color=colour[r["angle_deg"]], ls="-" if r["recovery"]["success"] else "--", lw=1)
        a1.plot(t, tr["offset"], **style)
        a2.plot(t, np.degrees(tr["heading_error"]), **style)
    a1.axhspan(-metrics.STABLE_OFFSET, metrics.STABLE_OFFSET, color="#d9f0d3", lw=0)
    a2.axhspan(-np.degrees(metrics.STABLE_HEADING), np.degrees(metrics.STABLE_HEADING), color="#d9f0d3", lw=0)
    for a in angles:
        a1.plot([], [], color=colour[a], label=f"{a:g} deg")
    a1.legend(fontsize=8, title="start rotation", title_fontsize=8)
    a1.set_ylabel("lateral offset (m, left +)")
    a2.set_ylabel("heading error (deg)")
    a2.set_xlabel("time (s); dashed: not recovered; shaded: stable band")
    a1.set_title(f"recovery: {records[0]['controller']}", fontsize=9)
    return save_figure(fig, out)


def turn_in_table(results: list[dict]) -> str:
    """How the policies riding beside the expert (`lidarnav drive --shadow`) turn into each corner
    against the expert, per node and maneuver, spread over seeds: the metres before the node at
    which the command first reaches metrics.TURN_IN_CURVATURE into the turn, and the degrees its
    commands turn through over the passage beyond the expert's (into the turn: positive turns
    tighter, negative wider; a wide turn drifts the car to the outside)."""
    rows = []
    for (ctrl,), group in sorted(_groups([r for r in results if r.get("shadow")], "intersections", ("controller",)).items()):
        corners: dict[tuple, list[dict]] = defaultdict(list)
        for j in (j for r in group for j in r["junctions"] if j["maneuver"] != "straight"):
            corners[j["node"], j["maneuver"]].append(j)
        for (node, maneuver), js in sorted(corners.items()):
            pairs = [(j["turn_in_m"], j["policy_turn_in_m"]) for j in js]
            early = [p - e for e, p in pairs if e is not None and p is not None]
            into = 1.0 if maneuver == "left" else -1.0
            tighter = [into * (j["policy_turned_deg"] - j["turned_deg"]) for j in js if "turned_deg" in j]
            rows.append([ctrl, str(node), maneuver, str(len(js)), _fmt([e for e, _ in pairs], 1),
                         _fmt([p for _, p in pairs], 1), _fmt(early, 1), _fmt(tighter, 1)])
    return ("Turn-ins beside the expert (m before the node; early: the policy's minus the expert's; "
            "tighter: the degrees the policy's commands turn through over the passage beyond the expert's):\n\n"
            + _table(["controller", "node", "maneuver", "passages", "expert", "policy", "early", "tighter (deg)"], rows))


# each suite's table and its heading in the report, in the order both show them
SUITE_TABLES = (("lane", "Lane-stable", lane_table), ("recovery", "Recovery", recovery_table),
                ("intersections", "Intersections", intersection_tables))


def suite_tables(results: list[dict]) -> str:
    """The tables of every suite in the results (and the turn-in table of shadow runs), as the
    drive command prints them."""
    suites = {r["suite"] for r in results}
    tables = [f"{table(results)}\n\n{NOTATION}" for suite, _, table in SUITE_TABLES if suite in suites]
    if any(r.get("shadow") for r in results):
        tables.append(turn_in_table(results))
    return "\n\n".join(tables)


def write_report(data: dict, out: str | os.PathLike) -> Path:
    """Write README.md and the plots for drive results into folder `out`; returns the markdown path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = data["results"]
    parts = ["# Closed-loop evaluation", ""]
    if data.get("note"):
        parts += [data["note"], ""]
    if data.get("left_out"):
        parts += ["Left out (the town cannot hold the suite):", ""] + [f"- {line}" for line in data["left_out"]] + [""]
    suites = {r["suite"] for r in results}
    for suite, heading, table in SUITE_TABLES:
        if suite not in suites:
            continue
        parts += [f"## {heading}", "", table(results), "", NOTATION, ""]
        if suite == "recovery":
            for i, (ctrl, group) in enumerate(sorted(_groups(results, "recovery", ("controller",)).items())):
                name = f"recovery-{i:02d}.png"
                plot_recovery(group, out / name)
                parts += [f"![recovery of {ctrl[0]}]({name})", ""]
        if suite == "intersections" and any(r.get("shadow") for r in results):
            parts += [turn_in_table(results), ""]
    figures = summary_figures(results, out)
    if figures:
        parts += ["## Figures", ""] + [f"![{name}]({path.name})" for name, path in figures.items()] + [""]
    sim = sum(r["metrics"]["duration_s"] for r in results)
    wall = sum(r["wall_s"] for r in results)
    parts += [f"Closed-loop speed: {sim:.0f} simulated s in {wall:.0f} wall s "
              f"({sim / wall if wall else float('nan'):.2f} simulated s per wall s).", ""]
    shown = set()
    for i, r in enumerate(results):
        key = (r["suite"], r["controller"], r["failures"])
        if r["suite"] == "recovery" or key in shown:
            continue
        shown.add(key)
        name = f"{i:03d}-{r['suite']}"
        plot_trajectory(r, data["towns"][r["town"]], out / f"{name}-trajectory.png")
        plot_uncertainty(r, out / f"{name}-uncertainty.png")
        parts += [f"### {r['controller']}, failures {r['failures']} ({r['scenario']})", "",
                  f"![trajectory]({name}-trajectory.png)", "", f"![uncertainty]({name}-uncertainty.png)", ""]
    return write_atomic(out / "README.md", "\n".join(parts))
