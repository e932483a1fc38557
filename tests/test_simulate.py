import hashlib

import numpy as np
import pytest

pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")

from lidarnav.data.drive import OXTS_FIELDS, Drive  # noqa: E402
from lidarnav.data.labels import LabelConfig, lookahead_labels  # noqa: E402
from lidarnav.data.osm import read_osm  # noqa: E402
from lidarnav.sim.expert import DriverParams  # noqa: E402
from lidarnav.sim.lidar import LidarConfig  # noqa: E402
from lidarnav.sim.simulate import simulate_drive  # noqa: E402
from lidarnav.sim.town import TownSpec, write_town  # noqa: E402

SPARSE = LidarConfig(azimuth_steps=120)  # a thin scan keeps the test quick


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.suffix != ".png":
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_simulated_drive_reads_back_with_every_part(tmp_path):
    s = simulate_drive(3, tmp_path / "drive", km=0.06, seed=1, lidar_config=SPARSE, progress=False)
    drive = Drive(tmp_path / "drive")
    assert len(drive) == s.frames > 20 and s.distance_m >= 60.0
    oxts = drive.oxts
    assert oxts.dtype.names == OXTS_FIELDS and np.isfinite(oxts.view((np.float64, 30))).all()
    assert np.allclose(np.diff(drive.timestamps), 0.1)
    scan = drive.scan(len(drive) // 2)
    assert scan.shape[1] == 4 and len(scan) > 1000
    # the ground lies about the mounting height below the sensor
    assert np.median(scan[:, 2][np.linalg.norm(scan[:, :2], axis=1) < 8]) == pytest.approx(-1.73, abs=0.3)
    labels = drive.maneuvers
    assert len(labels) == len(drive) and labels[0] == "junk"  # starts from rest
    net = read_osm(drive.map_path)
    assert len(net.roads) > 10
    # the route waypoints project onto the town, and the logged fixes stay within the GPS error
    rx, ry = net.projection.to_xy(*drive.route.T)
    gx, gy = net.projection.to_xy(oxts["lat"], oxts["lon"])
    near = np.hypot(gx[:, None] - rx[None], gy[:, None] - ry[None]).min(1)
    assert near.max() < 35.0
    assert (tmp_path / "drive" / "town.png").stat().st_size > 10_000
    lab = lookahead_labels(drive.timestamps, oxts["wz"], oxts["vf"], LabelConfig(k=5))
    assert len(lab.frames) > 0 and np.abs(lab.y).max() < 0.25


def test_cruise_speed_sets_the_logged_speed(tmp_path):
    fast = simulate_drive(3, tmp_path / "fast", km=0.06, seed=2, lidar_config=SPARSE, progress=False)
    slow = simulate_drive(3, tmp_path / "slow", km=0.06, seed=2, lidar_config=SPARSE, progress=False,
                          driver_params=DriverParams(cruise_speed=5.0))
    v_fast, v_slow = Drive(fast.out).oxts["vf"], Drive(slow.out).oxts["vf"]
    assert v_slow.max() < 5.2 < 9.5 < v_fast.max()  # both start from rest
    assert slow.frames > 1.3 * fast.frames


def test_same_seed_same_bits_and_cli(tmp_path):
    a = simulate_drive(3, tmp_path / "a", km=0.02, seed=2, lidar_config=SPARSE, progress=False)
    b = simulate_drive(3, tmp_path / "b", km=0.02, seed=2, lidar_config=SPARSE, progress=False)
    assert a.frames == b.frames and _digest(a.out) == _digest(b.out)
    # the GPS error is its own noise stream: another sigma moves the fixes and nothing else
    exact = simulate_drive(3, tmp_path / "exact", km=0.02, seed=2, lidar_config=SPARSE, gps_sigma=0.0, progress=False)
    ox_a, ox_e = Drive(a.out).oxts, Drive(exact.out).oxts
    net = read_osm(Drive(a.out).map_path)
    moved = np.hypot(*(np.subtract(net.projection.to_xy(ox_a["lat"], ox_a["lon"]),
                                   net.projection.to_xy(ox_e["lat"], ox_e["lon"]))))
    assert np.median(moved) > 0.5 and np.array_equal(ox_a["wz"], ox_e["wz"])
    assert np.array_equal(Drive(a.out).scan(5), Drive(exact.out).scan(5))
    with pytest.raises(ValueError):
        simulate_drive(3, tmp_path / "c", km=0.0)
    with pytest.raises(ValueError, match="cruise speed"):
        simulate_drive(3, tmp_path / "c", km=0.1, driver_params=DriverParams(cruise_speed=0.0))
    with pytest.raises(FileNotFoundError):
        simulate_drive("missing.osm", tmp_path / "d", km=0.1)


def test_seek_turns_reaches_the_route_planner(tmp_path):
    # no town corner turns by 179 deg: the planner refuses, so the option got through
    with pytest.raises(ValueError, match="no corner"):
        simulate_drive(3, tmp_path / "sharp", km=0.05, seed=2, lidar_config=SPARSE, seek_turn_deg=179.0, progress=False)
    with pytest.raises(ValueError, match="no left corner"):
        simulate_drive(3, tmp_path / "sharp", km=0.05, seed=2, lidar_config=SPARSE, seek_turn_deg=179.0,
                       seek_side="left", progress=False)


def test_town_spec_makes_the_procedural_town(tmp_path):
    diagonals = TownSpec(diagonal_prob=0.6)
    s = simulate_drive(3, tmp_path / "drive", km=0.01, seed=1, lidar_config=SPARSE, town_spec=diagonals, progress=False)
    logged = Drive(s.out).map_path.read_bytes()
    assert logged == write_town(tmp_path / "spec.osm", 3, "train", diagonals).read_bytes()
    plain = read_osm(write_town(tmp_path / "plain.osm", 3, "train"))
    assert len(read_osm(Drive(s.out).map_path).roads) > len(plain.roads)  # the diagonal streets
    with pytest.raises(ValueError, match="shares"):
        TownSpec(diagonal_prob=1.5)
