"""The readers a user feeds files to, fed broken files: a scan, an OXTS line, a timestamps file, a
bag message. Each either reads, or gives a clear error naming the file and the frame (or line),
or skips the frame and reports it; a `prepare` of several drives, one of them broken, finishes."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidarnav.data.drive import (CORRUPT_RANGE_M, OXTS_FIELDS, POINT_BYTES, BadFrameError, Drive, DriveError,
                                 DriveWriter, format_oxts, parse_oxts_line, read_scan)
from lidarnav.data.labels import LabelConfig
from lidarnav.data.prepare import PrepareConfig, prepare

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
GOOD_OXTS = format_oxts([49.0, 8.4, 110.0, 0.0, 0.0, 0.3] + [1.0] * 24)


@FUZZ
@given(data=st.binary(max_size=8 * POINT_BYTES + 7), index=st.integers(0, 10**6))
def test_read_scan_of_any_bytes_reads_or_names_the_file_and_frame(tmp_path, data, index):
    path = tmp_path / f"{index:010d}.bin"
    path.write_bytes(data)
    try:
        scan = read_scan(path, index)
    except BadFrameError as err:
        assert err.index == index and str(err).startswith(f"frame {index}: ") and path.name in str(err)
        return
    assert scan.dtype == np.float32 and scan.shape == (len(data) // POINT_BYTES, 4) and len(scan) > 0
    assert np.isfinite(scan).all() and (np.linalg.norm(scan[:, :3].astype(np.float64), axis=1) <= CORRUPT_RANGE_M).all()


@FUZZ
@given(cut=st.integers(1, 20 * POINT_BYTES - 1))
def test_a_truncated_scan_is_a_bad_frame_saying_so(tmp_path, cut):
    path = tmp_path / "0000000003.bin"
    path.write_bytes(np.ones((20, 4), np.float32).tobytes()[:cut])
    if cut % POINT_BYTES:
        with pytest.raises(BadFrameError, match=f"frame 3: scan {path.name} truncated \\({cut} bytes"):
            read_scan(path, 3)
    else:  # a whole number of points: a shorter scan
        assert len(read_scan(path, 3)) == cut // POINT_BYTES


def test_corrupt_and_unreadable_scans_are_bad_frames(tmp_path):
    scan = np.ones((5, 4), np.float32)
    scan[2, 0] = 1e6  # a corrupt return, 1,000 km out
    (tmp_path / "far.bin").write_bytes(scan.tobytes())
    with pytest.raises(BadFrameError, match="frame 4: scan far.bin has 1 corrupt returns beyond 200 m"):
        read_scan(tmp_path / "far.bin", 4)
    (tmp_path / "dir.bin").mkdir()  # not a file
    with pytest.raises(BadFrameError, match="frame 5: scan dir.bin cannot be read"):
        read_scan(tmp_path / "dir.bin", 5)


FIELD_TEXT = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                       st.text(alphabet="0123456789.-+eE,abc x", max_size=8))


@FUZZ
@given(fields=st.lists(FIELD_TEXT, max_size=len(OXTS_FIELDS) + 2), index=st.integers(0, 1000))
def test_an_oxts_line_of_any_fields_parses_or_says_why(fields, index):
    line = " ".join(fields)
    try:
        record = parse_oxts_line(line, index)
    except BadFrameError as err:
        assert err.index == index and ("values" in err.reason or "not a number" in err.reason)
        return
    assert len(line.split()) >= len(OXTS_FIELDS) and record.dtype.names == OXTS_FIELDS


def _drive(path, n=6, seed=0):
    rng = np.random.default_rng(seed)
    with DriveWriter(path) as w:
        for i in range(n):
            w.write_frame(rng.uniform(-20, 20, (30, 4)).astype(np.float32), parse_oxts_line(GOOD_OXTS), 1.3e9 + 0.1 * i)
    return path


def test_bad_oxts_files_are_bad_frames_naming_the_file(tmp_path, caplog):
    root = _drive(tmp_path / "d")
    oxts = root / "oxts" / "data"
    (oxts / "0000000001.txt").write_text("1.0 2.0 3.0\n")  # too few fields
    (oxts / "0000000002.txt").write_text(GOOD_OXTS.replace("110.0", "high", 1) + "\n")  # text for a number
    (oxts / "0000000003.txt").write_bytes(b"\xff\xfe\x00garbage")  # not text
    (oxts / "0000000004.txt").unlink()
    (oxts / "0000000004.txt").mkdir()  # not a file
    with caplog.at_level(logging.WARNING):
        drive = Drive(root)
        assert [f.index for f in drive.frames()] == [0, 5]
    assert drive.bad_frames[1] == "OXTS file 0000000001.txt: OXTS line has 3 of 30 values"
    assert drive.bad_frames[2] == "OXTS file 0000000002.txt: OXTS line has a value that is not a number"
    assert drive.bad_frames[3].startswith("OXTS file 0000000003.txt cannot be read as text ('utf-8' codec")
    assert drive.bad_frames[4] == "OXTS file 0000000004.txt cannot be read as text (Is a directory)"
    assert "frame 3" in caplog.text and np.isnan(drive.oxts["lat"][3])


def test_malformed_drive_files_name_the_file_and_line(tmp_path):
    root = _drive(tmp_path / "d")
    stamps = root / "velodyne_points" / "timestamps.txt"
    lines = stamps.read_text().split("\n")
    lines[2] = "2011-09-26 13:02:2x.964389445"
    stamps.write_text("\n".join(lines))
    with pytest.raises(DriveError, match=f"{stamps}: malformed timestamp line 3"):
        Drive(root)
    stamps.write_bytes(b"\x80\x81 not text\n")
    with pytest.raises(DriveError, match="timestamps.txt: cannot be read as text"):
        Drive(root)
    fine = _drive(tmp_path / "e")
    (fine / "maneuvers.txt").write_bytes(b"\xff\xff\n")
    with pytest.raises(DriveError, match="maneuvers.txt: cannot be read as text"):
        Drive(fine).maneuvers


def _labelled_drive(path, n=30):
    """A drive `prepare` labels: 5 m/s along a gentle left bend, scans of points 5 to 30 m out."""
    rng = np.random.default_rng(len(path.name))
    with DriveWriter(path) as w:
        for i in range(n):
            oxts = parse_oxts_line(GOOD_OXTS)
            oxts["vf"], oxts["wz"] = 5.0, 0.05
            points = rng.uniform(5, 30, (400, 4)) * rng.choice([-1, 1], (400, 4))
            points[:, 2], points[:, 3] = rng.uniform(-1.5, 1.0, 400), rng.uniform(0, 1, 400)
            w.write_frame(points.astype(np.float32), oxts, 1.3e9 + 0.1 * i)
    return path


def test_prepare_of_several_drives_finishes_past_a_broken_one(tmp_path, caplog):
    good = [_labelled_drive(tmp_path / name) for name in ("drive_a", "drive_c")]
    broken = _labelled_drive(tmp_path / "drive_b")
    scans = broken / "velodyne_points" / "data"
    (scans / "0000000004.bin").write_bytes((scans / "0000000004.bin").read_bytes()[:-5])  # truncated
    far = np.fromfile(scans / "0000000006.bin", np.float32).reshape(-1, 4)
    far[0, :3] = 1e9  # a corrupt return, which the voxel grid cannot hold
    far.tofile(scans / "0000000006.bin")
    (broken / "oxts" / "data" / "0000000008.txt").write_text("5.0 north\n")
    unreadable = _labelled_drive(tmp_path / "drive_d")
    (unreadable / "oxts" / "timestamps.txt").write_bytes(b"\x80 not a time\n")
    config = PrepareConfig(shard_size=8, labels=LabelConfig(k=4, spacing=1.0))
    with caplog.at_level(logging.WARNING):
        summary = prepare([*good[:1], broken, unreadable, good[1]], tmp_path / "cache", config)
    assert set(summary["bad_frames"]) == {"drive_b"}
    bad = summary["bad_frames"]["drive_b"]
    assert "truncated" in bad[4] and "corrupt returns" in bad[6] and "0000000008.txt" in bad[8]
    assert list(summary["skipped_drives"]) == ["drive_d"] and "timestamps.txt" in summary["skipped_drives"]["drive_d"]
    shards = tmp_path / "cache" / "shards"
    samples = {name: sum(len(np.load(shard / "frame.npy")) for shard in shards.glob(f"{name}-*"))
               for name in ("drive_a", "drive_b", "drive_c")}
    assert samples["drive_a"] == samples["drive_c"] == samples["drive_b"] + 3 > 3  # the good drives whole
    assert sum(samples.values()) == summary["samples"] and "drive_b: skipping frame 4" in caplog.text


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_a_bag_with_bad_messages_converts_the_rest_and_reports_them(tmp_path, caplog, ros1):
    pytest.importorskip("rosbags")
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    from lidarnav.data.rosbag import bag_to_drive
    from test_rosbag import N_SCANS, messages

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    msgs, _ = messages(store, np.random.default_rng(1))
    clouds = [m for m in msgs if m[0] == "/velodyne_points"]
    clouds[1][3].row_step += 4  # a layout that does not fit its data
    bag = tmp_path / ("drive.bag" if ros1 else "drive_bag")
    with Writer1(bag) if ros1 else Writer2(bag, version=9) as writer:
        conns = {}
        for topic, msgtype, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            raw = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            if msg is clouds[2][3] or (topic == "/imu/data" and t == msgs[-1][2]):
                raw = b"\x01\x02 not a message"  # truncated on the wire
            writer.write(conns[topic], t, raw)
    with caplog.at_level(logging.WARNING):
        drive = bag_to_drive(bag, tmp_path / "drive")
    assert len(drive) == N_SCANS - 2 and drive.bad_frames == {} and np.isfinite(drive.oxts["wz"]).all()
    assert f"{bag}: skipping message 1 on /velodyne_points" in caplog.text and "does not fit" in caplog.text
    assert f"{bag}: skipping message 2 on /velodyne_points" in caplog.text
    assert "on /imu/data" in caplog.text and "2 of 4 point clouds skipped" in caplog.text
