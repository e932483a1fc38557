"""ROS 1 and ROS 2 bags -> the drive layout, so the rest of the pipeline has one input path.

Every sensor_msgs/PointCloud2 message on the points topic becomes one frame. The other topics
are interpolated linearly (held at the ends) to each scan's header time and written as the frame's OXTS record:

- sensor_msgs/NavSatFix: lat, lon, alt; posacc = sqrt of the larger horizontal covariance.
- nav_msgs/Odometry: roll, pitch, yaw from the pose orientation (the odometry frame is taken
  as ENU, so yaw is 0 east, counter-clockwise positive, as in OXTS); vf, vl, vu from the twist
  (child frame: x forward, y left, z up); vn, ve from those and yaw.
- sensor_msgs/Imu: ax, ay, az and af, al, au from linear_acceleration; wx, wy, wz and wf, wl, wu
  from angular_velocity (the IMU frame is taken as the vehicle frame, x forward, z up). Without
  an IMU topic the angular rates come from the odometry twist.

Fields no topic provides are NaN (velacc, navstat, numsats and the GPS modes always are). Scan
intensities are divided by `intensity_scale` so that they land in KITTI's [0, 1] reflectance
range (255 for Velodyne drivers that publish 0..255); non-finite points are dropped.

A message that cannot be read (it does not deserialize, or a point cloud whose layout does not
fit its data) is skipped and logged with the bag, the topic, its number on the topic and its
time; a skipped point cloud is no frame of the drive. It never stops a conversion.
"""

from __future__ import annotations

import argparse
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarnav.data.drive import OXTS_DTYPE, Drive, DriveWriter

log = logging.getLogger(__name__)

# PointField datatype codes -> numpy types
_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_INTENSITY_NAMES = ("intensity", "reflectance", "i")


@dataclass(frozen=True)
class BagTopics:
    """Topic names to read; None skips a sensor."""

    points: str = "/velodyne_points"
    imu: str | None = "/imu/data"
    gps: str | None = "/gps/fix"
    odometry: str | None = "/odom"


def _stamp_ns(msg: object, fallback: int) -> int:
    stamp = msg.header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns else fallback


def pointcloud2_to_array(msg: object, intensity_scale: float = 1.0) -> np.ndarray:
    """A sensor_msgs/PointCloud2 -> float32 [N, 4] x y z reflectance (0 where it has no intensity);
    ValueError when its fields or its layout do not fit its data."""
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in "xyz" if name not in fields]
    if missing:
        raise ValueError(f"PointCloud2 lacks fields {missing}; has {sorted(fields)}")
    intensity = next((fields[n] for n in _INTENSITY_NAMES if n in fields), None)
    order = ">" if msg.is_bigendian else "<"
    wanted = [fields[n] for n in "xyz"] + ([intensity] if intensity else [])
    unknown = {f.name: f.datatype for f in wanted if f.datatype not in _POINT_TYPES}
    if unknown:
        raise ValueError(f"PointCloud2 fields of unknown datatype {unknown}; known: {sorted(_POINT_TYPES)}")
    beyond = [f.name for f in wanted if f.offset + np.dtype(_POINT_TYPES[f.datatype]).itemsize > msg.point_step]
    if beyond or msg.width * msg.point_step > msg.row_step or len(msg.data) < msg.height * msg.row_step:
        raise ValueError(f"PointCloud2 layout does not fit its data: {msg.height} x {msg.width} points of "
                         f"{msg.point_step} bytes in rows of {msg.row_step}, {len(msg.data)} bytes"
                         + (f", fields {beyond} past the point" if beyond else ""))
    dtype = np.dtype(
        {
            "names": [f.name for f in wanted],
            "formats": [order + _POINT_TYPES[f.datatype] for f in wanted],
            "offsets": [f.offset for f in wanted],
            "itemsize": msg.point_step,
        }
    )
    data = np.asarray(msg.data, dtype=np.uint8)[: msg.height * msg.row_step]
    rows = np.frombuffer(data.reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step].tobytes(), dtype=dtype)
    out = np.zeros((len(rows), 4), dtype=np.float32)
    for col, f in enumerate(wanted):
        out[:, col] = rows[f.name]
    out[:, 3] /= intensity_scale
    return out[np.isfinite(out).all(axis=1)]


def _quat_to_rpy(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, ...]:
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _unreadable() -> tuple[type[Exception], ...]:
    """What reading one message may raise when it is malformed: the reader's and the serde's
    errors, and a message without the fields its type promises or with values that are no numbers."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.serde import SerdeError

    return AnyReaderError, SerdeError, AttributeError, TypeError, ValueError


def _skip(bag: Path, topic: str, number: int, t: int, reason: object) -> None:
    """Report a message that cannot be read (module docstring)."""
    log.warning("%s: skipping message %d on %s (bag time %d ns): %s", bag, number, topic, t, reason)


def rpy_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation yaw about z, then pitch about y, then roll about x (ZYX)."""
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (np.cos, np.sin))
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def _read_topic(reader: object, topic: str | None, fields: dict, bag: Path) -> dict[str, np.ndarray] | None:
    """Time series of one topic: {'t': ns, name: values} with `fields` name -> getter(msg);
    messages that cannot be read are skipped (`_skip`)."""
    if topic is None:
        return None
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        log.warning("bag has no topic %s; its OXTS fields stay NaN", topic)
        return None
    series: dict[str, list] = {"t": [], **{name: [] for name in fields}}
    for number, (conn, t, raw) in enumerate(reader.messages(connections=conns)):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            row = [_stamp_ns(msg, t)] + [float(get(msg)) for get in fields.values()]
        except _unreadable() as err:
            _skip(bag, topic, number, t, err)
            continue
        for name, value in zip(series, row):
            series[name].append(value)
    if not series["t"]:
        log.warning("topic %s has no messages; its OXTS fields stay NaN", topic)
        return None
    out = {k: np.asarray(v, dtype=np.int64 if k == "t" else np.float64) for k, v in series.items()}
    order = np.argsort(out["t"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def _interp(series: dict[str, np.ndarray] | None, name: str, t: np.ndarray, angle: bool = False) -> np.ndarray:
    """Linear interpolation, held at the ends; angles are stored unwrapped and wrapped here."""
    if series is None:
        return np.full(len(t), np.nan)
    # relative int64 nanoseconds: absolute ones lose precision in float64
    origin = series["t"][0]
    out = np.interp((t - origin).astype(np.float64), (series["t"] - origin).astype(np.float64), series[name])
    return (out + np.pi) % (2 * np.pi) - np.pi if angle else out


def bag_to_drive(
    bag: str | os.PathLike,
    out: str | os.PathLike,
    topics: BagTopics = BagTopics(),
    intensity_scale: float = 1.0,
) -> Drive:
    """Convert a ROS 1 (.bag) or ROS 2 (folder) bag to a drive at `out`; see the module docstring."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        gps = _read_topic(reader, topics.gps, {
            "lat": lambda m: m.latitude, "lon": lambda m: m.longitude, "alt": lambda m: m.altitude,
            "posacc": lambda m: np.sqrt(max(m.position_covariance[0], m.position_covariance[4])),
        }, bag)  # fmt: skip
        odom = _read_topic(reader, topics.odometry, {
            **{q: (lambda m, q=q: getattr(m.pose.pose.orientation, q)) for q in "xyzw"},
            "vf": lambda m: m.twist.twist.linear.x, "vl": lambda m: m.twist.twist.linear.y,
            "vu": lambda m: m.twist.twist.linear.z, "wx": lambda m: m.twist.twist.angular.x,
            "wy": lambda m: m.twist.twist.angular.y, "wz": lambda m: m.twist.twist.angular.z,
        }, bag)  # fmt: skip
        imu = _read_topic(reader, topics.imu, {
            **{f"a{a}": (lambda m, a=a: getattr(m.linear_acceleration, a)) for a in "xyz"},
            **{f"w{a}": (lambda m, a=a: getattr(m.angular_velocity, a)) for a in "xyz"},
        }, bag)  # fmt: skip
        if odom is not None:
            rpy = _quat_to_rpy(odom["x"], odom["y"], odom["z"], odom["w"])
            odom.update(zip(("roll", "pitch", "yaw"), (np.unwrap(a) for a in rpy)))

        conns = [c for c in reader.connections if c.topic == topics.points]
        if not conns:
            raise ValueError(f"{bag} has no point cloud topic {topics.points!r}; topics: {sorted(reader.topics)}")
        writer = DriveWriter(out)
        count = sum(c.msgcount for c in conns)
        skipped = 0
        messages = reader.messages(connections=conns)
        for number, (conn, t, raw) in enumerate(tqdm(messages, total=count, desc=f"convert {bag.name}", unit="scan")):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                stamp = _stamp_ns(msg, t)
                scan = pointcloud2_to_array(msg, intensity_scale)
            except _unreadable() as err:
                _skip(bag, topics.points, number, t, err)
                skipped += 1
                continue
            ts = np.array([stamp], dtype=np.int64)
            rec = np.full(1, np.nan, dtype=OXTS_DTYPE)
            for name in ("lat", "lon", "alt", "posacc"):
                rec[name] = _interp(gps, name, ts)
            for name in ("roll", "pitch", "yaw"):
                rec[name] = _interp(odom, name, ts, angle=True)
            for name in ("vf", "vl", "vu"):
                rec[name] = _interp(odom, name, ts)
            yaw = rec["yaw"]
            rec["ve"] = rec["vf"] * np.cos(yaw) - rec["vl"] * np.sin(yaw)
            rec["vn"] = rec["vf"] * np.sin(yaw) + rec["vl"] * np.cos(yaw)
            for axis, vehicle in zip("xyz", "flu"):
                rec[f"a{axis}"] = rec[f"a{vehicle}"] = _interp(imu, f"a{axis}", ts)
                rec[f"w{axis}"] = rec[f"w{vehicle}"] = _interp(imu if imu is not None else odom, f"w{axis}", ts)
            writer.write_frame(scan, rec[0], stamp * 1e-9)
    if skipped:
        log.warning("%s: %d of %d point clouds skipped (unreadable); %d frames written",
                    bag, skipped, count, len(writer))
    return Drive(out)


def _bag_command(args: argparse.Namespace) -> int:
    drive = bag_to_drive(args.bag, args.out, topics_of(args), args.intensity_scale)
    print(f"{len(drive)} frames written to {drive.path}")
    if args.osm:
        from lidarnav.data.mapmatch import complete_drive

        try:
            print(complete_drive(drive, args.osm))
        except (ValueError, OSError) as e:  # MapMatchError and DriveError are ValueErrors
            raise SystemExit(f"lidarnav bag2drive: error: {e}") from None
    return 0


def add_topic_arguments(p: argparse.ArgumentParser) -> None:
    """The topic options of bag2drive and drive2bag (`topics_of` reads them back)."""
    defaults = BagTopics()
    p.add_argument("--points", default=defaults.points, help="sensor_msgs/PointCloud2 topic (default %(default)s)")
    p.add_argument("--imu", default=defaults.imu, help="sensor_msgs/Imu topic, '' for none (default %(default)s)")
    p.add_argument("--gps", default=defaults.gps, help="sensor_msgs/NavSatFix topic, '' for none (default %(default)s)")
    p.add_argument("--odometry", default=defaults.odometry, help="nav_msgs/Odometry topic, '' for none (default %(default)s)")


def topics_of(args: argparse.Namespace) -> BagTopics:
    """The BagTopics of parsed `add_topic_arguments` options ('' for none)."""
    return BagTopics(points=args.points, imu=args.imu or None, gps=args.gps or None, odometry=args.odometry or None)


def add_bag(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav bag2drive` sub-command."""
    p = sub.add_parser("bag2drive", help="convert a ROS 1 or ROS 2 bag to a drive (KITTI raw layout)")
    p.add_argument("bag", help="a ROS 1 .bag file or a ROS 2 bag folder")
    p.add_argument("--out", required=True, metavar="DRIVE", help="drive folder to create")
    add_topic_arguments(p)
    p.add_argument("--intensity-scale", type=float, default=1.0, help="divide intensities by this (255 for 0..255 drivers)")
    p.add_argument("--osm", metavar="EXTRACT",
                   help="an OSM extract (.osm, .osm.gz, .osm.bz2, .osm.pbf) to give the drive a map.osm (the "
                        "extract cut to its GPS track) and a route.json (the track map-matched to its roads), "
                        "with a report")
    p.set_defaults(func=_bag_command)
