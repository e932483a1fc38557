"""HDL-64E model against closed-form geometry: a plane, a wall, a straight-down ray."""

import numpy as np
import pytest

from lidarnav.sim import town
from lidarnav.sim.lidar import HDL64E_ELEVATIONS_DEG, LidarConfig, LidarSensor, pose_matrix
from lidarnav.sim.world import Material, World, WorldConfig, build_world

H = 1.73


def _quad_world(corners, material=Material.WALL):
    """One rectangle (two triangles) from 4 corners in order."""
    return World.from_mesh(np.asarray(corners, float), [[0, 1, 2], [0, 2, 3]], [material, material])


def test_beam_pattern():
    el = HDL64E_ELEVATIONS_DEG
    assert len(el) == 64 and el.max() == 2.0 and el.min() == -24.8
    up, low = -np.diff(el[:32]), -np.diff(el[32:])
    assert up.max() < low.min()  # the upper block is finer
    s = LidarSensor(_quad_world([[-1, -1, -5], [1, -1, -5], [1, 1, -5], [-1, 1, -5]]))
    assert s.rays_per_scan == 64 * 2000
    assert np.allclose(np.linalg.norm(s.directions, axis=1), 1, atol=1e-6)


def test_flat_ground_ranges_match_the_beam_elevations():
    w = _quad_world([[-500, -500, 0], [500, -500, 0], [500, 500, 0], [-500, 500, 0]], Material.ASPHALT)
    cfg = LidarConfig()
    pts = LidarSensor(w, cfg).scan((3.0, -2.0, 0.0, 0.7, 0.0, 0.0), np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    assert np.abs(pts[:, 2] + H).max() < 0.02 * 6  # every return lies on the ground, 1.73 m below
    # each beam below the horizon returns at range H / sin(-elevation), as far as 120 m
    rng_xy = np.hypot(pts[:, 0], pts[:, 1])
    el = np.degrees(np.arctan2(pts[:, 2], rng_xy))
    expected = [e for e in HDL64E_ELEVATIONS_DEG if e < 0 and H / np.sin(np.radians(-e)) <= 120]
    beam = np.abs(el[:, None] - np.asarray(expected)[None]).argmin(1)
    r = np.linalg.norm(pts[:, :3], axis=1)
    r_ref = H / np.sin(np.radians(-np.asarray(expected)))[beam]
    near = r_ref < 30  # far beams drift too much in elevation for this nearest-beam match
    assert np.abs(r[near] - r_ref[near]).mean() < 0.03
    counts = np.bincount(beam[near], minlength=len(expected))
    assert counts[np.unique(beam[near])].min() > 0.9 * 2000  # random drop is 2 %
    assert len(np.unique(beam[near])) >= 40
    # intensity = reflectance x cos(incidence): the steepest beam sees sin(24.8 deg) of it
    steep = beam == len(expected) - 1
    ref = w.reflectance[0] * np.sin(np.radians(24.8)) * np.exp(0.1**2 / 2)  # log-normal mean
    assert abs(pts[steep, 3].mean() - ref) < 0.002


def test_wall_at_10m_and_the_pose_convention():
    wall = _quad_world([[10, -50, -5], [10, 50, -5], [10, 50, 20], [10, -50, 20]])
    s = LidarSensor(wall)
    pts = s.scan((0, 0, 0, 0, 0, 0), np.random.default_rng(1))
    ahead = pts[(np.abs(pts[:, 1]) < 0.5) & (np.abs(pts[:, 2]) < 0.5)]
    assert len(ahead) > 50
    assert abs(ahead[:, 0].mean() - 10.0) < 0.01 and 0.012 < ahead[:, 0].std() < 0.03
    # yaw +90 deg (facing north): the wall east of the car is now on its right (y = -10)
    pts = s.scan((0, 0, 0, np.pi / 2, 0, 0), np.random.default_rng(1))
    side = pts[(np.abs(pts[:, 0]) < 0.5) & (np.abs(pts[:, 2]) < 0.5)]
    assert abs(side[:, 1].mean() + 10.0) < 0.01
    # pitch positive = nose down, roll positive = left side up (KITTI OXTS)
    m = pose_matrix((0, 0, 0, 0, 0.1, 0.2))
    assert m[2, 0] == pytest.approx(-np.sin(0.1)) and (m[:3, :3] @ [0, 1, 0])[2] > 0
    assert np.allclose(pose_matrix(m), m)
    for bad in [(0, 0, np.nan, 0, 0, 0), (1, 2, 3), np.eye(3)]:
        with pytest.raises(ValueError):
            s.scan(bad, np.random.default_rng(0))


@pytest.fixture(scope="module")
def town_world(tmp_path_factory):
    path = town.test_track(tmp_path_factory.mktemp("t") / "track.osm")
    return build_world(path, seed=3, config=WorldConfig(terrain_amplitude=0.0))


def test_straight_down_returns_the_mounting_height(town_world):
    s = LidarSensor(town_world)
    r = town_world.roads[0]
    p = (r.xy[len(r.xy) // 2] + r.xy[len(r.xy) // 2 + 1]) / 2
    d = r.xy[len(r.xy) // 2 + 1] - r.xy[len(r.xy) // 2]
    pose = town_world.pose_on_ground(*p, np.arctan2(d[1], d[0]))
    t, prim, cos = s.cast(pose, np.array([[0.0, 0.0, -1.0]]))
    assert t[0] == pytest.approx(H, abs=2e-3)
    assert town_world.material[prim[0]] in (Material.ASPHALT, Material.MARKING)
    assert cos[0] == pytest.approx(1.0, abs=1e-3)


def test_same_seed_same_bits(town_world):
    s = LidarSensor(town_world)
    r = town_world.roads[1]
    pose = town_world.pose_on_ground(*r.xy[2], 0.3)
    a = s.scan(pose, np.random.default_rng(7))
    b = LidarSensor(town_world).scan(pose, np.random.default_rng(7))
    c = s.scan(pose, np.random.default_rng(8))
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()
    assert 60_000 < len(a) < 128_000 and np.isfinite(a).all()
    assert np.linalg.norm(a[:, :3], axis=1).max() <= 120.1
    assert a[:, 3].min() >= 0 and a[:, 3].max() <= 1
