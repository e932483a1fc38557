"""HDL-64E simulation speed: scans per second in a procedural town with several km of road.

Builds a training town, then scans from poses along its streets and reports the median time of a
full scan (ray cast + noise, drop and intensity) and of the ray cast alone, with the mesh size.

    python benchmarks/lidar.py --json bench-results/lidar.json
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--town", type=int, default=0, help="training town index")
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2, help="ray-casting threads")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()

    from lidarnav.data.osm import read_osm
    from lidarnav.files import write_json
    from lidarnav.sim import town
    from lidarnav.sim.lidar import LidarConfig, LidarSensor
    from lidarnav.sim.world import build_world

    with tempfile.TemporaryDirectory() as tmp:
        net = read_osm(town.train_town(args.town, Path(tmp) / "town.osm"))
    t0 = time.perf_counter()
    world = build_world(net, seed=args.town)
    build_s = time.perf_counter() - t0
    sensor = LidarSensor(world, LidarConfig(threads=args.threads))

    # poses spread over the streets, on the right lane
    rng = np.random.default_rng(0)
    poses = []
    for road in rng.choice(np.array(world.roads, dtype=object), args.scans + 3):
        i = rng.integers(0, len(road.xy) - 1)
        d = road.xy[i + 1] - road.xy[i]
        yaw = float(np.arctan2(d[1], d[0]))
        p = road.xy[i] + 0.5 * d + road.width / 4 * np.array([np.sin(yaw), -np.cos(yaw)])
        poses.append(world.pose_on_ground(*p, yaw))
    for pose in poses[:3]:  # warm up
        sensor.scan(pose, rng)
    scan_t, cast_t, npts = [], [], []
    for pose in poses[3:]:
        t0 = time.perf_counter()
        sensor.cast(pose)
        cast_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        pts = sensor.scan(pose, rng)
        scan_t.append(time.perf_counter() - t0)
        npts.append(len(pts))
    res = {
        "benchmark": "lidar",
        "town": args.town,
        "road_km": round(net.road_length / 1000, 2),
        "triangles": int(len(world.triangles)),
        "world_build_s": round(build_s, 2),
        "rays_per_scan": sensor.rays_per_scan,
        "threads": args.threads,
        "scans": len(scan_t),
        "scan_ms_median": round(1000 * float(np.median(scan_t)), 2),
        "cast_ms_median": round(1000 * float(np.median(cast_t)), 2),
        "scan_ms_min": round(1000 * float(np.min(scan_t)), 2),
        "scans_per_s": round(1.0 / float(np.median(scan_t)), 1),
        "points_per_scan_median": int(np.median(npts)),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        # other work on the machine slows ray casting: judge the medians against this
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(res, indent=2))
    if args.json:
        write_json(args.json, res, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
