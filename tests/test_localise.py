import copy
import math

import numpy as np
import pytest

from lidarnav.data.corners import junction_corners
from lidarnav.data.localise import (LocaliserConfig, MapLocaliser, Registration, RoadSurfaceRegistration,
                                    road_surface)
from lidarnav.data.osm import Road

H = LocaliserConfig().mount_height_m
ASPHALT, SIDEWALK = 0.10, 0.30


def _segment_distance(points, line):
    """Distance [N] from points [N, 2] to a polyline, by projection on each segment."""
    best = np.full(len(points), np.inf)
    for a, b in zip(line[:-1], line[1:]):
        d = b - a
        t = np.clip(((points - a) @ d) / (d @ d), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(a + t[:, None] * d - points, axis=1))
    return best


def _ground_scan(roads, widths, sensor, yaw, rng):
    """Ground returns around a LiDAR at `sensor` (world m) facing `yaw`: asphalt on the carriageways,
    sidewalk elsewhere, intensity as a flat patch at range r returns it (reflectance x cos)."""
    r = np.repeat(np.arange(3.2, 24.0, 0.4), 360)
    a = np.tile(np.radians(np.arange(360.0)), len(r) // 360)
    x, y = r * np.cos(a), r * np.sin(a)
    c, s = math.cos(yaw), math.sin(yaw)
    world = np.stack([sensor[0] + c * x - s * y, sensor[1] + s * x + c * y], axis=1)
    on_road = np.zeros(len(r), bool)
    for line, width in zip(roads, widths):
        on_road |= _segment_distance(world, line) < width / 2
    reflectance = np.where(on_road, ASPHALT, SIDEWALK) * np.exp(rng.normal(0.0, 0.1, len(r)))
    z = np.full(len(r), -H) + rng.normal(0.0, 0.03, len(r))
    return np.stack([x, y, z, reflectance * H / np.hypot(r, H)], axis=1).astype(np.float32)


# an east-west road with a side street to the north at x = 0 (a T junction), both 7 m wide
T_ROADS = [np.array([[-100.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 0.0], [0.0, 100.0]])]
T_WIDTHS = [7.0, 7.0]


def test_ground_returns_are_split_by_their_incidence_corrected_intensity():
    rng = np.random.default_rng(0)
    scan = _ground_scan(T_ROADS, T_WIDTHS, np.array([-6.0, -1.5]), 0.0, rng)
    walls = np.array([[5.0, 8.0, 0.5, 0.4]] * 100, np.float32)  # above the ground band: not ground
    x, y, asphalt = road_surface(np.concatenate([scan, walls]), LocaliserConfig())
    assert len(x) == len(scan)
    # a point is asphalt when it lies on a carriageway, at every range (the raw intensity falls with range)
    world = np.stack([x - 6.0, y - 1.5], axis=1)
    truth = (np.abs(world[:, 1]) < 3.5) | ((np.abs(world[:, 0]) < 3.5) & (world[:, 1] > 0))
    assert (asphalt == truth).mean() > 0.99
    assert road_surface(np.zeros((0, 4), np.float32), LocaliserConfig()) is None
    assert road_surface(scan[:50], LocaliserConfig()) is None  # too little ground to tell


@pytest.mark.parametrize("yaw", [0.0, 0.6])
def test_registration_at_a_junction_finds_the_lidar_in_both_axes(yaw):
    rng = np.random.default_rng(1)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    roads = [line @ rot.T for line in T_ROADS]  # the same junction turned by yaw
    truth = rot @ np.array([-6.0, -1.5])
    scan = _ground_scan(roads, T_WIDTHS, truth, yaw, rng)
    reg = RoadSurfaceRegistration(roads, T_WIDTHS)
    guess = truth + rot @ np.array([2.5, -1.5])  # 2.5 m ahead and 1.5 m right of where it is
    found = reg.measure(scan, guess, yaw)
    assert np.linalg.norm(found.xy - truth) < 0.35
    assert np.sqrt(np.linalg.eigvalsh(found.cov)).max() < 0.6


def test_map_paves_the_junction_corners_out_to_the_kerb_arc():
    through = Road(1, np.array([1, 2, 3]), np.array([[-100.0, 0.0], [0.0, 0.0], [100.0, 0.0]]), 7.0, False, "residential")
    side = Road(2, np.array([2, 4]), T_ROADS[1], 7.0, False, "residential")
    radius = 6.0
    paved = RoadSurfaceRegistration(T_ROADS, T_WIDTHS, corners=junction_corners([through, side], radius))
    bare = RoadSurfaceRegistration(T_ROADS, T_WIDTHS)
    added = ((paved.carriageways(np.zeros(2), 0.3) > 0).sum() - (bare.carriageways(np.zeros(2), 0.3) > 0).sum())
    # two right-angle corners, each a square of side r less a quarter disc
    assert added * LocaliserConfig().cell_m ** 2 == pytest.approx(2 * radius ** 2 * (1 - math.pi / 4), rel=0.15)


def test_registration_on_a_straight_road_knows_the_side_but_not_how_far_along():
    rng = np.random.default_rng(2)
    roads, widths = [T_ROADS[0]], [7.0]
    truth = np.array([-6.0, -1.5])
    scan = _ground_scan(roads, widths, truth, 0.0, rng)
    found = RoadSurfaceRegistration(roads, widths).measure(scan, truth + [2.5, -1.5], 0.0)
    assert abs(found.xy[1] - truth[1]) < 0.35
    assert math.sqrt(found.cov[0, 0]) > 2.0 > 0.5 > math.sqrt(found.cov[1, 1])
    assert RoadSurfaceRegistration(roads, widths).measure(np.zeros((0, 4), np.float32), truth, 0.0) is None


class Surveyor:
    """Hand-made registrations: the true LiDAR position with a stated spread, or an outlier."""

    def __init__(self, sd=0.1):
        self.truth, self.sd, self.offset = None, sd, np.zeros(2)

    def measure(self, scan, guess, yaw):
        if self.truth is None:
            return None
        return Registration(self.truth + self.offset, np.eye(2) * self.sd ** 2)


def _drive(localiser, surveyor, frames, bias, start=0, speed=10.0, register=True):
    """Drive east at `speed` for `frames` frames of 0.1 s with a constant GPS error `bias`; returns the
    estimates' errors against the truth."""
    lever = localiser.config.lever_arm_m
    errors = []
    for i in range(start, start + frames):
        truth = np.array([speed * 0.1 * i, 0.0])
        surveyor.truth = truth + [lever, 0.0] if register else None
        p = localiser.step(0.1 * i, speed, 0.0, truth + bias, scan=np.zeros((0, 4)))
        errors.append(np.linalg.norm(p - truth))
    return np.array(errors)


def test_filter_learns_the_gps_error_and_carries_it_along_the_road():
    bias = np.array([2.5, -1.5])
    alone = MapLocaliser(None)
    assert _drive(alone, Surveyor(), 50, bias)[-1] == pytest.approx(np.linalg.norm(bias), abs=0.3)  # GPS only

    surveyor = Surveyor()
    loc = MapLocaliser(surveyor)
    assert _drive(loc, surveyor, 20, bias)[-1] < 0.2
    # 100 m with no registration: odometry and the learnt GPS error keep it placed
    coasting = _drive(loc, surveyor, 100, bias, start=20, register=False)
    assert coasting.max() < 0.8
    assert loc.position is not None and np.sqrt(np.diag(loc.cov[:2, :2])).max() < 1.5

    # the safety driver moved the car 1.2 m to the left and said so (the odometry of the takeover):
    # the position moves with it, and the GPS error learnt stays
    told = copy.deepcopy(loc)
    before, gps_error = told.position, told.state[2:].copy()
    told.reset(np.array([0.0, 1.2]))
    assert np.allclose(told.position, before + [0.0, 1.2]) and np.array_equal(told.state[2:], gps_error)
    truth = np.array([10.0 * 0.1 * 120, 1.2])
    assert np.linalg.norm(told.step(12.0, 10.0, 0.0, truth + bias, scan=np.zeros((0, 4))) - truth) < 0.8
    # ... or did not: the position restarts from the fix, the GPS error is kept
    loc.reset()
    assert loc.position is None
    assert _drive(loc, surveyor, 1, bias, start=200, register=False)[0] < 0.8


def test_filter_gates_an_outlier_registration_and_refuses_time_going_back():
    surveyor = Surveyor(sd=0.05)
    loc = MapLocaliser(surveyor)
    _drive(loc, surveyor, 20, np.zeros(2))
    before = _drive(loc, surveyor, 1, np.zeros(2), start=20)[0]
    surveyor.offset = np.array([0.0, 9.0])  # a registration onto the wrong street
    after = _drive(loc, surveyor, 1, np.zeros(2), start=21)[0]
    assert loc.last is None and after < before + 0.1
    with pytest.raises(ValueError, match="went back"):
        loc.step(0.5, 10.0, 0.0, np.zeros(2))
    assert MapLocaliser(None).step(0.0, 10.0, 0.0, None) is None  # nothing until a first fix
    assert loc.step(5.0, 10.0, math.nan, np.zeros(2)) is not None  # no heading: holds its estimate


def test_config_refuses_bad_values():
    with pytest.raises(ValueError):
        LocaliserConfig(cell_m=0)
    with pytest.raises(ValueError):
        LocaliserConfig(min_range_m=30.0, max_range_m=20.0)


def test_odometry_step_follows_a_braking_arc_to_the_closed_form():
    # braking at 2 m/s^2 from 10 m/s round a 20 m radius arc for 4 s, from a first fix on the
    # truth and nothing after: the position is dead reckoning alone. Taking each step at the
    # frame's own speed and heading would fall 0.4 m behind and 0.2 m inside by the end.
    radius, v0, decel, dt = 20.0, 10.0, 2.0, 0.1
    loc = MapLocaliser(None)
    for i in range(41):
        t = i * dt
        s = v0 * t - decel * t * t / 2.0
        truth = radius * np.array([math.sin(s / radius), 1.0 - math.cos(s / radius)])
        got = loc.step(t, v0 - decel * t, s / radius, truth if i == 0 else None)
    assert np.linalg.norm(got - truth) < 0.02
