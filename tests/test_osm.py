"""OSM reading, projection, routing graph and writing, on the real extracts where present."""

import gzip
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from lidarnav.data.osm import (DRIVABLE, LocalProjection, OsmNode, OsmWay, read_osm, road_width,
                               write_osm)

OSM = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "osm"


def _extract(name):
    p = OSM / name
    if not p.is_file():
        pytest.skip(f"real OSM extract {name} not present")
    return p


def test_projection_round_trip_and_scale():
    proj = LocalProjection(48.41, 15.6)
    rng = np.random.default_rng(0)
    lat = 48.41 + rng.uniform(-0.05, 0.05, 1000)
    lon = 15.6 + rng.uniform(-0.07, 0.07, 1000)
    x, y = proj.to_xy(lat, lon)
    lat2, lon2 = proj.to_latlon(x, y)
    assert np.abs(lat2 - lat).max() < 1e-9 and np.abs(lon2 - lon).max() < 1e-9
    # distances against the haversine great-circle formula (independent reference, sphere R = 6371 km)
    p1, l1, p2, l2 = map(np.radians, (lat[:-1], lon[:-1], lat[1:], lon[1:]))
    h = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin((l2 - l1) / 2) ** 2
    d_ref = 2 * 6371000.0 * np.arcsin(np.sqrt(h))
    d = np.hypot(np.diff(x), np.diff(y))
    assert np.abs(d / d_ref - 1).max() < 0.005
    assert proj.to_xy(48.41, 15.6) == (0.0, 0.0)
    with pytest.raises(ValueError):
        LocalProjection(float("nan"), 0.0)


def test_road_width_from_tags():
    assert road_width({"highway": "residential", "width": "7,5 m"}) == 7.5
    assert road_width({"highway": "residential", "lanes": "2"}) == 6.5
    assert road_width({"highway": "service"}) == 4.0
    assert road_width({"highway": "residential", "width": "narrow"}) == 6.5
    assert road_width({"highway": "primary", "width": "100"}) == 30.0


def test_krems_pbf_and_xml_agree_with_an_independent_parse():
    pbf, gz = _extract("krems.osm.pbf"), _extract("krems.osm.gz")
    a, b = read_osm(pbf), read_osm(gz)
    # reference counts from the XML with the standard library
    root = ET.parse(gzip.open(gz)).getroot()
    node_ids = {int(n.get("id")) for n in root.iter("node")}
    drivable = buildings = 0
    for w in root.iter("way"):
        tags = {t.get("k"): t.get("v") for t in w.iter("tag")}
        refs = [int(nd.get("ref")) for nd in w.iter("nd")]
        present = [r for r in refs if r in node_ids]
        if tags.get("highway") in DRIVABLE and tags.get("area") != "yes" and len(present) >= 2:
            drivable += 1
        elif "building" in tags and len(present) >= 4 and refs[0] == refs[-1] == present[0] == present[-1]:
            buildings += 1
    assert len(a.roads) == len(b.roads) == drivable
    assert len(a.buildings) == len(b.buildings) == buildings
    assert 400 < drivable < 1000 and buildings > 1000
    assert 50e3 < a.road_length < 200e3  # tens of km of streets
    for ra, rb in zip(a.roads, b.roads):
        assert ra.way_id == rb.way_id and np.abs(ra.xy - rb.xy).max() < 0.02
    # the header box centre is the origin
    bl = root.find("bounds")
    assert abs(a.projection.lat0 - (float(bl.get("minlat")) + float(bl.get("maxlat"))) / 2) < 1e-6


def test_west_oakland_graph_is_routable():
    import networkx as nx

    net = read_osm(_extract("West-Oakland.osm.bz2"))
    assert len(net.roads) == 23 and len(net.buildings) == 23
    g = net.graph()
    for u, v, d in g.edges(data=True):
        seg = np.linalg.norm(np.diff(d["geometry"], axis=0), axis=1).sum()
        assert abs(seg - d["length"]) < 1e-6
        assert np.allclose(d["geometry"][0], (g.nodes[u]["x"], g.nodes[u]["y"]))
        assert np.allclose(d["geometry"][-1], (g.nodes[v]["x"], g.nodes[v]["y"]))
        assert d["oneway"] or g.has_edge(v, u)
    oneway = [d for _, _, d in g.edges(data=True) if d["oneway"]]
    assert oneway, "West Oakland has one-way streets"
    comp = sorted(max(nx.strongly_connected_components(g), key=len))
    assert len(comp) > 10
    a, b = comp[0], comp[-1]
    length = nx.shortest_path_length(g, a, b, weight="length")
    euclid = math.dist((g.nodes[a]["x"], g.nodes[a]["y"]), (g.nodes[b]["x"], g.nodes[b]["y"]))
    assert euclid - 1e-6 <= length < 5 * euclid


def test_write_read_round_trip(tmp_path):
    proj = LocalProjection(48.2, 16.37)
    xy = np.array([[-100.0, 0.0], [0.0, 0.0], [100.0, 5.0], [0.0, 80.0]])
    lat, lon = proj.to_latlon(xy[:, 0], xy[:, 1])
    nodes = [OsmNode(i + 1, float(a), float(o)) for i, (a, o) in enumerate(zip(lat, lon))]
    nodes.append(OsmNode(99, float(lat[3]) + 1e-4, float(lon[3]), {"natural": "tree"}))
    ways = [OsmWay(1, [1, 2, 3], {"highway": "residential", "width": "7.0", "name": "A & B <st>"}),
            OsmWay(2, [2, 4], {"highway": "tertiary", "oneway": "-1"})]
    for name in ("t.osm", "t.osm.gz", "t.osm.bz2"):
        path = write_osm(tmp_path / name, nodes, ways, (lat.min(), lon.min(), lat.max(), lon.max()))
        net = read_osm(path, projection=proj)
        assert [r.way_id for r in net.roads] == [1, 2]
        assert np.abs(net.roads[0].xy - xy[:3]).max() < 0.02  # 1e-7 deg storage
        assert net.roads[0].width == 7.0 and net.roads[0].name == "A & B <st>"
        r2 = net.roads[1]
        assert r2.oneway and r2.nodes.tolist() == [4, 2]  # oneway=-1 reversed into travel direction
        assert len(net.trees) == 1
    with pytest.raises(ValueError, match="unknown nodes"):
        write_osm(tmp_path / "bad.osm", nodes, [OsmWay(3, [1, 1234])])
    assert not list(tmp_path.glob("*.tmp*"))


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_osm(tmp_path / "missing.osm")
    src = gzip.open(_extract("krems.osm.gz")).read()
    cut = tmp_path / "cut.osm"
    cut.write_bytes(src[: len(src) // 2])
    with pytest.raises(ValueError, match="cannot read"):
        read_osm(cut)
