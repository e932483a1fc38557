"""How well the expert reference drives each town: junction passages passed, lane interventions.

For each town of a split (or the towns named), the expert reference (true pose, pure pursuit along
`lane_path`, no steering noise) drives every leg of the intersections suite's junction tour and one
lane-keeping route of the lane suite (`--lane-m` m, halved while the town holds none that long),
without LiDAR failures. Where the expert fails, the simulator (its lane paths or its world) is at
fault, not the expert. Printed and written per town: junction passages, passed, rate, lane
interventions per km, and the worst passages (node, turn, which rule fired: offset over 1 m or
heading error over pi/10, and their values).

    python benchmarks/expert.py --split dev --json bench-results/expert-dev.json
    python benchmarks/expert.py --town krems monaco --worst 10
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np


def _passages(ep, path) -> list[dict]:
    """The episode's junction passages: node, turn, passed, and what fired within reach of it."""
    from lidarnav.eval import metrics

    fired = [_fired(ep, path, iv) for iv in ep.interventions]
    ok = metrics.junction_success([j[0] for j in ep.junctions], [iv[1] for iv in ep.interventions])
    out = []
    for (s, turn, node), passed in zip(ep.junctions, ok):
        near = [f for f, iv in zip(fired, ep.interventions) if abs(iv[1] - s) <= metrics.JUNCTION_REACH]
        out.append({"node": int(node), "turn_deg": round(math.degrees(turn), 1), "s": round(s, 1),
                    "passed": bool(passed), "fired": near})
    return out


def _fired(ep, path, iv) -> dict:
    """Which rule an intervention (t, s, x, y) broke: the offset where the car stood, and its heading
    error, the car's yaw carried on from the frame before along the curvature it drove (the frames
    logged from a takeover on start from the lane centre)."""
    from lidarnav.eval import metrics

    t, s, x, y = iv
    _, offset, lane_heading = path.project(x, y, s)
    before = np.flatnonzero(ep.t < t - 1e-6)
    heading = math.nan
    if len(before):
        k = before[-1]
        yaw = ep.heading_error[k] + path.project(ep.x[k], ep.y[k], ep.s[k])[2]
        yaw += ep.curvature[k] * math.hypot(x - ep.x[k], y - ep.y[k])
        heading = float(metrics.wrap_angle(yaw - lane_heading))
    rule = "offset" if abs(offset) > metrics.MAX_OFFSET else "heading"
    return {"s": round(s, 1), "rule": rule, "offset_m": round(offset, 2), "heading_deg": round(math.degrees(heading), 1)}


def drive_town(name: str, folder: Path, seed: int, lane_m: float) -> dict:
    """The expert's figures on one town."""
    from lidarnav.eval import metrics
    from lidarnav.eval.closed_loop import ExpertReference, LoopConfig, Town, run_episode
    from lidarnav.eval.scenarios import Scenario
    from lidarnav.sim.splits import write_town
    from tqdm import tqdm

    town = Town.load(write_town(name, folder))
    graph = town.network.graph()
    loop = LoopConfig(faults=None)
    legs = Scenario("intersections", f"expert-{name}", name, seed, loop, distance_m=math.inf).plan(graph)
    passages = []
    for path, start in tqdm(legs, desc=f"{name} junctions", unit="leg", leave=False):
        ep = run_episode(town, path, ExpertReference(), seed, loop, start, 0.0, distance_m=math.inf)
        passages += _passages(ep, path)
    passed = sum(p["passed"] for p in passages)
    worst = sorted((p for p in passages if not p["passed"]),
                   key=lambda p: -max((abs(f["heading_deg"]) for f in p["fired"]), default=0.0))
    out = {"passages": len(passages), "passed": passed, "rate": passed / len(passages) if passages else math.nan,
           "worst": worst, "lane_m": 0.0, "lane_interventions": 0, "lane_interventions_per_km": math.nan,
           "lane_fired": [], "lane_refused": None}
    while True:  # the town's lane-stable routes may all be shorter: halve the length, down to 100 m
        try:
            (path, start), = Scenario("lane", f"expert-lane-{name}", name, seed, loop, distance_m=lane_m).plan(graph)
            break
        except ValueError as e:
            out["lane_refused"] = str(e)
            if lane_m < 200.0:
                return out
            lane_m /= 2.0
    ep = run_episode(town, path, ExpertReference(), seed, loop, start, 0.0, distance_m=lane_m)
    out.update(lane_m=ep.distance_m, lane_interventions=len(ep.interventions),
               lane_interventions_per_km=metrics.interventions_per_km(len(ep.interventions), ep.distance_m),
               lane_fired=[_fired(ep, path, iv) for iv in ep.interventions])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--split", choices=("dev", "test"))
    which.add_argument("--town", nargs="+", help="town names (see lidarnav.sim.splits)")
    ap.add_argument("--seed", type=int, default=0, help="the tour's and the lane route's seed")
    ap.add_argument("--lane-m", type=float, default=500.0, help="length of the lane-keeping route, m")
    ap.add_argument("--worst", type=int, default=5, help="failed passages printed per town")
    ap.add_argument("--towns-dir", type=Path, help="where the town files are written (default: a temporary folder)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()

    from lidarnav.files import write_json
    from lidarnav.sim.splits import split_towns

    towns = split_towns(args.split) if args.split else args.town
    out = {"split": args.split, "seed": args.seed, "lane_m": args.lane_m, "towns": {}}
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.towns_dir or Path(tmp)
        for name in towns:
            r = drive_town(name, folder, args.seed, args.lane_m)
            out["towns"][name] = r
            print(f"{name:15s} passages {r['passed']:4d} / {r['passages']:4d} ({r['rate']:.3f}), "
                  f"lane {r['lane_interventions']} interventions in {r['lane_m']:.0f} m "
                  f"({r['lane_interventions_per_km']:.2f} / km)" + (f"; refused first: {r['lane_refused']}" if r["lane_refused"] else ""),
                  flush=True)
            for p in r["worst"][:args.worst]:
                fired = "; ".join(f"{f['rule']} (offset {f['offset_m']:+.2f} m, heading {f['heading_deg']:+.1f} deg)"
                                  for f in p["fired"])
                print(f"    node {p['node']} turn {p['turn_deg']:+.0f} deg: {fired}")
            for f in r["lane_fired"][:args.worst]:
                print(f"    lane s {f['s']:.0f} m: {f['rule']} (offset {f['offset_m']:+.2f} m, heading {f['heading_deg']:+.1f} deg)")
    rates = [r["rate"] for r in out["towns"].values()]
    out["min_rate"] = min(rates) if rates else math.nan
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
