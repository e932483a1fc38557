"""Closed-loop simulation speed: one lane run's frame costs, or a whole split's evaluation.

Without --split: lane-stable runs on dev town 0 with LiDAR failures every 50 m: the expert
reference (the simulator alone: world, sensors, car; no LiDAR is cast for it) and a policy through
the deployment Runtime with evidential fusion (a checkpoint, or an untrained navigation policy,
which costs the same), with the ray cast timed apart.

With --split: the whole evaluation of one checkpoint on the split, as `lidarnav drive` runs it,
with the expert row: lane keeping with and without a 1 s blackout every 50 m under the three
fusions, recovery under the three fusions, and every town's junction tour (no fusion); wall time
per suite, and where a policy's frame time goes (ray cast, the runtime's step, the rest).

    python benchmarks/closed_loop.py --metres 100 --json bench-results/closed_loop.json
    python benchmarks/closed_loop.py --split test --checkpoint checkpoints/nav_hybrid_fan.pt --workers 2 \
        --json bench-results/closed_loop_test.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def cast_ms(town, poses: int = 20) -> float:
    """Median wall time (ms) of one LiDAR scan of `town` at `poses` poses along its first road."""
    rng = np.random.default_rng(0)
    road = town.network.roads[0].xy
    times = []
    for x, y in road[np.linspace(0, len(road) - 1, poses).astype(int)]:
        pose = town.world.sensor_pose(float(x), float(y), 0.0)
        tic = time.perf_counter()
        town.lidar.scan(pose, rng)
        times.append(time.perf_counter() - tic)
    return float(np.median(times) * 1000)


def one_run(args) -> dict:
    import torch

    from lidarnav.deploy import Runtime
    from lidarnav.eval.closed_loop import ExpertReference, PolicyController, Town, episode_metrics, run_episode
    from lidarnav.eval.scenarios import lane_scenarios
    from lidarnav.models import Policy, PolicyConfig
    from lidarnav.sim.faults import FaultConfig

    sc = next(lane_scenarios(1, FaultConfig(), args.metres))
    with tempfile.TemporaryDirectory() as tmp:
        town = Town.load(sc.write_town(Path(tmp)))
        (path, start), = sc.plan(town.network.graph())
        policy = args.checkpoint or Policy(PolicyConfig(map=True))
        out = {"torch_threads": torch.get_num_threads(), "metres": args.metres, "cast_ms_median": cast_ms(town)}
        for name, ctrl in (("expert_reference", ExpertReference()),
                           ("policy_evidential", PolicyController(Runtime(policy, "evidential"), "policy"))):
            ep = run_episode(town, path, ctrl, sc.seed, sc.loop, start, distance_m=args.metres)
            m = episode_metrics(ep)
            out[name] = {"sim_s": m["duration_s"], "wall_s": ep.wall_s, "sim_s_per_wall_s": m["realtime_factor"],
                         "step_latency_ms_median": float(np.median(ep.latency) * 1000),
                         "step_latency_ms_p90": float(np.percentile(ep.latency, 90) * 1000)}
            print(name, json.dumps(out[name]))
    return out


def split_run(args) -> dict:
    """The split's whole evaluation of one checkpoint, timed per suite."""
    from lidarnav.eval.closed_loop import Town
    from lidarnav.eval.commands import DEMO_FAILURES, PAPER_FUSIONS, drive_jobs, evaluate, held_scenarios
    from lidarnav.eval.scenarios import suite_scenarios
    from lidarnav.sim.splits import split_towns, write_town

    towns = list(split_towns(args.split))
    suites = {"lane": [s for f in (None, DEMO_FAILURES) for s in suite_scenarios("lane", args.seeds, f, 500.0, towns)],
              "recovery": suite_scenarios("recovery", args.seeds, None, towns=towns),
              "intersections": suite_scenarios("intersections", args.seeds, None, towns=towns)}
    out = {"split": args.split, "checkpoint": args.checkpoint, "workers": args.workers, "suites": {}}
    for suite, scenarios in suites.items():
        kept, left_out = held_scenarios(scenarios, strict=False)
        fusions = ("none",) if suite == "intersections" else PAPER_FUSIONS
        data = evaluate(drive_jobs(kept, [args.checkpoint], fusions, expert=True), workers=args.workers)
        policy = [r for r in data["results"] if not r["controller"].startswith("expert")]
        frames = sum(len(r["trace"]["t"]) for r in policy)
        step_s = sum(r["metrics"]["latency_ms_median"] * len(r["trace"]["t"]) for r in policy) / 1000
        out["suites"][suite] = {"wall_s": data["throughput"]["wall_s"],
                                "simulated_s": data["throughput"]["simulated_s"],
                                "episodes": len(data["results"]), "left_out": left_out,
                                "policy_frames": frames, "policy_step_s": step_s,
                                "policy_episode_wall_s": sum(r["wall_s"] for r in policy)}
        print(suite, json.dumps(out["suites"][suite]))
    with tempfile.TemporaryDirectory() as tmp:  # the ray cast per frame, town by town
        out["cast_ms_median"] = {t: cast_ms(Town.load(write_town(t, tmp))) for t in towns}
    out["wall_s"] = sum(s["wall_s"] for s in out["suites"].values())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="policy checkpoint (default: an untrained navigation policy; "
                                         "required with --split)")
    ap.add_argument("--metres", type=float, default=100.0)
    ap.add_argument("--split", choices=("dev", "test"), help="time the whole evaluation of this split")
    ap.add_argument("--seeds", type=int, default=1, help="seeds per scenario with --split (default %(default)s)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes with --split (default %(default)s)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    if args.split and not args.checkpoint:
        ap.error("--split needs --checkpoint")

    from lidarnav.files import write_json

    out = {"platform": platform.processor() or platform.machine(), "cpus": os.cpu_count()}
    out |= split_run(args) if args.split else one_run(args)
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
