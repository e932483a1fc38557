"""A drive -> a ROS 2 bag (`lidarnav drive2bag`), the inverse of `bag2drive` (data.rosbag).

The bag opens in Foxglove and replays into ROS 2. Per frame, all stamped at the frame's scan
time (the time `bag2drive` interpolates the other topics to, so that it reads each frame's
record back as it was):

    /velodyne_points  sensor_msgs/PointCloud2   x y z intensity, float32, frame "velodyne": the
                                                scan's bytes as they are
    /gps/fix          sensor_msgs/NavSatFix     lat, lon, alt; a diagonal covariance of posacc^2
                                                (type unknown where posacc is not finite)
    /imu/data         sensor_msgs/Imu           orientation from roll, pitch, yaw; angular
                                                velocity wf wl wu and linear acceleration af al
                                                au, in the vehicle frame (x forward, z up)
    /odom             nav_msgs/Odometry         pose: ENU metres from the first fix and the
                                                orientation; twist: vf vl vu and wf wl wu

A drive without scans (a log of OXTS alone) gives the three pose topics, stamped at its OXTS
times. What comes back through `bag2drive`: the scans to the bit; lat, lon, alt, roll, pitch,
yaw, vf, vl, vu, af, al, au, wf, wl, wu and posacc to float precision; vn, ve recomputed from yaw
and the forward and left speeds; ax..az and wx..wz as af..au and wf..wu (a bag has one IMU frame);
velacc, navstat, numsats and the modes as NaN (no ROS message holds them). The storage is MCAP.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarnav.data.drive import Drive, DriveError
from lidarnav.data.osm import LocalProjection
from lidarnav.data.rosbag import BagTopics, add_topic_arguments, rpy_to_quaternion, topics_of

_FLOAT32 = 7  # sensor_msgs/PointField datatype code


class _Messages:
    """The ROS 2 message classes of one typestore, and builders of the four messages."""

    def __init__(self, typestore) -> None:
        self.types = typestore.types

    def _t(self, name: str):
        return self.types[name]

    def header(self, stamp_ns: int, frame: str):
        time = self._t("builtin_interfaces/msg/Time")(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
        return self._t("std_msgs/msg/Header")(stamp=time, frame_id=frame)

    def vector(self, x: float, y: float, z: float):
        return self._t("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))

    def quaternion(self, rec: np.void):
        x, y, z, w = rpy_to_quaternion(float(rec["roll"]), float(rec["pitch"]), float(rec["yaw"]))
        return self._t("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)

    def cloud(self, scan: np.ndarray, stamp_ns: int):
        fields = [self._t("sensor_msgs/msg/PointField")(name=n, offset=4 * i, datatype=_FLOAT32, count=1)
                  for i, n in enumerate(("x", "y", "z", "intensity"))]
        return self._t("sensor_msgs/msg/PointCloud2")(
            header=self.header(stamp_ns, "velodyne"), height=1, width=len(scan), fields=fields, is_bigendian=False,
            point_step=16, row_step=16 * len(scan), data=np.frombuffer(scan.astype(np.float32).tobytes(), dtype=np.uint8),
            is_dense=True)

    def fix(self, rec: np.void, stamp_ns: int):
        known = bool(np.isfinite(rec["posacc"]))
        status = self._t("sensor_msgs/msg/NavSatStatus")(status=0 if np.isfinite(rec["lat"]) else -1, service=1)
        covariance = np.zeros(9)
        covariance[[0, 4, 8]] = float(rec["posacc"]) ** 2 if known else 0.0
        return self._t("sensor_msgs/msg/NavSatFix")(
            header=self.header(stamp_ns, "gps"), status=status, latitude=float(rec["lat"]), longitude=float(rec["lon"]),
            altitude=float(rec["alt"]), position_covariance=covariance, position_covariance_type=2 if known else 0)

    def imu(self, rec: np.void, stamp_ns: int):
        zeros = np.zeros(9)
        return self._t("sensor_msgs/msg/Imu")(
            header=self.header(stamp_ns, "base_link"), orientation=self.quaternion(rec), orientation_covariance=zeros,
            angular_velocity=self.vector(rec["wf"], rec["wl"], rec["wu"]), angular_velocity_covariance=zeros,
            linear_acceleration=self.vector(rec["af"], rec["al"], rec["au"]), linear_acceleration_covariance=zeros)

    def odometry(self, rec: np.void, xy: tuple[float, float], stamp_ns: int):
        pose = self._t("geometry_msgs/msg/Pose")(
            position=self._t("geometry_msgs/msg/Point")(x=float(xy[0]), y=float(xy[1]), z=0.0), orientation=self.quaternion(rec))
        twist = self._t("geometry_msgs/msg/Twist")(linear=self.vector(rec["vf"], rec["vl"], rec["vu"]),
                                                   angular=self.vector(rec["wf"], rec["wl"], rec["wu"]))
        return self._t("nav_msgs/msg/Odometry")(
            header=self.header(stamp_ns, "odom"), child_frame_id="base_link",
            pose=self._t("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=np.zeros(36)),
            twist=self._t("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)))


def drive_to_bag(drive: str | os.PathLike, out: str | os.PathLike, topics: BagTopics = BagTopics(),
                 progress: bool = True) -> Path:
    """Write the drive at `drive` as a ROS 2 bag (MCAP) folder `out` (module docstring); its path.
    A bad frame (a scan or OXTS line the drive reader refuses) is left out and reported."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    drive = Drive(drive)
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; drive2bag writes a new bag folder")
    if not drive.has_oxts:
        raise DriveError(f"{drive.path} has no OXTS (oxts/data): nothing to write but scans without poses")
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    build = _Messages(typestore)
    oxts = drive.oxts
    times = drive.timestamps if drive.has_scans else drive.oxts_timestamps
    stamps = np.round(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64)
    good = np.flatnonzero(np.isfinite(oxts["lat"]) & np.isfinite(oxts["lon"]))
    if len(good) == 0:
        raise DriveError(f"{drive.path} has no OXTS record with a GPS fix")
    projection = LocalProjection(float(oxts["lat"][good[0]]), float(oxts["lon"][good[0]]))
    xs, ys = projection.to_xy(oxts["lat"], oxts["lon"])
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        def connect(topic: str | None, msgtype: str):
            return None if topic is None else writer.add_connection(topic, msgtype, typestore=typestore)

        conns = {"points": connect(topics.points if drive.has_scans else None, "sensor_msgs/msg/PointCloud2"),
                 "gps": connect(topics.gps, "sensor_msgs/msg/NavSatFix"), "imu": connect(topics.imu, "sensor_msgs/msg/Imu"),
                 "odometry": connect(topics.odometry, "nav_msgs/msg/Odometry")}

        def write(kind: str, msg, stamp: int) -> None:
            if conns[kind] is not None:
                writer.write(conns[kind], stamp, typestore.serialize_cdr(msg, conns[kind].msgtype))

        for i in tqdm(range(len(drive)), desc=f"drive2bag {drive.name}", unit="frame", disable=not progress):
            stamp, rec = int(stamps[i]), oxts[i]
            if drive.has_scans:
                try:
                    write("points", build.cloud(drive.scan(i), stamp), stamp)
                except DriveError as err:  # a bad scan: reported by the drive, left out of the bag
                    drive.report(err)
                    continue
            if i in drive.bad_frames:
                continue
            write("gps", build.fix(rec, stamp), stamp)
            write("imu", build.imu(rec, stamp), stamp)
            write("odometry", build.odometry(rec, (xs[i], ys[i]), stamp), stamp)
    return out


def _command(args: argparse.Namespace) -> int:
    try:
        out = drive_to_bag(args.drive, args.out, topics_of(args))
    except (DriveError, FileExistsError) as e:
        raise SystemExit(f"lidarnav drive2bag: error: {e}") from None
    print(f"wrote {out} (ROS 2, MCAP)")
    return 0


def add_drive2bag(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav drive2bag` sub-command."""
    p = sub.add_parser("drive2bag", help="write a drive as a ROS 2 bag (MCAP), the inverse of bag2drive")
    p.add_argument("drive", metavar="DRIVE", help="a drive folder (KITTI raw layout)")
    p.add_argument("--out", required=True, metavar="BAG", help="bag folder to create")
    add_topic_arguments(p)
    p.set_defaults(func=_command)
