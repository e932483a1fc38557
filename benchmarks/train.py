"""Training throughput: scans per second through forward, loss, backward and the Adam step.

On the 20 real KITTI raw HDL-64E scans (points within 3 m dropped, voxelized at each voxel size),
batched `--batch-size` at a time in a fixed order, with 64 px route maps (the map encoder's cost
does not depend on the image, so a fixed rendering stands in), for the navigation hybrid policy
(the shipped model) and its LiDAR-only twin. Reports the median step time after warm-up steps;
data loading is not included (benchmarks/loader.py measures it).

    python benchmarks/train.py --json bench-results/train.json
    python benchmarks/train.py --voxel-sizes 0.4 --batch-size 16 --steps 10 --threads 2

With --memory it measures instead how far the heap of a CPU training run grows, with and without
handing freed blocks back to the system every `TRIM_EVERY` steps (train.memory.release_freed_memory).
Each arm runs in a fresh process: training steps of the navigation hybrid policy at 0.4 m on
batches of the scans drawn at random, each augmented as training augments a sample, so that
every batch has other sizes, as in a real run. It reports the anonymous resident
memory (RssAnon) after the first step and at the end, and the median step time:

    python benchmarks/train.py --memory --steps 120 --threads 1 --json bench-results/train_memory.json
"""

from __future__ import annotations

import argparse
import json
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


def raw_scans() -> list:
    from lidarnav.data.drive import Drive

    drive = Drive(SCANS)
    return [drive.scan(i) for i in range(len(drive))]


class TrainStep:
    """One policy (navigation or LiDAR-only hybrid, seeded) and its Adam; `__call__` times one
    forward, loss, backward and step on a batch of (coords, feats) scans."""

    def __init__(self, uses_map: bool, batch_size: int) -> None:
        import torch

        from lidarnav.models.policy import Policy, PolicyConfig
        from lidarnav.train.config import preset

        torch.manual_seed(0)
        self.config = preset("cpu")
        self.policy = Policy(PolicyConfig(map=uses_map, head="hybrid", k=10))
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=self.config.lr, betas=self.config.betas,
                                    weight_decay=self.config.weight_decay)
        self.route_map = None
        if uses_map:
            self.route_map = torch.zeros(batch_size, 2, 64, 64)
            self.route_map[:, :, 28:36, :] = 1.0  # a straight road and route across the image

    def __call__(self, pick: list) -> float:
        import torch

        from lidarnav.sparse import sparse_collate
        from lidarnav.train.trainer import policy_loss

        lidar = sparse_collate([c for c, _ in pick], [f for _, f in pick])
        y = 0.01 * torch.randn(len(pick), 10)
        start = time.perf_counter()
        loss = policy_loss(self.policy(lidar, self.route_map), y, self.config)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return time.perf_counter() - start


def memory_arm(trim: bool, steps: int, batch_size: int) -> dict:
    """One --memory arm: `steps` steps on random batches of the scans, each augmented as training
    augments a cached sample (data.augment.Augmenter: turned, shifted, scaled, voxelized again)."""
    import numpy as np
    import torch

    from lidarnav.data.augment import Augmenter
    from lidarnav.data.points import prepare_points
    from lidarnav.train.memory import TRIM_EVERY, release_freed_memory

    rng = np.random.default_rng(0)
    samples = [dict(zip(("coords", "feats"), prepare_points(s, 0.4)), y=torch.zeros(10), maneuver=torch.tensor(0))
               for s in raw_scans()]
    augment = Augmenter(0.4, np.arange(1.0, 11.0))
    train_step = TrainStep(True, batch_size)
    times, heap = [], []
    for step in range(1, steps + 1):
        picked = [augment(samples[i], rng) for i in rng.integers(0, len(samples), batch_size)]
        times.append(train_step([(a["coords"], a["feats"]) for a in picked]))
        if trim and step % TRIM_EVERY == 0:
            release_freed_memory()
        heap.append(anon_mb())
    return {"trim_every": TRIM_EVERY if trim else 0, "steps": steps, "batch_size": batch_size,
            "heap_first_step_mb": heap[0], "heap_end_mb": heap[-1], "heap_peak_mb": max(heap),
            "median_step_s": statistics.median(times[1:])}


def memory(args: argparse.Namespace) -> list[dict]:
    """Both --memory arms, each in a fresh process."""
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
    return results


def throughput(args: argparse.Namespace) -> list[dict]:
    """Median step time per voxel size, navigation and LiDAR-only, scans in a fixed order."""
    from lidarnav.data.points import prepare_points

    raw = raw_scans()
    results = []
    for voxel in args.voxel_sizes:
        scans = [prepare_points(s, voxel) for s in raw]
        for uses_map in (True, False):
            train_step = TrainStep(uses_map, args.batch_size)
            times, voxels = [], []
            for step in range(args.warmup + args.steps):
                pick = [scans[(step * args.batch_size + b) % len(scans)] for b in range(args.batch_size)]
                elapsed = train_step(pick)
                if step >= args.warmup:
                    times.append(elapsed)
                    voxels.append(sum(len(c) for c, _ in pick) / args.batch_size)
            median = statistics.median(times)
            row = {"voxel_size": voxel, "map": uses_map, "batch_size": args.batch_size,
                   "median_step_s": median, "scans_per_s": args.batch_size / median,
                   "voxels_per_scan": statistics.mean(voxels), "steps": args.steps}
            results.append(row)
            print(f"voxel {voxel} m, {'navigation' if uses_map else 'LiDAR-only'}: {row['scans_per_s']:.2f} scans/s "
                  f"({median:.2f} s per batch of {args.batch_size}, {row['voxels_per_scan']:.0f} voxels a scan)")
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel-sizes", type=float, nargs="+", default=[0.4, 0.2])
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--steps", type=int, default=8, help="timed steps (after --warmup)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--memory", action="store_true", help="measure the heap's growth instead (see above)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--arm", choices=("trim", "plain"), help=argparse.SUPPRESS)  # one --memory arm, in a child
    args = ap.parse_args()
    if not SCANS.exists():
        print(f"real KITTI scans not found under {SCANS}", file=sys.stderr)
        return 1

    import torch

    from lidarnav.files import write_json

    torch.set_num_threads(args.threads)
    if args.arm:
        print(json.dumps(memory_arm(args.arm == "trim", args.steps, args.batch_size)))
        return 0
    results = memory(args) if args.memory else throughput(args)
    report = {"benchmark": "train_memory" if args.memory else "train", "threads": args.threads,
              "cpu_count": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
              "torch": torch.__version__, "results": results}
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
