"""Preparing drives into the sample cache: `prepare` writes, `data.cache.SampleCache` reads.

`prepare(drives, out)` (the `lidarnav prepare` command) turns each drive's labelled frames
into samples: voxel coords (int16, at `voxel_size`), voxel features (mean point x y z
reflectance, float16 by default), the lookahead labels y_0..y_{K-1} (float32), the maneuver code
(int8, index into MANEUVERS: from the drive's maneuvers.txt, else from route and map,
else from the curvature) and, when the drive has map.osm and route.json, the route map
(uint8 [2, S, S]), drawn at the position the LiDAR localises against the map (`data.localise`;
`localise=False`: at the GPS fix). Layout::

    CACHE/cache.json                 the PrepareConfig it was built with
    CACHE/shards/<drive>-<j>/        one shard: up to shard_size consecutive samples of a drive
        coords.npy feats.npy         all samples' voxels, concatenated
        offsets.npy                  int64 [n + 1]: sample i is rows offsets[i]:offsets[i+1]
        y.npy maneuver.npy frame.npy [n, K], [n], [n]
        map.npy                      uint8 [n, 2, S, S], only for drives with a map
        route.npy                    float32 [n, P, 2], the route ahead (routemap.RouteMapper.route_ahead),
                                     only for drives with a map and MapConfig.route_points > 0
        bad_frames.json              frames of the shard's range reported and skipped
    CACHE/tracks/<drive>.npy         float64 [frames, 2]: every frame's localised position (world
                                     m, NaN where unusable), for a rerun

A shard or track is written under a temporary name and renamed into place, so a killed run
leaves only whole ones, and a rerun skips them (resumable). `data.cache.SampleCache` memory-maps the shards.

`prepare(..., maps_from=CACHE)` (`--maps-from`) draws only the route maps (and points) again, with another
MapConfig, and takes everything else from a cache of the same drives: a map encoding is tried in
minutes, from drives whose scans were deleted after they were prepared.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarnav.data.drive import MANEUVERS, BadFrameError, Drive, DriveError
from lidarnav.data.labels import LabelConfig, derive_maneuvers, lookahead_labels
from lidarnav.data.points import MIN_RANGE, VOXEL_SIZE, prepare_points
from lidarnav.data.localise import localise_drive
from lidarnav.data.routemap import MapConfig, RouteMapper, match_to_route
from lidarnav.files import write_atomic

log = logging.getLogger(__name__)

CONFIG_FILE = "cache.json"
SHARDS = "shards"
TRACKS = "tracks"
_INT16 = np.iinfo(np.int16)
MAP_FILES = ("map.npy", "route.npy")  # what --maps-from draws again


@dataclass(frozen=True)
class PrepareConfig:
    """How samples are made; stored in the cache and checked when a run resumes."""

    voxel_size: float = VOXEL_SIZE
    min_range: float = MIN_RANGE
    labels: LabelConfig = field(default_factory=LabelConfig)
    map: MapConfig = field(default_factory=MapConfig)
    feats_dtype: str = "float16"
    shard_size: int = 256
    turn_curvature: float = 1.0 / 30.0  # for drives with neither maneuvers.txt nor a map (derive_maneuvers)
    # draw each map at the LiDAR-localised position (data.localise), else at the GPS fix
    localise: bool = True

    def __post_init__(self) -> None:
        if self.feats_dtype not in ("float16", "float32"):
            raise ValueError(f"feats_dtype must be float16 or float32, got {self.feats_dtype!r}")
        if self.shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {self.shard_size}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> PrepareConfig:
        """The config a cache or checkpoint stored; those from before `localise` drew maps at the GPS fix."""
        data = {"localise": False, **data}
        return cls(**{**data, "labels": LabelConfig(**data["labels"]), "map": MapConfig(**data["map"])})


# ---------------------------------------------------------------------------- writing


def _link(source: Path, target: Path) -> None:
    """A hard link where the filesystem allows (shards are replaced whole, never written in place), else a copy."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def _save_shard(path: Path, arrays: dict[str, np.ndarray], bad: dict[int, str] | None = None,
                linked: Sequence[Path] = ()) -> None:
    """Write a shard's arrays, its bad frames (unless among the `linked` files of another shard)
    and the `linked` files."""
    tmp = path.with_name("." + path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)  # left by a killed run
    tmp.mkdir(parents=True)
    for name, array in arrays.items():
        np.save(tmp / f"{name}.npy", array)
    for source in linked:
        _link(source, tmp / source.name)
    if bad is not None:
        (tmp / "bad_frames.json").write_text(json.dumps({str(k): v for k, v in sorted(bad.items())}))
    os.replace(tmp, path)


def _open_config(out: Path, config: PrepareConfig) -> None:
    path = out / CONFIG_FILE
    if path.exists():
        found = json.loads(path.read_text())
        if PrepareConfig.from_json(found) != config:
            raise ValueError(f"{out} was prepared with other settings ({found}); use a new --out or the same settings")
        return
    write_atomic(path, json.dumps(config.to_json(), indent=1))


def _localised_track(drive: Drive, network, fixes: np.ndarray, tracks: Path) -> np.ndarray:
    """`localise_drive` of the drive, kept in `tracks` so that a rerun does not localise again
    (it reads every scan)."""
    path = tracks / f"{drive.name}.npy"
    if path.exists():
        track = np.load(path)
        if track.shape == fixes.shape:
            return track
        log.warning("%s does not fit %s's %d frames: localising again", path, drive.name, len(fixes))
    track = localise_drive(drive, network, fixes)
    buffer = io.BytesIO()
    np.save(buffer, track)
    write_atomic(path, buffer.getvalue())
    return track


def _drive_plan(drive: Drive, config: PrepareConfig, tracks: Path):
    """Labelled frames and their labels, maneuver codes, route mapper, and the map positions
    (localised or GPS fixes) and route progress of the labelled frames (the last three or None).

    Maneuvers come from the drive's maneuvers.txt, else from its route and map (turns at
    junctions), else from the curvature labels (derive_maneuvers).
    """
    oxts = drive.oxts
    labels = lookahead_labels(drive.oxts_timestamps, oxts["wz"], oxts["vf"], config.labels)
    mapper = positions = progress = None
    if drive.map_path is not None and drive.route is not None:
        mapper = RouteMapper(drive.map_path, drive.route, config.map)
        positions = mapper.fixes(oxts["lat"], oxts["lon"])
        if config.localise:
            positions = _localised_track(drive, mapper.network, positions, tracks)
        positions = positions[labels.frames]
        progress = match_to_route(positions, mapper.route)
    else:
        log.warning("%s has no %s: its samples carry no route map (LiDAR-only models only)",
                    drive.name, "map.osm" if drive.map_path is None else "route.json")
    names = drive.maneuvers
    if names is not None:
        maneuvers = np.array([MANEUVERS.index(names[i]) for i in labels.frames], dtype=np.int8)
    elif mapper is not None:
        maneuvers = mapper.maneuvers(progress)
    else:
        maneuvers = derive_maneuvers(labels.y, config.turn_curvature)
    return labels, maneuvers, mapper, positions, progress


def _build_shard(drive: Drive, plan: tuple, rows: np.ndarray, config: PrepareConfig, bar: tqdm) -> dict[str, np.ndarray]:
    """The arrays of one shard: the samples of label rows `rows`, bad frames reported and left out."""
    labels, maneuvers, mapper, positions, progress = plan
    row_of = {int(labels.frames[r]): r for r in rows}
    coords, feats, kept, maps, routes = [], [], [], [], []
    for frame in drive.frames(labels.frames[rows]):
        c, f = prepare_points(frame.scan, config.voxel_size, config.min_range)
        if len(c) == 0:
            drive.report(BadFrameError(frame.index, f"no points beyond {config.min_range} m"))
            continue
        if c.abs().max() > _INT16.max:
            raise ValueError(f"{drive.name} frame {frame.index}: voxel coords exceed int16 (points over "
                             f"{_INT16.max * config.voxel_size:.0f} m away)")
        r = row_of[frame.index]
        coords.append(c.numpy().astype(np.int16))
        feats.append(f.numpy().astype(config.feats_dtype))
        kept.append(r)
        if mapper is not None:
            maps.append(mapper.render_frame(positions[r], frame.oxts["yaw"], progress[r]))
            routes.append(mapper.route_ahead(positions[r], frame.oxts["yaw"], progress[r]))
        bar.update(1)
    bar.update(len(rows) - len(kept))
    arrays = {
        "coords": np.concatenate(coords) if coords else np.zeros((0, 3), np.int16),
        "feats": np.concatenate(feats) if feats else np.zeros((0, 4), config.feats_dtype),
        "offsets": np.concatenate([[0], np.cumsum([len(c) for c in coords])]).astype(np.int64),
        "y": labels.y[kept].astype(np.float32).reshape(-1, config.labels.k),
        "maneuver": maneuvers[kept].astype(np.int8),
        "frame": labels.frames[kept].astype(np.int32),
    }
    if mapper is not None:
        arrays.update(_map_arrays(maps, routes, config.map))
    return arrays


def _map_arrays(maps: list[np.ndarray], routes: list[np.ndarray], config: MapConfig) -> dict[str, np.ndarray]:
    """A shard's route maps, and its route points when the config asks for them."""
    out = {"map": np.stack(maps) if maps else np.zeros((0, 2, config.size, config.size), np.uint8)}
    if config.route_points:
        out["route"] = np.stack(routes) if routes else np.zeros((0, config.route_points, 2), np.float32)
    return out


def _shards(drive: Drive, plan: tuple, config: PrepareConfig) -> list[tuple[str, np.ndarray]]:
    """The drive's shards: name and label rows of each."""
    n = len(plan[0].frames)
    return [(f"{drive.name}-{start // config.shard_size:05d}", np.arange(start, min(start + config.shard_size, n)))
            for start in range(0, n, config.shard_size)]


def _redrawn_shard(source: Path, drive: Drive, plan: tuple) -> dict[str, np.ndarray]:
    """The route maps (and points) of `source`'s samples (a shard of another cache, from the same
    drive and labels) drawn again as `plan`'s mapper says; none for a drive without a map."""
    labels, _, mapper, positions, progress = plan
    if mapper is None:
        return {}
    row_of = {int(f): r for r, f in enumerate(labels.frames)}
    rows = [row_of[int(f)] for f in np.load(source / "frame.npy")]
    yaw = drive.oxts["yaw"][labels.frames[rows]]
    maps = [mapper.render_frame(positions[r], yaw[i], progress[r]) for i, r in enumerate(rows)]
    routes = [mapper.route_ahead(positions[r], yaw[i], progress[r]) for i, r in enumerate(rows)]
    return _map_arrays(maps, routes, mapper.config)


def _maps_source(source: Path, config: PrepareConfig) -> Path:
    """`source` if it is a cache prepared with `config` but for the map, else a ValueError."""
    path = source / CONFIG_FILE
    if not path.exists():
        raise ValueError(f"{source} is not a sample cache (no {CONFIG_FILE}) to take the samples from")
    found = PrepareConfig.from_json(json.loads(path.read_text()))
    if replace(found, map=config.map) != config:
        raise ValueError(f"{source} was prepared with other settings than the map's ({found.to_json()}); "
                         "drawing new maps for its samples needs the same voxels, labels, shards and localisation")
    return source


def _take_track(drive: Drive, source: Path, out: Path) -> None:
    """Link the localised track of `drive` from the cache `source` into `out`, or raise DriveError
    (localising again would read the scans)."""
    track = source / TRACKS / f"{drive.name}.npy"
    if not track.exists():
        raise DriveError(f"{source} holds no localised track of {drive.name}")
    if not (out / TRACKS / track.name).exists():
        (out / TRACKS).mkdir(exist_ok=True)
        _link(track, out / TRACKS / track.name)


def prepare(drives: Sequence[str | os.PathLike], out: str | os.PathLike, config: PrepareConfig = PrepareConfig(),
            maps_from: str | os.PathLike | None = None) -> dict:
    """Prepare drives into the cache at `out` (see the module docstring); returns a summary.

    Bad frames are reported (logged, and listed per shard) and skipped; so are drives that
    cannot give samples (no scans or no OXTS), with the reason. Shards already in the cache are
    kept, so an interrupted run picks up where it stopped.

    With `maps_from`, a cache of the same drives prepared with `config` but for its `map`, only
    the route maps are drawn (at the localised positions that cache keeps); the voxels, labels,
    maneuvers and bad frames are its own, hard-linked where the filesystem allows. The drives'
    scans are not read, so they may have been deleted; a drive that cache lacks is skipped.
    """
    out = Path(out)
    names = [Path(d).name for d in drives]
    if len(set(names)) != len(names):
        raise ValueError(f"drives must have distinct folder names, got {names}")
    source = None if maps_from is None else _maps_source(Path(maps_from), config)
    _open_config(out, config)
    (out / SHARDS).mkdir(exist_ok=True)
    summary = {"samples": 0, "bad_frames": {}, "skipped_drives": {}, "shards_written": 0, "shards_kept": 0}
    plans = []
    for path in drives:
        try:
            drive = Drive(path)
            if source is None and not drive.has_scans:
                raise DriveError(f"{drive.path} has no scans (velodyne_points/data missing)")
            if source is not None and config.localise:
                _take_track(drive, source, out)
            plan = _drive_plan(drive, config, out / TRACKS)
            if source is not None and not all((source / SHARDS / name).is_dir() for name, _ in _shards(drive, plan, config)):
                raise DriveError(f"{source} lacks shards of {drive.name}")
            plans.append((drive, plan))
        except DriveError as err:
            log.error("skipping drive %s: %s", path, err)
            summary["skipped_drives"][Path(path).name] = str(err)
    with tqdm(total=sum(len(plan[0].frames) for _, plan in plans), desc="prepare", unit="frame") as bar:
        for drive, plan in plans:
            # reported as the scans are read, or those the source's shards list
            bad = drive.bad_frames if source is None else {}
            for name, rows in _shards(drive, plan, config):
                shard = out / SHARDS / name
                if shard.exists():
                    summary["shards_kept"] += 1
                    summary["samples"] += len(np.load(shard / "frame.npy", mmap_mode="r"))
                    bar.update(len(rows))
                    continue
                if source is None:
                    arrays = _build_shard(drive, plan, rows, config, bar)
                    in_shard = set(plan[0].frames[rows].tolist())
                    _save_shard(shard, arrays, {i: why for i, why in drive.bad_frames.items() if i in in_shard})
                    summary["samples"] += len(arrays["frame"])
                else:
                    arrays = _redrawn_shard(source / SHARDS / name, drive, plan)
                    linked = [f for f in sorted((source / SHARDS / name).iterdir()) if f.name not in MAP_FILES]
                    _save_shard(shard, arrays, linked=linked)
                    bad.update({int(i): why for i, why in json.loads((shard / "bad_frames.json").read_text()).items()})
                    summary["samples"] += len(np.load(shard / "frame.npy", mmap_mode="r"))  # the linked source's
                    bar.update(len(rows))
                summary["shards_written"] += 1
            if bad:
                summary["bad_frames"][drive.name] = dict(sorted(bad.items()))
    return summary


# ---------------------------------------------------------------------------- command line


def _prepare_command(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    config = PrepareConfig(
        voxel_size=args.voxel_size,
        min_range=args.min_range,
        labels=LabelConfig(k=args.k, spacing=args.spacing, min_speed=args.min_speed),
        map=MapConfig(size=args.map_size, extent=args.map_extent, road_width=args.map_road_width,
                      route_width=args.map_route_width, route_fade=args.map_route_fade,
                      route_points=args.map_route_points, route_step=args.map_route_step),
        feats_dtype=args.feats_dtype,
        shard_size=args.shard_size,
        localise=args.localise,
    )
    if args.osm:
        from lidarnav.data.mapmatch import complete_drives

        try:
            for report in complete_drives(args.drives, args.osm):
                print(report)
        except (ValueError, OSError) as e:  # MapMatchError and DriveError are ValueErrors
            raise SystemExit(f"lidarnav prepare: error: {e}") from None
    summary = prepare(args.drives, args.out, config, maps_from=args.maps_from)
    bad = sum(len(v) for v in summary["bad_frames"].values())
    print(f"{summary['samples']} samples in {args.out} ({summary['shards_written']} shards written, "
          f"{summary['shards_kept']} kept); {bad} bad frames and {len(summary['skipped_drives'])} drives skipped")
    return 0


def add_prepare(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav prepare` sub-command."""
    p = sub.add_parser("prepare", help="turn drives into a training sample cache")
    p.add_argument("drives", nargs="+", metavar="DRIVE", help="drive folders (KITTI raw layout)")
    p.add_argument("--out", required=True, metavar="CACHE", help="cache folder (created; resumed if present)")
    p.add_argument("--voxel-size", type=float, default=VOXEL_SIZE, help="voxel edge in m (default %(default)s)")
    p.add_argument("--min-range", type=float, default=MIN_RANGE, help="drop points nearer than this, m (default %(default)s)")
    p.add_argument("--k", type=int, default=LabelConfig.k, help="lookahead labels per sample (default %(default)s)")
    p.add_argument("--spacing", type=float, default=LabelConfig.spacing, help="lookahead spacing in m (default %(default)s)")
    p.add_argument("--min-speed", type=float, default=LabelConfig.min_speed, help="drop frames slower than this, m/s (default %(default)s)")
    p.add_argument("--map-size", type=int, default=MapConfig.size, help="route map pixels (default %(default)s)")
    p.add_argument("--map-extent", type=float, default=MapConfig.extent, help="metres the route map covers (default %(default)s)")
    p.add_argument("--map-road-width", type=float, default=MapConfig.road_width,
                   help="metres wide the map draws every road (default %(default)s)")
    p.add_argument("--map-route-width", type=float, default=MapConfig.route_width,
                   help="metres wide the map draws the route (default %(default)s)")
    p.add_argument("--map-route-points", type=int, default=MapConfig.route_points,
                   help="also give the route ahead as this many points in the car's frame (not the paper's; "
                        "default %(default)s: the image alone)")
    p.add_argument("--map-route-step", type=float, default=MapConfig.route_step,
                   help="metres between the route points along the route (default %(default)s)")
    p.add_argument("--map-route-fade", type=float, default=MapConfig.route_fade,
                   help="draw the route dimmer with every metre ahead of the car, down to a quarter at this many "
                        "metres, so that the map says which leg of a sharp corner comes first (default %(default)s: "
                        "all of it at full brightness)")
    p.add_argument("--feats-dtype", choices=("float16", "float32"), default="float16")
    p.add_argument("--shard-size", type=int, default=256, help="samples per shard (default %(default)s)")
    p.add_argument("--maps-from", metavar="CACHE",
                   help="draw only the route maps (with the --map-* options) and take the voxels, labels and "
                        "localised positions from CACHE, prepared from the same drives with the same other "
                        "settings: the scans are not read")
    p.add_argument("--no-localise", dest="localise", action="store_false",
                   help="draw route maps at the logged GPS fix instead of the LiDAR-localised position")
    p.add_argument("--osm", metavar="EXTRACT",
                   help="an OSM extract (.osm, .osm.gz, .osm.bz2, .osm.pbf) to give each drive that lacks them a "
                        "map.osm (the extract cut to its GPS track) and a route.json (the track map-matched to "
                        "its roads) first, with a report per drive; a drive's own map and route are kept")
    p.set_defaults(func=_prepare_command)
