"""Map localisation by LiDAR against the simulator's truth: how far along and across the road the
localised position and the GPS fix are off, near junctions and elsewhere, and the cost per frame;
and per corner of the tour, how far along the road the localiser places the car on the approach
(the 15 m before the node, where a policy reads its turn-in from the map).

The expert reference drives the junction tour of the test track (a tour per seed, leg by leg) while the
localiser (`lidarnav.data.localise`) runs beside it on the car's sensors: scan, wheel speed, INS
heading, GPS fix. Only the scoring reads the truth.

    python benchmarks/localisation.py --seeds 2 --metres 600 --json bench-results/localisation.json
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--metres", type=float, default=600.0, help="metres of each tour (default %(default)s)")
    ap.add_argument("--gps-sigma", type=float, default=None, help="the GPS error, m per axis (default the loop's)")
    ap.add_argument("--near-m", type=float, default=15.0, help="'near a junction' within this many metres")
    ap.add_argument("--map-kerb-radius", type=float, default=None,
                    help="the map's junction kerb radius, m (default the localiser's; 0: the road strips alone)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()

    from lidarnav.data.localise import LocaliserConfig, localiser_for
    from lidarnav.eval.closed_loop import ExpertReference, Town, run_episode
    from lidarnav.eval.metrics import maneuver_of
    from lidarnav.eval.scenarios import intersection_scenarios
    from lidarnav.files import write_json

    config = LocaliserConfig()
    if args.map_kerb_radius is not None:
        config = replace(config, kerb_radius_m=args.map_kerb_radius)

    class Scored(ExpertReference):
        def begin(self, route, path):
            super().begin(route, path)
            self.route, self.localiser, self.rows = route, localiser_for(route.network, config), []

        def control(self, frame):
            fix = self.route.fixes(frame.gps.lat, frame.gps.lon)
            start = time.perf_counter()
            p = self.localiser.step(frame.odometry.t, frame.odometry.speed, frame.gps.heading, fix, frame.scan)
            cost = time.perf_counter() - start
            s = frame.truth
            along, across = np.array([math.cos(s.yaw), math.sin(s.yaw)]), np.array([-math.sin(s.yaw), math.cos(s.yaw)])
            truth = np.array([s.x, s.y])
            near = np.linalg.norm(self.route.junctions - truth, axis=1).min() < args.near_m
            self.rows.append(((p - truth) @ along, (p - truth) @ across, (fix - truth) @ along,
                              (fix - truth) @ across, near, self.localiser.last is not None, cost))
            return super().control(frame)

    rows, approaches = [], defaultdict(list)  # (node, maneuver) -> along-road errors before it
    with tempfile.TemporaryDirectory() as tmp:
        town = None
        for sc in intersection_scenarios(args.seeds):
            loop = sc.loop if args.gps_sigma is None else replace(sc.loop, gps_sigma=args.gps_sigma)
            town = town or Town.load(sc.write_town(Path(tmp)))
            driven = 0.0
            for path, start in sc.plan(town.network.graph()):  # the tour's legs, until --metres
                expert = Scored()
                ep = run_episode(town, path, expert, sc.seed, replace(loop, faults=None), start,
                                 distance_m=args.metres - driven)
                along = np.array([row[0] for row in expert.rows])
                for js, turn, node in ep.junctions:
                    if (maneuver := maneuver_of(turn)) != "straight":
                        before = (ep.s >= js - args.near_m) & (ep.s <= js)
                        approaches[node, maneuver] += along[before].tolist()
                rows += expert.rows
                driven += float(ep.distance[-1])
                if driven >= args.metres - 1.0:
                    break
    r = np.array(rows, dtype=np.float64)
    near = r[:, 4] > 0

    def rms(col, mask):
        return float(np.sqrt(np.mean(r[mask, col] ** 2)))

    out = {"seeds": args.seeds, "metres_per_tour": args.metres, "frames": len(r), "near_m": args.near_m,
           "map_kerb_radius_m": config.kerb_radius_m,
           "registrations_taken": float(r[:, 5].mean()), "step_ms_median": float(np.median(r[:, 6]) * 1e3)}
    for name, mask in (("all", np.ones(len(r), bool)), ("near_junctions", near), ("elsewhere", ~near)):
        out[name] = {"frames": int(mask.sum()),
                     "localised_rms_along_m": rms(0, mask), "localised_rms_across_m": rms(1, mask),
                     "localised_mean_along_m": float(r[mask, 0].mean()),
                     "localised_mean_across_m": float(r[mask, 1].mean()),
                     "gps_rms_along_m": rms(2, mask), "gps_rms_across_m": rms(3, mask),
                     "localised_p95_along_m": float(np.percentile(np.abs(r[mask, 0]), 95))}
    for name in ("all", "near_junctions", "elsewhere"):
        o = out[name]
        print(f"{name:15s} {o['frames']:5d} frames: along {o['localised_rms_along_m']:.2f} m (95 %: "
              f"{o['localised_p95_along_m']:.2f}; mean {o['localised_mean_along_m']:+.2f}), across "
              f"{o['localised_rms_across_m']:.2f} m (mean {o['localised_mean_across_m']:+.2f}); "
              f"GPS {o['gps_rms_along_m']:.2f} / {o['gps_rms_across_m']:.2f} m")
    print(f"registrations taken in {out['registrations_taken']:.0%} of frames, {out['step_ms_median']:.1f} ms a frame (median)")
    out["approaches"] = [{"node": int(node), "maneuver": m, "frames": len(e),
                          "localised_mean_along_m": float(np.mean(e)),
                          "localised_rms_along_m": float(np.sqrt(np.mean(np.square(e))))}
                         for (node, m), e in sorted(approaches.items()) if e]
    print(f"along the road in the {args.near_m:g} m before each corner (+: the map shows the corner early):")
    for a in out["approaches"]:
        print(f"  node {a['node']:3d} {a['maneuver']:5s} {a['frames']:4d} frames: "
              f"mean {a['localised_mean_along_m']:+.2f} m, RMS {a['localised_rms_along_m']:.2f} m")
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
