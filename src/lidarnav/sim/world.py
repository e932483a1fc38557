"""OSM road network -> triangle-mesh world for the LiDAR simulator.

The world is one triangle soup (`World.vertices`, `World.triangles`) with a material id and a
reflectance per triangle. From each drivable OSM way it builds a crowned road surface, curbs (about
0.15 m; some roads low or without curbs, and driveway cuts), sidewalks with a grass verge, parking
bays with parked cars, a dashed centre line on some two-way roads, trees and street-light poles.
At every junction the inside corners between neighbouring roads are paved out to a kerb arc of
`WorldConfig.kerb_radius` (`JunctionCorner`), as real kerbs are rounded (5-15 m): without it a
sharp right turn's lane path would cross the sidewalk and verge where the road strips end.
Buildings are extruded from OSM footprints; along streets where the OSM has none, houses (and
garden fences) are generated. Everything sits on a gently rolling terrain, so roads have slope.
The same network and seed give the same bits.

Road geometry for driving (lane centres, lateral offsets) comes from `World.roads`: the OSM
polylines (`Road.xy`, metres, in travel direction for one-way roads) and carriageway widths
(`Road.width`); with right-hand traffic the lane of a two-way road lies between the centre line
and the right edge. Parking bays lie outside the carriageway, so they never narrow a lane.

Frames: world x east, y north, z up, metres (the OSM local projection of `World.network`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lidarnav.data.corners import KERB_RADIUS_M, JunctionCorner, junction_corners
from lidarnav.data.osm import RoadNetwork, Road, read_osm
from lidarnav.files import save_figure


class Material(IntEnum):
    GROUND = 0
    ASPHALT = 1
    MARKING = 2
    CURB = 3
    SIDEWALK = 4
    WALL = 5
    TRUNK = 6
    FOLIAGE = 7
    POLE = 8
    FENCE = 9
    CAR = 10


# Base reflectance in [0, 1] per material (KITTI-like remission: paint and signs bright, asphalt dark).
REFLECTANCE = np.array([0.22, 0.10, 0.65, 0.35, 0.30, 0.40, 0.20, 0.12, 0.50, 0.28, 0.55],
                       dtype=np.float32)

# Road classes that get curbs, sidewalks, houses and parked cars (others: bare shoulders).
URBAN = frozenset({"residential", "living_street", "unclassified", "tertiary", "secondary",
                   "primary", "tertiary_link", "secondary_link", "primary_link", "road"})
HOUSING = frozenset({"residential", "living_street", "unclassified", "tertiary", "road"})


@dataclass(frozen=True)
class WorldConfig:
    """Knobs of the world builder; defaults give a suburban scene with hard cases mixed in."""

    step: float = 2.0  # resampling of road polylines (m)
    ground_cell: float = 20.0  # ground grid spacing (m)
    margin: float = 60.0  # ground beyond the roads (m)
    terrain_amplitude: float = 1.2  # m; 0 gives flat ground
    terrain_wavelength: tuple[float, float] = (250.0, 700.0)
    crown_slope: float = 0.02  # cross slope of the crowned carriageway
    curb_height: float = 0.15
    curb_low_prob: float = 0.15  # roads whose curb is only 3-8 cm
    curb_missing_prob: float = 0.15  # urban roads with neither curb nor sidewalk
    driveway_prob: float = 0.05  # per step: start a 4-6 m driveway cut (curb down to 2 cm)
    sidewalk_width: tuple[float, float] = (1.5, 2.5)
    verge_width: float = 1.5  # grass ramp from sidewalk down to the ground
    bay_prob: float = 0.35  # per road side: has parking bays
    bay_width: float = 2.3
    car_fill: float = 0.7  # share of bay slots with a car
    marking_prob: float = 0.5  # two-way roads of >= 5.5 m with a dashed centre line
    tree_prob: float = 0.6  # per road side: lined with trees
    tree_spacing: tuple[float, float] = (9.0, 25.0)
    pole_spacing: tuple[float, float] = (28.0, 45.0)
    houses: bool = True  # generate houses where the OSM has no buildings
    lot_width: tuple[float, float] = (15.0, 24.0)
    house_size: tuple[float, float] = (8.0, 14.0)
    setback: tuple[float, float] = (3.0, 8.0)
    fence_prob: float = 0.3  # per generated lot: garden fence along the street
    wall_depth: float = 0.3  # walls start this far below ground so no gap shows
    kerb_radius: float = KERB_RADIUS_M  # junction corners are paved out to a kerb arc of this radius; 0: none


class Terrain:
    """Smooth rolling ground height h(x, y): a few random plane waves, deterministic for a seed."""

    def __init__(self, seed: int, amplitude: float, wavelength: tuple[float, float], waves: int = 3):
        rng = np.random.default_rng([seed, 7])
        self.amp = np.full(waves, amplitude / waves) * rng.uniform(0.6, 1.0, waves)
        lam = rng.uniform(*wavelength, waves)
        ang = rng.uniform(0, 2 * np.pi, waves)
        self.k = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / lam)[:, None]
        self.phase = rng.uniform(0, 2 * np.pi, waves)

    def __call__(self, x, y) -> np.ndarray:
        x = np.asarray(x, np.float64)[..., None]
        y = np.asarray(y, np.float64)[..., None]
        return (self.amp * np.sin(x * self.k[:, 0] + y * self.k[:, 1] + self.phase)).sum(-1)


class RoadClearance:
    """clearance(p) = min over roads of (distance to centre line - half width): < 0 on a carriageway.

    Centre lines are sampled every 0.5 m; samples are grouped by half width so each group needs
    one nearest-neighbour query. Paved junction corners (`corners`) count as carriageway, with
    their `JunctionCorner.clearance`, computed within 3 m of them.
    """

    def __init__(self, roads: list[Road], corners: list[JunctionCorner] = (), spacing: float = 0.5):
        groups: dict[float, list[np.ndarray]] = {}
        for r in roads:
            groups.setdefault(round(r.width / 2, 3), []).append(_resample(r.xy, spacing))
        self._trees = [(hw, cKDTree(np.concatenate(p))) for hw, p in groups.items()]
        self._corners = list(corners)
        self._corner_xy = np.array([c.corner for c in self._corners]).reshape(-1, 2)
        self._corner_reach = np.array([c.reach + 3.0 for c in self._corners])

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        out = np.full(len(xy), np.inf)
        for hw, tree in self._trees:
            d, _ = tree.query(xy)
            np.minimum(out, d - hw, out=out)
        if self._corners and len(xy):
            # only the corners within reach of the points' bounding box can lower their clearance
            gap = np.maximum(np.maximum(xy.min(0) - self._corner_xy, self._corner_xy - xy.max(0)), 0.0)
            near = cKDTree(xy)
            for k in np.flatnonzero(np.linalg.norm(gap, axis=1) <= self._corner_reach):
                c = self._corners[k]
                i = np.asarray(near.query_ball_point(c.corner, self._corner_reach[k]), dtype=np.int64)
                if len(i):
                    out[i] = np.minimum(out[i], c.clearance(xy[i]))
        return out


def _resample(xy: np.ndarray, step: float) -> np.ndarray:
    """Polyline with extra vertices so that no segment is longer than `step`; keeps the originals."""
    seg = np.diff(xy, axis=0)
    n = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step).astype(int), 1)
    t = np.concatenate([np.arange(k) / k for k in n])
    start = np.repeat(xy[:-1], n, axis=0)
    return np.concatenate([start + np.repeat(seg, n, axis=0) * t[:, None], xy[-1:]])


def _frames(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit tangents, left normals and cumulative arc length at polyline vertices."""
    d = np.gradient(p, axis=0)
    t = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    return t, np.stack([-t[:, 1], t[:, 0]], 1), s


class _Mesh:
    """Accumulates triangle batches; `finish` concatenates them once."""

    def __init__(self):
        self.v, self.f, self.m, self.r, self.n = [], [], [], [], 0

    def add(self, verts: np.ndarray, faces: np.ndarray, material: Material, refl=None):
        if len(faces) == 0:
            return
        self.v.append(verts)
        self.f.append(faces + self.n)
        self.n += len(verts)
        self.m.append(np.full(len(faces), int(material), np.uint8))
        r = REFLECTANCE[int(material)] if refl is None else refl
        self.r.append(np.broadcast_to(np.asarray(r, np.float32), (len(faces),)))

    def finish(self):
        return (np.concatenate(self.v).astype(np.float32), np.concatenate(self.f).astype(np.int32),
                np.concatenate(self.m), np.concatenate(self.r).astype(np.float32))


def _strip(p, nrm, off_a, off_b, h_a, h_b, terrain, keep=None):
    """Quads between the lateral offsets a and b (left positive) along a polyline.

    Vertex heights are terrain + h. `keep` masks quads (one per segment). Returns verts, faces.
    """
    n = len(p)
    a = p + nrm * np.broadcast_to(off_a, (n,))[:, None]
    b = p + nrm * np.broadcast_to(off_b, (n,))[:, None]
    za = terrain(a[:, 0], a[:, 1]) + h_a
    zb = terrain(b[:, 0], b[:, 1]) + h_b
    verts = np.concatenate([np.column_stack([a, za]), np.column_stack([b, zb])])
    i = np.arange(n - 1) if keep is None else np.flatnonzero(keep)
    faces = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + n, i + n + 1, i + 1], 1)])
    return verts, faces


def _quad_centres(p, nrm, off_a, off_b):
    """xy centre of each strip quad."""
    mid = (off_a + off_b) / 2 if np.ndim(off_a) or np.ndim(off_b) else np.full(len(p), (off_a + off_b) / 2)
    c = p + nrm * np.broadcast_to(mid, (len(p),))[:, None]
    return (c[:-1] + c[1:]) / 2


def _runs(rng, n: int, p_start: float, length: tuple[int, int]) -> np.ndarray:
    """Boolean mask over n steps: runs of `length` steps starting with probability p_start."""
    mask = np.zeros(n, bool)
    for s in np.flatnonzero(rng.random(n) < p_start):
        mask[s:s + rng.integers(length[0], length[1] + 1)] = True
    return mask


_BOX_FACES = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
                       [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]])


def _boxes(cx, cy, z0, z1, length, width, yaw):
    """Oriented boxes (arrays of equal length K) -> verts [8K, 3], faces [12K, 3]."""
    k = len(cx)
    ux, uy = np.array([1, 1, -1, -1]) / 2, np.array([1, -1, -1, 1]) / 2
    lx, ly = ux * length[:, None], uy * width[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = cx[:, None] + c * lx - s * ly
    y = cy[:, None] + s * lx + c * ly
    bottom = np.stack([x, y, np.repeat(z0[:, None], 4, 1)], -1)
    top = np.stack([x, y, np.repeat(z1[:, None], 4, 1)], -1)
    verts = np.concatenate([bottom, top], 1).reshape(-1, 3)
    faces = (_BOX_FACES[None] + 8 * np.arange(k)[:, None, None]).reshape(-1, 3)
    return verts, faces


def _prisms(cx, cy, z0, z1, radius, sides: int = 6):
    """Vertical open prisms (trunks, poles) -> verts, faces."""
    k = len(cx)
    a = np.arange(sides) * 2 * np.pi / sides
    x = cx[:, None] + radius[:, None] * np.cos(a)
    y = cy[:, None] + radius[:, None] * np.sin(a)
    verts = np.concatenate([np.stack([x, y, np.repeat(z0[:, None], sides, 1)], -1),
                            np.stack([x, y, np.repeat(z1[:, None], sides, 1)], -1)], 1).reshape(-1, 3)
    i = np.arange(sides)
    j = (i + 1) % sides
    quad = np.concatenate([np.stack([i, j, i + sides], 1), np.stack([j, j + sides, i + sides], 1)])
    faces = (quad[None] + 2 * sides * np.arange(k)[:, None, None]).reshape(-1, 3)
    return verts, faces


def _spheroids(cx, cy, cz, rx, rz, seg: int = 8, stacks: int = 5):
    """Low-poly ellipsoids (tree crowns) -> verts, faces."""
    k = len(cx)
    th = np.arange(1, stacks) * np.pi / stacks  # rings without the poles
    ph = np.arange(seg) * 2 * np.pi / seg
    ring = np.stack([np.outer(np.sin(th), np.cos(ph)), np.outer(np.sin(th), np.sin(ph)),
                     np.repeat(np.cos(th)[:, None], seg, 1)], -1).reshape(-1, 3)
    unit = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]])
    nv = len(unit)
    faces = []
    for j in range(seg):  # caps
        jn = (j + 1) % seg
        faces.append([0, 1 + j, 1 + jn])
        faces.append([nv - 1, 1 + (stacks - 2) * seg + jn, 1 + (stacks - 2) * seg + j])
    for r in range(stacks - 2):
        for j in range(seg):
            jn = (j + 1) % seg
            a, b = 1 + r * seg + j, 1 + r * seg + jn
            faces += [[a, a + seg, b], [b, a + seg, b + seg]]
    faces = np.asarray(faces)
    scale = np.stack([rx, rx, rz], 1)[:, None, :]
    verts = (unit[None] * scale + np.stack([cx, cy, cz], 1)[:, None, :]).reshape(-1, 3)
    return verts, (faces[None] + nv * np.arange(k)[:, None, None]).reshape(-1, 3)


def _walls(rings: list[np.ndarray], z0: np.ndarray, z1: np.ndarray):
    """Vertical walls along closed footprint rings -> verts, faces, ring index per face."""
    a = np.concatenate(rings)
    b = np.concatenate([np.roll(r, -1, axis=0) for r in rings])
    idx = np.repeat(np.arange(len(rings)), [len(r) for r in rings])
    lo, hi = z0[idx], z1[idx]
    m = len(a)
    verts = np.concatenate([np.column_stack([a, lo]), np.column_stack([b, lo]),
                            np.column_stack([b, hi]), np.column_stack([a, hi])])
    i = np.arange(m)
    faces = np.concatenate([np.stack([i, i + m, i + 2 * m], 1), np.stack([i, i + 2 * m, i + 3 * m], 1)])
    return verts, faces, np.concatenate([idx, idx])


def place_houses(roads: list[Road], rng: np.random.Generator, existing: list[np.ndarray] = (),
                 config: WorldConfig = WorldConfig(),
                 clearance: RoadClearance | None = None) -> list[np.ndarray]:
    """Rectangular house footprints ([4, 2] metres each) along residential streets.

    Lots of random width line both sides of each street in `HOUSING`; a house sits behind the
    sidewalk with a random setback and is kept only when it stays 2 m clear of every carriageway
    and does not overlap an `existing` footprint or an earlier house.
    """
    clearance = clearance or RoadClearance(roads, junction_corners(roads, config.kerb_radius))
    cand = []
    sw = config.sidewalk_width[1]
    for r in roads:
        if r.highway not in HOUSING or r.length < 20:
            continue
        p = _resample(r.xy, 1.0)
        t, nrm, s = _frames(p)
        for side in (-1.0, 1.0):
            lots = np.cumsum(rng.uniform(*config.lot_width, int(s[-1] / config.lot_width[0]) + 2))
            lots = lots[lots < s[-1] - 8.0]
            if len(lots) == 0:
                continue
            along = rng.uniform(*config.house_size, len(lots))
            depth = rng.uniform(*config.house_size, len(lots))
            off = r.width / 2 + sw + rng.uniform(*config.setback, len(lots)) + depth / 2
            i = np.searchsorted(s, lots)
            c = p[i] + side * nrm[i] * off[:, None]
            u, v = t[i], nrm[i]
            for k in range(len(lots)):
                hx, hy = u[k] * along[k] / 2, v[k] * depth[k] / 2
                cand.append(np.array([c[k] + hx + hy, c[k] - hx + hy, c[k] - hx - hy, c[k] + hx - hy]))
    if not cand:
        return []
    cand_arr = np.stack(cand)
    probe = np.concatenate([cand_arr, cand_arr.mean(1, keepdims=True)], 1)
    ok = clearance(probe.reshape(-1, 2)).reshape(len(cand), 5).min(1) > 2.0
    # overlap test on bounding circles, against existing footprints and accepted houses
    centres = [f.mean(0) for f in existing]
    radii = [np.linalg.norm(f - f.mean(0), axis=1).max() for f in existing]
    cell = 30.0
    grid: dict[tuple[int, int], list[int]] = {}
    for j, c in enumerate(centres):
        grid.setdefault((int(c[0] // cell), int(c[1] // cell)), []).append(j)
    rmax = max(radii + [0.0])
    out = []
    for f in cand_arr[ok]:
        c = f.mean(0)
        r = np.linalg.norm(f - c, axis=1).max()
        reach = int(np.ceil((r + rmax) / cell))
        gx, gy = int(c[0] // cell), int(c[1] // cell)
        clash = any(np.hypot(*(centres[j] - c)) < 0.85 * (r + radii[j])
                    for dx in range(-reach, reach + 1) for dy in range(-reach, reach + 1)
                    for j in grid.get((gx + dx, gy + dy), ()))
        if clash:
            continue
        grid.setdefault((gx, gy), []).append(len(centres))
        centres.append(c)
        radii.append(r)
        rmax = max(rmax, r)
        out.append(f)
    return out


@dataclass
class World:
    """A triangle-mesh world; see the module docstring for frames and road geometry.

    vertices [V, 3] float32, triangles [T, 3] int32, material [T] uint8 (`Material`),
    reflectance [T] float32 in [0, 1]. `parked_cars` is [P, 5]: x, y, yaw, length, width;
    `houses` the generated footprints ([4, 2] each), `trees` the tree positions [K, 2].
    `ground` marks the triangles a vehicle can stand on (roads, sidewalks, ground), used by
    `ground_z`.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    reflectance: np.ndarray
    network: RoadNetwork | None = None
    terrain: Terrain | None = None
    parked_cars: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    houses: list[np.ndarray] = field(default_factory=list)
    trees: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    seed: int = 0
    _ground_scene: object = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        t = len(self.triangles)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or self.triangles.shape[1:] != (3,):
            raise ValueError("vertices must be [V, 3] and triangles [T, 3]")
        if len(self.material) != t or len(self.reflectance) != t:
            raise ValueError("material and reflectance need one entry per triangle")
        if t and (self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices)):
            raise ValueError("triangle indices out of range")
        if not np.isfinite(self.vertices).all():
            raise ValueError("vertices must be finite")

    @classmethod
    def from_mesh(cls, vertices, triangles, material, reflectance=None) -> "World":
        """A world from a given mesh (e.g. test scenes); reflectance defaults to the material's."""
        material = np.asarray(material, np.uint8)
        refl = REFLECTANCE[material] if reflectance is None else np.asarray(reflectance, np.float32)
        return cls(np.asarray(vertices, np.float32), np.asarray(triangles, np.int32), material, refl)

    @property
    def roads(self) -> list[Road]:
        """The drivable roads (OSM polylines and widths in metres)."""
        return self.network.roads if self.network is not None else []

    @property
    def ground(self) -> np.ndarray:
        return np.isin(self.material, [Material.GROUND, Material.ASPHALT, Material.MARKING,
                                       Material.SIDEWALK, Material.CURB])

    def _cast_down(self, x, y) -> tuple[np.ndarray, dict]:
        """Rays straight down onto the drivable surface: the top height and open3d's answer."""
        import open3d as o3d

        if self._ground_scene is None:
            sel = self.triangles[self.ground]
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(sel.astype(np.uint32)))
            self._ground_scene = scene
        top = float(self.vertices[:, 2].max()) + 10.0
        rays = np.zeros((x.size, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = x.ravel(), y.ravel(), top, -1.0
        return top, self._ground_scene.cast_rays(o3d.core.Tensor(rays))

    def ground_z(self, x, y) -> np.ndarray:
        """Height of the drivable surface (road, sidewalk or ground) below (x, y); NaN off the world."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        top, hit = self._cast_down(x, y)
        t = hit["t_hit"].numpy().astype(np.float64).reshape(x.shape)
        return np.where(np.isfinite(t), top - t, np.nan)

    def ground_material(self, x, y) -> np.ndarray:
        """`Material` of the drivable surface below (x, y) (int array); -1 off the world."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        _, hit = self._cast_down(x, y)
        i = hit["primitive_ids"].numpy().astype(np.int64).reshape(x.shape)
        material = self.material[self.ground].astype(np.int64)  # the cast's triangles, in its order
        on = i < len(material)  # open3d marks a miss with the largest id
        return np.where(on, material[np.where(on, i, 0)], -1)

    def sensor_pose(self, x: float, y: float, yaw: float, wheelbase: float = 2.7) -> tuple[float, ...]:
        """pose_on_ground of a car whose rear axle is at (x, y): the LiDAR stands above the car's
        centre, half a wheelbase ahead of the axle."""
        half = wheelbase / 2.0
        return self.pose_on_ground(x + half * math.cos(yaw), y + half * math.sin(yaw), yaw, wheelbase)

    def pose_on_ground(self, x: float, y: float, yaw: float, wheelbase: float = 2.7,
                       track: float = 1.6) -> tuple[float, float, float, float, float, float]:
        """(x, y, z, yaw, pitch, roll) of a car whose centre stands at (x, y) with heading yaw.

        z is the surface height under the centre; pitch (positive nose down) and roll (positive
        left side up), as in KITTI OXTS, fit the surface under the four wheels.
        """
        c, s = np.cos(yaw), np.sin(yaw)
        lx = np.array([1, 1, -1, -1]) * wheelbase / 2
        ly = np.array([1, -1, 1, -1]) * track / 2
        z = self.ground_z(np.r_[x + c * lx - s * ly, x], np.r_[y + s * lx + c * ly, y])
        if not np.isfinite(z).all():
            raise ValueError(f"({x:.1f}, {y:.1f}) is off the world")
        front, rear = z[:2].mean(), z[2:4].mean()
        left, right = z[[0, 2]].mean(), z[[1, 3]].mean()
        pitch = float(np.arctan2(rear - front, wheelbase))
        roll = float(np.arctan2(left - right, track))
        return float(x), float(y), float(z[4]), float(yaw), pitch, roll


def build_world(source: RoadNetwork | str | os.PathLike, seed: int = 0,
                config: WorldConfig = WorldConfig(),
                region: tuple[float, float, float, float] | None = None) -> World:
    """Build the mesh world of an OSM file or `RoadNetwork`, deterministic for `seed`.

    `region` = (xmin, ymin, xmax, ymax) in metres keeps only roads and buildings that touch it.
    Raises ValueError when no drivable road is left.
    """
    net = _network(source, region)
    terrain = Terrain(seed, config.terrain_amplitude, config.terrain_wavelength)
    corners = junction_corners(net.roads, config.kerb_radius)
    site = _Site(_Mesh(), terrain, RoadClearance(net.roads, corners), config)
    found = _Furniture()
    curbs = np.array([_road(site, road, np.random.default_rng([seed, 1, ri]), found)
                      for ri, road in enumerate(net.roads)])
    rng = np.random.default_rng([seed, 3])
    for c in corners:
        _junction_corner(site, c, float(min(curbs[list(c.roads)])), rng)
    rng = np.random.default_rng([seed, 2])  # one stream, drawn in this order
    houses, rings = _buildings(site, net, rng)
    _fences(site, list(net.fences), houses, rng)
    trees = _trees(site, np.concatenate(found.trees + [net.trees.reshape(-1, 2)]), rng)
    _poles(site, np.concatenate(found.poles) if found.poles else np.zeros((0, 2)), rng)
    cars = _parked_cars(site, np.concatenate(found.cars) if found.cars else np.zeros((0, 5)), rng)
    _ground(site, np.concatenate([r.xy for r in net.roads] + rings))
    verts, faces, mat, refl = site.mesh.finish()
    return World(verts, faces, mat, np.clip(refl, 0, 1), net, terrain, cars, houses, trees.reshape(-1, 2), seed)


@dataclass
class _Site:
    """What every part of the world is built on: the mesh it is added to, the terrain under it,
    the roads' clearance it keeps and the config."""

    mesh: _Mesh
    terrain: Terrain
    clear: RoadClearance
    config: WorldConfig


@dataclass
class _Furniture:
    """What the roads place and `build_world` builds after them, each a list of arrays: tree and
    pole positions [n, 2] and parked cars [n, 5] (x, y, yaw, length, width)."""

    trees: list[np.ndarray] = field(default_factory=list)
    poles: list[np.ndarray] = field(default_factory=list)
    cars: list[np.ndarray] = field(default_factory=list)


def _network(source: RoadNetwork | str | os.PathLike, region: tuple[float, float, float, float] | None) -> RoadNetwork:
    """The network of `source`, with only the roads, buildings, trees and fences that touch `region`;
    ValueError when no road is left."""
    net = source if isinstance(source, RoadNetwork) else read_osm(source)
    if region is not None:
        x0, y0, x1, y1 = region

        def inside(xy):
            return bool(((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)).any())

        net = RoadNetwork(net.projection, [r for r in net.roads if inside(r.xy)],
                          [b for b in net.buildings if inside(b.xy)],
                          net.trees[[inside(t[None]) for t in net.trees]] if len(net.trees) else net.trees,
                          [f for f in net.fences if inside(f)])
    if not net.roads:
        raise ValueError("no drivable roads to build a world from")
    return net


def _curb_height(road: Road, rng: np.random.Generator, cfg: WorldConfig) -> float:
    """A road's curb height: none off `URBAN` roads and on some urban ones, low on some, standard on the rest."""
    kind = rng.random()
    if road.highway not in URBAN or kind < cfg.curb_missing_prob:
        return 0.0
    if kind < cfg.curb_missing_prob + cfg.curb_low_prob:
        return rng.uniform(0.03, 0.08)
    return cfg.curb_height + rng.uniform(-0.02, 0.02)


def _road(site: _Site, road: Road, rng: np.random.Generator, found: _Furniture) -> float:
    """One road: its crowned carriageway, parking bays (their cars into `found`), kerbs on both
    sides, the poles and trees along it (into `found`) and perhaps a dashed centre line; its curb
    height (0: none)."""
    cfg = site.config
    p = _resample(road.xy, cfg.step)
    if len(p) < 2:
        return 0.0
    t, nrm, s = _frames(p)
    n = len(p)
    hw = road.width / 2
    crown = cfg.crown_slope * hw
    curb0 = _curb_height(road, rng, cfg)
    for side in (-1.0, 1.0):
        edge = np.full(n, hw)
        curb = np.full(n, curb0)
        if curb0 > 0:
            curb[_runs(rng, n, cfg.driveway_prob, (2, 3))] = 0.02
            if road.highway in HOUSING and rng.random() < cfg.bay_prob and s[-1] > 40:
                bay, cars = _parking_bays(p, t, nrm, s, hw, side, rng, cfg)
                edge[bay] = hw + cfg.bay_width
                found.cars.append(cars)
        # carriageway half (crowned) and bay, both asphalt
        v, f = _strip(p, nrm, 0.0, side * hw, crown, 0.0, site.terrain)
        site.mesh.add(v, f, Material.ASPHALT)
        wide = (edge[:-1] > hw + 0.01) | (edge[1:] > hw + 0.01)
        v, f = _strip(p, nrm, side * hw, side * edge, 0.0, 0.0, site.terrain, keep=wide)
        site.mesh.add(v, f, Material.ASPHALT)
        if curb0 <= 0:
            continue
        sw = rng.uniform(*cfg.sidewalk_width)
        _kerb(site, p, nrm, side * edge, side, sw, cfg.verge_width, curb)
        # street furniture: poles at the curb, trees in the verge
        if side > 0 or rng.random() < 0.3:
            at = np.cumsum(rng.uniform(*cfg.pole_spacing, int(s[-1] / cfg.pole_spacing[0]) + 1))
            i = np.searchsorted(s, at[at < s[-1]])
            found.poles.append(p[i] + side * nrm[i] * (edge[i] + 0.5)[:, None])
        if rng.random() < cfg.tree_prob:
            at = np.cumsum(rng.uniform(*cfg.tree_spacing, int(s[-1] / cfg.tree_spacing[0]) + 1))
            i = np.searchsorted(s, at[at < s[-1]])
            found.trees.append(p[i] + side * nrm[i] * (edge[i] + sw + rng.uniform(0.5, 1.5, len(i)))[:, None])
    if not road.oneway and road.width >= 5.5 and rng.random() < cfg.marking_prob:
        dash = (np.floor(s / 3.0).astype(int) % 3 == 0)[:-1] & (s[:-1] > 8) & (s[1:] < s[-1] - 8)
        v, f = _strip(p, nrm, -0.06, 0.06, crown + 0.005, crown + 0.005, site.terrain, keep=dash)
        site.mesh.add(v, f, Material.MARKING)
    return curb0


def _parking_bays(p, t, nrm, s, hw: float, side: float, rng: np.random.Generator,
                  cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Parking bays along one side of a road of half width `hw` (polyline p, tangents t, left
    normals nrm, arc length s): where they lie (mask over p) and the cars parked in them [n, 5]
    (x, y, yaw, length, width)."""
    bay = _runs(rng, len(p), 0.04, (8, 25)) & (s > 12) & (s < s[-1] - 12)
    slots = np.flatnonzero(bay)[::3]  # a slot every 3 steps (~6 m)
    slots = slots[rng.random(len(slots)) < cfg.car_fill]
    pos = p[slots] + side * nrm[slots] * (hw + cfg.bay_width / 2)
    yaw = np.arctan2(t[slots, 1], t[slots, 0])
    return bay, np.column_stack([pos, yaw, rng.uniform(3.9, 4.9, len(slots)), rng.uniform(1.7, 1.95, len(slots))])


def _kerb(site: _Site, line: np.ndarray, nrm: np.ndarray, at, outward: float, sidewalk: float, verge: float,
          curb) -> None:
    """A curb at offset `at` along `line` (offsets along `nrm`), then a sidewalk `sidewalk` m wide
    and a grass verge `verge` m wide ramping down to the ground, both towards `outward` (+1 or -1);
    each vanishes where it would lie on a carriageway."""
    walk = at + outward * sidewalk
    out = walk + outward * verge
    clear, terrain = site.clear, site.terrain
    v, f = _strip(line, nrm, at, at, 0.0, curb, terrain, keep=clear(_quad_centres(line, nrm, at, at)) > -0.05)
    site.mesh.add(v, f, Material.CURB)
    v, f = _strip(line, nrm, at, walk, curb, curb, terrain, keep=clear(_quad_centres(line, nrm, at, walk)) > 0.0)
    site.mesh.add(v, f, Material.SIDEWALK)
    v, f = _strip(line, nrm, walk, out, curb, -0.03, terrain, keep=clear(_quad_centres(line, nrm, walk, out)) > 0.0)
    site.mesh.add(v, f, Material.GROUND)


def _junction_corner(site: _Site, c: JunctionCorner, curb: float, rng: np.random.Generator) -> None:
    """A junction corner paved with asphalt out to its kerb arc, and (between kerbed roads, `curb` > 0)
    the kerb along the arc."""
    to_corner = c.corner - c.arc
    reach = np.linalg.norm(to_corner, axis=1)
    inward = to_corner / np.maximum(reach, 1e-9)[:, None]
    for f0, f1 in ((0.0, 0.4), (0.4, 0.75), (0.75, 1.0)):  # rings, so the surface follows the terrain
        v, f = _strip(c.arc, inward, f0 * reach, f1 * reach, 0.0, 0.0, site.terrain)
        site.mesh.add(v, f, Material.ASPHALT)
    if curb <= 0:
        return
    out = (c.arc - c.centre) / c.radius  # radial, towards the road: the sidewalk lies at negative offsets
    sw = min(rng.uniform(*site.config.sidewalk_width), 0.6 * c.radius)
    verge = min(site.config.verge_width, 0.9 * c.radius - sw)
    _kerb(site, c.arc, out, 0.0, -1.0, sw, verge, curb)


def _buildings(site: _Site, net: RoadNetwork, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The walls of the OSM footprints and of houses generated along empty streets; the houses and
    all footprints."""
    cfg = site.config
    footprints = [b.xy for b in net.buildings if len(b.xy) >= 3]
    heights = [b.height or rng.uniform(4.0, 10.0) for b in net.buildings if len(b.xy) >= 3]
    houses = place_houses(net.roads, rng, footprints, cfg, site.clear) if cfg.houses else []
    heights += list(rng.uniform(3.5, 7.5, len(houses)))
    rings = footprints + houses
    if rings:
        base = np.array([site.terrain(r[:, 0], r[:, 1]).min() for r in rings]) - cfg.wall_depth
        v, f, idx = _walls(rings, base, base + cfg.wall_depth + np.asarray(heights))
        site.mesh.add(v, f, Material.WALL, REFLECTANCE[Material.WALL] * rng.uniform(0.6, 1.5, len(rings))[idx])
    return houses, rings


def _fences(site: _Site, fences: list[np.ndarray], houses: list[np.ndarray], rng: np.random.Generator) -> None:
    """The OSM fence lines and garden fences along the street side of some generated lots, except
    where near a carriageway."""
    clear, terrain = site.clear, site.terrain
    for h in houses:
        if rng.random() < site.config.fence_prob:
            front = h[[2, 3]] if clear(h[[2, 3]]).mean() < clear(h[[0, 1]]).mean() else h[[0, 1]]
            u = (front[1] - front[0]) / np.linalg.norm(front[1] - front[0])
            push = np.array([u[1], -u[0]])
            if clear(front.mean(0, keepdims=True) + push) > clear(front.mean(0, keepdims=True)):
                push = -push  # towards the road
            d = rng.uniform(1.0, 2.0)
            fences.append(front + push * d + u * np.array([[-4.0], [4.0]]))
    if not fences:
        return
    a = np.concatenate([f[:-1] for f in fences])
    b = np.concatenate([f[1:] for f in fences])
    keep = clear((a + b) / 2) > 0.5
    a, b = a[keep], b[keep]
    za, zb = terrain(a[:, 0], a[:, 1]) - 0.1, terrain(b[:, 0], b[:, 1]) - 0.1
    hgt = rng.uniform(1.0, 1.6, len(a))
    m = len(a)
    v = np.concatenate([np.column_stack([a, za]), np.column_stack([b, zb]),
                        np.column_stack([b, zb + hgt]), np.column_stack([a, za + hgt])])
    i = np.arange(m)
    site.mesh.add(v, np.concatenate([np.stack([i, i + m, i + 2 * m], 1), np.stack([i, i + 2 * m, i + 3 * m], 1)]),
                  Material.FENCE)


def _trees(site: _Site, xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Trees (trunk and crown) at the positions `xy` [n, 2] clear of the carriageways; those positions."""
    xy = xy[site.clear(xy) > 1.0] if len(xy) else xy
    if len(xy):
        k = len(xy)
        zt = site.terrain(xy[:, 0], xy[:, 1])
        trunk_h = rng.uniform(1.8, 3.0, k)
        crown_r = rng.uniform(1.5, 3.0, k)
        v, f = _prisms(xy[:, 0], xy[:, 1], zt - 0.1, zt + trunk_h + 0.5, rng.uniform(0.12, 0.3, k))
        site.mesh.add(v, f, Material.TRUNK)
        v, f = _spheroids(xy[:, 0], xy[:, 1], zt + trunk_h + crown_r, crown_r, crown_r * rng.uniform(0.9, 1.4, k))
        site.mesh.add(v, f, Material.FOLIAGE, np.repeat(REFLECTANCE[Material.FOLIAGE] * rng.uniform(0.7, 1.3, k), len(f) // k))
    return xy


def _poles(site: _Site, xy: np.ndarray, rng: np.random.Generator) -> None:
    """Street-light poles at the positions `xy` [n, 2] clear of the carriageways."""
    xy = xy[site.clear(xy) > 0.3]
    if len(xy):
        zp = site.terrain(xy[:, 0], xy[:, 1])
        v, f = _prisms(xy[:, 0], xy[:, 1], zp - 0.1, zp + rng.uniform(6.0, 8.0, len(zp)), np.full(len(zp), 0.12))
        site.mesh.add(v, f, Material.POLE)


def _parked_cars(site: _Site, car: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Parked cars (body and cabin boxes) [n, 5] (x, y, yaw, length, width), but those on another
    road's carriageway (a bay that runs past a junction); the cars built."""
    if len(car):
        car = car[site.clear(car[:, :2]) > 0.5]
    if len(car):
        zc = site.terrain(car[:, 0], car[:, 1])
        paint = REFLECTANCE[Material.CAR] * rng.uniform(0.3, 1.6, len(car))
        v1, f1 = _boxes(car[:, 0], car[:, 1], zc + 0.25, zc + 0.95, car[:, 3], car[:, 4], car[:, 2])
        back = -0.1 * car[:, 3]
        v2, f2 = _boxes(car[:, 0] + back * np.cos(car[:, 2]), car[:, 1] + back * np.sin(car[:, 2]),
                        zc + 0.95, zc + 1.45, 0.55 * car[:, 3], car[:, 4] - 0.1, car[:, 2])
        site.mesh.add(np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)]), Material.CAR,
                      np.clip(np.concatenate([np.repeat(paint, 12), np.repeat(paint, 12)]), 0, 1))
    return car


def _ground(site: _Site, xy: np.ndarray) -> None:
    """The ground: a grid `margin` m beyond the points `xy` (roads and footprints), 3 cm under the road edges."""
    cfg, terrain = site.config, site.terrain
    lo, hi = xy.min(0) - cfg.margin, xy.max(0) + cfg.margin
    gx = np.arange(lo[0], hi[0] + cfg.ground_cell, cfg.ground_cell)
    gy = np.arange(lo[1], hi[1] + cfg.ground_cell, cfg.ground_cell)
    X, Y = np.meshgrid(gx, gy)
    v = np.column_stack([X.ravel(), Y.ravel(), terrain(X.ravel(), Y.ravel()) - 0.03])
    nx_ = len(gx)
    i = (np.arange(len(gy) - 1)[:, None] * nx_ + np.arange(nx_ - 1)[None]).ravel()
    site.mesh.add(v, np.concatenate([np.stack([i, i + 1, i + nx_], 1), np.stack([i + 1, i + nx_ + 1, i + nx_], 1)]),
                  Material.GROUND)


def plot_topdown(world: World, path_xy: np.ndarray | None = None, out: str | os.PathLike = "town.png",
                 dpi: int = 150) -> Path:
    """Top-down PNG of the world: carriageways, buildings, trees, parked cars and a driven path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    fig, ax = plt.subplots(figsize=(10, 10))
    ax.set_facecolor("#e8efe0")
    bx0, by0, bx1, by1 = world.network.bounds() if world.network else (*world.vertices[:, :2].min(0), *world.vertices[:, :2].max(0))
    span = max(bx1 - bx0, by1 - by0, 1.0)
    pt_per_m = 10 * 72 / span
    ax.add_collection(LineCollection([r.xy for r in world.roads], colors="#555555",
                                     linewidths=[r.width * pt_per_m for r in world.roads],
                                     capstyle="round", joinstyle="round"))
    polys = [b.xy for b in world.network.buildings] if world.network else []
    ax.add_collection(PolyCollection(polys + list(world.houses), facecolors="#b0766a", edgecolors="none"))
    if len(world.trees):
        ax.scatter(world.trees[:, 0], world.trees[:, 1], s=4, c="#2f7d32", linewidths=0)
    if len(world.parked_cars):
        ax.scatter(world.parked_cars[:, 0], world.parked_cars[:, 1], s=2, c="#1f4fb4", marker="s")
    if path_xy is not None and len(path_xy):
        path_xy = np.asarray(path_xy)
        ax.plot(path_xy[:, 0], path_xy[:, 1], color="#e4002b", lw=1.5)
    ax.set_xlim(bx0 - 10, bx0 + span + 10)
    ax.set_ylim(by0 - 10, by0 + span + 10)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    return save_figure(fig, out, dpi)
