import math

import numpy as np
import pytest
import scipy.special

from lidarnav.data.osm import LocalProjection, Road, RoadNetwork
from lidarnav.sim.expert import DriverParams, ExpertDriver
from lidarnav.sim.lanepath import _spiral_bridge, _unit_spiral_turn, lane_path
from lidarnav.sim.route import junction_turn, random_route
from lidarnav.sim.vehicle import Vehicle, VehicleParams

WIDTH = 7.0


def _road(way_id, ids, pts, oneway=False):
    return Road(way_id, np.asarray(ids, np.int64), np.asarray(pts, float), WIDTH, oneway, "residential")


def _cross():
    """An X intersection at node 0 with 120 m arms west (1), east (2), north (3), south (4)."""
    t = np.linspace(0, 120, 13)
    arms = {1: (-1, 0), 2: (1, 0), 3: (0, 1), 4: (0, -1)}
    roads = []
    for end, (ex, ey) in arms.items():
        pts = np.stack([t * ex, t * ey], 1)
        ids = [0] + [1000 * end + i for i in range(1, 12)] + [end]
        roads.append(_road(end, ids, pts))
    return RoadNetwork(LocalProjection(48.0, 15.0), roads, [], np.zeros((0, 2)), []).graph()


def _grid(n=4, block=80.0, extra=()):
    roads, wid = list(extra), 0
    node = lambda i, j: 10 * i + j + 1
    for i in range(n):
        for j in range(n - 1):
            for a, b in (((i, j), (i, j + 1)), ((j, i), (j + 1, i))):
                wid += 1
                roads.append(_road(wid, [node(*a), node(*b)], [np.array(a) * block, np.array(b) * block]))
    return RoadNetwork(LocalProjection(48.0, 15.0), roads, [], np.zeros((0, 2)), []).graph()


def _drive(path, seed=0, params=DriverParams(), frames=5000):
    rng = np.random.default_rng(seed)
    driver = ExpertDriver(path, rng, params)
    xy0, h0 = path.at(0.0)
    car = Vehicle(VehicleParams(), x=xy0[0], y=xy0[1], yaw=h0, speed=params.cruise_speed)
    log = []
    for _ in range(frames):
        if driver.finished:
            break
        cmd = driver.act(car.state)
        log.append((cmd, car.state))
        car.step(cmd.curvature, cmd.speed)
    return log


def test_lane_path_lies_on_the_right_lane_centre():
    path = lane_path(_cross(), [1, 0, 2])  # west to east, straight through
    assert path.length == pytest.approx(240.0, abs=0.5)
    np.testing.assert_allclose(path.xy[:, 1], -WIDTH / 4, atol=1e-9)
    back = lane_path(_cross(), [2, 0, 1])  # east to west: the lane is on the north side
    np.testing.assert_allclose(back.xy[:, 1], WIDTH / 4, atol=1e-9)
    assert [round(math.degrees(j.turn)) for j in path.junctions] == [0]


def test_right_turn_geometry_and_drivable_radius():
    path = lane_path(_cross(), [1, 0, 4])  # heading east, then south
    (j,) = path.junctions
    assert math.degrees(j.turn) == pytest.approx(-90.0)
    start, end = path.xy[0], path.xy[-1]
    assert start == pytest.approx([-120.0, -WIDTH / 4])
    assert end == pytest.approx([-WIDTH / 4, -120.0])  # south-bound lane is on the west side
    assert np.abs(path.curvature).max() < VehicleParams().max_curvature
    assert path.curvature.min() < -0.05  # a right turn curves clockwise


def _menger_curvature(xy):
    """Signed curvature through each three consecutive points (the circle through them)."""
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    sides = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1)
    return 2.0 * cross / sides


def _corner_path(turn_deg, in_m, out_m):
    """The lane path of two roads, `in_m` and `out_m` m long, meeting at node 0; the second leaves
    at turn_deg from the first's heading."""
    out = np.radians(turn_deg)
    west = np.hstack([np.linspace(-in_m, 0, 11)[:, None], np.zeros((11, 1))])
    onward = np.linspace(0, out_m, 11)[:, None] * np.array([[math.cos(out), math.sin(out)]])
    roads = [_road(1, [1] + list(range(101, 110)) + [0], west),
             _road(2, [0] + list(range(201, 210)) + [2], onward)]
    return lane_path(RoadNetwork(LocalProjection(48.0, 15.0), roads, [], np.zeros((0, 2)), []).graph(), [1, 0, 2])


@pytest.mark.parametrize("turn_deg", [-150, -120, -90, -45, 45, 90, 120])
def test_turn_curvature_rises_from_zero_and_stays_drivable(turn_deg):
    out = np.radians(turn_deg)
    path = _corner_path(turn_deg, 100.0, 100.0)
    kappa = _menger_curvature(path.xy)
    limit = VehicleParams().max_curvature
    assert np.abs(kappa).max() < 0.85 * limit  # unsmoothed: the path itself, not its average
    assert np.abs(kappa).max() > 0.03
    assert np.sign(kappa[np.argmax(np.abs(kappa))]) == np.sign(turn_deg)
    # no step anywhere: at the 3.4 m/s of a 0.16 1/m turn the wheel changes the curvature by
    # up to 0.066 1/m per metre (0.6 rad/s over a 2.7 m wheelbase); the path's samples are 0.5 m
    assert np.abs(np.diff(kappa)).max() < 0.03
    assert np.unwrap(path.heading)[-1] - path.heading[0] == pytest.approx(out, abs=0.02)


def test_sharp_corner_keeps_its_radius_on_a_road_with_room_for_it():
    # a 146 deg right turn cuts each road about 35 m from the node: an 80 m road has room for
    # that beside the cut at its other end, so the corner is the one of long roads
    peak = [np.abs(_menger_curvature(_corner_path(-146, a, b).xy)).max() for a, b in ((80, 130), (300, 300))]
    assert peak[0] == pytest.approx(peak[1], rel=0.02)
    # a road too short for the whole cut gets a tighter, still drivable corner
    short = np.abs(_menger_curvature(_corner_path(-146, 70, 130).xy)).max()
    assert peak[1] * 1.02 < short < 0.85 * VehicleParams().max_curvature


@pytest.mark.parametrize("turn_deg, share", [(30, 1.0), (90, 0.5), (145, 0.3), (145, 0.8)])
def test_spiral_turn_has_the_road_designers_tangent_length(turn_deg, share):
    # The textbook setting-out of a symmetric clothoid-arc-clothoid of radius 1 with ramps of
    # length L: the clothoid's end from the Fresnel integrals, the arc's shift p and the
    # tangent's extension m; tangent length (1 + p) tan(turn / 2) + m.
    turn = math.radians(turn_deg)
    ramp = share * turn
    fresnel_s, fresnel_c = scipy.special.fresnel(math.sqrt(ramp / math.pi))
    x, y = math.sqrt(math.pi * ramp) * fresnel_c, math.sqrt(math.pi * ramp) * fresnel_s
    tau = ramp / 2.0  # the ramp's heading change
    shift, extension = y - (1.0 - math.cos(tau)), x - math.sin(tau)
    xy, tangent = _unit_spiral_turn(turn, share, 20000)
    assert tangent == pytest.approx((1.0 + shift) * math.tan(turn / 2.0) + extension, rel=1e-6)
    assert np.hypot(*(xy[-1] - [tangent, 0.0])) == pytest.approx(tangent, rel=1e-6)  # symmetric
    end = xy[-1] - xy[-2]
    assert math.atan2(end[1], end[0]) == pytest.approx(turn, abs=1e-3)


def test_spiral_bridge_meets_the_lanes_and_runs_straight_on_the_longer_side():
    # A 145 deg right turn whose lanes end 22 m before and 30 m after the corner.
    turn = math.radians(-145.0)
    d0, d1 = np.array([1.0, 0.0]), np.array([math.cos(turn), math.sin(turn)])
    corner = np.array([22.0, 0.0])
    p0, p1 = np.zeros(2), corner + 30.0 * d1
    xy, _ = _spiral_bridge(p0, d0, p1, d1, 0.5)
    assert np.allclose(xy[0], p0) and np.allclose(xy[-1], p1)
    heading = np.unwrap(np.arctan2(*np.diff(xy, axis=0)[:, ::-1].T))
    assert heading[0] == pytest.approx(0.0, abs=1e-3)
    assert heading[-1] == pytest.approx(turn, abs=1e-3)
    assert (np.diff(heading) <= 1e-9).all()  # one way round
    # the last 8 m run along the outgoing lane: the turn is symmetric on the shorter tangent
    assert np.allclose(xy[-2], corner + 22.0 * d1, atol=1e-3)
    kappa = _menger_curvature(xy[:-1])
    assert abs(kappa[0]) < 0.005 and abs(kappa[-1]) < 0.005
    assert _spiral_bridge(p0, d0, p0 + [10.0, 3.0], d0, 0.5) is None  # no turn: the quintic's


def test_expert_follows_a_straight_lane_with_an_inexact_hand():
    path = lane_path(_cross(), [1, 0, 2])
    log = _drive(path, seed=1)
    lateral = np.array([c.lateral for c, _ in log])[50:]
    assert np.abs(lateral).max() < 1.0
    assert 0.05 < lateral.std() < 0.5  # not a machine holding the centre exactly
    assert sum(c.maneuver == "lane_stable" for c, _ in log[50:]) / len(log[50:]) > 0.95
    again = _drive(path, seed=1)
    assert [c.curvature for c, _ in again] == [c.curvature for c, _ in log]


def test_expert_log_holds_recoveries_towards_the_lane_centre():
    # What a policy learns from the log: the curvature the car then drove, against where it was.
    # The centring signal must be there (a wandering pursuit target left almost none).
    path = lane_path(_cross(), [1, 0, 2])
    log = _drive(path, seed=4)[50:]
    lateral = np.array([c.lateral for c, _ in log])
    heading = np.array([st.yaw for _, st in log])  # the lane runs due east
    driven = np.array([st.curvature for _, st in log])
    ahead = 5  # frames: the command reaches the wheels with latency and a steering-rate limit
    design = np.stack([lateral[:-ahead], heading[:-ahead], np.ones(len(log) - ahead)], axis=1)
    (k_offset, k_heading, _), *_ = np.linalg.lstsq(design, driven[ahead:], rcond=None)
    assert k_offset < -0.005  # 1/m of curvature per m off the centre: steers back
    assert k_heading < -0.1


def test_expert_slows_for_and_labels_a_left_turn():
    params = DriverParams(cruise_speed=12.0)
    path = lane_path(_cross(), [1, 0, 3])
    log = _drive(path, seed=2, params=params)
    (j,) = path.junctions
    assert math.degrees(j.turn) == pytest.approx(90.0)
    s = np.array([c.s for c, _ in log])
    speed = np.array([st.speed for _, st in log])
    near = np.abs(s - j.s) < 5
    kmax = np.abs(path.curvature).max()
    assert speed[near].min() <= math.sqrt(params.lat_accel / kmax) + 0.5
    assert speed[s < j.s - 60].min() > 11.0
    lateral = np.array([c.lateral for c, _ in log])
    assert np.abs(lateral).max() < 1.0
    labels = np.array([c.maneuver for c, _ in log])
    assert set(labels[np.abs(s - j.s) < 8]) == {"turn"}
    assert "turn" not in set(labels[np.abs(s - j.s) > 30])
    final = log[-1][1]
    assert final.x == pytest.approx(WIDTH / 4, abs=1.0) and final.y > 90  # north-bound lane


def test_random_route_never_turns_back_and_is_drivable():
    g = _grid()
    rng = np.random.default_rng(3)
    route = random_route(g, rng, 1500.0)
    assert all(a != c for a, c in zip(route[:-2], route[2:]))
    assert sum(g.get_edge_data(u, v)[0]["length"] for u, v in zip(route[:-1], route[1:])) >= 1500.0
    log = _drive(lane_path(g, route), seed=4, frames=3000)
    lateral = np.array([c.lateral for c, _ in log])
    assert np.abs(lateral).max() < 1.2
    labels = {c.maneuver for c, _ in log}
    assert {"lane_stable", "turn"} <= labels


def test_lane_stable_route_goes_straight_through_junctions():
    g = _grid()  # a 4 x 4 lattice: straight on, a walk can only run along one row or column
    for seed in range(6):
        route = random_route(g, np.random.default_rng(seed), 1500.0, max_turn=math.radians(30.0))
        xy = np.array([[g.nodes[n]["x"], g.nodes[n]["y"]] for n in route])
        assert len(route) >= 2
        assert np.ptp(xy[:, 0]) < 1e-6 or np.ptp(xy[:, 1]) < 1e-6  # one straight line
        assert all(a != c for a, c in zip(route[:-2], route[2:]))
        path = lane_path(g, route)
        assert all(j.turn == pytest.approx(0.0, abs=1e-6) for j in path.junctions)


def test_lane_stable_route_ends_at_a_fork():
    # a road east (1 -> 0) that forks at node 0 into two roads 15 deg left and right of straight on
    t = np.linspace(0, 100, 11)[:, None]
    west = np.hstack([-t[::-1], 0 * t])
    arm = lambda a: t * np.array([[math.cos(a), math.sin(a)]])
    roads = [_road(1, [1] + [100 + i for i in range(9)] + [0], west),
             _road(2, [0] + [200 + i for i in range(9)] + [2], arm(math.radians(15))),
             _road(3, [0] + [300 + i for i in range(9)] + [3], arm(math.radians(-15))),
             _road(4, [2, 3], np.vstack([arm(math.radians(15))[-1], arm(math.radians(-15))[-1]])),
             _road(5, [1, 2], np.vstack([west[0], arm(math.radians(15))[-1]]))]
    g = RoadNetwork(LocalProjection(48.0, 15.0), roads, [], np.zeros((0, 2)), []).graph()
    # (road 4 joins the arms and road 5 closes the loop back to 1: walks stay in the 2-core)
    def ends_at_the_fork(route):
        at = [i for i in range(len(route) - 1) if route[i:i + 2] == [1, 0]]
        return all(i + 2 == len(route) for i in at), bool(at)

    plain = [ends_at_the_fork(random_route(g, np.random.default_rng(s), 500.0, start=1)) for s in range(8)]
    assert not all(ok for ok, _ in plain)  # a plain walk takes one of the arms
    stable = [ends_at_the_fork(random_route(g, np.random.default_rng(s), 500.0, start=1, max_turn=math.radians(30.0)))
              for s in range(8)]
    assert all(ok for ok, _ in stable) and any(seen for _, seen in stable)


def test_bad_routes_raise():
    g = _cross()
    with pytest.raises(ValueError):
        lane_path(g, [1])
    with pytest.raises(ValueError, match="no road"):
        lane_path(g, [1, 2])
    with pytest.raises(ValueError, match="loop"):
        random_route(g, np.random.default_rng(0), 100.0)


def test_random_route_skips_closed_loop_roads():
    roads = [_road(1, [1, 2], [(0, 0), (100, 0)]), _road(2, [2, 3], [(100, 0), (100, 100)]),
             _road(3, [3, 1], [(100, 100), (0, 0)]),
             _road(4, [1, 91, 92, 1], [(0, 0), (-30, 10), (-30, -10), (0, 0)])]  # a closed way
    g = RoadNetwork(LocalProjection(48.0, 15.0), roads, [], np.zeros((0, 2)), []).graph()
    assert g.has_edge(1, 1)
    route = random_route(g, np.random.default_rng(0), 1000.0)
    assert all(a != b for a, b in zip(route[:-1], route[1:]))


def test_junctions_of_a_long_route_sit_at_their_nodes():
    """Cut corners make the path shorter than the centre line; junctions must still be found."""
    g = _grid(n=5, block=60.0)
    route = random_route(g, np.random.default_rng(8), 4000.0)
    path = lane_path(g, route)
    s_junctions = [j.s for j in path.junctions]
    assert len(s_junctions) == len(route) - 2
    assert all(b > a for a, b in zip(s_junctions, s_junctions[1:]))
    for j in path.junctions:
        node = np.array([g.nodes[j.node]["x"], g.nodes[j.node]["y"]])
        near = np.abs(path.s - j.s) < 40.0
        dist = np.linalg.norm(path.xy - node, axis=1)
        # the junction is where the path passes its node (not a stretch that drifted away)
        assert dist[np.argmin(np.abs(path.s - j.s))] < dist[near].min() + 0.5
        assert dist[near].min() < 12.0


def test_swerves_leave_the_lane_centre_and_recover_with_the_swerve_labelled_junk():
    path = lane_path(_cross(), [1, 0, 2])  # 240 m due east
    params = DriverParams(swerve_every=50.0)
    log = _drive(path, seed=2, params=params)
    lateral = np.array([c.lateral for c, _ in log])
    kappa = np.array([c.curvature for c, _ in log])
    s = np.array([c.s for c, _ in log])
    yaw = np.array([math.remainder(state.yaw, 2 * math.pi) for _, state in log])
    junk = np.array([c.maneuver == "junk" for c, _ in log])
    # a swerve holds one curvature for swerve_s (pure pursuit never repeats itself exactly)
    held = np.flatnonzero(np.abs(np.diff(kappa)) < 1e-12) + 1
    runs = np.split(held, np.flatnonzero(np.diff(held) > 1) + 1)
    assert len(runs) >= 2 and all(len(r) == round(params.swerve_s / params.dt) - 1 for r in runs[:-1])
    for run in runs[:-1]:  # the last may be cut short by the end of the route
        start, end = run[0] - 1, run[-1]
        assert junk[start:end + 1].all()
        assert junk[(s > s[start] - params.swerve_margin) & (s < s[start])].all()  # labels that hold it
        turning_back = end + 1 + np.argmax(np.abs(yaw[end + 1:]) < np.abs(yaw[end:-1]))  # the path runs east
        assert junk[end:turning_back].all() and not junk[turning_back]  # the steering unwinding is junk too
        after = np.abs(lateral[end:end + 40])
        assert after.max() > 0.4  # well beyond the gentle disturbance (0.2 m std)
        if end + 80 < len(log):
            assert np.abs(lateral[end + 60:end + 80]).max() < 0.4  # steered back to the centre
    assert not junk[50:].all() and np.abs(lateral[~junk]).max() < params.junk_offset
    plain = _drive(path, seed=2)
    assert not any(c.maneuver == "junk" for c, _ in plain[50:])  # no swerves unless asked


def test_drifts_hold_an_offset_left_of_the_lane_and_return_with_the_return_labelled():
    path = lane_path(_cross(), [1, 0, 2])  # 240 m due east
    params = DriverParams(drift_every=40.0, drift_offset=2.0, steer_noise_std=0.0)
    log = _drive(path, seed=3, params=params)
    lateral = np.array([c.lateral for c, _ in log])
    junk = np.array([c.maneuver == "junk" for c, _ in log])
    starts = np.flatnonzero(junk[1:] & ~junk[:-1]) + 1
    assert len(starts) >= 2
    for a in starts[:-1]:
        b = a + np.argmax(~junk[a:])  # the first labelled frame after the drift: the return
        assert 0.9 < lateral[b] < 2.1  # it stood up to 2 m left (1-2 m drawn)
        assert np.abs(lateral[a:b]).max() < 2.1 and (lateral[a:b] > -0.1).all()  # to the left only
        back = b + np.argmax(np.abs(lateral[b:]) < 0.3)
        assert back > b and not junk[b:back].any()  # the whole way back is learnt from
    plain = _drive(path, seed=3, params=DriverParams(steer_noise_std=0.0))
    assert np.abs([c.lateral for c, _ in plain[20:]]).max() < 0.1
    with pytest.raises(ValueError, match="drift"):
        DriverParams(drift_every=40.0, drift_offset=-1.0)
    with pytest.raises(ValueError, match="drift"):
        DriverParams(drift_every=40.0, drift_right_offset=-1.0)


def test_drifts_go_right_too_when_given_a_right_offset():
    path = lane_path(_cross(), [1, 0, 2])  # 240 m due east
    params = DriverParams(drift_every=20.0, drift_m=10.0, drift_offset=2.0, drift_right_offset=0.8,
                          steer_noise_std=0.0)
    log = _drive(path, seed=5, params=params)
    lateral = np.array([c.lateral for c, _ in log])
    junk = np.array([c.maneuver == "junk" for c, _ in log])
    starts = np.flatnonzero(junk[1:] & ~junk[:-1]) + 1
    stood = np.array([lateral[a + np.argmax(~junk[a:])] for a in starts[:-1]])  # where each return starts
    assert len(stood) >= 3
    right, left = stood[stood < 0], stood[stood > 0]
    assert len(right) and len(left)
    assert (right > -0.81).all() and (right < -0.3).all()  # 0.4-0.8 m drawn on the right
    assert (left > 0.6).all()  # 1-2 m drawn, not all reached within the 10 m


def test_swerves_in_turns_steer_late_or_tight_and_the_turn_is_still_made():
    path = lane_path(_cross(), [1, 0, 3])  # a left turn
    (j,) = path.junctions
    for in_turns in (False, True):
        params = DriverParams(swerve_every=6.0, swerve_margin=2.0, steer_noise_std=0.0, swerve_in_turns=in_turns)
        log = _drive(path, seed=4, params=params)
        pursuit = ExpertDriver(path, np.random.default_rng(0), DriverParams(steer_noise_std=0.0))
        ratios, labels = [], []
        for cmd, state in log:
            if abs(cmd.s - j.s) < params.turn_before:
                pursuit.s = cmd.s
                aim = pursuit.act(state).curvature  # what plain pursuit steers from here
                if abs(aim) > 0.03:
                    ratios.append(cmd.curvature / aim)
                    labels.append(cmd.maneuver)
        ratios, labels = np.array(ratios), np.array(labels)
        swerved = np.abs(ratios - 1.0) > 0.4
        final = log[-1][1]
        assert final.x == pytest.approx(WIDTH / 4, abs=1.0) and final.y > 90  # north-bound lane all the same
        if not in_turns:
            assert not swerved.any()  # swerves wait for the straight
            continue
        assert swerved.any() and (labels[swerved] == "junk").all()
        assert ((ratios[swerved] <= 0.5 + 1e-9) | (ratios[swerved] >= 1.5 - 1e-9)).all()
        assert "turn" in labels  # the recoveries inside the turn are turn frames


def _corner_moves(g, min_turn):
    return {(u, v, w) for v in g.nodes for u in g.predecessors(v) for w in g.successors(v)
            if len({u, v, w}) == 3 and abs(junction_turn(g, u, v, w)) >= min_turn}


def _moves(route):
    return set(zip(route, route[1:], route[2:]))


def test_corner_seeking_route_takes_every_sharp_corner():
    g = _grid(extra=[_road(99, [1, 12], [(0.0, 0.0), (80.0, 80.0)])])  # a diagonal: 135 deg corners at its ends
    sharp = _corner_moves(g, math.radians(130.0))
    assert len(sharp) >= 4
    seeking = random_route(g, np.random.default_rng(0), 5000.0, seek_turn=math.radians(130.0))
    assert sharp <= _moves(seeking)
    assert all(a != c for a, c in zip(seeking[:-2], seeking[2:]))  # never turns back
    plain = [len(sharp & _moves(random_route(g, np.random.default_rng(s), 5000.0))) for s in range(4)]
    assert max(plain) < len(sharp)
    with pytest.raises(ValueError, match="no corner"):
        random_route(_grid(), np.random.default_rng(0), 1000.0, seek_turn=math.radians(130.0))


def test_corner_seeking_route_keeps_to_one_side():
    g = _grid(extra=[_road(99, [1, 12], [(0.0, 0.0), (80.0, 80.0)])])
    sharp = _corner_moves(g, math.radians(130.0))
    lefts = {c for c in sharp if junction_turn(g, *c) > 0}
    assert lefts and lefts != sharp  # the diagonal makes sharp corners both ways
    route = random_route(g, np.random.default_rng(0), 5000.0, seek_turn=math.radians(130.0), seek_side="left")
    assert lefts <= _moves(route)
    with pytest.raises(ValueError, match="seek_side"):
        random_route(g, np.random.default_rng(0), 1000.0, seek_turn=math.radians(130.0), seek_side="up")
