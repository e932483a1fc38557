"""Maps and routes for real drives: a simulated drive in a real town, its map.osm and route.json
removed, is map-matched against the town's whole OSM extract, and the matched route is checked
against the route the simulator drove (an independent reference: it was planned on the road
graph before any GPS was logged). A drive whose GPS lies elsewhere is refused."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("leuvenmapmatching")
pytest.importorskip("osmium")
pytest.importorskip("open3d")

from lidarnav.cli import main  # noqa: E402
from lidarnav.data.drive import Drive  # noqa: E402
from lidarnav.data.mapmatch import JUMP, NO_FIX, MapMatchError, Unmatched, complete_drive  # noqa: E402
from lidarnav.data.osm import LocalProjection  # noqa: E402
from lidarnav.data.routemap import ROUTE_CHANNEL, arc_lengths, match_to_route, point_at  # noqa: E402
from lidarnav.sim import splits  # noqa: E402
from lidarnav.sim.lidar import HDL64E_ELEVATIONS_DEG, LidarConfig  # noqa: E402
from lidarnav.sim.simulate import simulate_drive  # noqa: E402

KITTI = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw_2011_09_26"
         / "2011_09_26_drive_0001_sync")
# A correct match follows the same OSM centre lines as the simulator's route, so it lies on it (to
# the centimetre that map.osm stores); the road beside it is a lane (3 m) or more away. 2 m tells
# the two apart with room for either route's vertices being rounded.
TOLERANCE_M = 2.0
GPS_SIGMA_M = 5.0  # the raised GPS error (m per axis; the simulator's default is 3)


def _krems() -> Path:
    for name in ("krems.osm.pbf", "krems.osm.gz"):
        if (splits.osm_dir() / name).is_file():
            return splits.osm_dir() / name
    pytest.skip(f"the real extract krems.osm.pbf is not in {splits.osm_dir()} (set {splits.OSM_DIR_ENV})")


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A 300 m drive through Krems (seed 3 turns at junctions), with a sparse LiDAR to keep it quick:
    the folder and the metres driven."""
    extract = _krems()
    out = tmp_path_factory.mktemp("mapmatch") / "krems-drive"
    lidar = LidarConfig(elevations_deg=tuple(HDL64E_ELEVATIONS_DEG[::4].tolist()), azimuth_steps=500)
    summary = simulate_drive("krems", out, km=0.3, seed=3, lidar_config=lidar, gps_sigma=GPS_SIGMA_M, progress=False)
    assert summary.distance_m > 250
    return out, summary.distance_m, extract


@pytest.fixture(scope="module")
def matched(simulated, tmp_path_factory):
    """The drive without its map.osm and route.json, matched against the whole Krems extract:
    the folder, the report and the simulator's route (lat/lon)."""
    source, _, extract = simulated
    out = tmp_path_factory.mktemp("matched") / "krems-real"
    shutil.copytree(source, out)
    true_route = Drive(out).route
    (out / "map.osm").unlink()
    (out / "route.json").unlink()
    return out, complete_drive(out, extract, progress=False), true_route


def _sample(line: np.ndarray, start: float, end: float) -> np.ndarray:
    arc = arc_lengths(line)
    return point_at(line, arc, np.arange(start, min(end, arc[-1]), 1.0))


def _distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    d = b - a
    t = np.clip(((points[:, None] - a) * d).sum(2) / np.maximum((d * d).sum(1), 1e-12), 0, 1)
    return np.linalg.norm(a + t[..., None] * d - points[:, None], axis=2).min(1)


def test_the_matched_route_is_the_route_driven(simulated, matched):
    _, driven_m, _ = simulated
    drive_path, report, true_latlon = matched
    drive = Drive(drive_path)
    assert report.written == ("map.osm", "route.json") and report.kept == ()
    assert report.share >= 0.95, str(report)
    proj = LocalProjection(*true_latlon[0])
    true = np.stack(proj.to_xy(*true_latlon.T), 1)
    got = np.stack(proj.to_xy(*drive.route.T), 1)
    # the simulator's route, from the start over the metres the car drove, lies on the matched route
    off = _distance(_sample(true, 0.0, driven_m), got)
    assert (off <= TOLERANCE_M).mean() >= 0.95, f"{(off <= TOLERANCE_M).mean():.1%} of the driven route matched"
    # and the matched route, from the first fix to the last, lies on the simulator's
    fixes = np.stack(proj.to_xy(drive.oxts["lat"], drive.oxts["lon"]), 1)
    along = match_to_route(fixes, got)
    back = _distance(_sample(got, along[0], along[-1]), true)
    assert (back <= TOLERANCE_M).mean() >= 0.95, f"{(back <= TOLERANCE_M).mean():.1%} of the matched route driven"
    assert report.gps_to_route_m < 3 * GPS_SIGMA_M


def test_a_matched_drive_prepares_into_a_cache_with_route_maps(matched, tmp_path):
    drive, _, _ = matched
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        args = ["prepare", str(drive), "--osm", str(_krems()), "--out", str(tmp_path / "cache"), "--no-localise"]
        assert main(args) == 0
    assert "keeps its map.osm and route.json" in out.getvalue()
    shards = sorted((tmp_path / "cache" / "shards").iterdir())
    assert shards and all((s / "map.npy").is_file() for s in shards)
    maps = np.concatenate([np.load(s / "map.npy") for s in shards])
    assert (maps[:, ROUTE_CHANNEL].reshape(len(maps), -1).max(1) > 0).mean() >= 0.95  # the route shows


def _oxts_copy(source: Path, target: Path, edit) -> Path:
    """A drive of `source`'s OXTS alone, each record's values passed through `edit(frame, values)`."""
    (target / "oxts" / "data").mkdir(parents=True)
    shutil.copy(source / "oxts" / "timestamps.txt", target / "oxts" / "timestamps.txt")
    for path in sorted((source / "oxts" / "data").glob("*.txt")):
        values = [float(v) for v in path.read_text().split()]
        (target / "oxts" / "data" / path.name).write_text(" ".join(map(repr, edit(int(path.stem), values))) + "\n")
    return target


def test_a_gps_jump_and_frames_without_a_fix_are_reported_and_the_rest_matched(simulated, matched, tmp_path):
    source, driven_m, extract = simulated
    _, _, true_latlon = matched

    def spoil(frame, values):
        if 150 <= frame < 170:  # the fixes jump 110 m east, onto other roads, for 2 s
            return [values[0], values[1] + 0.0015] + values[2:]
        return [float("nan")] * 2 + values[2:] if 300 <= frame < 310 else values

    drive = _oxts_copy(source, tmp_path / "spoilt", spoil)
    report = complete_drive(drive, extract, progress=False)
    assert report.unmatched == (Unmatched(150, 169, JUMP), Unmatched(300, 309, NO_FIX)), str(report)
    proj = LocalProjection(*true_latlon[0])
    off = _distance(_sample(np.stack(proj.to_xy(*true_latlon.T), 1), 0.0, driven_m),
                    np.stack(proj.to_xy(*Drive(drive).route.T), 1))
    assert (off <= TOLERANCE_M).mean() >= 0.95  # the route is the one driven all the same


def test_a_drive_whose_gps_is_elsewhere_is_refused(simulated, tmp_path):
    source, _, extract = simulated
    drive = _oxts_copy(source, tmp_path / "shifted", lambda frame, values: [values[0] + 1.0] + values[1:])
    with pytest.raises(MapMatchError, match="GPS does not fall on the extract") as err:
        complete_drive(drive, extract, progress=False)
    assert "shifted" in str(err.value) and str(extract) in str(err.value)
    assert sorted(p.name for p in drive.iterdir()) == ["oxts"]  # nothing written, nothing left behind
    with pytest.raises(SystemExit, match="GPS does not fall on the extract"):
        main(["prepare", str(drive), "--osm", str(extract), "--out", str(tmp_path / "cache")])


def test_real_kitti_gps_in_karlsruhe_is_not_on_the_krems_extract():
    if not (KITTI / "oxts" / "data").is_dir():
        pytest.skip(f"the KITTI raw drive {KITTI.name} is not in ../shared/data")
    with pytest.raises(MapMatchError, match=f"drive {KITTI.name}: its GPS does not fall on the extract"):
        complete_drive(KITTI, _krems(), progress=False)

