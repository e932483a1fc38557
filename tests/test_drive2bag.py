"""`drive2bag` then `bag2drive` gives the drive back: a simulated drive (scans to the bit, OXTS to
float precision) and the real KITTI raw OXTS drive (its poses, read back from the bag's messages)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from lidarnav.data.drive import Drive, DriveWriter, OXTS_DTYPE  # noqa: E402
from lidarnav.data.drive2bag import drive_to_bag  # noqa: E402
from lidarnav.data.rosbag import _quat_to_rpy, bag_to_drive, rpy_to_quaternion  # noqa: E402

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_raw_2011_09_26" / "2011_09_26_drive_0001_sync"
# what a bag carries of an OXTS record and so comes back (the module docstring of data.drive2bag)
KEPT = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vf", "vl", "vu", "af", "al", "au", "wf", "wl", "wu", "posacc")


def _close(a: np.ndarray, b: np.ndarray, fields=KEPT) -> None:
    for name in fields:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=1e-9, equal_nan=True, err_msg=name)


def test_quaternion_inverts_the_readers_rpy():
    rng = np.random.default_rng(0)
    rpy = np.column_stack([rng.uniform(-np.pi, np.pi, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-np.pi, np.pi, 50)])
    q = np.array([rpy_to_quaternion(*row) for row in rpy])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    back = np.column_stack(_quat_to_rpy(*q.T))
    np.testing.assert_allclose(back, rpy, atol=1e-9)


def test_simulated_drive_round_trips_through_a_bag(tmp_path):
    pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")
    from lidarnav.sim.lidar import LidarConfig
    from lidarnav.sim.simulate import simulate_drive

    simulate_drive(3, tmp_path / "drive", km=0.03, seed=1, lidar_config=LidarConfig(azimuth_steps=400), progress=False)
    original = Drive(tmp_path / "drive")
    bag = drive_to_bag(original.path, tmp_path / "bag", progress=False)
    assert any(bag.glob("*.mcap"))
    back = bag_to_drive(bag, tmp_path / "back")
    assert len(back) == len(original) > 10
    for i in range(len(original)):
        assert back.scan(i).tobytes() == original.scan(i).tobytes()
    _close(back.oxts, original.oxts)
    np.testing.assert_allclose(back.timestamps, original.timestamps, atol=1e-6)
    heading = original.oxts["yaw"]
    np.testing.assert_allclose(back.oxts["ve"], original.oxts["vf"] * np.cos(heading) - original.oxts["vl"] * np.sin(heading), atol=1e-9)


def test_a_bad_scan_is_left_out_of_the_bag(tmp_path):
    writer = DriveWriter(tmp_path / "drive")
    rec = np.zeros(1, dtype=OXTS_DTYPE)[0]
    rec["lat"], rec["lon"] = 49.0, 8.4
    for i in range(3):
        writer.write_frame(np.full((5, 4), i, dtype=np.float32), rec, 100.0 + 0.1 * i)
    (tmp_path / "drive/velodyne_points/data/0000000001.bin").write_bytes(b"\0" * 10)  # truncated
    back = bag_to_drive(drive_to_bag(tmp_path / "drive", tmp_path / "bag", progress=False), tmp_path / "back")
    assert len(back) == 2 and back.scan(1).tobytes() == np.full((5, 4), 2, dtype=np.float32).tobytes()


def test_real_kitti_oxts_poses_survive_the_bag(tmp_path):
    if not KITTI.is_dir():
        pytest.skip("../shared/data/kitti_raw_2011_09_26 is absent")
    from rosbags.highlevel import AnyReader

    from lidarnav.data.rosbag import _read_topic

    drive = Drive(KITTI)
    assert not drive.has_scans
    bag = drive_to_bag(KITTI, tmp_path / "bag", progress=False)
    with AnyReader([bag]) as reader:
        assert sorted(reader.topics) == ["/gps/fix", "/imu/data", "/odom"]
        fix = _read_topic(reader, "/gps/fix", {"lat": lambda m: m.latitude, "lon": lambda m: m.longitude,
                                               "alt": lambda m: m.altitude}, bag)
        odom = _read_topic(reader, "/odom", {**{q: (lambda m, q=q: getattr(m.pose.pose.orientation, q)) for q in "xyzw"},
                                             "vf": lambda m: m.twist.twist.linear.x, "wu": lambda m: m.twist.twist.angular.z},
                            bag)
    oxts = drive.oxts
    assert len(fix["t"]) == len(drive) == 108
    np.testing.assert_allclose(fix["t"] * 1e-9, drive.oxts_timestamps, atol=1e-6)
    for name in ("lat", "lon", "alt"):
        np.testing.assert_allclose(fix[name], oxts[name], rtol=1e-15)
    roll, pitch, yaw = _quat_to_rpy(odom["x"], odom["y"], odom["z"], odom["w"])
    np.testing.assert_allclose(np.column_stack([roll, pitch, yaw]), np.column_stack([oxts["roll"], oxts["pitch"], oxts["yaw"]]), atol=1e-9)
    np.testing.assert_allclose(odom["vf"], oxts["vf"])
    np.testing.assert_allclose(odom["wu"], oxts["wu"])
