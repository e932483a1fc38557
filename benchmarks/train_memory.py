"""Training memory: how far the heap of a CPU training run grows, with and without handing freed
blocks back to the system every `TRIM_EVERY` steps (trainer.release_freed_memory).

Each arm runs in a fresh process: training steps of the navigation hybrid policy at 0.4 m on batches
of the 20 real KITTI raw scans drawn at random and each turned by a random yaw (as the rotation
augmentation does), so that every batch has other sizes, as in a real run. Reports the anonymous
resident memory (RssAnon) after the first step and at the end, and the median step time.

    python benchmarks/train_memory.py --json bench-results/train_memory.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SCANS = DATA / "kitti_raw_scans"


def anon_mb() -> float:
    """This process's anonymous resident memory (Linux /proc), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no RssAnon in /proc/self/status (Linux only)")


def arm(trim: bool, steps: int, batch_size: int, threads: int) -> dict:
    import numpy as np
    import torch

    from lidarnav.data.drive import Drive
    from lidarnav.data.points import prepare_points
    from lidarnav.models.policy import Policy, PolicyConfig
    from lidarnav.sparse import sparse_collate
    from lidarnav.train.config import preset
    from lidarnav.train.trainer import TRIM_EVERY, policy_loss, release_freed_memory

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    config = preset("cpu")
    drive = Drive(SCANS)
    raw = [drive.scan(i) for i in range(len(drive))]
    policy = Policy(PolicyConfig(map=True, head="hybrid", k=10))
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
    route_map = torch.zeros(batch_size, 2, 64, 64)
    route_map[:, :, 28:36, :] = 1.0
    times, heap = [], []
    for step in range(1, steps + 1):
        pick = []
        for i in rng.integers(0, len(raw), batch_size):
            yaw = rng.uniform(-math.pi / 12, math.pi / 12)
            c, s = math.cos(yaw), math.sin(yaw)
            pts = raw[i].copy()
            pts[:, 0], pts[:, 1] = c * raw[i][:, 0] - s * raw[i][:, 1], s * raw[i][:, 0] + c * raw[i][:, 1]
            pick.append(prepare_points(pts, 0.4))
        lidar = sparse_collate([c for c, _ in pick], [f for _, f in pick])
        y = 0.01 * torch.randn(batch_size, 10)
        start = time.perf_counter()
        loss = policy_loss(policy(lidar, route_map), y, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if trim and step % TRIM_EVERY == 0:
            release_freed_memory()
        times.append(time.perf_counter() - start)
        heap.append(anon_mb())
    return {"trim_every": TRIM_EVERY if trim else 0, "steps": steps, "batch_size": batch_size,
            "heap_first_step_mb": heap[0], "heap_end_mb": heap[-1], "heap_peak_mb": max(heap),
            "median_step_s": statistics.median(times[1:])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1, help="compute threads (the cpu preset's 1)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--arm", choices=("trim", "plain"), help=argparse.SUPPRESS)  # one arm, in a child process
    args = ap.parse_args()
    if not SCANS.exists():
        print(f"real KITTI scans not found under {SCANS}", file=sys.stderr)
        return 1
    if args.arm:
        print(json.dumps(arm(args.arm == "trim", args.steps, args.batch_size, args.threads)))
        return 0

    import torch

    from lidarnav.files import write_json

    results = []
    for name in ("plain", "trim"):
        child = subprocess.run([sys.executable, __file__, "--arm", name, "--steps", str(args.steps),
                                "--batch-size", str(args.batch_size), "--threads", str(args.threads)],
                               check=True, capture_output=True, text=True)
        row = json.loads(child.stdout.strip().splitlines()[-1])
        results.append(row)
        print(f"{'trim every ' + str(row['trim_every']) if row['trim_every'] else 'no trim':>14}: heap "
              f"{row['heap_first_step_mb']:.0f} MB after the first step, {row['heap_end_mb']:.0f} MB after "
              f"{row['steps']} (peak {row['heap_peak_mb']:.0f}); {row['median_step_s']:.2f} s a step")
    report = {"benchmark": "train_memory", "threads": args.threads, "cpu_count": os.cpu_count(),
              "machine": platform.machine(), "python": platform.python_version(), "torch": torch.__version__,
              "results": results}
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
