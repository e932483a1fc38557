"""Lane paths of real OSM: kinked polylines, roads of a few metres, tunnels; the expert must drive them."""

import logging
import math

import numpy as np
import pytest

from lidarnav.data import osm
from lidarnav.data.osm import LocalProjection, Road, RoadNetwork
from lidarnav.eval import metrics
from lidarnav.sim import splits
from lidarnav.sim.expert import DriverParams, ExpertDriver
from lidarnav.sim.lanepath import EASE_CURVATURE, EASE_WINDOW_M, _ease, lane_path
from lidarnav.sim.vehicle import Vehicle, VehicleParams

# West-Oakland's worst junctions before the lane paths were mended: right turns where the heading
# rule fired at 19-37 deg with the car under 0.5 m off the lane, the path bending at 0.23-0.37 1/m
# (the 89 m road between the two is an OSM polyline with kinks of 25-64 deg)
WEST_OAKLAND_JUNCTIONS = (3982627017, 3982626979)


def _network(roads):
    return RoadNetwork(LocalProjection(48.0, 15.0), roads, [], np.zeros((0, 2)), [])


def _expert_interventions(path):
    """Frames where the safety driver would take over from the noiseless expert on `path`."""
    driver = ExpertDriver(path, np.random.default_rng(0), DriverParams(steer_noise_std=0.0))
    (x, y), yaw = path.at(0.0)
    car = Vehicle(VehicleParams(), x=float(x), y=float(y), yaw=yaw, speed=float(driver.speed_profile[0]))
    fired = []
    while not driver.finished and car.state.t < 120.0:
        st = car.state
        s, offset, heading = path.project(st.x, st.y, driver.s)
        if metrics.needs_intervention(offset, metrics.wrap_angle(st.yaw - heading)):
            fired.append((s, offset, math.degrees(metrics.wrap_angle(st.yaw - heading))))
        cmd = driver.act(st)
        car.step(cmd.curvature, cmd.speed)
    return fired


def test_ease_spreads_a_kink_and_leaves_a_smooth_path_alone():
    step = 0.5
    t = np.arange(0.0, 40.0 + step / 2, step)[:, None]
    kinked = np.vstack([t * [1.0, 0.0], 40.0 * np.array([1.0, 0.0]) + t[1:] * [math.cos(1.0), math.sin(1.0)]])
    eased = _ease(kinked, step, EASE_CURVATURE, EASE_WINDOW_M)
    d = np.diff(eased, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    n = int(EASE_WINDOW_M / step)
    assert np.abs(h[n:] - h[:-n]).max() <= EASE_CURVATURE * EASE_WINDOW_M * 1.05
    assert np.allclose(eased[[0, -1]], kinked[[0, -1]])
    assert np.abs(eased - kinked).max() < 2.0  # spread over metres, not moved off the road
    straight = t * [1.0, 0.0]
    assert _ease(straight, step, EASE_CURVATURE, EASE_WINDOW_M) is straight


def test_short_road_between_junctions_is_one_passage():
    # a side road that meets a through road from the north at one node and leaves it to the south
    # at a node 4 m on (a staggered crossing as OSM maps it): crossing it is one passage
    roads = [
        Road(1, np.array([1, 2, 3]), np.array([[-100.0, 0.0], [0.0, 0.0], [4.0, 0.0]]), 7.0, False, "residential"),
        Road(2, np.array([3, 4]), np.array([[4.0, 0.0], [100.0, 0.0]]), 7.0, False, "residential"),
        Road(3, np.array([2, 5]), np.array([[0.0, 0.0], [0.0, 100.0]]), 7.0, False, "residential"),
        Road(4, np.array([3, 6]), np.array([[4.0, 0.0], [4.0, -100.0]]), 7.0, False, "residential"),
    ]
    g = _network(roads).graph()
    path = lane_path(g, [5, 2, 3, 6])  # south from the north arm, across both nodes, on south
    assert len(path.junctions) == 1
    assert abs(path.junctions[0].turn) < math.radians(5.0)
    assert not _expert_interventions(path)


def test_tunnels_and_closed_roads_are_left_out_of_the_routes(caplog, monkeypatch):
    roads = [
        Road(1, np.array([1, 2]), np.array([[0.0, 0.0], [100.0, 0.0]]), 7.0, False, "residential"),
        Road(7, np.array([2, 3]), np.array([[100.0, 0.0], [200.0, 0.0]]), 7.0, False, "residential", tags={"tunnel": "yes"}),
        Road(8, np.array([2, 4]), np.array([[100.0, 0.0], [100.0, 100.0]]), 7.0, False, "service", tags={"access": "private"}),
        Road(9, np.array([1, 5]), np.array([[0.0, 0.0], [0.0, 100.0]]), 7.0, False, "service",
             tags={"access": "no", "motor_vehicle": "yes"}),
    ]
    monkeypatch.setattr(osm, "_LEFT_OUT_SAID", set())
    with caplog.at_level(logging.WARNING, logger="lidarnav.data.osm"):
        g = _network(roads).graph()
        warned = caplog.text
        _network(roads).graph()
    assert {d["way_id"] for _, _, d in g.edges(data=True)} == {1, 9}
    assert "(7)" in warned and "tunnel=yes" in warned and "(8)" in warned and "access=private" in warned
    assert caplog.text == warned  # once


@pytest.fixture(scope="module")
def west_oakland(tmp_path_factory):
    source = splits.osm_dir() / splits.REAL_TOWNS["West-Oakland"]
    if not source.is_file():
        pytest.skip(f"real OSM extract {source.name} not present")
    from lidarnav.data.osm import read_osm

    return read_osm(splits.write_town("West-Oakland", tmp_path_factory.mktemp("town"))).graph()


@pytest.mark.parametrize("node", WEST_OAKLAND_JUNCTIONS)
def test_expert_drives_every_move_through_west_oaklands_worst_junctions(west_oakland, node):
    g = west_oakland
    moves = [(u, w) for u in g.predecessors(node) for w in g.successors(node) if w != u]
    assert moves
    for u, w in moves:
        before = next((v for v in g.predecessors(u) if v != node), None)
        after = next((v for v in g.successors(w) if v != node), None)
        route = [n for n in (before, u, node, w, after) if n is not None]
        path = lane_path(g, route)
        assert not _expert_interventions(path), f"route {route}"
        assert np.abs(path.curvature).max() < VehicleParams().max_curvature


# Monaco's hairpins, where the expert left the road on the first test-split tours: left turns of
# 147 and 152 deg whose lane paths bend at 0.32 and 0.38 1/m, beyond the car's 0.2 1/m
MONACO_HAIRPINS = (25238712, 252420413)


def test_monacos_hairpins_are_left_out_of_its_tour_and_said_so(tmp_path, caplog, monkeypatch):
    from lidarnav.data.osm import read_osm
    from lidarnav.eval.scenarios import hairpins, junction_tour, tour_area, tour_targets
    from lidarnav.sim.route import junction_turn

    source = splits.osm_dir() / splits.REAL_TOWNS["monaco"]
    if not source.is_file():
        pytest.skip(f"real OSM extract {source.name} not present")
    g = read_osm(splits.write_town("monaco", tmp_path)).graph()
    sharp = hairpins(g, tour_area(g))
    assert set(MONACO_HAIRPINS) <= {v for _, v, _ in sharp}
    for u, v, w in sharp:  # each one is turned sharply and bent beyond the car's lock
        assert abs(junction_turn(g, u, v, w)) > math.radians(135.0)
        path = lane_path(g, [u, v, w])
        assert np.abs(path.curvature).max() > VehicleParams().max_curvature
    monkeypatch.setattr(osm, "_LEFT_OUT_SAID", set())
    with caplog.at_level(logging.WARNING, logger="lidarnav.data.osm"):
        tour = junction_tour(g, np.random.default_rng([0, 2]), tour_targets(g, "monaco"), town="monaco")
    assert "junction tour of monaco" in caplog.text and str(MONACO_HAIRPINS[0]) in caplog.text
    assert len(tour) > 20 and not set(zip(tour, tour[1:], tour[2:])) & set(sharp)


def test_the_acute_junctions_of_procedural_towns_are_no_hairpins(tmp_path):
    from lidarnav.data.osm import read_osm
    from lidarnav.eval.scenarios import hairpins, tour_area
    from lidarnav.sim.route import junction_turn

    g = read_osm(splits.write_town("track", tmp_path)).graph()
    area = tour_area(g)
    acute = [(u, v, w) for v in area for u in g.predecessors(v) for w in g.successors(v)
             if len({u, v, w}) == 3 and abs(junction_turn(g, u, v, w)) > math.radians(135.0)]
    assert acute and not hairpins(g, area)  # turned as sharply, but wide enough to take in one sweep
