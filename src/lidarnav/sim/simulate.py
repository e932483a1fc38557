"""`lidarnav simulate`: drive the expert through a town and log the drive as a real car would.

The town is a procedural training town (an integer seed), a named town (`sim.splits`: validation
drives are simulated in dev towns; a test-split town is refused) or an OSM file. The world mesh
is built from it, the expert drives a random route through its road graph, and every 10 Hz frame
is written through `DriveWriter` (KITTI raw layout, map.osm, route.json, maneuvers.txt): the LiDAR scan,
the OXTS packet from the simulated INS and GPS, and the expert's maneuver label. Nothing of the
simulator's internal state goes into the log. A top-down PNG of the town with the driven path
is written beside the drive.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarnav.data.drive import DriveWriter
from lidarnav.data.osm import read_osm
from lidarnav.sim import splits
from lidarnav.sim.expert import DriverParams, ExpertDriver
from lidarnav.sim.lanepath import lane_path
from lidarnav.sim.lidar import LidarConfig, LidarSensor
from lidarnav.sim.route import SEEK_SIDES, random_route
from lidarnav.sim.sensors import GPS_SIGMA_M, CoarseGps, OxtsSensor
from lidarnav.sim.town import TownSpec, write_town
from lidarnav.sim.vehicle import Vehicle, VehicleParams
from lidarnav.sim.world import build_world, plot_topdown

START_TIME = 1_622_548_800.0  # 2021-06-01 12:00:00 UTC, the first frame's timestamp


@dataclass(frozen=True)
class SimulationSummary:
    """What a simulated drive holds: frames, metres driven, seconds simulated, maneuver counts."""

    frames: int
    distance_m: float
    duration_s: float
    maneuvers: dict[str, int]
    out: Path


def _as_osm_xml(source: Path, target: Path) -> Path:
    """Copy any OSM format libosmium reads (.pbf, .osm.gz, .osm.bz2, .osm) to plain OSM XML."""
    import osmium

    tmp = target.with_name(target.name + ".tmp.osm")
    writer = osmium.SimpleWriter(str(tmp))
    try:
        for obj in osmium.FileProcessor(str(source)):
            writer.add(obj)
    except RuntimeError as e:
        raise ValueError(f"cannot read OSM file {source}: {e}") from e
    finally:
        writer.close()
    os.replace(tmp, target)
    return target


def simulate_drive(town: str | int, out: str | os.PathLike, km: float, seed: int = 0,
                   lidar_config: LidarConfig = LidarConfig(),
                   driver_params: DriverParams = DriverParams(),
                   gps_sigma: float = GPS_SIGMA_M, seek_turn_deg: float | None = None,
                   seek_side: str = "both", town_spec: TownSpec = TownSpec(), progress: bool = True) -> SimulationSummary:
    """Simulate a drive of about `km` kilometres in `town` (seed or OSM file) into folder `out`.

    The drive ends early when the route does (a one-way trap in a real map); the summary says
    how far it went. `seed` fixes the world details, the route, the driver's steering disturbance
    and all sensor noise: the same arguments give the same bits. `gps_sigma`: the logged GPS
    fixes' error (m per axis, sensors.CoarseGps). `seek_turn_deg`: plan the route through the
    corners that turn by at least that many degrees, towards `seek_side` (route.random_route's
    seek_turn and seek_side).
    `town_spec`: how a procedural town (an integer `town`) is generated.
    """
    from tqdm import tqdm

    if not km > 0:
        raise ValueError(f"km must be positive, got {km}")
    out = Path(out)
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5)]
    rng_route, rng_driver, rng_imu, rng_gps, rng_lidar = streams
    if splits.split_of(str(town)) == "test":
        raise ValueError(f"town {town} is of the test split, which only reports: no drive is simulated there "
                         f"(simulate training drives in train towns, validation drives in dev towns)")
    with tempfile.TemporaryDirectory() as tmp:
        if isinstance(town, int) or str(town).lstrip("-").isdigit():
            osm = write_town(Path(tmp) / "town.osm", int(town), "train", town_spec)
        else:
            source = splits.write_town(str(town), tmp)
            osm = source if source.suffix == ".osm" else _as_osm_xml(source, Path(tmp) / "town.osm")
        net = read_osm(osm)
        world = build_world(net, seed=seed)
        graph = net.graph()
        path = lane_path(graph, random_route(
            graph, rng_route, 1000.0 * km + 2 * driver_params.max_lookahead,
            seek_turn=None if seek_turn_deg is None else math.radians(seek_turn_deg), seek_side=seek_side))
        route_lat, route_lon = net.projection.to_latlon(path.centreline[:, 0], path.centreline[:, 1])
        writer = DriveWriter(out, map_osm=osm, route_latlon=np.stack([route_lat, route_lon], 1))
    lidar = LidarSensor(world, lidar_config)
    params = VehicleParams()
    driver = ExpertDriver(path, rng_driver, driver_params)
    (x0, y0), yaw0 = path.at(0.0)
    car = Vehicle(params, x=float(x0), y=float(y0), yaw=yaw0)
    ins = OxtsSensor(net.projection, rng_imu, gps=CoarseGps(rng_gps, sigma=gps_sigma))
    counts: dict[str, int] = {}
    driven = []
    goal = min(1000.0 * km, path.length - driver_params.max_lookahead)
    with tqdm(total=round(goal), unit="m", desc="simulate", disable=not progress) as bar:
        while car.state.distance < goal and not driver.finished:
            state = car.state
            cmd = driver.act(state)
            pose = world.sensor_pose(state.x, state.y, state.yaw, params.wheelbase)
            scan = lidar.scan(pose, rng_lidar)
            packet = ins.packet(state, z=pose[2], roll=pose[5], pitch=pose[4])
            writer.write_frame(scan, packet, START_TIME + state.t, maneuver=cmd.maneuver)
            counts[cmd.maneuver] = counts.get(cmd.maneuver, 0) + 1
            driven.append(pose[:2])
            car.step(cmd.curvature, cmd.speed)
            bar.update(min(round(car.state.distance), bar.total) - bar.n)
    plot_topdown(world, np.array(driven), out / "town.png")
    return SimulationSummary(len(writer), car.state.distance, car.state.t, counts, out)


def _run(args: argparse.Namespace) -> int:
    s = simulate_drive(args.town, args.out, args.km, args.seed,
                       driver_params=DriverParams(cruise_speed=args.cruise_speed, steer_noise_std=args.steer_noise,
                                                  swerve_every=args.swerve_every, swerve_curvature=args.swerve_curvature,
                                                  swerve_in_turns=args.swerve_in_turns, drift_every=args.drift_every,
                                                  drift_offset=args.drift_offset,
                                                  drift_right_offset=args.drift_right_offset),
                       gps_sigma=args.gps_sigma, seek_turn_deg=args.seek_turns, seek_side=args.seek_side,
                       town_spec=TownSpec(diagonal_prob=args.diagonals))
    share = ", ".join(f"{k} {v}" for k, v in sorted(s.maneuvers.items()))
    print(f"wrote {s.frames} frames, {s.distance_m / 1000:.2f} km in {s.duration_s:.0f} s "
          f"simulated to {s.out} ({share}); top-down view: {s.out / 'town.png'}")
    return 0


def add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="drive the expert through a town, write a KITTI-layout drive")
    p.add_argument("--town", required=True,
                   help="a procedural training town's seed (an integer), a named town (dev-<i>, track or a dev "
                        "extract, for validation drives: `lidarnav drive --help` lists them) or an OSM file; "
                        "the test split's towns are refused")
    p.add_argument("--km", type=float, required=True, help="kilometres to drive")
    p.add_argument("--out", required=True, help="drive folder to create")
    p.add_argument("--seed", type=int, default=0, help="world details, route, driver and sensor noise")
    p.add_argument("--cruise-speed", type=float, default=DriverParams.cruise_speed, metavar="M/S",
                   help="the expert's speed on straight roads, m/s (default %(default)s); it slows for "
                        "curves and turns, and steers for a point 0.8 s (at least 4 m) ahead")
    p.add_argument("--steer-noise", type=float, default=DriverParams.steer_noise_std, metavar="STD",
                   help="the driver's steering disturbance, 1/m of curvature (default %(default)s): "
                        "how far the car strays from the lane centre and is steered back")
    p.add_argument("--swerve-every", type=float, default=DriverParams.swerve_every, metavar="M",
                   help="swerve off the lane centre about every M metres and recover, for recovery data "
                        "(the swerves, and the frames after one while the car still turns away from the "
                        "path, are labelled junk; default %(default)s: never)")
    p.add_argument("--swerve-curvature", type=float, default=DriverParams.swerve_curvature, metavar="1/M",
                   help="the largest curvature a swerve holds for its second (default %(default)s; each "
                        "swerve draws 0.4-1 of it): at 5 m/s, 0.2 turns the car by up to 27 deg")
    p.add_argument("--swerve-in-turns", action="store_true",
                   help="swerves also in turns: the turn steered too little or too tight for a moment, then recovered")
    p.add_argument("--drift-every", type=float, default=DriverParams.drift_every, metavar="M",
                   help="drift up to --drift-offset m left of the lane centre about every M metres, hold "
                        f"it for {DriverParams.drift_m:g} m and steer back, for returns from a standing offset "
                        "(the drift is labelled junk; default %(default)s: never)")
    p.add_argument("--drift-offset", type=float, default=DriverParams.drift_offset, metavar="M",
                   help="the largest offset of a drift, m (default %(default)s; each draws 0.5-1 of it)")
    p.add_argument("--drift-right-offset", type=float, default=DriverParams.drift_right_offset, metavar="M",
                   help="send half the drifts right of the lane centre instead, up to M m (default "
                        "%(default)s: all go left; the kerb is nearer on the right)")
    p.add_argument("--gps-sigma", type=float, default=GPS_SIGMA_M, metavar="M",
                   help="the GPS fixes' slowly wandering error, m per axis (default %(default)s)")
    p.add_argument("--seek-turns", type=float, default=None, metavar="DEG",
                   help="plan the route through the town's corners that turn by at least DEG degrees, "
                        "for data with the sharp corners a random route seldom drives (default: a random route)")
    p.add_argument("--seek-side", choices=sorted(SEEK_SIDES), default="both",
                   help="with --seek-turns, only the corners turning this way (default %(default)s)")
    p.add_argument("--diagonals", type=float, default=TownSpec.diagonal_prob, metavar="SHARE",
                   help="share of a procedural town's blocks crossed by a diagonal street (default "
                        "%(default)s); where a diagonal meets the lattice it makes the acute corners")
    p.set_defaults(func=_run)
