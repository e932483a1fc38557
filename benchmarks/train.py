"""Training throughput: scans per second through forward, loss, backward and the Adam step.

On the 20 real KITTI raw HDL-64E scans (points within 3 m dropped, voxelized at each voxel size),
batched `--batch-size` at a time in a fixed order, with 64 px route maps (the map encoder's cost
does not depend on the image, so a fixed rendering stands in), for the navigation hybrid policy
(the shipped model) and its LiDAR-only twin. Reports the median step time after warm-up steps;
data loading is not included (benchmarks/loader.py measures it).

    python benchmarks/train.py --json bench-results/train.json
    python benchmarks/train.py --voxel-sizes 0.4 --batch-size 16 --steps 10 --threads 2
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SCANS = DATA / "kitti_raw_scans"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel-sizes", type=float, nargs="+", default=[0.4, 0.2])
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--steps", type=int, default=8, help="timed steps (after --warmup)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    if not SCANS.exists():
        print(f"real KITTI scans not found under {SCANS}", file=sys.stderr)
        return 1

    import torch

    from lidarnav.data.drive import Drive
    from lidarnav.data.points import prepare_points
    from lidarnav.files import write_json
    from lidarnav.models.policy import Policy, PolicyConfig
    from lidarnav.sparse import sparse_collate
    from lidarnav.train.config import preset
    from lidarnav.train.trainer import policy_loss

    torch.set_num_threads(args.threads)
    config = preset("cpu")
    drive = Drive(SCANS)
    raw = [drive.scan(i) for i in range(len(drive))]
    results = []
    for voxel in args.voxel_sizes:
        scans = [prepare_points(s, voxel) for s in raw]
        for uses_map in (True, False):
            torch.manual_seed(0)
            policy = Policy(PolicyConfig(map=uses_map, head="hybrid", k=10))
            opt = torch.optim.Adam(policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
            route_map = torch.zeros(args.batch_size, 2, 64, 64)
            route_map[:, :, 28:36, :] = 1.0  # a straight road and route across the image
            times, voxels = [], []
            for step in range(args.warmup + args.steps):
                pick = [scans[(step * args.batch_size + b) % len(scans)] for b in range(args.batch_size)]
                lidar = sparse_collate([c for c, _ in pick], [f for _, f in pick])
                y = 0.01 * torch.randn(args.batch_size, 10)
                start = time.perf_counter()
                out = policy(lidar, route_map if uses_map else None)
                loss = policy_loss(out, y, config)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                if step >= args.warmup:
                    times.append(time.perf_counter() - start)
                    voxels.append(len(lidar) / args.batch_size)
            median = statistics.median(times)
            row = {"voxel_size": voxel, "map": uses_map, "batch_size": args.batch_size,
                   "median_step_s": median, "scans_per_s": args.batch_size / median,
                   "voxels_per_scan": statistics.mean(voxels), "steps": args.steps}
            results.append(row)
            print(f"voxel {voxel} m, {'navigation' if uses_map else 'LiDAR-only'}: {row['scans_per_s']:.2f} scans/s "
                  f"({median:.2f} s per batch of {args.batch_size}, {row['voxels_per_scan']:.0f} voxels a scan)")
    report = {"benchmark": "train", "threads": args.threads, "cpu_count": os.cpu_count(),
              "machine": platform.machine(), "python": platform.python_version(), "torch": torch.__version__,
              "results": results}
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
