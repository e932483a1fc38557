"""Training input speed: augmented samples per second from the sample cache through a DataLoader.

By default builds a drive from the real KITTI files (the 20 raw HDL-64E scans, cycled, with the
108 real OXTS packets of drive 0001 and a one-street OSM map along its GPS track), prepares it at
the paper's settings (0.2 m voxels, K = 10 at 1 m, 64 px maps over 80 m), then times whole
epochs of augmented batches with `--workers` DataLoader workers; reports the median, and the
median time of one augmented item on one core in the main process (less sensitive to other load).

    python benchmarks/loader.py --json bench-results/loader.json
    python benchmarks/loader.py --cache CACHE        # an existing cache instead
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def build_drive(path: Path) -> Path:
    """The benchmark drive: real scans and OXTS, and a street along the GPS track as map and route."""
    from lidarnav.data.drive import Drive, DriveWriter
    from lidarnav.data.osm import OsmNode, OsmWay, write_osm

    scans = Drive(DATA / "kitti_raw_scans")
    oxts = Drive(DATA / "kitti_raw_2011_09_26" / "2011_09_26_drive_0001_sync")
    lat, lon = oxts.oxts["lat"], oxts.oxts["lon"]
    nodes = [OsmNode(k + 1, a, b) for k, (a, b) in enumerate(zip(lat[::5], lon[::5]))]
    osm = write_osm(path.parent / "street.osm", nodes, [OsmWay(1, [n.id for n in nodes], {"highway": "residential"})])
    with DriveWriter(path, map_osm=osm, route_latlon=np.stack([lat[::5], lon[::5]], axis=1)) as w:
        for i in range(len(oxts)):
            w.write_frame(scans.scan(i % len(scans)), oxts.oxts[i], oxts.timestamps[i], oxts.oxts_timestamps[i])
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, help="an existing sample cache (default: build one from KITTI)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--epochs", type=int, default=5, help="timed epochs (after one warm-up epoch)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()

    import torch

    from lidarnav.data.augment import AugmentConfig
    from lidarnav.data.cache import SampleCache, collate
    from lidarnav.data.prepare import prepare

    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache
        if cache is None:
            cache = Path(tmp) / "cache"
            prepare([build_drive(Path(tmp) / "kitti_drive")], cache)
        data = SampleCache(cache, augment=AugmentConfig(), seed=0)
        loader = torch.utils.data.DataLoader(
            data, batch_size=args.batch_size, shuffle=True, num_workers=args.workers,
            collate_fn=collate, persistent_workers=args.workers > 0,
        )
        rates, voxels = [], []
        for epoch in range(args.epochs + 1):
            data.set_epoch(epoch)
            t0 = time.perf_counter()
            n = 0
            for batch in loader:
                n += len(batch["y"])
                voxels.append(len(batch["lidar"].feats) / len(batch["y"]))
            if epoch:  # the first epoch starts the workers
                rates.append(n / (time.perf_counter() - t0))
        del loader  # stop the workers before the single-core timing
        torch.set_num_threads(1)
        item_ms = []
        for i in range(min(len(data), 200)):
            t0 = time.perf_counter()
            data[i]
            item_ms.append(1e3 * (time.perf_counter() - t0))
        result = {
            "benchmark": "loader",
            "samples_per_epoch": len(data),
            "samples_per_s_median": statistics.median(rates),
            "samples_per_s": rates,
            "target_samples_per_s": 200,
            "item_ms_median_one_core": statistics.median(item_ms),
            "mean_voxels_per_sample": float(np.mean(voxels)),
            "workers": args.workers,
            "batch_size": args.batch_size,
            "map": data.config.map.size if "map" in data[0] else None,
            "cache": "built from KITTI raw scans + drive 0001 OXTS" if args.cache is None else str(args.cache),
            "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "torch": torch.__version__,
        }
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
