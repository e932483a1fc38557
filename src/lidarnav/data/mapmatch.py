"""Maps and routes for real drives: an OSM extract cut to the drive, and its GPS track map-matched.

A drive has a map and a route (map.osm, route.json; see `data.drive`) when the simulator wrote it;
a real log has only its GPS. `complete_drive(drive, extract)` gives it what it lacks, from an
OpenStreetMap extract the user has (.osm, .osm.gz, .osm.bz2, .osm.pbf):

1. map.osm: the extract cut to the GPS track's bounding box plus `MatchConfig.margin` metres
   (`osm.crop_osm`: drivable roads, fences, trees and the buildings wholly inside).
2. route.json: the track matched to the drivable road network of that map by a hidden Markov
   model (leuvenmapmatching's DistanceMatcher, after Newson and Krumm 2009: the emission is a
   Gaussian of a fix's distance to the road, the transition prefers road paths as long as the
   straight line between the fixes), on one fix every `MatchConfig.step` metres of travel. The
   route is the matched roads' centre lines as lat/lon in driving order, as the simulator writes
   its route (the planned path along the road centre lines), continued along the road at either
   end up to the next junction (at most `MatchConfig.extend` m), where the car could only go on.
3. A `MatchReport`: the share of frames on the matched route, and the stretches (frame ranges)
   that are not, each with its reason: no GPS fix, no drivable road within `max_dist` m, no
   road path that fits the fixes (a way the map lacks, or a one-way driven against it), or a
   GPS jump (a stretch matched to roads that no path as short as the distance driven reaches).
   Matched stretches on either side of a gap are joined by the shortest road path between them.

What a drive already has is kept: a drive with both files is left as it is; one with a map.osm
of its own is matched against that map. A drive whose GPS does not fall on the extract (outside
its bounds, or no drivable road of it within `max_dist` m of any fix) raises MapMatchError naming
the drive and the extract, and nothing is written.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarnav.data.drive import Drive, DriveError
from lidarnav.data.osm import LocalProjection, RoadNetwork, crop_osm, read_osm, unroutable
from lidarnav.files import write_atomic

MAP, ROUTE = "map.osm", "route.json"
# A fix's error beside the GPS's own: the car drives in its lane, not on the centre line OSM
# draws, and OSM's geometry is itself off by a metre or two.
ROAD_OFFSET_M = 2.0
DEFAULT_GPS_SIGMA_M = 5.0  # when the OXTS records give no accuracy (posacc)
# The odds the matcher gives a car's turning back on a road, against going on (the library's 0.5):
# cars seldom turn back, and with the library's odds a fix drifted beside a side road matched an
# out-and-back detour into it (a 5 m GPS error, simulated in Krems).
TURN_BACK_ODDS = 0.05
# A fix this far (m) beyond the distance the car drove since the previous fix has jumped: a GPS
# error wanders by far less in a frame. Only where the OXTS log the speed (vf).
JUMP_M = 15.0

NO_FIX = "no GPS fix"
NO_PATH = "no road path fits the fixes (a way the map lacks, or a one-way driven against it)"
JUMP = "the fixes jump away from the road driven (no road path there is as short as the distance driven)"


def no_road(max_dist: float) -> str:
    """The reason for fixes with no drivable road near."""
    return f"no drivable road within {max_dist:g} m"


class MapMatchError(DriveError):
    """A drive cannot be matched to an extract: no GPS, or its GPS is not on the extract."""


@dataclass(frozen=True)
class MatchConfig:
    """How a drive is cut out of an extract and matched.

    `margin`: metres of map kept around the track's bounding box (the route map shows 40 m about
    the car, and localisation needs the buildings about it). `step`: metres travelled between the
    fixes given to the matcher. `max_dist`: the farthest (m) a fix may lie from its road, the
    paper's +-30 m GPS error. `gps_sigma`: the GPS error (m per axis); None takes the median OXTS
    posacc. `extend`: metres the route is continued along the road past either end of the track,
    up to the next junction. `detour`: how far (m) the road path from one fix to the next may
    differ from the straight line between them (the transition's spread, the library's
    dist_noise): a car cuts an acute corner by about that much, and with the GPS error as the
    spread the matcher turned back on the road it came from instead (a parking aisle in Krems).
    `lattice_width`: candidate road positions the matcher keeps per fix.
    """

    margin: float = 150.0
    step: float = 10.0
    max_dist: float = 30.0
    gps_sigma: float | None = None
    extend: float = 60.0
    detour: float = 15.0
    lattice_width: int = 10

    def __post_init__(self) -> None:
        if not (self.margin >= 0 and self.step > 0 and self.max_dist > 0 and self.extend >= 0 and self.detour > 0
                and self.lattice_width >= 1 and (self.gps_sigma is None or self.gps_sigma > 0)):
            raise ValueError(f"MatchConfig needs margin >= 0, step > 0, max_dist > 0, extend >= 0, "
                             f"detour > 0, lattice_width >= 1 and gps_sigma > 0 or None: {self}")


@dataclass(frozen=True)
class Unmatched:
    """Frames `first`..`last` (inclusive) of a drive that are not on its matched route, and why."""

    first: int
    last: int
    reason: str

    def __str__(self) -> str:
        return f"frames {self.first}-{self.last}: {self.reason}"


@dataclass(frozen=True)
class MatchReport:
    """What `complete_drive` did for one drive.

    `matched`: frames on the matched route (None when the drive kept both its files and nothing
    was matched); `unmatched`: the stretches that are not, with the reason; `route_m`: the
    route's length; `gps_to_route_m`: the median distance of the matched frames' fixes from the
    route; `written` and `kept`: the files made and the files the drive already had.
    """

    drive: str
    frames: int
    matched: int | None = None
    unmatched: tuple[Unmatched, ...] = ()
    route_m: float = 0.0
    gps_to_route_m: float = math.nan
    written: tuple[str, ...] = ()
    kept: tuple[str, ...] = ()

    @property
    def share(self) -> float | None:
        """The share of the drive's frames on the matched route."""
        return None if self.matched is None else self.matched / max(self.frames, 1)

    def __str__(self) -> str:
        kept = f"keeps its {' and '.join(self.kept)}" if self.kept else ""
        if self.matched is None:
            return f"{self.drive}: {kept} (not matched)"
        lines = [f"{self.drive}: {self.share:.1%} of {self.frames} frames matched, route {self.route_m:.0f} m, "
                 f"median fix {self.gps_to_route_m:.1f} m from it; wrote {' and '.join(self.written) or 'nothing'}"
                 + (f", {kept}" if kept else "")]
        lines += [f"  not matched: {u}" for u in self.unmatched]
        return "\n".join(lines)


def _segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) from each point [P, 2] to each segment a -> b [S, 2]: [P, S]."""
    d = b - a
    t = np.clip(((points[:, None] - a) * d).sum(2) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * d - points[:, None], axis=2)


def _distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) from each point [P, 2] to the nearest of the segments a -> b [S, 2]; inf without any."""
    out = np.full(len(points), np.inf)
    if len(a):
        for start in range(0, len(points), 256):
            out[start:start + 256] = _segment_distances(points[start:start + 256], a, b).min(1)
    return out


class _Roads:
    """The routable drivable roads of a map as a graph of their vertices in local metres:
    `nodes` OSM node id -> (x, y), `succ` the ids one may drive to from each (a one-way road only
    along), and the same directed segments as `seg` (ids) and `a` -> `b` [S, 2] (metres)."""

    def __init__(self, net: RoadNetwork) -> None:
        self.nodes: dict[int, tuple[float, float]] = {}
        self.succ: dict[int, list[int]] = {}
        self.seg: list[tuple[int, int]] = []
        for r in net.roads:
            if unroutable(r.tags):
                continue
            ids = r.nodes.tolist()
            for i, n in enumerate(ids):
                self.nodes.setdefault(n, (float(r.xy[i, 0]), float(r.xy[i, 1])))
                self.succ.setdefault(n, [])
            for u, v in zip(ids[:-1], ids[1:]):
                for a, b in ((u, v), (v, u))[: 1 if r.oneway else 2]:
                    if a != b and b not in self.succ[a]:
                        self.succ[a].append(b)
                        self.seg.append((a, b))
        ends = np.array([(self.nodes[a], self.nodes[b]) for a, b in self.seg], dtype=np.float64).reshape(-1, 2, 2)
        self.a, self.b = ends[:, 0], ends[:, 1]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from each point [P, 2] to the nearest road."""
        return _distance_to_segments(points, self.a, self.b)

    def xy(self, path: Sequence[int]) -> np.ndarray:
        """The positions [N, 2] of node ids."""
        return np.array([self.nodes[n] for n in path], dtype=np.float64).reshape(-1, 2)

    @cached_property
    def _graph(self):
        import networkx as nx

        g = nx.DiGraph()
        g.add_weighted_edges_from((a, b, math.dist(self.nodes[a], self.nodes[b])) for a, b in self.seg)
        return g

    def shortest_path(self, source: int, target: int) -> list[int] | None:
        """Node ids of the shortest road path from source to target, or None when none leads there."""
        import networkx as nx

        try:
            return nx.shortest_path(self._graph, source, target, weight="weight")
        except (nx.NetworkXNoPath, nx.NodeNotFound):
            return None

    def continuation(self, path: list[int], limit: float, backwards: bool) -> list[int]:
        """The node ids that continue `path` (in driving order) past its last node while the car
        can go on one way only, or before its first while it can have come one way only; up to
        `limit` m, so never past a junction."""
        if backwards:
            ways_from: dict[int, list[int]] = {}
            for a, b in self.seg:
                ways_from.setdefault(b, []).append(a)
            ends = path[::-1]
        else:
            ways_from, ends = self.succ, path
        prev, here = (ends[-2] if len(ends) > 1 else None), ends[-1]
        out, length, seen = [], 0.0, set(path)
        while length < limit:
            ways = [n for n in ways_from.get(here, []) if n != prev]
            if len(ways) != 1 or ways[0] in seen:
                break
            prev, here = here, ways[0]
            seen.add(here)
            out.append(here)
            length += math.dist(self.nodes[prev], self.nodes[here])
        return out[::-1] if backwards else out

    def matcher(self, sigma: float, config: MatchConfig):
        """leuvenmapmatching's DistanceMatcher over these roads, for fixes given as (y, x) metres."""
        from leuvenmapmatching.map.inmem import InMemMap
        from leuvenmapmatching.matcher.distance import DistanceMatcher

        roads = self

        class RoadMap(InMemMap):
            # The stock search without an rtree index looks only at edges whose first node is
            # within max_dist, so a fix beside the middle of a long straight segment finds no
            # road; this one measures every segment (vectorised) and is exact.
            def edges_closeto(self, loc, max_dist=None, max_elmt=None):
                dist = _segment_distances(np.array([[loc[1], loc[0]]], dtype=np.float64), roads.a, roads.b)[0]
                near = np.flatnonzero(dist < (np.inf if max_dist is None else max_dist))
                found = []
                for i in near.tolist():
                    l1, l2 = roads.seg[i]
                    p1, p2 = self.graph[l1][0], self.graph[l2][0]
                    dist, pi, ti = self.distance_point_to_segment(loc, p1, p2)
                    found.append((dist, l1, p1, l2, p2, pi, ti))
                found.sort()
                return found[:max_elmt] if max_elmt else found

        graph = RoadMap("roads", use_latlon=False)
        for n, (x, y) in self.nodes.items():
            graph.add_node(n, (y, x))
        for a, b in self.seg:
            graph.add_edge(a, b)
        matcher = DistanceMatcher(graph, obs_noise=sigma, obs_noise_ne=1.5 * sigma, dist_noise=config.detour,
                                  max_dist=config.max_dist, max_dist_init=config.max_dist,
                                  non_emitting_states=True, max_lattice_width=config.lattice_width)
        matcher.gobackonedge_factor_log = matcher.gobacktoedge_factor_log = math.log(TURN_BACK_ODDS)
        return matcher


# ---------------------------------------------------------------------------- matching


@dataclass(frozen=True)
class TrackMatch:
    """A track matched to roads: `reason` per frame (None on the matched route), and the route as
    node ids of the roads in driving order (`nodes`) and as metres [R, 2] (`xy`)."""

    reason: list[str | None]
    nodes: list[int]
    xy: np.ndarray

    def unmatched(self) -> tuple[Unmatched, ...]:
        """The runs of frames off the route, each with its reason."""
        runs: list[Unmatched] = []
        for i, why in enumerate(self.reason):
            if why is None:
                continue
            if runs and runs[-1].last == i - 1 and runs[-1].reason == why:
                runs[-1] = Unmatched(runs[-1].first, i, why)
            else:
                runs.append(Unmatched(i, i, why))
        return tuple(runs)


def _edge_nodes(edges: list[tuple[int, int]]) -> list[int]:
    """The node ids a sequence of matched edges (u, v) passes, in order."""
    nodes = list(edges[0])
    for u, v in edges[1:]:
        if (u, v) == (nodes[-2], nodes[-1]):
            continue
        nodes += [v] if u == nodes[-1] else [u, v]
    return nodes


def _join(route: list[int], nodes: list[int], roads: _Roads) -> list[int]:
    """Two matched stretches' node ids as one route: where the second starts on the first's last
    edges (a restart of the matcher a few metres on) they are merged, otherwise joined by the
    shortest road path, and by a straight line where no road leads from one to the other."""
    if route[-1] in nodes[:3]:
        return route + nodes[nodes.index(route[-1]) + 1:]
    if nodes[0] in route[-3:]:
        cut = len(route) - 1 - route[::-1].index(nodes[0])
        return route[:cut] + nodes
    bridge = roads.shortest_path(route[-1], nodes[0])
    return route + (bridge[1:-1] if bridge else []) + nodes


@dataclass(frozen=True)
class _Piece:
    """A stretch the matcher followed: frames `first`..`last` (fixes given to it) and the node ids."""

    first: int
    last: int
    nodes: list[int]


def _joins(a: _Piece, b: _Piece, roads: _Roads, travelled: np.ndarray, max_dist: float) -> bool:
    """Whether the car can have driven from stretch `a` to stretch `b`: the road path between them
    (the straight line where none leads there) is at most twice what it drove, give or take a
    fix's distance from its road at either end."""
    if a.nodes[-1] in b.nodes[:3] or b.nodes[0] in a.nodes[-3:]:
        return True
    path = roads.shortest_path(a.nodes[-1], b.nodes[0]) or [a.nodes[-1], b.nodes[0]]
    length = float(np.linalg.norm(np.diff(roads.xy(path), axis=0), axis=1).sum())
    return length <= 2.0 * (travelled[b.first] - travelled[a.last]) + 2.0 * max_dist


def _drivable(pieces: list[_Piece], roads: _Roads, travelled: np.ndarray, max_dist: float) -> list[_Piece]:
    """The stretches that make one route, in order: of two the car cannot have driven one after
    the other (`_joins`), the GPS jumped for the one of fewer frames, and it is left out."""
    kept: list[_Piece] = []
    for piece in pieces:
        while kept and not _joins(kept[-1], piece, roads, travelled, max_dist):
            if kept[-1].last - kept[-1].first >= piece.last - piece.first:
                break
            kept.pop()
        else:
            kept.append(piece)
    return kept


def _observations(frames: np.ndarray, travelled: np.ndarray, step: float) -> list[int]:
    """Of consecutive frames, the first, then one each `step` metres travelled, and the last."""
    out = [int(frames[0])]
    for f in frames[1:-1]:
        if travelled[f] - travelled[out[-1]] >= step:
            out.append(int(f))
    if frames[-1] != out[-1]:
        out.append(int(frames[-1]))
    return out


def match_track(net: RoadNetwork, xy: np.ndarray, travelled: np.ndarray, sigma: float,
                config: MatchConfig = MatchConfig(), progress: bool = False) -> TrackMatch:
    """Match fixes [F, 2] (metres in `net`'s projection, NaN where a frame has none) to the
    routable drivable roads of `net`; see the module docstring.

    `travelled`: metres driven at each frame, which spaces the fixes given to the matcher;
    `sigma`: the fixes' error (m per axis). Each run of consecutive frames with a road within
    `max_dist` m is matched on its own, and so is each run after a GPS jump (JUMP_M); where the
    matcher finds no road path on to the next fix it starts again from that fix, and the frames
    between stay unmatched. Of two stretches the car cannot have driven one after the other, the
    shorter is left out (a GPS jump); the rest are joined into the route.
    """
    roads = _Roads(net)
    fix = np.isfinite(xy).all(axis=1)
    dist = np.full(len(xy), np.inf)
    dist[fix] = roads.distance(xy[fix])
    near = dist <= config.max_dist
    reason: list[str | None] = [NO_FIX if not f else NO_PATH if n else no_road(config.max_dist)
                                for f, n in zip(fix, near)]
    # a fix that moved JUMP_M beyond what the car drove since the last one starts a stretch of its
    # own, so that the matcher does not follow a GPS jump onto another road (`_drivable` drops it)
    jumped = np.zeros(len(xy), dtype=bool)
    at = np.flatnonzero(fix)
    jumped[at[1:]] = np.linalg.norm(np.diff(xy[at], axis=0), axis=1) - np.diff(travelled[at]) > JUMP_M
    starts = np.flatnonzero(near & (~np.r_[False, near[:-1]] | jumped))
    ends = np.flatnonzero(near & (~np.r_[near[1:], False] | np.r_[jumped[1:], False]))
    runs = [_observations(np.arange(a, b + 1), travelled, config.step) for a, b in zip(starts, ends)]
    matcher = roads.matcher(sigma, config)
    pieces: list[_Piece] = []
    with tqdm(total=sum(map(len, runs)), desc="map-match", unit="fix", disable=not (progress and runs)) as bar:
        for obs in runs:
            k = 0
            while k < len(obs):
                states, last = matcher.match([(xy[f, 1], xy[f, 0]) for f in obs[k:]])
                if not states:
                    k += 1  # this fix leads nowhere on the roads: it and the frames after it stay unmatched
                    bar.update(1)
                    continue
                nodes = _edge_nodes([(m.edge_m.l1, m.edge_m.l2) for m in matcher.lattice_best])
                pieces.append(_Piece(obs[k], obs[k + last], nodes))
                bar.update(last + 1)
                k += last + 1
    route: list[int] = []
    for piece in _drivable(pieces, roads, travelled, config.max_dist):
        route = _join(route, piece.nodes, roads) if route else piece.nodes
        for f in range(piece.first, piece.last + 1):
            reason[f] = None
    for f, why in enumerate(reason):
        if why == NO_PATH and any(p.first <= f <= p.last for p in pieces):  # a stretch left out
            reason[f] = JUMP
    if route:
        route = (roads.continuation(route, config.extend, backwards=True) + route
                 + roads.continuation(route, config.extend, backwards=False))
    return TrackMatch(reason, route, roads.xy(route))


# ---------------------------------------------------------------------------- drives


def _travelled(drive: Drive, xy: np.ndarray) -> np.ndarray:
    """Metres driven at each frame: the logged forward speed over time, GPS steps where it is missing."""
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    speed = np.abs(drive.oxts["vf"][:-1]) * np.diff(drive.oxts_timestamps)
    ds = np.where(np.isfinite(speed), speed, np.where(np.isfinite(step), step, 0.0))
    return np.concatenate([[0.0], np.cumsum(ds)])


def gps_sigma(drive: Drive) -> float:
    """The GPS error (m per axis) a drive's OXTS records report (median posacc), else DEFAULT_GPS_SIGMA_M."""
    acc = drive.oxts["posacc"]
    acc = acc[np.isfinite(acc) & (acc > 0)]
    return float(np.median(acc)) if len(acc) else DEFAULT_GPS_SIGMA_M


def _not_on(drive: Drive, source: Path, lat: np.ndarray, lon: np.ndarray, why: str) -> MapMatchError:
    return MapMatchError(f"drive {drive.name}: its GPS does not fall on the extract {source} ({why}; the track "
                         f"spans lat {lat.min():.5f}..{lat.max():.5f}, lon {lon.min():.5f}..{lon.max():.5f})")


def _check_bounds(drive: Drive, extract: Path, lat: np.ndarray, lon: np.ndarray) -> None:
    """MapMatchError when the extract's bounds, where its header states them, hold no fix."""
    import osmium

    if not extract.is_file():
        raise FileNotFoundError(f"OSM extract {extract} does not exist")
    try:
        box = osmium.FileProcessor(str(extract)).header.box()
    except RuntimeError as e:
        raise ValueError(f"cannot read OSM file {extract}: {e}") from e
    if box.valid():
        bl, tr = box.bottom_left, box.top_right
        if not ((lat >= bl.lat) & (lat <= tr.lat) & (lon >= bl.lon) & (lon <= tr.lon)).any():
            raise _not_on(drive, extract, lat, lon, f"no fix inside its bounds lat {bl.lat:.5f}..{tr.lat:.5f}, "
                                                    f"lon {bl.lon:.5f}..{tr.lon:.5f}")


def _cut(extract: Path, target: Path, lat: np.ndarray, lon: np.ndarray, margin: float) -> Path:
    """Crop `extract` into `target`: the square about the track's bounding box plus `margin` m."""
    centre = ((lat.min() + lat.max()) / 2, (lon.min() + lon.max()) / 2)
    x, y = LocalProjection(*centre).to_xy(lat, lon)
    return crop_osm(extract, target, centre, float(max(np.abs(x).max(), np.abs(y).max())) + margin)


def complete_drive(drive: str | os.PathLike | Drive, extract: str | os.PathLike | None,
                   config: MatchConfig = MatchConfig(), progress: bool = True) -> MatchReport:
    """Give a drive the map.osm and route.json it lacks, from `extract`; see the module docstring.

    Raises MapMatchError when the drive has no GPS, when its GPS does not fall on the extract (or
    on its own map.osm), or when no stretch of it matches a road; nothing is written then.
    """
    drive = drive if isinstance(drive, Drive) else Drive(drive)
    has = {MAP: drive.map_path is not None, ROUTE: (drive.path / ROUTE).exists()}
    kept = tuple(name for name, present in has.items() if present)
    if len(kept) == len(has):
        return MatchReport(drive.name, len(drive), kept=kept)
    if not has[MAP] and extract is None:
        raise MapMatchError(f"drive {drive.name} has no {MAP}: give an OSM extract to cut it from")
    lat, lon = drive.oxts["lat"], drive.oxts["lon"]
    fix = np.isfinite(lat) & np.isfinite(lon)
    if not fix.any():
        raise MapMatchError(f"drive {drive.name} has no GPS fix (OXTS lat/lon) to match to a map")
    source = drive.map_path if has[MAP] else Path(extract)
    if not has[MAP]:
        _check_bounds(drive, source, lat[fix], lon[fix])
    with tempfile.TemporaryDirectory(dir=drive.path, prefix=".mapmatch-") as tmp:
        map_path = source if has[MAP] else _cut(source, Path(tmp) / MAP, lat[fix], lon[fix], config.margin)
        net = read_osm(map_path)
        xy = np.stack(net.projection.to_xy(lat, lon), axis=1)
        sigma = math.hypot(config.gps_sigma or gps_sigma(drive), ROAD_OFFSET_M)
        match = match_track(net, xy, _travelled(drive, xy), sigma, config, progress)
        if all(why in (NO_FIX, no_road(config.max_dist)) for why in match.reason):
            raise _not_on(drive, source, lat[fix], lon[fix],
                          f"no drivable road within {config.max_dist:g} m of any fix")
        if len(match.nodes) < 2:
            raise MapMatchError(f"drive {drive.name}: no stretch of its track matches a road of {source} "
                                f"({NO_PATH})")
        written = []
        if not has[MAP]:
            os.replace(map_path, drive.path / MAP)
            written.append(MAP)
        if not has[ROUTE]:
            route_lat, route_lon = net.projection.to_latlon(match.xy[:, 0], match.xy[:, 1])
            # the layout DriveWriter.write_route writes
            route = np.stack([route_lat, route_lon], axis=1)
            write_atomic(drive.path / ROUTE, json.dumps({"latlon": route.tolist()}).encode())
            written.append(ROUTE)
    on = np.array([why is None for why in match.reason])
    seg_a, seg_b = match.xy[:-1], match.xy[1:]
    return MatchReport(
        drive.name, len(drive), int(on.sum()), match.unmatched(),
        route_m=float(np.linalg.norm(seg_b - seg_a, axis=1).sum()),
        gps_to_route_m=float(np.median(_distance_to_segments(xy[on], seg_a, seg_b))) if on.any() else math.nan,
        written=tuple(written), kept=kept)


def complete_drives(drives: Sequence[str | os.PathLike], extract: str | os.PathLike | None,
                    config: MatchConfig = MatchConfig(), progress: bool = True) -> list[MatchReport]:
    """`complete_drive` for each drive, in order (the `--osm` of `prepare` and `bag2drive`)."""
    return [complete_drive(d, extract, config, progress) for d in drives]
