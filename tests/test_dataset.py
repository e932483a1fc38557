"""The sample cache on a drive made of real KITTI scans and real KITTI OXTS."""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lidarnav.data.augment import AugmentConfig
from lidarnav.data import prepare as preparing
from lidarnav.data.cache import SampleCache, collate
from lidarnav.data.drive import Drive, DriveWriter
from lidarnav.data.labels import LabelConfig, lookahead_labels
from lidarnav.data.points import prepare_points
from lidarnav.data.prepare import PrepareConfig, prepare
from lidarnav.data.routemap import MapConfig
from lidarnav.sparse import SparseTensor

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SCANS = DATA / "kitti_raw_scans"
OXTS = DATA / "kitti_raw_2011_09_26" / "2011_09_26_drive_0001_sync"
N = 30
BAD = 5  # a labelled frame whose scan gets truncated
CONFIG = PrepareConfig(shard_size=8, labels=LabelConfig(k=10, spacing=1.0), map=MapConfig(size=32, extent=80.0))


def make_drive(path: Path, with_map: bool, n: int = N) -> Path:
    """Real scans (cycled) with real OXTS; with a one-street OSM map along the GPS track and its route."""
    if not (SCANS.exists() and OXTS.exists()):
        pytest.skip("real KITTI data not present")
    scans, oxts = Drive(SCANS), Drive(OXTS)
    lat, lon = oxts.oxts["lat"][:n], oxts.oxts["lon"][:n]
    map_file = route = None
    if with_map:
        from lidarnav.data.osm import OsmNode, OsmWay, write_osm

        # the street runs 100 m beyond both ends of the track
        dlat, dlon = lat[-1] - lat[0], lon[-1] - lon[0]
        f = 100.0 / (np.hypot(dlat * 111_000, dlon * 73_000))
        ends = [(lat[0] - f * dlat, lon[0] - f * dlon), (lat[-1] + f * dlat, lon[-1] + f * dlon)]
        nodes = [OsmNode(k + 1, a, b) for k, (a, b) in enumerate([ends[0], *zip(lat[::5], lon[::5]), ends[1]])]
        map_file = write_osm(path.parent / f"{path.name}.osm", nodes, [OsmWay(1, [n.id for n in nodes], {"highway": "residential"})])
        route = [ends[0], ends[1]]
    with DriveWriter(path, map_osm=map_file, route_latlon=route) as w:
        for i in range(n):
            w.write_frame(scans.scan(i % 20), oxts.oxts[i], oxts.timestamps[i], oxts.oxts_timestamps[i])
    bin_file = path / "velodyne_points" / "data" / f"{BAD:010d}.bin"
    bin_file.write_bytes(bin_file.read_bytes()[:-3])
    return path


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    drive = make_drive(root / "drive_a", with_map=True)
    summary = prepare([drive], root / "cache", CONFIG)
    return drive, root / "cache", summary


def test_samples_equal_a_direct_computation(cache):
    drive_path, root, summary = cache
    drive = Drive(drive_path)
    labels = lookahead_labels(drive.oxts_timestamps, drive.oxts["wz"], drive.oxts["vf"], CONFIG.labels)
    assert BAD in labels.frames and 15 < len(labels.frames) < N
    assert summary["bad_frames"] == {"drive_a": {BAD: summary["bad_frames"]["drive_a"][BAD]}}
    assert "truncated" in summary["bad_frames"]["drive_a"][BAD]
    data = SampleCache(root)
    assert len(data) == summary["samples"] == len(labels.frames) - 1
    frames = [int(data[i]["frame"]) for i in range(len(data))]
    assert frames == [f for f in labels.frames.tolist() if f != BAD]
    for i in (0, len(data) - 1):
        item = data[i]
        frame = int(item["frame"])
        coords, feats = prepare_points(drive.scan(frame))
        assert item["coords"].dtype == torch.int32 and torch.equal(item["coords"], coords)
        torch.testing.assert_close(item["feats"], feats, atol=0.05, rtol=1e-3)  # stored as float16
        row = labels.frames.tolist().index(frame)
        np.testing.assert_allclose(item["y"].numpy(), labels.y[row], rtol=1e-6)
        assert int(item["maneuver"]) == 0 and item["drive"] == "drive_a"  # straight: lane_stable
        assert item["map"].shape == (2, 32, 32) and item["map"].dtype == torch.uint8
        assert item["map"][:, 14:18, 14:18].amax(dim=(1, 2)).tolist() == [255, 255]  # on the road and route
    bad_list = json.loads((root / "shards" / "drive_a-00000" / "bad_frames.json").read_text())
    assert list(bad_list) == [str(BAD)]


def test_resume_keeps_whole_shards_and_checks_settings(cache, tmp_path, monkeypatch):
    drive_path, root, summary = cache
    copy = tmp_path / "cache"
    shutil.copytree(root, copy)
    shards = sorted((copy / "shards").iterdir())
    assert len(shards) == summary["shards_written"] >= 3
    shutil.rmtree(shards[1])  # as if the run had been killed while writing it
    (copy / "shards" / ".drive_a-00001.tmp").mkdir()
    # the localised track is kept: a rerun does not localise (read every scan) again
    assert np.load(copy / "tracks" / "drive_a.npy").shape == (N, 2)
    monkeypatch.setattr(preparing, "localise_drive", lambda *a, **k: pytest.fail("localised again"))
    again = prepare([drive_path], copy, CONFIG)
    assert again["shards_written"] == 1 and again["shards_kept"] == len(shards) - 1
    assert again["samples"] == summary["samples"] and len(SampleCache(copy)) == summary["samples"]
    for name in ("coords", "map", "y"):  # the shard written again is the one that was lost
        np.testing.assert_array_equal(np.load(shards[1] / f"{name}.npy"),
                                      np.load(root / "shards" / shards[1].name / f"{name}.npy"))
    monkeypatch.undo()
    with pytest.raises(ValueError, match="other settings"):
        prepare([drive_path], copy, PrepareConfig(voxel_size=0.4, shard_size=8))
    # a cache from before the localised maps drew them at the GPS fix: it resumes as that
    stored = json.loads((copy / "cache.json").read_text())
    del stored["localise"]
    (copy / "cache.json").write_text(json.dumps(stored))
    assert PrepareConfig.from_json(stored) == replace(CONFIG, localise=False)
    with pytest.raises(ValueError, match="other settings"):
        prepare([drive_path], copy, CONFIG)
    with pytest.raises(ValueError, match="not a sample cache"):
        SampleCache(tmp_path)


def test_maps_drawn_again_from_a_cache_equal_a_cache_prepared_from_the_scans(cache, tmp_path, monkeypatch, capsys):
    from lidarnav.cli import main

    drive_path, root, summary = cache
    config = replace(CONFIG, map=MapConfig(size=32, extent=40.0, route_width=1.25, route_fade=20.0, route_points=6))
    direct = prepare([drive_path], tmp_path / "direct", config)
    scanless = tmp_path / "drive_a"
    shutil.copytree(drive_path, scanless, ignore=shutil.ignore_patterns("velodyne_points"))
    monkeypatch.setattr(preparing, "localise_drive", lambda *a, **k: pytest.fail("localised again"))
    args = ["prepare", str(scanless), "--out", str(tmp_path / "redrawn"), "--maps-from", str(root),
            "--shard-size", "8", "--k", "10", "--spacing", "1.0",
            "--map-size", "32", "--map-extent", "40", "--map-route-width", "1.25", "--map-route-fade", "20",
            "--map-route-points", "6"]
    assert main(args) == 0
    assert f"{direct['samples']} samples" in capsys.readouterr().out and direct["bad_frames"] == summary["bad_frames"]
    files = sorted(p.relative_to(tmp_path / "direct") for p in (tmp_path / "direct").rglob("*") if p.is_file())
    assert len(files) == 1 + 1 + 9 * summary["shards_written"]  # cache.json, the track, 9 files a shard
    for name in files:  # byte for byte what preparing from the scans writes
        assert (tmp_path / "redrawn" / name).read_bytes() == (tmp_path / "direct" / name).read_bytes(), name
    shard = Path("shards") / "drive_a-00000"
    assert not np.array_equal(np.load(root / shard / "map.npy"), np.load(tmp_path / "redrawn" / shard / "map.npy"))
    assert (root / shard / "feats.npy").samefile(tmp_path / "redrawn" / shard / "feats.npy")  # linked, not copied
    route = np.load(tmp_path / "redrawn" / shard / "route.npy")
    assert route.shape == (len(np.load(root / shard / "frame.npy")), 6, 2) and not (root / shard / "route.npy").exists()
    batch = collate([SampleCache(tmp_path / "redrawn")[i] for i in range(3)])
    assert batch["route"].shape == (3, 6, 2) and torch.equal(batch["route"][0], torch.from_numpy(route[0]))
    with pytest.raises(ValueError, match="other settings than the map's"):
        prepare([scanless], tmp_path / "other", replace(config, voxel_size=0.4), maps_from=root)
    with pytest.raises(ValueError, match="not a sample cache"):
        prepare([scanless], tmp_path / "other", config, maps_from=tmp_path)
    shutil.copytree(scanless, tmp_path / "drive_z")  # a drive the source was not prepared from
    again = prepare([scanless, tmp_path / "drive_z"], tmp_path / "redrawn", config, maps_from=root)
    assert again["shards_kept"] == summary["shards_written"] and again["shards_written"] == 0
    assert "no localised track of drive_z" in again["skipped_drives"]["drive_z"]


def test_loader_workers_collate_and_seeded_augmentation(cache):
    _, root, _ = cache
    data = SampleCache(root, augment=AugmentConfig(), seed=3)
    loader = torch.utils.data.DataLoader(data, batch_size=4, num_workers=2, collate_fn=collate)
    batches = list(loader)
    batch = batches[0]
    assert isinstance(batch["lidar"], SparseTensor) and batch["lidar"].coords.shape[1] == 4
    assert batch["lidar"].coords[:, 0].unique().tolist() == [0, 1, 2, 3]
    assert batch["y"].shape == (4, 10) and batch["map"].shape == (4, 2, 32, 32) and batch["map"].max() <= 1.0
    # the same seed and epoch give the same augmentation in any worker, in any order
    again = data[1]
    assert torch.equal(again["coords"], batches[0]["lidar"].coords[batches[0]["lidar"].coords[:, 0] == 1, 1:])
    assert torch.equal(again["y"], batch["y"][1])
    # set_epoch reaches persistent workers
    loader = torch.utils.data.DataLoader(data, batch_size=4, num_workers=2, collate_fn=collate, persistent_workers=True)
    first = next(iter(loader))
    data.set_epoch(1)
    second = next(iter(loader))
    assert torch.equal(first["y"], batch["y"]) and not torch.equal(second["y"], batch["y"])
    assert torch.equal(second["y"][1], data[1]["y"])
    plain = SampleCache(root)
    assert not torch.equal(plain[1]["y"], again["y"])  # the yaw correction moved the labels


def test_drive_without_map_and_lane_stable_filter(tmp_path, caplog):
    drive = make_drive(tmp_path / "drive_b", with_map=False, n=16)
    with caplog.at_level(logging.WARNING):
        summary = prepare([drive], tmp_path / "cache", CONFIG)
    assert "no map.osm" in caplog.text and "LiDAR-only" in caplog.text
    data = SampleCache(tmp_path / "cache", maneuvers=["lane_stable"])
    assert len(data) == summary["samples"] and "map" not in data[0]
    assert len(SampleCache(tmp_path / "cache", maneuvers=["turn"])) == 0
    batch = collate([data[0], data[1]])
    assert "map" not in batch and batch["lidar"].feats.dtype == torch.float32
    with pytest.raises(ValueError, match="have a map"):
        collate([data[0], {**data[1], "map": torch.zeros(2, 32, 32, dtype=torch.uint8)}])


def test_prepare_command_skips_drives_without_oxts(tmp_path, capsys):
    from lidarnav.cli import main

    drive = make_drive(tmp_path / "drive_c", with_map=False, n=16)
    args = ["prepare", str(drive), str(SCANS), str(OXTS), "--out", str(tmp_path / "cache"), "--shard-size", "64", "--voxel-size", "0.4"]
    assert main(args) == 0
    assert "1 bad frames and 2 drives skipped" in capsys.readouterr().out
    data = SampleCache(tmp_path / "cache")
    assert data.config.voxel_size == 0.4 and len(data) >= 5 and {data[i]["drive"] for i in range(len(data))} == {"drive_c"}
