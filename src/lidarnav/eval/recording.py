"""Rerun recordings of drives and of closed-loop episodes (`lidarnav view`).

A recording (.rrd) opens in the Rerun viewer (`rerun FILE.rrd`) on two timelines, `frame` (the
frame index) and `time` (seconds from the first frame). Entities, east-north-up metres from the
first GPS fix (a drive) or the town's frame (an episode):

    world/map/roads, world/map/route   the road network and the route, line strips (static)
    world/path                         the car's path so far
    world/car                          the car's pose (a transform: position and orientation)
    world/car/scan                     a drive's scan in the car's frame, under the car's pose,
                                       so it shows in the world view and, with the view's
                                       origin at world/car, in the car's frame; coloured by
                                       height, thinned to one point per `THIN_VOXEL_M` voxel
    world/interventions                an episode's interventions, markers where they happened
    policy/route_map                   the route map the policy was given (a recorded episode)
    signals/...                        scalars: a drive's lookahead curvature labels, speed and
                                       yaw rate; an episode's command, prediction, variance,
                                       fusion age, offset, heading error and LiDAR failures

An episode is recorded two ways: from the trace in `lidarnav drive --json` results (no scans:
`record_episode`), or as it is driven, scans, maps and every lookahead included, by the
`EpisodeRecorder` observer (`lidarnav drive --record DIR`, one .rrd per episode).

The blueprint lays out the world view, the car's view and the signals. Thinning: a full
HDL-64E scan has some 120k points (1.9 MB a frame); one point per 0.4 m voxel (the cpu models'
resolution: what the network sees) keeps some 15k, so that a 300 m episode's recording stays
far under 200 MB.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarnav.data.drive import Drive, DriveError
from lidarnav.data.rosbag import rpy_to_quaternion
from lidarnav.data.labels import LabelConfig, lookahead_labels
from lidarnav.data.osm import LocalProjection, read_osm

THIN_VOXEL_M = 0.4
_CELL_OFFSET = 1 << 20  # voxel indices within +-2^20 pack into 21 bits each
APPLICATION = "lidarnav"
EPISODE_SIGNALS = ("curvature", "policy", "prediction", "variance", "fusion_age", "offset", "heading_error")


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise SystemExit("lidarnav view needs the Rerun SDK: pip install 'lidarnav[view]' (or rerun-sdk)") from None
    return rr


def thin(points: np.ndarray, voxel: float = THIN_VOXEL_M) -> np.ndarray:
    """One point (the first) of `points` [N, >= 3] per cubic voxel of edge `voxel` metres."""
    if len(points) == 0:
        return points
    cells = np.floor(points[:, :3] / voxel).astype(np.int64) + _CELL_OFFSET
    if (cells < 0).any() or (cells >= 2 * _CELL_OFFSET).any():
        raise ValueError(f"points farther than {_CELL_OFFSET * voxel:g} m from the origin cannot be thinned")
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]  # one integer a cell: a 1-D unique is fast
    _, first = np.unique(keys, return_index=True)
    return points[np.sort(first)]


def height_colours(z: np.ndarray, low: float = -2.0, high: float = 3.0) -> np.ndarray:
    """RGB uint8 [N, 3] from blue (z <= low) through green to red (z >= high), m in the car's frame."""
    u = np.clip((np.asarray(z, dtype=np.float64) - low) / (high - low), 0.0, 1.0)
    rgb = np.stack([np.clip(2 * u - 1, 0, 1), 1 - np.abs(2 * u - 1), np.clip(1 - 2 * u, 0, 1)], axis=1)
    return (255 * rgb).astype(np.uint8)


def _blueprint(rr, signals: list[str]):
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial3DView(origin="/world", name="world"),
                     rrb.Spatial3DView(origin="/world/car", contents="/world/car/**", name="car")),
        rrb.Vertical(*(rrb.TimeSeriesView(origin=f"/signals/{s}", name=s) for s in signals)),
        column_shares=[2, 1]))


def _log_map(rr, rec, osm: Path, projection: LocalProjection, route_xy: np.ndarray | None) -> None:
    net = read_osm(osm, projection)
    rec.log("world/map/roads", rr.LineStrips3D([np.column_stack([r.xy, np.zeros(len(r.xy))]) for r in net.roads],
                                               colors=[110, 110, 110], radii=0.15), static=True)
    if route_xy is not None:
        rec.log("world/map/route", rr.LineStrips3D([np.column_stack([route_xy, np.full(len(route_xy), 0.05)])],
                                                   colors=[40, 120, 255], radii=0.4), static=True)


def record_drive(drive: str | os.PathLike, out: str | os.PathLike, thin_voxel: float = THIN_VOXEL_M,
                 labels: LabelConfig = LabelConfig(), progress: bool = True) -> Path:
    """Write the recording of a drive (module docstring); bad frames are skipped, as `Drive.frames` does."""
    rr = _rerun()
    drive = Drive(drive)
    if not drive.has_oxts:
        raise DriveError(f"{drive.path} has no OXTS: a recording needs the car's poses")
    oxts, times = drive.oxts, drive.timestamps
    good = np.flatnonzero(np.isfinite(oxts["lat"]) & np.isfinite(oxts["lon"]))
    if len(good) == 0:
        raise DriveError(f"{drive.path} has no OXTS record with a GPS fix")
    projection = LocalProjection(float(oxts["lat"][good[0]]), float(oxts["lon"][good[0]]))
    x, y = projection.to_xy(oxts["lat"], oxts["lon"])
    z = oxts["alt"] - oxts["alt"][good[0]]
    lab = lookahead_labels(drive.oxts_timestamps, oxts["wz"], oxts["vf"], labels)
    label_of = dict(zip(lab.frames.tolist(), lab.y))
    signals = ["curvature_labels", "speed", "yaw_rate"]
    rec = rr.RecordingStream(APPLICATION)
    out = Path(out)
    rec.save(out)
    rec.send_blueprint(_blueprint(rr, signals))
    if drive.map_path is not None:
        route = drive.route
        _log_map(rr, rec, drive.map_path, projection,
                 None if route is None else np.stack(projection.to_xy(route[:, 0], route[:, 1]), axis=1))
    path: list[list[float]] = []
    for i in tqdm(range(len(drive)), desc=f"record {drive.name}", unit="frame", disable=not progress):
        if not (np.isfinite(x[i]) and np.isfinite(y[i])):
            continue
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(times[i] - times[0]))
        row = oxts[i]
        rec.log("world/car", rr.Transform3D(translation=[x[i], y[i], z[i]],
                                            quaternion=rpy_to_quaternion(row["roll"], row["pitch"], row["yaw"])))
        path.append([float(x[i]), float(y[i]), float(z[i])])
        rec.log("world/path", rr.LineStrips3D([path], colors=[255, 200, 0], radii=0.2))
        if drive.has_scans:
            try:
                scan = thin(drive.scan(i), thin_voxel)
                rec.log("world/car/scan", rr.Points3D(scan[:, :3], colors=height_colours(scan[:, 2]), radii=0.06))
            except DriveError as err:  # a bad scan: reported, the frame's other parts still logged
                drive.report(err)
        if i in label_of:
            rec.log("signals/curvature_labels", rr.Scalars(label_of[i]))
        rec.log("signals/speed", rr.Scalars(float(row["vf"])))
        rec.log("signals/yaw_rate", rr.Scalars(float(row["wz"])))
    rec.flush()
    return out


def _episode(data: dict, name: str | None) -> tuple[int, dict]:
    results = data["results"]
    if not results:
        raise ValueError("the results hold no episode")
    names = [f"{r['scenario']} | {r['controller']}" for r in results]
    if name is None:
        return 0, results[0]
    matches = [i for i, n in enumerate(names) if name == n or name == results[i]["scenario"]]
    if len(matches) != 1:
        shown = "\n  ".join(names[:20]) + ("\n  ..." if len(names) > 20 else "")
        raise ValueError(f"--episode {name!r} names {'no' if not matches else len(matches)} episodes; "
                         f"name one as 'SCENARIO | CONTROLLER' of:\n  {shown}")
    return matches[0], results[matches[0]]


def record_episode(results: str | os.PathLike, out: str | os.PathLike, episode: str | None = None) -> Path:
    """Write the recording of one episode of `lidarnav drive --json` results (module docstring):
    its path, pose, interventions and signals from the trace, the town's roads."""
    rr = _rerun()
    data = json.loads(Path(results).read_text())
    _, ep = _episode(data, episode)
    trace = {k: np.asarray(v, dtype=np.float64) for k, v in ep["trace"].items()}
    rec = rr.RecordingStream(APPLICATION)
    out = Path(out)
    rec.save(out)
    signals = list(EPISODE_SIGNALS) + ["lidar_failure"]
    rec.send_blueprint(_blueprint(rr, signals))
    roads = data.get("towns", {}).get(ep["town"], [])
    if roads:
        rec.log("world/map/roads", rr.LineStrips3D([np.column_stack([r, np.zeros(len(r))]) for r in map(np.asarray, roads)],
                                                   colors=[110, 110, 110], radii=0.15), static=True)
    heading = np.unwrap(np.arctan2(np.gradient(trace["y"]), np.gradient(trace["x"]))) if len(trace["x"]) > 1 else np.zeros(1)
    for i, t in enumerate(trace["t"]):
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(t - trace["t"][0]))
        rec.log("world/car", rr.Transform3D(translation=[trace["x"][i], trace["y"][i], 0.0],
                                            quaternion=rpy_to_quaternion(0.0, 0.0, float(heading[i]))))
        rec.log("world/path", rr.LineStrips3D([np.column_stack([trace["x"][:i + 1], trace["y"][:i + 1], np.zeros(i + 1)])],
                                              colors=[255, 200, 0], radii=0.2))
        for key in EPISODE_SIGNALS:
            if np.isfinite(trace[key][i]):
                rec.log(f"signals/{key}", rr.Scalars(float(trace[key][i])))
        rec.log("signals/lidar_failure", rr.Scalars(float(trace["fault"][i])))
    if ep["interventions"]:
        at = np.array([np.interp(iv[0], trace["t"], trace["x"]) for iv in ep["interventions"]])
        yt = np.array([np.interp(iv[0], trace["t"], trace["y"]) for iv in ep["interventions"]])
        rec.log("world/interventions", rr.Points3D(np.column_stack([at, yt, np.ones(len(at))]), colors=[255, 0, 0],
                                                   radii=1.0, labels=["intervention"] * len(at)), static=True)
    rec.flush()
    return out


class EpisodeRecorder:
    """A closed-loop observer (closed_loop.Observer) that records its episode as it is driven:
    the scan the car's LiDAR gave (in the sensor's frame, under its pose), the route map the
    policy was given (policy/route_map: roads red, route blue), the command, each lookahead's
    prediction and variance, the fusion age, offset, heading error, latency and the failures,
    and the interventions where they happen. Poses are the simulator's true ones (for looking
    at, never given to the policy)."""

    def __init__(self, out: str | os.PathLike, thin_voxel: float = THIN_VOXEL_M) -> None:
        self.out, self.thin_voxel = Path(out), thin_voxel

    def begin(self, town, path, controller) -> None:
        from lidarnav.sim.faults import FAULT_KINDS
        from lidarnav.sim.vehicle import VehicleParams

        self.rr = rr = _rerun()
        self.rec = rr.RecordingStream(APPLICATION)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(self.out)
        self.town, self.wheelbase, self.lidar_kinds = town, VehicleParams().wheelbase, set(FAULT_KINDS)
        self.frame, self.path, self.interventions = 0, [], []
        self.rec.send_blueprint(_blueprint(rr, ["command", "prediction", "variance", "fusion_age", "offset",
                                                "heading_error", "lidar_failure"]))
        self.rec.log("world/map/roads", rr.LineStrips3D([np.column_stack([r.xy, np.zeros(len(r.xy))]) for r in town.network.roads],
                                                        colors=[110, 110, 110], radii=0.15), static=True)
        self.rec.log("world/map/route", rr.LineStrips3D([np.column_stack([path.centreline, np.full(len(path.centreline), 0.05)])],
                                                        colors=[40, 120, 255], radii=0.4), static=True)

    def step(self, step) -> None:
        rr, rec, state, info = self.rr, self.rec, step.frame.truth, step.info
        rec.set_time("frame", sequence=self.frame)
        rec.set_time("time", duration=float(state.t))
        self.frame += 1
        x, y, z, yaw, pitch, roll = self.town.world.sensor_pose(state.x, state.y, state.yaw, self.wheelbase)
        rec.log("world/car", rr.Transform3D(translation=[x, y, z], quaternion=rpy_to_quaternion(roll, pitch, yaw)))
        scan = thin(np.asarray(step.frame.scan, dtype=np.float32).reshape(-1, 4), self.thin_voxel)
        rec.log("world/car/scan", rr.Points3D(scan[:, :3], colors=height_colours(scan[:, 2]), radii=0.06))
        self.path.append([state.x, state.y, 0.1])
        rec.log("world/path", rr.LineStrips3D([self.path], colors=[255, 200, 0], radii=0.2))
        if step.intervened:
            self.interventions.append([state.x, state.y, 1.0])
            rec.log("world/interventions", rr.Points3D(self.interventions, colors=[255, 0, 0], radii=1.0))
        rec.log("signals/command", rr.Scalars(step.command))
        rec.log("signals/offset", rr.Scalars(step.offset))
        rec.log("signals/heading_error", rr.Scalars(step.heading_error))
        rec.log("signals/lidar_failure", rr.Scalars(float(bool(self.lidar_kinds & set(step.fault.split("+"))))))
        if info is None:
            return
        for k, (value, var) in enumerate(zip(info.prediction, info.variance)):
            rec.log(f"signals/prediction/k{k}", rr.Scalars(float(value)))
            if np.isfinite(var):
                rec.log(f"signals/variance/k{k}", rr.Scalars(float(var)))
        rec.log("signals/fusion_age", rr.Scalars(info.fusion_age_m))
        rec.log("signals/latency_ms", rr.Scalars(1000.0 * info.latency_s))
        if info.route_map is not None:
            roads, route = (np.clip(255 * c, 0, 255).astype(np.uint8) for c in info.route_map[:2])
            rec.log("policy/route_map", rr.Image(np.stack([roads, np.zeros_like(roads), route], axis=-1)))

    def end(self, episode) -> None:
        self.rec.flush()


def _view(args: argparse.Namespace) -> int:
    source = Path(args.source)
    try:
        if source.is_dir():
            out = record_drive(source, args.out)
        elif source.suffix == ".json":
            out = record_episode(source, args.out, args.episode)
        else:
            raise ValueError(f"{source} is neither a drive folder nor a results .json of lidarnav drive")
    except (ValueError, DriveError) as e:
        raise SystemExit(f"lidarnav view: error: {e}") from None
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB); open it with: rerun {out}")
    return 0


def add_view(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav view` sub-command."""
    p = sub.add_parser("view", help="a Rerun recording (.rrd) of a drive or of a closed-loop episode")
    p.add_argument("source", metavar="DRIVE|RESULTS.json", help="a drive folder, or the results of lidarnav drive --json")
    p.add_argument("--episode", metavar="NAME", help="which episode of the results ('SCENARIO | CONTROLLER' or a "
                                                     "scenario driven once; default: the first)")
    p.add_argument("--out", required=True, metavar="FILE.rrd", help="the recording to write")
    p.set_defaults(func=_view)
