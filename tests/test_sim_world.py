"""Procedural towns (OSM out, read back through osmium) and the mesh world built from OSM."""

from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from lidarnav.data.osm import LocalProjection, Road, RoadNetwork, read_osm
from lidarnav.sim import town
from lidarnav.sim.world import Material, WorldConfig, build_world, junction_corners, plot_topdown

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
    assert np.isnan(w.ground_z(1e5, 1e5)) and w.ground_material(1e5, 1e5) == -1
    assert w.ground_material(*(p + n)) == Material.ASPHALT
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


def _tee(width=6.0):
    """A T junction at the origin: a through road along x, a side road going south."""
    through = Road(1, np.arange(1, 14), np.column_stack([np.linspace(-60, 60, 13), np.zeros(13)]), width,
                   False, "residential")
    side = Road(2, np.r_[7, np.arange(20, 26)], np.column_stack([np.zeros(7), np.linspace(0, -60, 7)]), width,
                False, "residential")
    return RoadNetwork(LocalProjection(48.2, 16.37), [through, side], [], np.zeros((0, 2)), [])


def _surface(world, xy):
    """The drivable surface's material at one point."""
    return Material(int(world.ground_material(*xy)))


def test_junction_corner_is_the_kerb_arc_tangent_to_both_edges():
    net, r = _tee(), 8.0
    corners = junction_corners(net.roads, r)
    assert len(corners) == 2  # the two inside corners of the T; none along the through road
    c = max(corners, key=lambda c: c.corner[0])  # the south-east one
    np.testing.assert_allclose(c.corner, [3.0, -3.0], atol=1e-9)
    np.testing.assert_allclose(c.centre, [3.0 + r, -3.0 - r], atol=1e-9)
    assert c.radius == r
    np.testing.assert_allclose(np.linalg.norm(c.arc - c.centre, axis=1), r)
    np.testing.assert_allclose(sorted(map(tuple, c.arc[[0, -1]])), [(3.0, -3.0 - r), (3.0 + r, -3.0)], atol=1e-9)
    # paved from the corner out to the arc, whose middle lies r (sqrt 2 - 1) from the corner
    u = np.array([1.0, -1.0]) / np.sqrt(2.0)
    reach = r * (np.sqrt(2.0) - 1.0)
    inside, beyond = c.corner + 0.8 * reach * u, c.corner + (reach + 1.0) * u
    assert c.clearance(inside[None])[0] < 0 < c.clearance(beyond[None])[0]
    cfg = dict(terrain_amplitude=0.0, houses=False, tree_prob=0.0, bay_prob=0.0, curb_missing_prob=0.0,
               curb_low_prob=0.0, driveway_prob=0.0)
    paved = build_world(net, seed=0, config=WorldConfig(kerb_radius=r, **cfg))
    bare = build_world(net, seed=0, config=WorldConfig(kerb_radius=0.0, **cfg))
    assert _surface(paved, inside) == Material.ASPHALT
    assert _surface(bare, inside) != Material.ASPHALT
    assert _surface(paved, beyond) == Material.SIDEWALK  # behind the kerb
    assert paved.ground_z(*(c.arc[len(c.arc) // 2] - 0.3 * u)) == pytest.approx(0.15, abs=0.025)
    # the roads' own curbs do not run on across the paved corner
    tri = paved.vertices[paved.triangles]
    curb = tri[paved.material == Material.CURB][:, :, :2].mean(1)
    assert (c.clearance(curb) < -0.3).sum() == 0
    assert junction_corners(net.roads, 0.0) == []


def test_expert_junction_paths_stay_on_the_carriageway():
    """The junction tour's lane paths, with the car's sides (+-0.9 m), run on asphalt at every
    junction of the test track: the kerb radius holds the expert's turns."""
    import tempfile

    from lidarnav.eval.closed_loop import Town
    from lidarnav.eval.scenarios import intersection_scenarios, junction_surface

    scs = list(intersection_scenarios(4))
    t = Town.load(scs[0].write_town(Path(tempfile.mkdtemp())))
    graph = t.network.graph()
    plans = [p for sc in scs for p, _ in sc.plan(graph)]
    paved = np.array(list(junction_surface(t.world, plans).values()))
    bare = build_world(t.network, seed=t.world.seed, config=WorldConfig(kerb_radius=0.0))
    bare = np.array(list(junction_surface(bare, plans).values()))
    assert (bare > 5.0).sum() >= 5  # without kerb radii the sharp right turns cross sidewalk and grass
    assert paved.max() <= 2.5 and paved.sum() <= 0.1 * bare.sum()
