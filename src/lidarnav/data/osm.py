"""OpenStreetMap in local metres: the one OSM reader (and writer) of the project.

`read_osm` turns an .osm / .osm.gz / .osm.bz2 / .osm.pbf file into a `RoadNetwork`: the roads cars
drive (polylines in metres with width, one-way flag, name and class), building footprints, trees
and fences, plus a routing graph. Coordinates are east/north metres about an origin stored in
`RoadNetwork.projection`, so GPS fixes are projected exactly the same way (`LocalProjection`).
`write_osm` writes OSM XML, used by the procedural town generator.
"""

from __future__ import annotations

import bz2
import gzip
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence
from xml.sax.saxutils import quoteattr

import numpy as np

log = logging.getLogger(__name__)
_LEFT_OUT_SAID: set[tuple[str, str, tuple[int, ...]]] = set()  # the parts left out that were warned of (say_left_out)

# WGS84 ellipsoid
_A = 6378137.0
_E2 = 6.69437999014e-3

# Highway classes that cars drive on (tracks, paths and footways are left out).
DRIVABLE = frozenset({
    "motorway", "trunk", "primary", "secondary", "tertiary", "unclassified", "residential",
    "living_street", "service", "road",
    "motorway_link", "trunk_link", "primary_link", "secondary_link", "tertiary_link",
})

# Carriageway width (m) when a way has neither `width` nor `lanes`; both directions included.
DEFAULT_WIDTH = {
    "motorway": 11.0, "trunk": 9.0, "primary": 8.5, "secondary": 8.0, "tertiary": 7.0,
    "unclassified": 6.0, "residential": 6.5, "living_street": 5.0, "service": 4.0, "road": 6.0,
    "motorway_link": 5.0, "trunk_link": 5.0, "primary_link": 5.0, "secondary_link": 5.0,
    "tertiary_link": 5.0,
}
LANE_WIDTH = 3.25
MIN_WIDTH, MAX_WIDTH = 2.5, 30.0


class LocalProjection:
    """Equirectangular east/north projection about (lat0, lon0), in metres.

    Uses the WGS84 meridian and prime-vertical radii at lat0. The mapping is affine, so it round-trips
    exactly; its scale error grows as (north offset / R) * tan(lat0), i.e. under 0.1 % within 5 km
    of the origin at mid latitudes, which is far below GPS noise. Everything in the project that
    turns lat/lon into metres (worlds, route maps, GPS) uses this one class.
    """

    def __init__(self, lat0: float, lon0: float):
        if not (math.isfinite(lat0) and math.isfinite(lon0)) or abs(lat0) >= 89.0:
            raise ValueError(f"invalid projection origin ({lat0}, {lon0})")
        self.lat0, self.lon0 = float(lat0), float(lon0)
        s = math.sin(math.radians(self.lat0))
        w = math.sqrt(1.0 - _E2 * s * s)
        self._m_per_deg_lat = math.radians(1.0) * _A * (1.0 - _E2) / w**3
        self._m_per_deg_lon = math.radians(1.0) * _A / w * math.cos(math.radians(self.lat0))

    def to_xy(self, lat, lon) -> tuple[np.ndarray, np.ndarray]:
        """(lat, lon) in degrees -> (x east, y north) in metres; scalars or arrays."""
        lat = np.asarray(lat, dtype=np.float64)
        lon = np.asarray(lon, dtype=np.float64)
        return (lon - self.lon0) * self._m_per_deg_lon, (lat - self.lat0) * self._m_per_deg_lat

    def to_latlon(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(x east, y north) in metres -> (lat, lon) in degrees; scalars or arrays."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return self.lat0 + y / self._m_per_deg_lat, self.lon0 + x / self._m_per_deg_lon

    def __repr__(self) -> str:
        return f"LocalProjection({self.lat0!r}, {self.lon0!r})"


@dataclass
class Road:
    """A drivable OSM way. `xy` runs in the direction of travel when `oneway` is set."""

    way_id: int
    nodes: np.ndarray  # int64 OSM node ids, one per vertex of xy
    xy: np.ndarray  # [N, 2] float64 metres
    width: float  # carriageway width in metres, both directions
    oneway: bool
    highway: str
    name: str = ""
    lanes: int | None = None
    tags: dict[str, str] = field(default_factory=dict)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.xy, axis=0), axis=1).sum())


@dataclass
class Building:
    way_id: int
    xy: np.ndarray  # [N, 2] footprint ring, not closed (first vertex not repeated)
    height: float | None  # metres, from `height` or `building:levels`, else None
    tags: dict[str, str] = field(default_factory=dict)


@dataclass
class RoadNetwork:
    """Roads, buildings and small features of an OSM file in local metres."""

    projection: LocalProjection
    roads: list[Road]
    buildings: list[Building]
    trees: np.ndarray  # [T, 2] natural=tree nodes
    fences: list[np.ndarray]  # barrier=fence/wall/hedge ways, [N, 2] each

    @property
    def road_length(self) -> float:
        """Total centre-line length of the drivable roads in metres."""
        return sum(r.length for r in self.roads)

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) over roads and buildings."""
        pts = [r.xy for r in self.roads] + [b.xy for b in self.buildings]
        if not pts:
            raise ValueError("the network is empty")
        allp = np.concatenate(pts)
        return (*allp.min(0), *allp.max(0))

    def graph(self):
        """Routing graph as a networkx.MultiDiGraph.

        Nodes are the OSM node ids where roads meet or end, with attributes x, y (metres). Each
        edge follows one road between two such nodes, with attributes length (m), geometry ([K, 2]
        metres, from the edge's tail to its head), way_id, highway, width, name and oneway. Two-way
        roads give an edge in each direction; one-way roads only along their direction. Roads that
        cannot be driven honestly (`unroutable`) are left out, with a warning naming them (once).
        """
        import networkx as nx

        uses = node_uses(self.roads)
        g = nx.MultiDiGraph()
        left_out: dict[str, list[int]] = {}
        for r in self.roads:
            why = unroutable(r.tags)
            if why:
                left_out.setdefault(why, []).append(r.way_id)
                continue
            ids = r.nodes.tolist()
            cut = [i for i, n in enumerate(ids) if i in (0, len(ids) - 1) or uses[n] > 1]
            for a, b in zip(cut[:-1], cut[1:]):
                geom = r.xy[a:b + 1]
                length = float(np.linalg.norm(np.diff(geom, axis=0), axis=1).sum())
                if length <= 0.0:
                    continue
                for u, v, gm in ((ids[a], ids[b], geom), (ids[b], ids[a], geom[::-1])):
                    g.add_node(u, x=float(gm[0, 0]), y=float(gm[0, 1]))
                    g.add_node(v, x=float(gm[-1, 0]), y=float(gm[-1, 1]))
                    g.add_edge(u, v, length=length, geometry=gm.copy(), way_id=r.way_id,
                               highway=r.highway, width=r.width, name=r.name, oneway=r.oneway)
                    if r.oneway:
                        break
        for why, ids in left_out.items():
            say_left_out("of the routes", f"way(s) {why}", ids)
        return g


def say_left_out(of: str, what: str, ids: list) -> None:
    """Log once (a warning; later the same: debug) that the parts `ids` of a map are left out `of`
    something ("of the routes"), and why (`what`: "way(s) in a tunnel ..."): a network's graph is
    built by several readers, a tour planned by several workers."""
    said = (of, what, tuple(ids)) in _LEFT_OUT_SAID
    _LEFT_OUT_SAID.add((of, what, tuple(ids)))
    shown = ", ".join(map(str, ids[:12])) + (f" and {len(ids) - 12} more" if len(ids) > 12 else "")
    log.log(logging.DEBUG if said else logging.WARNING, "left out %s: %d %s (%s)", of, len(ids), what, shown)


def unroutable(tags: dict[str, str]) -> str | None:
    """Why a drivable way is kept out of the routing graph, or None: a tunnel (the world is built
    on the ground, so a car would drive it through the buildings and terrain above), or a road
    closed to cars (access=no / private, unless motor_vehicle or motorcar opens it)."""
    if tags.get("tunnel", "no") != "no":
        return f"in a tunnel (tunnel={tags['tunnel']}: the world has no tunnels)"
    key = next((k for k in ("motorcar", "motor_vehicle", "access") if k in tags), None)
    if key and tags[key] in ("no", "private"):
        return f"closed to cars ({key}={tags[key]})"
    return None


def node_uses(roads: list[Road]) -> dict[int, int]:
    """How many times each node id occurs over the roads' vertices: more than once where roads meet."""
    uses: dict[int, int] = {}
    for r in roads:
        for n in r.nodes.tolist():
            uses[n] = uses.get(n, 0) + 1
    return uses


def street_count(graph, node) -> int:
    """How many streets meet at a node of `RoadNetwork.graph()` (a junction has three or more)."""
    return len(set(graph.successors(node)) | set(graph.predecessors(node)))


def _parse_float(text: str | None) -> float | None:
    """'7', '7.5 m', '7,5' -> float; None when absent or not a number."""
    if not text:
        return None
    m = re.match(r"\s*([0-9]+(?:[.,][0-9]+)?)", text)
    return float(m.group(1).replace(",", ".")) if m else None


def road_width(tags: dict[str, str]) -> float:
    """Carriageway width from `width`, else `lanes` x 3.25 m, else the class default."""
    w = _parse_float(tags.get("width"))
    if w is None:
        lanes = _parse_float(tags.get("lanes"))
        if lanes:
            w = lanes * LANE_WIDTH
    if w is None:
        w = DEFAULT_WIDTH.get(tags.get("highway", ""), 6.0)
    return float(min(max(w, MIN_WIDTH), MAX_WIDTH))


def _building_height(tags: dict[str, str]) -> float | None:
    h = _parse_float(tags.get("height"))
    if h is None:
        levels = _parse_float(tags.get("building:levels"))
        if levels:
            h = 3.0 * levels + 1.0
    return h


def read_osm(path: str | os.PathLike, projection: LocalProjection | None = None) -> RoadNetwork:
    """Read an OSM file (.osm, .osm.gz, .osm.bz2, .osm.pbf) into a `RoadNetwork`.

    The projection origin is the centre of the file's bounding box when its header has one, else
    the centre of the nodes read; pass `projection` to use another. Way vertices whose node is
    missing from the extract are skipped; ways left with fewer than two vertices are dropped.
    Raises FileNotFoundError for a missing file and ValueError for an unreadable one.
    """
    import osmium

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(path)
    ways: list[tuple[str, int, list[int], list[float], list[float], dict]] = []
    trees: list[tuple[float, float]] = []
    try:
        fp = osmium.FileProcessor(str(path)).with_locations()
        box = fp.header.box()
        for o in fp:
            if o.is_node():
                if o.tags.get("natural") == "tree" and o.location.valid():
                    trees.append((o.location.lat, o.location.lon))
                continue
            if not o.is_way():
                continue
            tags = {t.k: t.v for t in o.tags}
            hw = tags.get("highway")
            if hw in DRIVABLE and tags.get("area") != "yes":
                kind = "road"
            elif "building" in tags and tags["building"] != "no":
                kind = "building"
            elif tags.get("barrier") in ("fence", "wall", "hedge"):
                kind = "fence"
            else:
                continue
            ids, lats, lons = [], [], []
            for n in o.nodes:
                if n.location.valid():
                    ids.append(n.ref)
                    lats.append(n.location.lat)
                    lons.append(n.location.lon)
            ways.append((kind, o.id, ids, lats, lons, tags))
    except RuntimeError as e:  # libosmium reports truncated or malformed input this way
        raise ValueError(f"cannot read OSM file {path}: {e}") from e

    if projection is None:
        if box.valid():
            bl, tr = box.bottom_left, box.top_right
            projection = LocalProjection((bl.lat + tr.lat) / 2, (bl.lon + tr.lon) / 2)
        else:
            lat = np.concatenate([w[3] for w in ways] + [[t[0] for t in trees]])
            lon = np.concatenate([w[4] for w in ways] + [[t[1] for t in trees]])
            if lat.size == 0:
                raise ValueError(f"{path} holds no roads, buildings or trees")
            projection = LocalProjection((lat.min() + lat.max()) / 2, (lon.min() + lon.max()) / 2)

    roads, buildings, fences = [], [], []
    for kind, wid, ids, lats, lons, tags in ways:
        if len(ids) < 2:
            continue
        x, y = projection.to_xy(lats, lons)
        xy = np.stack([x, y], axis=1)
        nodes = np.asarray(ids, dtype=np.int64)
        if kind == "road":
            ow = tags.get("oneway", "no")
            if ow == "-1":
                xy, nodes = xy[::-1].copy(), nodes[::-1].copy()
            # roundabouts and motorways are one-way unless tagged otherwise
            implied = tags.get("junction") == "roundabout" or tags["highway"] == "motorway"
            oneway = ow in ("yes", "true", "1", "-1") or ("oneway" not in tags and implied)
            lanes = _parse_float(tags.get("lanes"))
            roads.append(Road(wid, nodes, xy, road_width(tags), oneway, tags["highway"],
                              tags.get("name", ""), int(lanes) if lanes else None, tags))
        elif kind == "building":
            if len(ids) < 4 or ids[0] != ids[-1]:
                continue  # not a closed ring (cut by the extract)
            buildings.append(Building(wid, xy[:-1], _building_height(tags), tags))
        else:
            fences.append(xy)
    if trees:
        tlat, tlon = np.asarray(trees).T
        tx, ty = projection.to_xy(tlat, tlon)
        tree_xy = np.stack([tx, ty], axis=1)
    else:
        tree_xy = np.zeros((0, 2))
    return RoadNetwork(projection, roads, buildings, tree_xy, fences)


@dataclass
class OsmNode:
    id: int
    lat: float
    lon: float
    tags: dict[str, str] = field(default_factory=dict)


@dataclass
class OsmWay:
    id: int
    refs: Sequence[int]
    tags: dict[str, str] = field(default_factory=dict)


def _open_text(path: Path, mode: str):
    name = path.name
    if name.endswith(".gz"):
        return gzip.open(path, mode + "t", encoding="utf-8")
    if name.endswith(".bz2"):
        return bz2.open(path, mode + "t", encoding="utf-8")
    return open(path, mode, encoding="utf-8")


def write_osm(path: str | os.PathLike, nodes: Iterable[OsmNode], ways: Iterable[OsmWay],
              bounds: tuple[float, float, float, float] | None = None) -> Path:
    """Write OSM XML (.osm, or compressed by a .gz / .bz2 suffix), atomically.

    `bounds` = (min_lat, min_lon, max_lat, max_lon) goes into the <bounds> element, whose centre
    `read_osm` takes as the projection origin. Coordinates are written to 1e-7 degrees (about
    1 cm), the resolution OSM and libosmium store. Every way reference must name a written node.
    """
    path = Path(path)
    nodes = sorted(nodes, key=lambda n: n.id)
    ways = sorted(ways, key=lambda w: w.id)
    known = {n.id for n in nodes}
    for w in ways:
        if len(w.refs) < 2:
            raise ValueError(f"way {w.id} has fewer than two nodes")
        missing = [r for r in w.refs if r not in known]
        if missing:
            raise ValueError(f"way {w.id} references unknown nodes {missing[:5]}")

    def tag_lines(tags: dict[str, str]) -> str:
        return "".join(f"    <tag k={quoteattr(str(k))} v={quoteattr(str(v))}/>\n"
                       for k, v in sorted(tags.items()))

    tmp = path.with_name(path.name + ".tmp" + "".join(path.suffixes[-1:]))
    with _open_text(tmp, "w") as f:
        f.write("<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\" generator=\"lidarnav\">\n")
        if bounds is not None:
            f.write(f'  <bounds minlat="{bounds[0]:.7f}" minlon="{bounds[1]:.7f}" '
                    f'maxlat="{bounds[2]:.7f}" maxlon="{bounds[3]:.7f}"/>\n')
        for n in nodes:
            if not (math.isfinite(n.lat) and math.isfinite(n.lon)):
                raise ValueError(f"node {n.id} has a non-finite location")
            head = f'  <node id="{n.id}" version="1" lat="{n.lat:.7f}" lon="{n.lon:.7f}"'
            f.write(f"{head}>\n{tag_lines(n.tags)}  </node>\n" if n.tags else f"{head}/>\n")
        for w in ways:
            f.write(f'  <way id="{w.id}" version="1">\n')
            f.write("".join(f'    <nd ref="{r}"/>\n' for r in w.refs))
            f.write(tag_lines(w.tags))
            f.write("  </way>\n")
        f.write("</osm>\n")
    os.replace(tmp, path)
    return path


def crop_osm(source: str | os.PathLike, target: str | os.PathLike, centre: tuple[float, float],
             half_m: float) -> Path:
    """Write the part of an OSM file within a square of 2 `half_m` m about `centre` (lat, lon) to
    `target` (OSM XML), with that square as its bounds (so `read_osm` projects about `centre`).

    Kept: drivable roads, fences and tree nodes inside the square, a road cut where it leaves the
    square (each stretch inside becomes a way of its own, under a new id above the file's largest),
    and the buildings wholly inside it. Tags are kept as they are.
    """
    import osmium

    source = Path(source)
    if not source.is_file():
        raise FileNotFoundError(source)
    proj = LocalProjection(*centre)
    nodes: dict[int, OsmNode] = {}
    ways: list[OsmWay] = []
    cut: list[tuple[dict, list[int]]] = []
    top = 0
    try:
        for o in osmium.FileProcessor(str(source)).with_locations():
            top = max(top, o.id)
            if o.is_node():
                if o.tags.get("natural") == "tree" and o.location.valid():
                    x, y = proj.to_xy(o.location.lat, o.location.lon)
                    if max(abs(float(x)), abs(float(y))) <= half_m:
                        nodes[o.id] = OsmNode(o.id, o.location.lat, o.location.lon, {"natural": "tree"})
                continue
            if not o.is_way():
                continue
            tags = {t.k: t.v for t in o.tags}
            road = tags.get("highway") in DRIVABLE and tags.get("area") != "yes"
            building = "building" in tags and tags["building"] != "no"
            if not (road or building or tags.get("barrier") in ("fence", "wall", "hedge")):
                continue
            refs = [(n.ref, n.location.lat, n.location.lon) for n in o.nodes if n.location.valid()]
            if not refs:
                continue
            x, y = proj.to_xy(np.array([r[1] for r in refs]), np.array([r[2] for r in refs]))
            inside = np.maximum(np.abs(x), np.abs(y)) <= half_m
            if building:
                if not inside.all() or len(refs) < 4 or refs[0][0] != refs[-1][0]:
                    continue
                runs = [refs]
            else:
                edges = np.flatnonzero(np.diff(np.r_[0, inside.astype(int), 0]))
                runs = [refs[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]
            for i, run in enumerate(runs):
                for ref, lat, lon in run:
                    nodes.setdefault(ref, OsmNode(ref, lat, lon))
                if i == 0:
                    ways.append(OsmWay(o.id, [r[0] for r in run], tags))
                else:
                    cut.append((tags, [r[0] for r in run]))
    except RuntimeError as e:
        raise ValueError(f"cannot read OSM file {source}: {e}") from e
    ways += [OsmWay(top + 1 + i, refs, tags) for i, (tags, refs) in enumerate(cut)]
    lat, lon = proj.to_latlon(np.array([-half_m, half_m]), np.array([-half_m, half_m]))
    return write_osm(target, nodes.values(), ways, (float(lat[0]), float(lon[0]), float(lat[1]), float(lon[1])))
