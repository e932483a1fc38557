"""ROS 1 and ROS 2 bags written with rosbags' writers convert to a drive that reads back equal."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from lidarnav.data.rosbag import BagTopics, bag_to_drive  # noqa: E402

T0 = 1_700_000_000_000_000_000  # ns
N_SCANS = 4


def wz_at(t_ns: int) -> float:
    return 0.01 + 0.02 * (t_ns - T0) * 1e-9


def messages(store, rng):
    """(topic, msgtype, t_ns, message) of a short drive; the IMU runs at twice the scan rate."""
    T = store.types
    header = lambda t, frame: T["std_msgs/msg/Header"](  # noqa: E731
        **({"seq": 0} if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__ else {}),
        stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id=frame,
    )
    vec = lambda x, y, z: T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)  # noqa: E731
    out, scans = [], []
    for i in range(N_SCANS):
        t = T0 + i * 100_000_000
        pts = rng.uniform(-40, 40, size=(50 + i, 4)).astype(np.float32)
        pts[:, 3] = rng.integers(0, 256, size=len(pts))
        pts[7, 1] = np.nan  # organised clouds carry NaN for missing returns
        # x y z at 0, 4, 8, 4 bytes of padding, intensity at 16: offsets must be honoured
        rows = np.zeros((len(pts), 5), np.float32)
        rows[:, :3], rows[:, 4] = pts[:, :3], pts[:, 3]
        fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=7, count=1) for n, o in (("x", 0), ("y", 4), ("z", 8), ("intensity", 16))]
        cloud = T["sensor_msgs/msg/PointCloud2"](
            header=header(t, "velodyne"), height=1, width=len(pts), fields=fields, is_bigendian=False,
            point_step=20, row_step=20 * len(pts), data=rows.view(np.uint8).ravel(), is_dense=False,
        )
        out.append(("/velodyne_points", "sensor_msgs/msg/PointCloud2", t, cloud))
        scans.append(pts)
        status = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
        cov = np.diag([4.0, 9.0, 16.0]).ravel()
        fix = T["sensor_msgs/msg/NavSatFix"](header=header(t, "gps"), status=status, latitude=49.0 + 1e-5 * i, longitude=8.4 + 2e-5 * i, altitude=110.0 + i, position_covariance=cov, position_covariance_type=2)
        out.append(("/gps/fix", "sensor_msgs/msg/NavSatFix", t, fix))
        yaw = 3.0 + 0.1 * i  # crosses +pi: angles must be unwrapped before interpolation
        quat = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
        pose = T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(i), y=0.0, z=0.0), orientation=quat), covariance=np.zeros(36))
        twist = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=vec(5.0 + i, 0.5, 0.0), angular=vec(0.0, 0.0, 0.9)), covariance=np.zeros(36))
        odom = T["nav_msgs/msg/Odometry"](header=header(t, "odom"), child_frame_id="base_link", pose=pose, twist=twist)
        out.append(("/odom", "nav_msgs/msg/Odometry", t, odom))
    for k in range(2 * N_SCANS):
        t = T0 + k * 50_000_000 + 20_000_000  # between the scans: the reader must interpolate
        imu = T["sensor_msgs/msg/Imu"](
            header=header(t, "imu"), orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9), angular_velocity=vec(0.001, -0.002, wz_at(t)),
            angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(0.3, 0.1, 9.81), linear_acceleration_covariance=np.zeros(9),
        )
        out.append(("/imu/data", "sensor_msgs/msg/Imu", t, imu))
    return sorted(out, key=lambda m: m[2]), scans


def write_bag(path, ros1: bool):
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    msgs, scans = messages(store, np.random.default_rng(1))
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer:
        conns = {}
        for topic, msgtype, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            raw = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], t, raw)
    return scans


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_bag_converts_to_an_equal_drive(tmp_path, ros1):
    bag = tmp_path / ("drive.bag" if ros1 else "drive_bag")
    scans = write_bag(bag, ros1)
    drive = bag_to_drive(bag, tmp_path / "drive", intensity_scale=255.0)
    assert len(drive) == N_SCANS and drive.bad_frames == {}
    ox = drive.oxts
    for i, pts in enumerate(scans):
        expected = pts[np.isfinite(pts).all(axis=1)].copy()
        expected[:, 3] /= 255.0
        np.testing.assert_array_equal(drive.scan(i), expected)
        t = T0 + i * 100_000_000
        assert drive.timestamps[i] == pytest.approx(t * 1e-9, abs=1e-6)
        row = ox[i]
        assert row["lat"] == pytest.approx(49.0 + 1e-5 * i, abs=1e-12) and row["alt"] == pytest.approx(110.0 + i)
        assert row["posacc"] == pytest.approx(3.0)
        yaw = (3.0 + 0.1 * i + math.pi) % (2 * math.pi) - math.pi
        assert row["yaw"] == pytest.approx(yaw, abs=1e-9) and row["roll"] == pytest.approx(0.0, abs=1e-12)
        assert row["vf"] == 5.0 + i and row["vl"] == 0.5
        assert row["ve"] == pytest.approx((5.0 + i) * math.cos(yaw) - 0.5 * math.sin(yaw))
        assert row["vn"] == pytest.approx((5.0 + i) * math.sin(yaw) + 0.5 * math.cos(yaw))
        # IMU wins over the odometry twist; scan 0 precedes the first IMU sample (held)
        assert row["wz"] == pytest.approx(wz_at(max(t, T0 + 20_000_000)), abs=1e-12)
        assert row["wu"] == row["wz"] and row["az"] == pytest.approx(9.81) and row["af"] == pytest.approx(0.3)
        assert np.isnan(row["numsats"])


def test_missing_points_topic_is_a_clear_error(tmp_path):
    bag = tmp_path / "drive.bag"
    write_bag(bag, ros1=True)
    with pytest.raises(ValueError, match="no point cloud topic '/lidar'"):
        bag_to_drive(bag, tmp_path / "drive", BagTopics(points="/lidar"))


def test_bag2drive_command(tmp_path):
    from lidarnav.cli import main
    from lidarnav.data.drive import Drive

    bag = tmp_path / "drive_bag"
    write_bag(bag, ros1=False)
    assert main(["bag2drive", str(bag), "--out", str(tmp_path / "drive"), "--gps", ""]) == 0
    drive = Drive(tmp_path / "drive")
    assert len(drive) == N_SCANS and np.isnan(drive.oxts["lat"]).all() and np.isfinite(drive.oxts["wz"]).all()
