"""Towns by name and the dev / test splits: disjoint by their road graphs, driven by `lidarnav drive --town`."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("osmium")

from lidarnav.cli import main  # noqa: E402
from lidarnav.data.osm import LocalProjection, OsmNode, OsmWay, read_osm, write_osm  # noqa: E402
from lidarnav.sim import splits, town  # noqa: E402
from lidarnav.sim.town import TEST_LAYOUTS, TownSpec, generate_town  # noqa: E402

OSM = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "osm"


def _streets(seed: int, kind: str, spec: TownSpec = TownSpec()) -> frozenset:
    """A procedural town's road graph as the set of its street vertices (cm), houses left out
    (they are drawn after the streets, so the streets are the town's)."""
    nodes, ways, _ = generate_town(seed, kind, TownSpec(**{**spec.__dict__, "houses": False}))
    return frozenset((round(n.lat, 7), round(n.lon, 7)) for n in nodes)


def test_the_test_towns_share_no_road_graph_with_a_training_dev_or_track_town():
    tests = [_streets(i, "test", TEST_LAYOUTS[town.test_layout(i)]) for i in range(splits.TEST_TOWNS)]
    assert len(set(tests)) == splits.TEST_TOWNS  # six different towns
    others = [_streets(i, "train") for i in range(128)] + [_streets(i, "dev") for i in range(8)]
    others.append(_streets(0, "track", town.TRACK_SPEC))
    for t in tests:
        assert all(len(t & o) == 0 for o in others)  # not one street vertex in common


def test_the_test_layouts_differ_as_named():
    nets = {name: generate_town(0, "test", spec) for name, spec in TEST_LAYOUTS.items()}
    widths = {name: [float(w.tags["width"]) for w in ways if "highway" in w.tags] for name, (_, ways, _) in nets.items()}
    assert np.mean(widths["narrow"]) + 1.0 < min(np.mean(widths[n]) for n in TEST_LAYOUTS if n != "narrow")
    assert [town.test_layout(i) for i in range(6)] == list(TEST_LAYOUTS)


def test_fan_towns_have_junctions_of_five_or_more_streets(tmp_path):
    from lidarnav.sim.route import drivable_core

    core = drivable_core(read_osm(splits.write_town("test-3", tmp_path)).graph())
    assert town.test_layout(3) == "fan" and max(d for _, d in core.degree()) >= 5


def test_splits_name_their_towns_once_and_apart():
    dev, test = (set(splits.split_towns(s)) for s in ("dev", "test"))
    assert not dev & test
    assert {"krems", "West-Oakland", "andorra"} <= dev and {"monaco", "north-bayreuth", "moscow"} <= test
    assert sum(t.startswith("test-") for t in test) >= 6
    assert splits.split_of("test-9") == "test" and splits.split_of("dev-4") == "dev"
    assert splits.split_of("somewhere/monaco.osm.gz") == "test" and splits.split_of("train-3") is None
    with pytest.raises(ValueError, match="unknown town 'paris'"):
        splits.check_town("paris")
    with pytest.raises(ValueError, match="unknown split"):
        splits.split_towns("val")


def test_simulate_refuses_a_test_split_town(tmp_path):
    from lidarnav.sim.simulate import simulate_drive

    with pytest.raises(ValueError, match="test-2 is of the test split"):
        simulate_drive("test-2", tmp_path / "drive", km=0.1)


@pytest.fixture(scope="module")
def extracts():
    if not (OSM / "krems.osm.gz").is_file():
        pytest.skip("real OSM extracts not present in ../shared/data/osm")
    return OSM


def test_real_extracts_of_the_two_splits_share_no_road(extracts, tmp_path, monkeypatch):
    monkeypatch.setenv(splits.OSM_DIR_ENV, str(extracts))
    vertices = {}
    for name in splits.REAL_TOWNS:
        net = read_osm(splits.write_town(name, tmp_path))
        lat, lon = net.projection.to_latlon(*np.concatenate([r.xy for r in net.roads]).T)
        vertices[name] = set(zip(np.round(lat, 6), np.round(lon, 6)))
        assert net.road_length > 3000.0  # the crop holds a town, not a few streets
    for a in splits.split_towns("dev"):
        for b in splits.split_towns("test"):
            if a in vertices and b in vertices:
                assert not vertices[a] & vertices[b]


def test_a_real_town_is_cropped_about_its_densest_junctions(extracts, tmp_path, monkeypatch):
    monkeypatch.setenv(splits.OSM_DIR_ENV, str(extracts))
    osm = splits.write_town("moscow", tmp_path)
    net = read_osm(osm)
    xy = np.concatenate([r.xy for r in net.roads])
    assert np.abs(xy).max() <= splits.REAL_HALF_M + 1.0  # inside the square about the projection origin
    centre = splits.real_centre(extracts / "moscow.osm.gz")
    assert (net.projection.lat0, net.projection.lon0) == pytest.approx(centre, abs=1e-7)
    assert splits.write_town("moscow", tmp_path) == osm  # made once


def test_drive_takes_a_real_osm_file_as_town(extracts, tmp_path):
    out = tmp_path / "results.json"
    assert main(["drive", "--town", str(extracts / "West-Oakland.osm.bz2"), "--suite", "lane", "--lane-m", "60",
                 "--seeds", "1", "--failures", "none", "--expert", "--fusion", "none",
                 "--checkpoint", "lidar", "--json", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert {r["town"] for r in results} == {str(extracts / "West-Oakland.osm.bz2")}
    assert len(results) == 2 and all(r["metrics"]["distance_m"] > 40.0 for r in results)


def _square_town(path: Path) -> Path:
    """Four streets around one block: a loop to drive around, with no junction."""
    proj = LocalProjection(48.2, 16.37)
    corners = [(0.0, 0.0), (200.0, 0.0), (200.0, 200.0), (0.0, 200.0)]
    nodes = [OsmNode(i + 1, *map(float, proj.to_latlon(x, y))) for i, (x, y) in enumerate(corners)]
    ways = [OsmWay(10 + i, [i + 1, (i + 1) % 4 + 1], {"highway": "residential"}) for i in range(4)]
    return write_osm(path, nodes, ways)


def test_a_town_without_a_junction_is_refused_for_the_intersections_suite_by_name(tmp_path):
    osm = _square_town(tmp_path / "block.osm")
    with pytest.raises(SystemExit, match=r"town .*block\.osm cannot hold the intersections suite: .*no junction"):
        main(["drive", "--town", str(osm), "--suite", "intersections", "--expert", "--seeds", "1"])


def test_recovery_starts_lie_on_straight_wide_stretches_clear_of_junctions(tmp_path):
    from lidarnav.data.osm import street_count
    from lidarnav.eval import scenarios

    graph = read_osm(splits.write_town("dev-1", tmp_path)).graph()
    path, start, census = scenarios.recovery_start(graph, np.random.default_rng(3), 300.0)
    stretch = (path.s >= start) & (path.s <= start + scenarios.RECOVERY_AHEAD_M)
    assert np.abs(path.curvature[stretch]).max() <= scenarios.RECOVERY_MAX_CURVATURE
    near = [j.s for j in path.junctions if street_count(graph, j.node) >= 3
            and start - scenarios.RECOVERY_BEHIND_M <= j.s <= start + scenarios.RECOVERY_AHEAD_M]
    assert not near and start + scenarios.RECOVERY_AHEAD_M <= path.length
    assert census["offered"] == scenarios.RECOVERY_CANDIDATES
    assert census["kept"] + sum(census["rejected"].values()) == census["offered"]


def test_a_town_of_narrow_roads_offers_no_recovery_start_and_says_why(tmp_path):
    from lidarnav.eval.scenarios import Scenario, recovery_scenarios

    osm = town.write_town(tmp_path / "lanes.osm", 0, "train", TownSpec(residential_width=(4.0, 4.5),
                                                                       tertiary_width=(4.0, 4.5), houses=False))
    sc = next(recovery_scenarios(1, towns=[str(osm)]))
    assert isinstance(sc, Scenario) and sc.town == str(osm)
    with pytest.raises(ValueError, match=r"lanes\.osm cannot hold the recovery suite: none of its 16 .*narrow 1[0-9]"):
        sc.plan(read_osm(osm).graph())


def test_a_tour_visits_a_fixed_subset_of_a_large_towns_junctions_within_its_length(tmp_path):
    from lidarnav.eval import scenarios
    from lidarnav.sim.lanepath import lane_path

    graph = read_osm(splits.write_town("test-0", tmp_path)).graph()
    targets = scenarios.tour_targets(graph, "test-0")
    assert len(targets) == scenarios.TOUR_JUNCTIONS and targets == scenarios.tour_targets(graph, "test-0")
    assert targets != scenarios.tour_targets(graph, "test-1")  # another town's name, another subset
    tour = scenarios.junction_tour(graph, np.random.default_rng(0), targets)
    longest = max(e["length"] for _, _, e in graph.edges(data=True))
    assert lane_path(graph, tour).length <= scenarios.TOUR_MAX_M + longest
    assert len(set(tour) & targets) >= scenarios.TOUR_JUNCTIONS // 2
