"""`lidarnav drive`, `lidarnav report` and `lidarnav demo`: closed-loop suites, their report, a short demo.

`evaluate` runs every scenario with every controller (each checkpoint under each fusion mode,
and the expert reference when asked) and returns one JSON-ready record per episode.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarnav.deploy.runtime import Runtime, load_policy
from lidarnav.eval import metrics
from lidarnav.eval.closed_loop import Episode, ExpertReference, PolicyController, Town, episode_metrics, run_episode
from lidarnav.eval.report import lane_table, write_report
from lidarnav.eval.scenarios import SUITES, Scenario, suite_scenarios
from lidarnav.files import write_json
from lidarnav.sim.lidar import LidarConfig

FUSIONS = ("none", "uniform", "evidential")
# the shipped policies live in the repository's checkpoints/ (with the commands that made them);
# an installed copy of the package without the repository beside it has none
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[3] / "checkpoints" / "lidar_hybrid.pt"


def episode_record(sc: Scenario, ep: Episode, fusion: str) -> dict:
    """One episode as JSON-ready data: what ran, its metrics, its outcome per suite, its trace."""
    rec = {
        "suite": sc.suite, "scenario": sc.name, "town": sc.town, "seed": sc.seed,
        "controller": ep.controller, "fusion": fusion,
        "failures": "every50m" if sc.loop.faults else "none",
        "metrics": episode_metrics(ep), "wall_s": ep.wall_s,
        "interventions": [list(map(float, iv)) for iv in ep.interventions],
        "trace": {k: np.round(getattr(ep, k), 6).tolist()
                  for k in ("t", "x", "y", "s", "distance", "curvature", "prediction", "variance", "offset",
                           "heading_error")}
        | {"fault": [bool(f) for f in ep.fault]},
    }
    if sc.suite == "recovery":
        rec["direction"] = "ccw" if sc.rotation > 0 else "cw"
        rec["angle_deg"] = round(math.degrees(abs(sc.rotation)), 3)
        rec["recovery"] = {
            "success": metrics.recovery_success(ep.t, ep.offset, ep.heading_error, bool(ep.interventions)),
            "time_s": metrics.recovery_time(ep.t, ep.offset, ep.heading_error),
        }
    if sc.suite == "intersections":
        ok = metrics.junction_success([j[0] for j in ep.junctions], [iv[1] for iv in ep.interventions])
        rec["junctions"] = [{"node": int(node), "maneuver": metrics.maneuver_of(turn), "success": bool(k)}
                            for (_, turn, node), k in zip(ep.junctions, ok)]
    return rec


def _json_safe(obj):
    """NaN and inf as null: strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def evaluate(scenarios: Sequence[Scenario], checkpoints: Sequence[str], fusions: Sequence[str],
             expert: bool, lidar: LidarConfig = LidarConfig(), progress: bool = True,
             without_route: bool = False) -> dict:
    """Run the scenarios with each checkpoint x fusion (and the expert reference); results and towns.

    without_route: also drive each map-taking checkpoint with the route left off its map.
    """
    policies = []
    for ckpt in checkpoints:
        policy, prepare = load_policy(ckpt)
        routes = (True, False) if without_route and policy.uses_map else (True,)
        for fusion in fusions:
            if fusion == "evidential" and getattr(policy.config, "head", "hybrid") != "hybrid":
                continue  # a deterministic head has no variance to weight by
            for show in routes:
                name = Path(ckpt).stem + ("" if show else " (no route)")
                policies.append((f"{name} / {fusion}", fusion, policy, prepare, show))
    controllers = [(lambda p=p, f=f, prep=prep, lab=lab, show=show:
                    PolicyController(Runtime(p, f, prep, show_route=show), lab), f)
                   for lab, f, p, prep, show in policies]
    if expert:
        controllers.append((ExpertReference, "n/a"))
    if not controllers:
        raise ValueError("nothing to drive: give --checkpoint and/or --expert")
    results, towns = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        cache: dict[str, Town] = {}
        jobs = [(sc, c) for sc in scenarios for c in controllers]
        for sc, (make, fusion) in tqdm(jobs, desc="drive", unit="run", disable=not progress):
            if sc.town not in cache:
                cache[sc.town] = Town.load(sc.write_town(Path(tmp)), lidar, seed=0)
                towns[sc.town] = [np.round(r.xy, 2).tolist() for r in cache[sc.town].network.roads]
            town = cache[sc.town]
            for path, start in sc.plan(town.network.graph()):
                ep = run_episode(town, path, make(), sc.seed, sc.loop, start, sc.rotation,
                                 sc.distance_m, sc.duration_s)
                results.append(episode_record(sc, ep, fusion))
    return {"results": results, "towns": towns, "lidar_azimuth_steps": lidar.azimuth_steps}


def _drive(args: argparse.Namespace) -> int:
    scenarios = [s for f in args.failures
                 for s in suite_scenarios(args.suite, args.seeds, f == "every50m", args.lane_m)]
    seen, unique = set(), []
    for s in scenarios:  # recovery ignores the failure setting: run it once
        if s.name not in seen:
            seen.add(s.name)
            unique.append(s)
    data = evaluate(unique, args.checkpoint, args.fusion, args.expert, LidarConfig(azimuth_steps=args.azimuth_steps),
                    without_route=args.without_route)
    if args.json:
        write_json(Path(args.json), _json_safe(data), indent=None)
    if args.report:
        print(f"report: {write_report(data, args.report)}")
    if any(r["suite"] == "lane" for r in data["results"]):
        print(lane_table(data["results"]))
    return 0


def _report(args: argparse.Namespace) -> int:
    data = json.loads(Path(args.results).read_text())
    print(f"report: {write_report(data, args.out)}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    ckpt = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    if ckpt.exists():
        checkpoints, note = [str(ckpt)], f"Checkpoint: {ckpt.name}."
    else:
        checkpoints = []
        note = (f"NO CHECKPOINT: {ckpt} does not exist, so only the expert reference (true pose, "
                f"not a learned model) drives; train one (`lidarnav train`) or pass --checkpoint.")
        print(note)
    scenarios = list(suite_scenarios("lane", 1, True, args.lane_m))
    data = evaluate(scenarios, checkpoints, FUSIONS, expert=True)
    data["note"] = note + f" Lane-stable, {args.lane_m:g} m on test town 0, a LiDAR failure every 50 m."
    print(lane_table(data["results"]))
    write_json(Path(args.out) / "results.json", _json_safe(data), indent=None)
    print(f"report: {write_report(data, args.out)}")
    return 0


def add_drive(sub: argparse._SubParsersAction) -> None:
    """`lidarnav drive`: the closed-loop suites."""
    p = sub.add_parser("drive", help="closed-loop evaluation suites in the simulator")
    p.add_argument("--checkpoint", action="append", default=[], metavar="CKPT",
                   help="policy checkpoint (repeat for several models)")
    p.add_argument("--expert", action="store_true", help="add the expert reference row (true pose, not learned)")
    p.add_argument("--without-route", action="store_true",
                   help="also drive each navigation (map) checkpoint with no route on its map")
    p.add_argument("--suite", choices=SUITES + ("all",), default="lane")
    p.add_argument("--fusion", nargs="+", choices=FUSIONS, default=list(FUSIONS))
    p.add_argument("--failures", nargs="+", choices=("every50m", "none"), default=["every50m"])
    p.add_argument("--seeds", type=int, default=3, help="seeds per scenario (default %(default)s)")
    p.add_argument("--lane-m", type=float, default=500.0, help="metres per lane-stable run (default %(default)s)")
    p.add_argument("--azimuth-steps", type=int, default=LidarConfig.azimuth_steps,
                   help="LiDAR azimuth steps; keep the training drives' value (default %(default)s)")
    p.add_argument("--json", metavar="PATH", help="write all results here")
    p.add_argument("--report", metavar="DIR", help="also write the report folder")
    p.set_defaults(func=_drive)


def add_report(sub: argparse._SubParsersAction) -> None:
    """`lidarnav report`: markdown and plots from `lidarnav drive --json` results."""
    p = sub.add_parser("report", help="markdown tables and plots from drive results")
    p.add_argument("results", metavar="JSON", help="results of lidarnav drive --json")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_report)


def add_demo(sub: argparse._SubParsersAction) -> None:
    """`lidarnav demo`: the reduced suite with the shipped checkpoint."""
    p = sub.add_parser("demo", help="lane-stable with LiDAR failures, three fusions, on a built-in test town")
    p.add_argument("--checkpoint", help=f"policy checkpoint (default: the shipped {SHIPPED_CHECKPOINT.name})")
    p.add_argument("--lane-m", type=float, default=300.0, help="metres per run (default %(default)s)")
    p.add_argument("--out", default="demo-report", metavar="DIR", help="report folder (default %(default)s)")
    p.set_defaults(func=_demo)
