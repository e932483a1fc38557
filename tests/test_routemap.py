"""Route maps: heading-up geometry, route matching, and rendering over a real OSM street network."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lidarnav.data.routemap import (ROAD_CHANNEL, ROUTE_CHANNEL, ROUTE_FLOOR, MapConfig, Polylines, RouteMapper,
                                    match_to_route, metres_to_pixels, pixels_to_metres, render_map, to_car_frame)

KREMS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "osm" / "krems.osm.pbf"
CFG = MapConfig(size=64, extent=80.0)


def test_pixel_convention_round_trip():
    rows, cols = np.mgrid[0:64, 0:64]
    x, y = pixels_to_metres(rows, cols, (64, 64), 1.25)
    assert x[0, 0] == pytest.approx(31.5 * 1.25) and y[0, 0] == pytest.approx(31.5 * 1.25)  # top left: ahead, left
    assert x[63, 63] == pytest.approx(-31.5 * 1.25) and y[63, 63] == pytest.approx(-31.5 * 1.25)


def test_heading_up_rendering():
    road = np.array([[100.0, 200.0], [100.0, 260.0]])  # a road running north from the car
    car = np.array([100.0, 200.0])
    facing_north = render_map([road], None, car, math.pi / 2, CFG)[ROAD_CHANNEL]
    cols = np.flatnonzero(facing_north[10])  # 25 m ahead
    assert len(cols) and abs(cols.mean() - 31.5) <= 1.5  # straight up the middle
    assert facing_north[50].max() == 0  # nothing behind the car
    facing_east = render_map([road], None, car, 0.0, CFG)[ROAD_CHANNEL]
    rows = np.flatnonzero(facing_east[:, 10])  # column 10: 27 m to the left
    assert len(rows) and abs(rows.mean() - 31.5) <= 1.5
    assert facing_east[:, 54].max() == 0  # nothing to the right
    both = render_map([road], road, car, math.pi / 2, CFG)
    assert np.array_equal(both[ROAD_CHANNEL], both[ROUTE_CHANNEL])


def test_a_faded_route_tells_the_approach_of_an_acute_corner_from_its_exit_leg():
    # a 144 deg left corner 20 m ahead: the exit leg comes back 36 deg beside the approach
    car = np.array([0.0, 0.0])
    node = np.array([0.0, 20.0])
    out = np.array([-math.sin(math.radians(36)), -math.cos(math.radians(36))])  # the exit leg's direction
    exit_leg = node + np.outer(np.linspace(0.0, 40.0, 9), out)
    route = np.concatenate([[[0.0, -20.0]], [node], exit_leg[1:]])
    config = MapConfig(size=64, extent=80.0, route_width=1.25, route_fade=60.0)
    image = render_map([], route, car, math.pi / 2, config, car_arc=20.0)[ROUTE_CHANNEL].astype(int)
    binary = render_map([], route, car, math.pi / 2, MapConfig(size=64, extent=80.0, route_width=1.25))[ROUTE_CHANNEL]
    assert set(np.unique(binary)) == {0, 255}
    assert np.array_equal(image > 0, binary > 0)  # the same strokes, only their brightness differs

    def brightness(point: np.ndarray) -> int:
        r, c = (int(round(v)) for v in metres_to_pixels(point[1], -point[0], (64, 64), config.resolution))
        return image[r - 1:r + 2, c - 1:c + 2].max()

    behind, at_car = brightness(np.array([0.0, -10.0])), brightness(car)
    approach = [brightness(np.array([0.0, d])) for d in (5.0, 10.0, 15.0)]
    exit_12m = brightness(node + 12.0 * out)
    assert behind == at_car == 255
    assert at_car > approach[0] > approach[1] > approach[2]  # dimmer with every metre ahead
    assert exit_12m < approach[2]  # the exit leg, 32 m ahead along the route, is dimmer than the approach
    assert image.max() == 255 and image[image > 0].min() >= ROUTE_FLOOR
    with pytest.raises(ValueError, match="route_fade"):
        MapConfig(route_fade=-1.0)


def test_route_points_run_along_an_acute_corner_in_the_car_frame(tmp_path):
    # the corner of the test above, the car 1.5 m right of the approach's centre line, 20 m before
    # the node and facing north: the points go up the approach, then back along the exit leg
    pytest.importorskip("osmium")
    from lidarnav.data.osm import LocalProjection, OsmNode, OsmWay, write_osm

    out = np.array([-math.sin(math.radians(36)), -math.cos(math.radians(36))])
    proj = LocalProjection(48.4, 15.6)
    latlon = np.stack(proj.to_latlon(*np.array([[0.0, -20.0], [0.0, 20.0], [0.0, 20.0] + 40.0 * out]).T), axis=1)
    nodes = [OsmNode(i + 1, float(lat), float(lon)) for i, (lat, lon) in enumerate(latlon)]
    osm = write_osm(tmp_path / "corner.osm", nodes, [OsmWay(1, [1, 2, 3], {"highway": "residential"})],
                    bounds=(48.39, 15.59, 48.41, 15.61))
    mapper = RouteMapper(osm, latlon, MapConfig(route_points=8, route_step=5.0))
    points = mapper.route_ahead(np.array([1.5, 0.0]), math.pi / 2, 20.0)
    assert points.dtype == np.float32 and points.shape == (8, 2)
    expected = [(5.0 * i, 1.5) for i in range(5)] + [(20.0 + 5.0 * i * out[1], 1.5 - 5.0 * i * out[0]) for i in (1, 2, 3)]
    np.testing.assert_allclose(points, expected, atol=0.01)  # x ahead, y left (the projection's round trip: mm)
    np.testing.assert_allclose(np.stack(to_car_frame(np.array([[1.5, 7.0], [0.0, 0.0]]), np.array([1.5, 0.0]), math.pi / 2), 1),
                               [[7.0, 0.0], [0.0, 1.5]], atol=1e-12)
    past_the_end = mapper.route_ahead(np.array([1.5, 0.0]), math.pi / 2, 70.0)
    np.testing.assert_allclose(past_the_end[2:], np.repeat(past_the_end[2:3], 6, axis=0))  # the end repeated
    assert not mapper.route_ahead(np.array([np.nan, 0.0]), math.pi / 2, 20.0).any()  # no position: zeros
    with pytest.raises(ValueError, match="route_points"):
        MapConfig(route_points=-1)


def test_polylines_near_keeps_every_line_that_passes_within_reach():
    rng = np.random.default_rng(3)
    lines = [np.cumsum(rng.normal(0.0, 15.0, (rng.integers(1, 6), 2)), axis=0) + rng.uniform(-200, 200, 2)
             for _ in range(60)]
    index = Polylines(lines)
    for _ in range(40):
        position, reach = rng.uniform(-200, 200, 2), float(rng.uniform(5.0, 60.0))
        near = set(index.near(position, reach))
        for i, line in enumerate(lines):
            # the reference: points every 0.05 of each segment, against the box of half-side reach
            t = np.linspace(0.0, 1.0, 21)[:, None, None]
            dense = (line[:-1] + t * (line[1:] - line[:-1])).reshape(-1, 2) if len(line) >= 2 else np.zeros((0, 2))
            if len(dense) and np.abs(dense - position).max(axis=1).min() <= reach:
                assert i in near
            if len(line) < 2 or np.abs(line - position).max(axis=1).min() > reach + np.abs(np.diff(line, axis=0)).max():
                assert i not in near  # no vertex within reach plus the longest segment: left out
    assert Polylines([]).near(np.zeros(2), 10.0) == []


def test_match_to_route_follows_driving_order():
    route = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0]])
    assert match_to_route(np.array([[30.0, 2.0]]), route) == pytest.approx([30.0])
    assert match_to_route(np.array([[101.0, 20.0]]), route) == pytest.approx([120.0])
    # out and back along the same street: sequential fixes follow the drive, not the nearest leg
    there_and_back = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 0.5]])
    fixes = np.array([[10.0 * k, 0.2] for k in range(11)] + [[100.0 - 10.0 * k, 0.3] for k in range(1, 11)])
    s = match_to_route(fixes, there_and_back, window=30.0)
    assert np.all(np.diff(s) > 0) and s[-1] == pytest.approx(200.0, abs=0.5)
    assert np.isnan(match_to_route(np.array([[np.nan, 0.0]]), route)).sum() == 0


def test_route_maps_over_krems():
    if not KREMS.exists():
        pytest.skip(f"OSM data not present: {KREMS}")
    pytest.importorskip("osmium")
    import networkx as nx

    from lidarnav.data.osm import read_osm

    net = read_osm(KREMS)
    graph = net.graph()
    big = max(nx.strongly_connected_components(graph), key=len)
    nodes = sorted(big)
    path = nx.shortest_path(graph, nodes[0], nodes[len(nodes) // 2], weight="length")
    xy = np.concatenate([min(graph[u][v].values(), key=lambda e: e["length"])["geometry"] for u, v in zip(path[:-1], path[1:])])
    lat, lon = net.projection.to_latlon(xy[:, 0], xy[:, 1])
    route_latlon = np.stack([lat, lon], axis=1)
    mapper = RouteMapper(KREMS, route_latlon, CFG)
    # drive along the route: a fix every 10 m (fixes are matched to the route in driving order,
    # each within 60 m of the last), yaw along the route
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    at = np.arange(0.0, s[-1] - 1.0, 10.0)
    fx, fy = np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])
    heading = np.arctan2(np.interp(at + 1.0, s, xy[:, 1]) - fy, np.interp(at + 1.0, s, xy[:, 0]) - fx)
    lat, lon = net.projection.to_latlon(fx, fy)
    maps = mapper.render(lat, lon, heading)
    assert maps.shape == (len(at), 2, 64, 64) and maps.dtype == np.uint8
    centre = maps[:, :, 30:34, 30:34]
    assert np.all(centre[:, ROAD_CHANNEL].max(axis=(1, 2)) == 255)  # the car is on a road
    assert np.all(centre[:, ROUTE_CHANNEL].max(axis=(1, 2)) == 255)  # and on its route
    on_route = maps[:, ROUTE_CHANNEL] > 0
    assert (maps[:, ROAD_CHANNEL][on_route] > 0).mean() > 0.95  # the route is drawn over roads
    assert maps[:, ROAD_CHANNEL].mean() > maps[:, ROUTE_CHANNEL].mean()  # more roads than route
    # the route ahead leaves the image forwards more than backwards (the driven part is cut)
    ahead = maps[:, ROUTE_CHANNEL, :28].sum()
    behind = maps[:, ROUTE_CHANNEL, 36:].sum()
    assert ahead > behind


def test_turns_at_junctions_from_route_and_map(tmp_path):
    pytest.importorskip("osmium")
    from lidarnav.data.osm import LocalProjection, OsmNode, OsmWay, write_osm

    # a T junction at the origin: a west-east street and a street north from the junction
    proj = LocalProjection(48.4, 15.6)
    pts = {1: (-200.0, 0.0), 2: (0.0, 0.0), 3: (200.0, 0.0), 4: (0.0, 200.0)}
    nodes = [OsmNode(k, *(float(v) for v in proj.to_latlon(*xy))) for k, xy in pts.items()]
    ways = [OsmWay(1, [1, 2, 3], {"highway": "residential"}), OsmWay(2, [2, 4], {"highway": "residential"})]
    osm = write_osm(tmp_path / "t.osm", nodes, ways, bounds=(48.39, 15.59, 48.41, 15.61))

    def latlon(ids):
        lat, lon = proj.to_latlon(*np.array([pts[k] for k in ids]).T)
        return np.stack([lat, lon], axis=1)

    left = RouteMapper(osm, latlon([1, 2, 4]), CFG)
    assert len(left.junctions) == 1 and np.allclose(left.junctions[0], [0.0, 0.0], atol=0.05)
    progress = np.arange(2.5, 400.0, 5.0)  # the junction is 200 m along
    codes = left.maneuvers(progress)
    np.testing.assert_array_equal(codes == 1, (progress >= 180.0) & (progress <= 210.0))
    straight = RouteMapper(osm, latlon([1, 2, 3]), CFG)
    assert (straight.maneuvers(progress) == 0).all()
