"""Closed-loop simulation speed: simulated seconds per wall second, and the runtime's step latency.

Drives lane-stable runs on test town 0 with LiDAR failures every 50 m: the expert reference (the
simulator alone: world, LiDAR, sensors, car) and a policy through the deployment Runtime with
evidential fusion (a checkpoint, or an untrained navigation policy, which costs the same).

    python benchmarks/closed_loop.py --metres 100 --json bench-results/closed_loop.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="policy checkpoint (default: an untrained navigation policy)")
    ap.add_argument("--metres", type=float, default=100.0)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()

    import torch

    from lidarnav.deploy import Runtime
    from lidarnav.eval.closed_loop import ExpertReference, PolicyController, episode_metrics, run_episode, Town
    from lidarnav.eval.scenarios import lane_scenarios
    from lidarnav.sim.faults import FaultConfig
    from lidarnav.files import write_json
    from lidarnav.models import Policy, PolicyConfig

    sc = next(lane_scenarios(1, FaultConfig(), args.metres))
    with tempfile.TemporaryDirectory() as tmp:
        town = Town.load(sc.write_town(Path(tmp)))
        (path, start), = sc.plan(town.network.graph())
        policy = args.checkpoint or Policy(PolicyConfig(map=True))
        out = {"platform": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
               "torch_threads": torch.get_num_threads(), "metres": args.metres}
        for name, ctrl in (("expert_reference", ExpertReference()),
                           ("policy_evidential", PolicyController(Runtime(policy, "evidential"), "policy"))):
            ep = run_episode(town, path, ctrl, sc.seed, sc.loop, start, distance_m=args.metres)
            m = episode_metrics(ep)
            out[name] = {"sim_s": m["duration_s"], "wall_s": ep.wall_s, "sim_s_per_wall_s": m["realtime_factor"],
                         "step_latency_ms_median": float(np.median(ep.latency) * 1000),
                         "step_latency_ms_p90": float(np.percentile(ep.latency, 90) * 1000)}
            print(name, json.dumps(out[name]))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
