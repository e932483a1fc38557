"""Procedural towns (OSM out, read back through osmium) and the mesh world built from OSM."""

from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from lidarnav.data.osm import read_osm
from lidarnav.sim import town
from lidarnav.sim.world import Material, WorldConfig, build_world, plot_topdown

OSM = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "osm"


@pytest.fixture(scope="module")
def track(tmp_path_factory):
    return read_osm(town.test_track(tmp_path_factory.mktemp("town") / "track.osm"))


def _junction_angles(net):
    """Smallest angle (deg) between streets at each node of degree >= 3, from the way geometry."""
    g = net.graph()
    und = nx.Graph(g.to_undirected())
    out = {}
    for n, deg in und.degree():
        if deg < 3:
            continue
        dirs = []
        for _, _, d in g.out_edges(n, data=True):
            gm = d["geometry"]
            k = np.searchsorted(np.cumsum(np.linalg.norm(np.diff(gm, axis=0), axis=1)), 8.0)
            v = gm[min(k + 1, len(gm) - 1)] - gm[0]
            dirs.append(np.arctan2(v[1], v[0]))
        a = np.sort(np.mod(dirs, 2 * np.pi))
        gaps = np.diff(np.r_[a, a[0] + 2 * np.pi])
        out[n] = (deg, np.degrees(gaps.min()))
    return out


def test_test_track_has_the_asked_for_junctions(track):
    angles = _junction_angles(track)
    degs = [d for d, _ in angles.values()]
    assert len(angles) >= 8
    assert degs.count(3) >= 2 and degs.count(4) >= 2  # T and X junctions
    smallest = np.array([a for _, a in angles.values()])
    assert (smallest < 80).sum() >= 2  # sharp junctions
    assert smallest.min() > 20
    assert all(not r.oneway for r in track.roads)
    assert len({r.width for r in track.roads}) >= 5
    # some streets curve: the polyline leaves its chord by more than 3 m
    bulge = []
    for r in track.roads:
        a, b = r.xy[0], r.xy[-1]
        u = (b - a) / np.linalg.norm(b - a)
        bulge.append(np.abs((r.xy - a) @ np.array([-u[1], u[0]])).max())
    assert sum(x > 3 for x in bulge) >= 2 and sum(x < 0.5 for x in bulge) >= 2
    assert len(track.buildings) > 50


def test_towns_are_deterministic_and_distinct(tmp_path):
    a = town.train_town(3, tmp_path / "a.osm").read_bytes()
    assert a == town.train_town(3, tmp_path / "b.osm").read_bytes()
    assert a != town.train_town(4, tmp_path / "c.osm").read_bytes()
    assert a != town.test_town(3, tmp_path / "d.osm").read_bytes()
    net = read_osm(tmp_path / "a.osm")
    assert net.road_length > 4000  # several km of road
    with pytest.raises(ValueError):
        town.generate_town(0, kind="nope")


def test_world_from_town(track, tmp_path):
    cfg = WorldConfig(terrain_amplitude=0.0)
    w = build_world(track, seed=1, config=cfg)
    w2 = build_world(track, seed=1, config=cfg)
    assert w.vertices.tobytes() == w2.vertices.tobytes() and w.triangles.tobytes() == w2.triangles.tobytes()
    assert w.reflectance.tobytes() == w2.reflectance.tobytes()
    assert build_world(track, seed=2, config=cfg).vertices.tobytes() != w.vertices.tobytes()
    counts = np.bincount(w.material, minlength=len(Material))
    for m in (Material.ASPHALT, Material.CURB, Material.SIDEWALK, Material.WALL, Material.TRUNK,
              Material.FOLIAGE, Material.POLE, Material.CAR):
        assert counts[m] > 0, m.name
    assert np.all((w.reflectance >= 0) & (w.reflectance <= 1))
    # flat ground: a 2 % crown falls to the road edges, curbs stand 3-17 cm
    r = max(track.roads, key=lambda r: r.length)
    i = len(r.xy) // 2
    p = r.xy[i]
    t = (r.xy[i + 1] - r.xy[i - 1]) / np.linalg.norm(r.xy[i + 1] - r.xy[i - 1])
    n = np.array([-t[1], t[0]])
    z_centre = w.ground_z(*p)
    assert abs(w.ground_z(*(p + n)) - 0.02 * (r.width / 2 - 1.0)) < 1e-4  # 1 m off the centre line
    steps = []
    for road in track.roads:
        j = len(road.xy) // 2
        q, tt = road.xy[j], road.xy[j + 1] - road.xy[j - 1]
        nn = np.array([-tt[1], tt[0]]) / np.linalg.norm(tt)
        inner = w.ground_z(*(q + nn * (road.width / 2 - 0.1)))
        outer = w.ground_z(*(q + nn * (road.width / 2 + 0.1)))
        steps.append(outer - inner)
    steps = np.array(steps)
    assert (np.abs(steps - 0.15) < 0.025).sum() >= 3  # standard curbs (or a parking bay: 0)
    assert np.all(steps < 0.18)
    x, y, z, yaw, pitch, roll = w.pose_on_ground(*p, np.arctan2(t[1], t[0]))
    assert abs(pitch) < 1e-3 and abs(roll) < 1e-3 and z == pytest.approx(z_centre)
    assert np.isnan(w.ground_z(1e5, 1e5))
    png = plot_topdown(w, path_xy=r.xy, out=tmp_path / "top.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_terrain_gives_slope(track):
    w = build_world(track, seed=0)
    r = max(track.roads, key=lambda r: r.length)
    z = w.ground_z(r.xy[:, 0], r.xy[:, 1])
    assert np.isfinite(z).all() and np.ptp(z) > 0.1


def test_world_from_krems():
    path = OSM / "krems.osm.pbf"
    if not path.is_file():
        pytest.skip("real OSM extract krems.osm.pbf not present")
    net = read_osm(path)
    w = build_world(net, seed=0, region=(-2600.0, 900.0, -2000.0, 1500.0))  # the old town
    osm_buildings = [b for b in w.network.buildings]
    assert len(w.network.roads) > 20 and len(osm_buildings) > 50
    walls = (w.material == Material.WALL).sum()
    assert walls >= 2 * sum(len(b.xy) for b in osm_buildings)
    x, y = w.network.roads[0].xy[0]
    assert np.isfinite(w.ground_z(x, y))


def test_empty_network_is_refused(track):
    with pytest.raises(ValueError, match="no drivable roads"):
        build_world(track, region=(1e6, 1e6, 1e6 + 1, 1e6 + 1))
