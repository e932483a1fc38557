"""Rerun recordings read back with Rerun's own reader: the entities exist, one scan per frame on
the timeline, and the signals equal what was recorded (a drive's labels, an episode's trace)."""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the Rerun SDK (lidarnav[view]) is not installed")

from lidarnav.data.drive import Drive  # noqa: E402
from lidarnav.data.labels import lookahead_labels  # noqa: E402
from lidarnav.eval.recording import EPISODE_SIGNALS, height_colours, record_drive, record_episode, thin  # noqa: E402


def _read(path) -> dict[str, list]:
    """Entity path -> its record batches, from the .rrd file."""
    out = defaultdict(list)
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def _series(batches, component: str) -> dict[int, list]:
    """frame -> the component's value, over an entity's batches."""
    out = {}
    for rb in batches:
        for frame, value in zip(rb.column("frame").to_pylist(), rb.column(component).to_pylist()):
            out[frame] = value
    return out


def test_thin_keeps_one_point_per_voxel_and_colours_by_height():
    points = np.array([[0.1, 0.1, 0.1, 1], [0.2, 0.3, 0.1, 2], [0.5, 0.1, 0.1, 3], [-0.1, 0, 0, 4]], dtype=np.float32)
    assert thin(points, 0.4)[:, 3].tolist() == [1, 3, 4]
    colours = height_colours(np.array([-5.0, 0.5, 9.0]))
    assert colours[0].tolist() == [0, 0, 255] and colours[2].tolist() == [255, 0, 0] and colours[1, 1] == 255


def test_a_drive_recording_holds_every_frame_scan_pose_and_label(tmp_path):
    pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")
    from lidarnav.sim.lidar import LidarConfig
    from lidarnav.sim.simulate import simulate_drive

    simulate_drive(3, tmp_path / "drive", km=0.03, seed=1, lidar_config=LidarConfig(azimuth_steps=400), progress=False)
    drive = Drive(tmp_path / "drive")
    entities = _read(record_drive(drive.path, tmp_path / "d.rrd", progress=False))
    assert {"/world/map/roads", "/world/map/route", "/world/car", "/world/car/scan", "/world/path",
            "/signals/curvature_labels", "/signals/speed"} <= set(entities)
    scans = _series(entities["/world/car/scan"], "Points3D:positions")
    assert sorted(scans) == list(range(len(drive)))
    for i in (0, len(drive) - 1):
        assert len(scans[i]) == len(thin(drive.scan(i)))
    labels = lookahead_labels(drive.oxts_timestamps, drive.oxts["wz"], drive.oxts["vf"])
    recorded = _series(entities["/signals/curvature_labels"], "Scalars:scalars")
    assert sorted(recorded) == labels.frames.tolist()
    np.testing.assert_allclose([recorded[f] for f in labels.frames.tolist()], labels.y)
    speed = _series(entities["/signals/speed"], "Scalars:scalars")
    np.testing.assert_allclose([speed[i][0] for i in range(len(drive))], drive.oxts["vf"])


def test_an_episode_recording_follows_its_trace(tmp_path):
    n = 12
    rng = np.random.default_rng(3)
    trace = {key: rng.normal(size=n).round(6).tolist() for key in EPISODE_SIGNALS}
    trace |= {"t": (0.1 * np.arange(n)).tolist(), "x": np.arange(n, dtype=float).tolist(), "y": np.zeros(n).tolist(),
              "s": np.arange(n, dtype=float).tolist(), "distance": np.arange(n, dtype=float).tolist(),
              "fault": [i in (4, 5) for i in range(n)]}
    trace["variance"][2] = None  # a frame without a variance (JSON null): no point there
    results = {"results": [{"scenario": "lane/dev-0/seed0", "controller": "nav / evidential", "town": "dev-0",
                            "interventions": [[0.55, 5.5]], "trace": trace}],
               "towns": {"dev-0": [[[0, -5], [0, 5]], [[-5, 0], [20, 0]]]}}
    (tmp_path / "r.json").write_text(json.dumps(results))
    entities = _read(record_episode(tmp_path / "r.json", tmp_path / "e.rrd", episode="lane/dev-0/seed0"))
    assert {"/world/map/roads", "/world/car", "/world/path", "/world/interventions", "/signals/lidar_failure"} <= set(entities)
    for key in EPISODE_SIGNALS:
        got = _series(entities[f"/signals/{key}"], "Scalars:scalars")
        want = {i: v for i, v in enumerate(trace[key]) if v is not None}
        assert sorted(got) == sorted(want), key
        np.testing.assert_allclose([got[i][0] for i in sorted(want)], [want[i] for i in sorted(want)])
    failure = _series(entities["/signals/lidar_failure"], "Scalars:scalars")
    assert [i for i in sorted(failure) if failure[i][0]] == [4, 5]
    with pytest.raises(ValueError, match="names no episodes"):
        record_episode(tmp_path / "r.json", tmp_path / "x.rrd", episode="nothing")


def test_an_episode_recorded_as_it_is_driven_holds_every_frame_and_equals_its_trace(tmp_path):
    pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")
    from lidarnav.deploy import Runtime
    from lidarnav.eval.closed_loop import LoopConfig, PolicyController, Town, run_episode
    from lidarnav.eval.recording import EpisodeRecorder
    from lidarnav.sim.faults import FaultConfig
    from lidarnav.sim.lanepath import lane_path
    from lidarnav.sim.lidar import LidarConfig
    from lidarnav.sim.route import random_route
    from lidarnav.sim.town import TownSpec, write_town

    town = Town.load(write_town(tmp_path / "tiny.osm", 0, "dev", TownSpec(cols=3, rows=3, houses=False)),
                     LidarConfig(azimuth_steps=120))
    graph = town.network.graph()
    path = lane_path(graph, random_route(graph, np.random.default_rng(0), 200.0))
    loop = LoopConfig(faults=FaultConfig(kinds=("blackout",), every_m=10.0, frames=3))
    ep = run_episode(town, path, PolicyController(Runtime("lidar", "evidential"), "lidar"), seed=1, config=loop,
                     distance_m=25.0, observers=[EpisodeRecorder(tmp_path / "e.rrd")])
    entities = _read(tmp_path / "e.rrd")
    assert {"/world/map/roads", "/world/map/route", "/world/car", "/world/car/scan", "/signals/command",
            "/signals/prediction/k9", "/signals/variance/k0", "/signals/lidar_failure"} <= set(entities)
    frames = len(ep.t)
    assert sorted(_series(entities["/world/car/scan"], "Points3D:positions")) == list(range(frames))
    for entity, values in (("/signals/command", ep.curvature), ("/signals/prediction/k0", ep.prediction),
                           ("/signals/variance/k0", ep.variance)):
        got = _series(entities[entity], "Scalars:scalars")
        np.testing.assert_allclose([got[i][0] for i in range(frames)], values, rtol=1e-12)
    failure = _series(entities["/signals/lidar_failure"], "Scalars:scalars")
    assert [bool(failure[i][0]) for i in range(frames)] == [f == "blackout" for f in ep.fault]
    assert any(f == "blackout" for f in ep.fault)
