"""The drive layout: real KITTI raw drives, write/read round trips, bad frames."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from lidarnav.data.drive import OXTS_FIELDS, BadFrameError, Drive, DriveError, DriveWriter, format_timestamp, parse_timestamps

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DRIVE_0001 = DATA / "kitti_raw_2011_09_26" / "2011_09_26_drive_0001_sync"
SCANS = DATA / "kitti_raw_scans"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real KITTI data not present: {path}")
    return path


def test_real_oxts_has_30_named_fields():
    drive = Drive(need(DRIVE_0001))
    assert len(drive) == 108 and drive.bad_frames == {}
    oxts = drive.oxts
    assert oxts.dtype.names == OXTS_FIELDS and len(OXTS_FIELDS) == 30 and len(oxts) == 108
    for i in (0, 57, 107):
        text = (DRIVE_0001 / "oxts" / "data" / f"{i:010d}.txt").read_text().split()
        assert len(text) == 30
        np.testing.assert_array_equal(np.array(oxts[i].tolist()), np.array([float(v) for v in text]))
    assert oxts["lat"][0] == pytest.approx(49.015003823272) and oxts["orimode"][0] == 6
    assert oxts["vf"][0] == pytest.approx(13.172716663769) and oxts["vf"][-1] == pytest.approx(4.61172315, abs=1e-6)


def test_real_timestamps_match_datetime():
    drive = Drive(need(DRIVE_0001))
    first = dt.datetime(2011, 9, 26, 13, 2, 25, 964389, tzinfo=dt.timezone.utc).timestamp() + 445e-9
    assert drive.oxts_timestamps[0] == pytest.approx(first, abs=1e-6)
    assert drive.timestamps[0] == pytest.approx(first - (0.964389445 - 0.951199337), abs=1e-6)
    assert np.all(np.diff(drive.timestamps) > 0.09) and np.all(np.diff(drive.timestamps) < 0.12)


def test_missing_parts_give_clear_messages():
    drive = Drive(need(DRIVE_0001))
    with pytest.raises(DriveError, match="no scans"):
        drive.scan(0)
    scans = Drive(need(SCANS))
    assert len(scans) == 20 and scans.missing
    with pytest.raises(DriveError, match="no OXTS"):
        scans.oxts
    with pytest.raises(DriveError, match="no timestamps"):
        scans.timestamps
    first = scans.scan(0)
    size = (SCANS / "velodyne_points" / "data" / "0000000000.bin").stat().st_size
    assert first.dtype == np.float32 and first.shape == (size // 16, 4) and 111_000 < len(first) < 115_000


def random_oxts(rng: np.random.Generator) -> np.ndarray:
    return rng.normal(size=30)


def write_drive(path: Path, n: int, seed: int = 0, maneuvers: bool = True):
    rng = np.random.default_rng(seed)
    scans = [rng.normal(size=(int(rng.integers(1, 50)), 4)).astype(np.float32) for _ in range(n)]
    oxts = [random_oxts(rng) for _ in range(n)]
    times = 1.3e9 + 0.1 * np.arange(n) + rng.uniform(0, 0.01, n)
    labels = [("lane_stable", "turn", "junk")[i % 3] for i in range(n)]
    route = [[49.0, 8.4], [49.001, 8.401], [49.002, 8.4015]]
    with DriveWriter(path, route_latlon=route) as w:
        for i in range(n):
            w.write_frame(scans[i], oxts[i], times[i], maneuver=labels[i] if maneuvers else None)
    return scans, oxts, times, labels, route


def test_written_drive_reads_back_equal(tmp_path):
    (tmp_path / "town.osm").write_text("<osm version='0.6'/>\n")
    scans, oxts, times, labels, route = write_drive(tmp_path / "d", 7)
    drive = Drive(tmp_path / "d")
    assert len(drive) == 7 and drive.missing == []
    for i in range(7):
        np.testing.assert_array_equal(drive.scan(i), scans[i])
        np.testing.assert_array_equal(np.array(drive.oxts[i].tolist()), oxts[i])
    np.testing.assert_allclose(drive.timestamps, times, rtol=0, atol=1e-6)
    np.testing.assert_allclose(drive.oxts_timestamps, times, rtol=0, atol=1e-6)
    assert drive.maneuvers == labels
    np.testing.assert_array_equal(drive.route, route)
    assert drive.map_path is None
    assert [f.index for f in drive.frames()] == list(range(7))

    mapped = DriveWriter(tmp_path / "m", map_osm=tmp_path / "town.osm")
    mapped.write_frame(scans[0], oxts[0], 0.0)
    assert Drive(tmp_path / "m").map_path.read_text() == "<osm version='0.6'/>\n"
    assert Drive(tmp_path / "m").maneuvers is None and Drive(tmp_path / "m").route is None


def test_killed_writer_leaves_a_readable_prefix(tmp_path):
    scans, *_ = write_drive(tmp_path / "d", 4)
    root = tmp_path / "d"
    # What a kill between the steps of frame 4 can leave: the files, a half line of timestamps.
    (root / "velodyne_points" / "data" / "0000000004.bin").write_bytes(scans[0].tobytes())
    with open(root / "oxts" / "timestamps.txt", "a") as f:
        f.write(format_timestamp(2e9) + "\n")
    with open(root / "velodyne_points" / "timestamps.txt", "a") as f:
        f.write("2011-09-26 13:0")
    with open(root / "maneuvers.txt", "a") as f:
        f.write("lane_stable\ntu")
    drive = Drive(root)
    assert len(drive) == 4 and len(drive.oxts_timestamps) == 4 and len(drive.maneuvers) == 4
    assert [f.index for f in drive.frames()] == [0, 1, 2, 3]


def test_writer_rejects_bad_input(tmp_path):
    w = DriveWriter(tmp_path / "d")
    with pytest.raises(ValueError, match="finite"):
        w.write_frame(np.array([[0, 0, np.nan, 0]], np.float32), np.zeros(30), 0.0)
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        w.write_frame(np.zeros((3, 3), np.float32), np.zeros(30), 0.0)
    with pytest.raises(ValueError, match="30 values"):
        w.write_frame(np.zeros((3, 4), np.float32), np.zeros(29), 0.0)
    with pytest.raises(ValueError, match="maneuver"):
        w.write_frame(np.zeros((3, 4), np.float32), np.zeros(30), 0.0, maneuver="left")
    w.write_frame(np.zeros((3, 4), np.float32), np.zeros(30), 0.0)
    with pytest.raises(DriveError, match="already holds a drive"):
        DriveWriter(tmp_path / "d")


def test_bad_frames_are_reported_and_skipped(tmp_path, caplog):
    write_drive(tmp_path / "d", 8)
    root = tmp_path / "d"
    scan_file = lambda i: root / "velodyne_points" / "data" / f"{i:010d}.bin"  # noqa: E731
    scan_file(1).write_bytes(scan_file(1).read_bytes()[:-5])  # truncated
    nan = np.fromfile(scan_file(2), np.float32)
    nan[1] = np.nan
    nan.tofile(scan_file(2))
    scan_file(3).write_bytes(b"")  # empty
    (root / "oxts" / "data" / "0000000005.txt").write_text("1.0 2.0 3.0\n")  # short
    (root / "oxts" / "data" / "0000000006.txt").unlink()  # missing
    scan_file(7).unlink()

    drive = Drive(root)
    assert [f.index for f in drive.frames()] == [0, 4]
    assert sorted(drive.bad_frames) == [1, 2, 3, 5, 6, 7]
    assert "truncated" in drive.bad_frames[1] and "non-finite" in drive.bad_frames[2]
    assert "no points" in drive.bad_frames[3] and "3 of 30" in drive.bad_frames[5]
    assert "missing" in drive.bad_frames[6] and "missing" in drive.bad_frames[7]
    assert np.isnan(drive.oxts["wz"][5]) and "frame 5" in caplog.text
    with pytest.raises(BadFrameError) as err:
        drive.scan(1)
    assert err.value.index == 1


def test_timestamp_text_round_trip():
    text = "2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.074347616\n"
    t = parse_timestamps(text)
    assert t[1] - t[0] == pytest.approx(0.109958171, abs=1e-6)
    assert format_timestamp(t[0])[:26] == "2011-09-26 13:02:25.964389"
    with pytest.raises(DriveError, match="malformed"):
        parse_timestamps("yesterday\n")
