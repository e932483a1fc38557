"""Procedural suburban towns, written as OpenStreetMap XML.

A town starts from a lattice of junctions that is rotated, sheared, jittered and warped, so
blocks are not square and streets bend; some lattice streets are removed (X junctions become T
junctions, some streets end) and some blocks get a diagonal street, which makes sharp junctions
well under 90 degrees. Streets are straight or curved (a quadratic Bezier), all two-way, with
widths varying by street; every third lattice line is a wider tertiary road. Houses line the
residential streets (footprints as `building=house` ways). The same seed and kind always give the
same file; `train_town`, `dev_town`, `test_town` and `test_track` draw from separate seed streams
(`KINDS`), so training, dev and test towns never coincide; the held-out test towns vary the street
layout (`TEST_LAYOUTS`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarnav.data.osm import LocalProjection, OsmNode, OsmWay, Road, write_osm
from lidarnav.sim.world import place_houses

# the seed streams: training drives, dev towns (named test towns before the splits existed, so
# their files are unchanged), the test track, and the held-out test towns that only report
KINDS = {"train": 0, "dev": 1, "track": 2, "test": 3}
ORIGIN = (48.2, 16.37)  # where towns are placed on the globe (lat, lon); only GPS sees it


@dataclass(frozen=True)
class TownSpec:
    cols: int = 7  # lattice junctions east-west
    rows: int = 6  # and north-south
    spacing: tuple[float, float] = (75.0, 130.0)  # block size range (m)
    shear_deg: float = 25.0  # max lattice shear: junction angles away from 90 degrees
    jitter: float = 10.0  # junction position noise (m)
    warp: float = 18.0  # amplitude of the smooth warp that bends long streets (m)
    curve_prob: float = 0.4  # share of streets drawn as curves
    curve_bulge: float = 0.15  # Bezier control offset, times the street length
    drop_prob: float = 0.15  # lattice streets removed (keeping the town connected)
    diagonal_prob: float = 0.15  # blocks crossed by a diagonal street
    residential_width: tuple[float, float] = (5.5, 7.5)
    tertiary_width: tuple[float, float] = (7.5, 9.5)
    houses: bool = True
    vertex_spacing: float = 5.0  # metres between OSM nodes along a street
    max_arms: int = 4  # streets a diagonal may bring a junction to (5 or more: fan junctions)

    def __post_init__(self) -> None:
        shares = {k: getattr(self, k) for k in ("curve_prob", "drop_prob", "diagonal_prob")}
        if not all(0.0 <= v <= 1.0 for v in shares.values()):
            raise ValueError(f"a town's shares must lie in [0, 1], got {shares}")


TRACK_SPEC = TownSpec(cols=5, rows=4, drop_prob=0.1, diagonal_prob=0.25)


def _streets(rng: np.random.Generator, spec: TownSpec):
    """Junction positions [J, 2] and street list [(a, b, is_main)] of a connected town graph."""
    import networkx as nx

    sx = np.concatenate([[0.0], np.cumsum(rng.uniform(*spec.spacing, spec.cols - 1))])
    sy = np.concatenate([[0.0], np.cumsum(rng.uniform(*spec.spacing, spec.rows - 1))])
    gx, gy = np.meshgrid(sx - sx[-1] / 2, sy - sy[-1] / 2)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    shear = np.tan(np.radians(rng.uniform(-spec.shear_deg, spec.shear_deg)))
    pts = pts @ np.array([[1.0, 0.0], [shear, 1.0]])
    rot = rng.uniform(0, np.pi)
    pts = pts @ np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
    k = 2 * np.pi / rng.uniform(300, 600, 2)
    ph = rng.uniform(0, 2 * np.pi, 2)
    pts = pts + spec.warp * np.stack([np.sin(k[0] * pts[:, 1] + ph[0]), np.sin(k[1] * pts[:, 0] + ph[1])], 1)
    pts = pts + rng.uniform(-spec.jitter, spec.jitter, pts.shape)

    def idx(i, j):
        return j * spec.cols + i

    g = nx.Graph()
    g.add_nodes_from(range(len(pts)))
    for j in range(spec.rows):
        for i in range(spec.cols):
            if i + 1 < spec.cols:
                g.add_edge(idx(i, j), idx(i + 1, j), main=j % 3 == 1)
            if j + 1 < spec.rows:
                g.add_edge(idx(i, j), idx(i, j + 1), main=i % 3 == 1)
    for a, b in sorted(g.edges()):
        if rng.random() < spec.drop_prob and not g.edges[a, b]["main"]:
            g.remove_edge(a, b)
            if not nx.is_connected(g) or min(g.degree(a), g.degree(b)) < 2:
                g.add_edge(a, b, main=False)
    for j in range(spec.rows - 1):
        for i in range(spec.cols - 1):
            if rng.random() < spec.diagonal_prob:
                a, b = (idx(i, j), idx(i + 1, j + 1)) if rng.random() < 0.5 else (idx(i + 1, j), idx(i, j + 1))
                if g.degree(a) < spec.max_arms and g.degree(b) < spec.max_arms:
                    g.add_edge(a, b, main=False)
    return pts, [(a, b, g.edges[a, b]["main"]) for a, b in sorted(g.edges())]


def _street_shape(rng, pa, pb, spec: TownSpec) -> np.ndarray:
    """Polyline from pa to pb: straight, or a quadratic Bezier bulging sideways."""
    chord = pb - pa
    length = float(np.linalg.norm(chord))
    n = max(int(np.ceil(length / spec.vertex_spacing)), 1)
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    ctrl = (pa + pb) / 2
    if rng.random() < spec.curve_prob:
        ctrl = ctrl + np.array([-chord[1], chord[0]]) / length * rng.normal(0, spec.curve_bulge) * length
    return (1 - t) ** 2 * pa + 2 * (1 - t) * t * ctrl + t ** 2 * pb


def generate_town(seed: int, kind: str = "train", spec: TownSpec = TownSpec()):
    """Nodes, ways and bounds of a town: the arguments of `lidarnav.data.osm.write_osm`."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    if spec.cols < 2 or spec.rows < 2:
        raise ValueError("a town needs at least 2 x 2 junctions")
    rng = np.random.default_rng([int(seed), KINDS[kind]])
    proj = LocalProjection(*ORIGIN)
    pts, streets = _streets(rng, spec)
    xy_of: dict[int, np.ndarray] = {i + 1: p for i, p in enumerate(pts)}  # junction node ids 1..J
    next_node = len(pts) + 1
    roads: list[Road] = []
    for w, (a, b, main) in enumerate(streets, start=1):
        line = _street_shape(rng, pts[a], pts[b], spec)
        ids = [a + 1] + list(range(next_node, next_node + len(line) - 2)) + [b + 1]
        next_node += len(line) - 2
        for i, p in zip(ids[1:-1], line[1:-1]):
            xy_of[i] = p
        hw = "tertiary" if main else "residential"
        width = round(float(rng.uniform(*(spec.tertiary_width if main else spec.residential_width))), 1)
        roads.append(Road(w, np.asarray(ids), line, width, False, hw, f"{'Main' if main else 'Oak'} Street {w}"))
    ways = [OsmWay(r.way_id, r.nodes.tolist(), {"highway": r.highway, "width": f"{r.width:.1f}",
                                                "name": r.name, "sidewalk": "both"}) for r in roads]
    if spec.houses:
        for h in place_houses(roads, rng):
            ids = list(range(next_node, next_node + 4))
            next_node += 4
            xy_of.update(zip(ids, h))
            ways.append(OsmWay(len(ways) + 1, ids + ids[:1], {"building": "house"}))
    ids = np.fromiter(xy_of, dtype=np.int64)
    xy = np.stack([xy_of[i] for i in ids.tolist()])
    lat, lon = proj.to_latlon(xy[:, 0], xy[:, 1])
    nodes = [OsmNode(int(i), float(a), float(o)) for i, a, o in zip(ids, lat, lon)]
    reach = np.abs(xy).max() + 50.0  # bounds centred on the origin, so it stays the projection origin
    la, lo = proj.to_latlon(np.array([-reach, reach]), np.array([-reach, reach]))
    return nodes, ways, (float(la[0]), float(lo[0]), float(la[1]), float(lo[1]))


def write_town(path: str | os.PathLike, seed: int, kind: str = "train", spec: TownSpec = TownSpec()) -> Path:
    """Generate a town and write it as OSM XML to `path`."""
    return write_osm(path, *generate_town(seed, kind, spec))


def train_town(index: int, path: str | os.PathLike) -> Path:
    """Training town number `index`."""
    return write_town(path, index, "train")


def dev_town(index: int, path: str | os.PathLike) -> Path:
    """Dev town number `index`: the towns on which models and settings are chosen."""
    return write_town(path, index, "dev")


# The held-out test towns' street layouts, one per town in turn: a near-regular grid, many
# diagonals (acute corners), curved streets, fan junctions of five or six arms, narrow roads, and
# the default mix; 9 x 4 junctions, long enough for lane-stable routes of 500 m and with
# fewer junctions than the default town (7 x 6).
TEST_LAYOUTS = {
    "grid": TownSpec(cols=9, rows=4, shear_deg=5.0, jitter=4.0, warp=5.0, curve_prob=0.05, diagonal_prob=0.0),
    "diagonals": TownSpec(cols=9, rows=4, diagonal_prob=0.5),
    "curved": TownSpec(cols=9, rows=4, warp=30.0, curve_prob=0.8, curve_bulge=0.22, diagonal_prob=0.05),
    "fan": TownSpec(cols=9, rows=4, diagonal_prob=0.6, max_arms=6),
    "narrow": TownSpec(cols=9, rows=4, residential_width=(4.5, 5.5), tertiary_width=(6.0, 7.0)),
    "mixed": TownSpec(cols=9, rows=4),
}


def test_layout(index: int) -> str:
    """The street layout of test town `index` (TEST_LAYOUTS, in turn)."""
    return list(TEST_LAYOUTS)[index % len(TEST_LAYOUTS)]


def test_town(index: int, path: str | os.PathLike) -> Path:
    """Held-out test town number `index` (its own seed stream; layout `test_layout(index)`)."""
    return write_town(path, index, "test", TEST_LAYOUTS[test_layout(index)])


def test_track(path: str | os.PathLike) -> Path:
    """The named test track: a fixed compact town with at least 8 junctions (a dev town)."""
    return write_town(path, 0, "track", TRACK_SPEC)


# named like tests, but they make towns: keep pytest from collecting them where imported
test_town.__test__ = False
test_track.__test__ = False
test_layout.__test__ = False
