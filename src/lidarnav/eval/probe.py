"""`lidarnav probe`: how a policy's instantaneous command answers where the car stands in its lane.

The sensor is placed on straight stretches of a town at lateral offsets (left +) and yaw errors
(counter-clockwise +) from the lane centre; one scan is cast at each pose and the policy's x_0 is
read through the deployment runtime with no fusion. The least-squares slopes of x_0 over the
offset (1/m per m) and over the yaw (1/m per rad) are the policy's centring and heading gains: a
policy that keeps and regains its lane needs both clearly negative. For scale, pure pursuit with
lookahead L has -2 / L^2 and -2 / L (the simulator's expert at 10 m/s: about -0.03 and -0.25).

A navigation policy gets the route map rendered at the true pose (a diagnostic of the response,
not a drive: driving uses the noisy GPS).

Beside the real offsets, the probe also shifts the centre pose's scan sideways, as the training's
shift augmentation does (`max_shift_m`): a shifted scan keeps the sensor-centred pattern of the
rings and shadows where a real offset would move it, so a policy that answers shifted scans more
strongly than real offsets has learnt to read the augmentation, not the lane.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarnav.deploy.runtime import GpsFix, Odometry, Runtime
from lidarnav.eval.closed_loop import Town
from lidarnav.eval.scenarios import Scenario, lane_stable_path, straightest_start
from lidarnav.files import json_safe, write_json
from lidarnav.models.checkpoint import resolve_checkpoint
from lidarnav.sim.lidar import LidarConfig

DEFAULT_OFFSETS = (-1.0, -0.5, 0.0, 0.5, 1.0)
DEFAULT_YAWS_DEG = (-10.0, -5.0, 0.0, 5.0, 10.0)


@dataclass
class ProbeResult:
    """x_0 at each spot: [spots, offsets] on the lane heading, [spots, yaws] on the lane centre,
    [spots, offsets] for the centre scan shifted as if by each offset."""

    offsets: np.ndarray  # m, left +
    yaws: np.ndarray  # rad, CCW +
    x0_offset: np.ndarray
    x0_yaw: np.ndarray
    x0_shifted: np.ndarray

    @staticmethod
    def _slope(u: np.ndarray, x0: np.ndarray) -> float:
        """The least-squares slope of x_0 over u; NaN for fewer than two distinct u (no slope to fit)."""
        if len(np.unique(u)) < 2:
            return math.nan
        return float(np.polyfit(np.tile(u, len(x0)), x0.ravel(), 1)[0])

    @property
    def centring_gain(self) -> float:
        """d x_0 / d offset, 1/m of curvature per m (negative: steers back to the centre)."""
        return self._slope(self.offsets, self.x0_offset)

    @property
    def shifted_centring_gain(self) -> float:
        """d x_0 / d offset for shifted scans (the shift augmentation's view of an offset)."""
        return self._slope(self.offsets, self.x0_shifted)

    @property
    def heading_gain(self) -> float:
        """d x_0 / d yaw, 1/m per rad (negative: turns back to the lane heading)."""
        return self._slope(self.yaws, self.x0_yaw)

    def to_json(self) -> dict:
        """As strict JSON: a gain with no slope to fit is null."""
        return json_safe({"offsets_m": self.offsets.tolist(), "yaws_rad": self.yaws.tolist(),
                          "x0_offset": self.x0_offset.tolist(), "x0_yaw": self.x0_yaw.tolist(),
                          "x0_shifted": self.x0_shifted.tolist(), "centring_gain": self.centring_gain,
                          "heading_gain": self.heading_gain, "shifted_centring_gain": self.shifted_centring_gain})


def probe(runtime: Runtime, world, lidar, spots: Sequence[tuple[float, float, float]],
          offsets: Sequence[float] = DEFAULT_OFFSETS, yaws: Sequence[float] = np.radians(DEFAULT_YAWS_DEG),
          seed: int = 0, route=None, projection=None, wheelbase: float = 2.7) -> ProbeResult:
    """x_0 of `runtime`'s policy at each spot (x, y, lane heading) of the lane centre, shifted by
    each offset and turned by each yaw. `world` and `lidar` cast the scans (seeded by `seed`); a
    map-taking policy also needs the town's `route` (RouteMapper) and `projection`."""
    if runtime.uses_map and (route is None or projection is None):
        raise ValueError("a navigation policy needs the route and the town's projection to be probed")
    offsets, yaws = np.asarray(offsets, float), np.asarray(yaws, float)
    rng = np.random.default_rng(seed)

    def x0(x: float, y: float, heading: float, offset: float, yaw: float, shift: float = 0.0) -> float:
        """x_0 at the pose, or (shift != 0) at the centre with the scan moved right by `shift`."""
        # (car_x, car_y) is the rear axle, as in the closed loop
        car_x, car_y = x - offset * math.sin(heading), y + offset * math.cos(heading)
        pose = world.sensor_pose(car_x, car_y, heading + yaw, wheelbase)
        gps = None
        if runtime.uses_map:
            lat, lon = projection.to_latlon(np.array([car_x]), np.array([car_y]))
            gps = GpsFix(float(lat[0]), float(lon[0]), heading + yaw)
        scan = lidar.scan(pose, rng)
        scan[:, 1] -= shift  # as data.augment shifts a sample (the car `shift` m further left)
        runtime.reset()
        runtime.step(scan, Odometry(0.0, 0.0, 0.0), gps, route)
        return float(runtime.last.prediction[0])

    x0_offset = np.array([[x0(*spot, d, 0.0) for d in offsets] for spot in spots])
    x0_yaw = np.array([[x0(*spot, 0.0, a) for a in yaws] for spot in spots])
    x0_shifted = np.array([[x0(*spot, 0.0, 0.0, d) for d in offsets] for spot in spots])
    return ProbeResult(offsets, yaws, x0_offset, x0_yaw, x0_shifted)


def straight_spots(town, count: int, seed: int = 0, ahead: float = 40.0) -> list:
    """`count` (lane path, (x, y, heading)) pairs at the straightest stretch of lane-stable routes."""
    graph = town.network.graph()
    rng = np.random.default_rng(seed)
    spots = []
    for _ in range(count):
        path = lane_stable_path(graph, rng, 2 * ahead)
        (x, y), heading = path.at(straightest_start(path, ahead))
        spots.append((path, (float(x), float(y), float(heading))))
    return spots


def _run(args: argparse.Namespace) -> int:
    try:
        checkpoint = resolve_checkpoint(args.checkpoint)
    except FileNotFoundError as e:
        raise SystemExit(f"lidarnav probe: error: {e}") from None
    runtime = Runtime(checkpoint, "none")
    with tempfile.TemporaryDirectory() as tmp:
        town = Town.load(Scenario("lane", "probe", args.town, 0).write_town(Path(tmp)),
                         LidarConfig(azimuth_steps=args.azimuth_steps))
        results = []
        for path, spot in straight_spots(town, args.spots, args.seed):
            results.append(probe(runtime, town.world, town.lidar, [spot], args.offsets, np.radians(args.yaws),
                                 args.seed, town.route_mapper(path), town.network.projection))
    stacked = (np.concatenate([getattr(r, f) for r in results]) for f in ("x0_offset", "x0_yaw", "x0_shifted"))
    merged = ProbeResult(results[0].offsets, results[0].yaws, *stacked)
    print(f"{checkpoint.name} on {args.town}, {args.spots} straight spots:")
    print(f"  centring gain {merged.centring_gain:+.4f} 1/m per m    (x_0 by offset: "
          + ", ".join(f"{d:+g} m {v:+.4f}" for d, v in zip(merged.offsets, merged.x0_offset.mean(0))) + ")")
    print(f"  heading gain  {merged.heading_gain:+.4f} 1/m per rad  (x_0 by yaw: "
          + ", ".join(f"{math.degrees(a):+g} deg {v:+.4f}" for a, v in zip(merged.yaws, merged.x0_yaw.mean(0))) + ")")
    ratio = merged.shifted_centring_gain / merged.centring_gain if merged.centring_gain else math.nan
    print(f"  shifted scans {merged.shifted_centring_gain:+.4f} 1/m per m    (the centre scan shifted as the shift "
          f"augmentation does: {ratio:.1f}x the centring gain; far more than 1x means the policy reads the augmentation)")
    if args.json:
        write_json(Path(args.json), {"checkpoint": str(checkpoint), "town": args.town, **merged.to_json()})
    return 0


def add_probe(sub: argparse._SubParsersAction) -> None:
    """`lidarnav probe`: a policy's centring and heading gains."""
    p = sub.add_parser("probe", help="a policy's command against lateral offset and yaw on straight lanes")
    p.add_argument("--checkpoint", required=True, metavar="CKPT",
                   help="policy checkpoint: a file or a role of checkpoints/index.json (lidar, nav, ...)")
    p.add_argument("--town", default="dev-0", help="a town (`lidarnav drive --help` names them) or an OSM file; "
                                                  "choose on dev towns (default %(default)s)")
    p.add_argument("--spots", type=int, default=4, help="straight stretches to probe (default %(default)s)")
    p.add_argument("--offsets", type=float, nargs="+", default=list(DEFAULT_OFFSETS), metavar="M")
    p.add_argument("--yaws", type=float, nargs="+", default=list(DEFAULT_YAWS_DEG), metavar="DEG")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--azimuth-steps", type=int, default=LidarConfig.azimuth_steps)
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=_run)
