import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
import torch
from torch import nn

from lidarnav.cli import main as lidarnav_main
from lidarnav.data.labels import LabelConfig
from lidarnav.data.osm import LocalProjection, OsmNode, OsmWay, write_osm
from lidarnav.data.prepare import PrepareConfig
from lidarnav.data.routemap import MapConfig, RouteMapper
from lidarnav.car import CarLimits
from lidarnav.deploy import GpsFix, Odometry, Runtime
from lidarnav.deploy.runtime import PREDICT_S, REANCHOR_READINGS
from lidarnav.models import Policy, PolicyConfig, nig_from_raw
from lidarnav.models.average import average_checkpoints
from lidarnav.models.checkpoint import policy_record, read_checkpoint, save_checkpoint
from lidarnav.sim.faults import ODOMETRY_FAULT_KINDS, OdometryFaultConfig, OdometryFaultInjector
from lidarnav.sim.vehicle import VehicleParams
from lidarnav.sparse import global_avg_pool

K = 4
PREP = PrepareConfig(labels=LabelConfig(k=K))
MAP_CELLS = 4  # StandIn reads the map at 4 x 4 cells a channel


class StandIn(nn.Module):
    """A tiny hybrid policy for wiring tests: pooled voxel features -> K controls and NIG.

    The controls are `steer` tanh(.): within the car's curvature limit (0.2 1/m) by default, so
    that the command is the fused control; a larger `steer` commands beyond it."""

    def __init__(self, uses_map: bool = False, steer: float = 0.15):
        super().__init__()
        torch.manual_seed(0)
        self.lin = nn.Linear(4, 5 * K)
        self.map_lin = nn.Linear(2 * MAP_CELLS ** 2, 5 * K)  # the map's channels pooled to a coarse grid
        self.uses_map = uses_map
        self.steer = steer
        self.seen = []  # (voxels, route map) per call

    def forward(self, lidar, route_map=None):
        self.seen.append((lidar.feats.shape[0], route_map))
        out = self.lin(global_avg_pool(lidar))
        if route_map is not None:
            out = out + self.map_lin(nn.functional.adaptive_avg_pool2d(route_map, MAP_CELLS).flatten(1))
        return self.steer * torch.tanh(out[:, :K]), nig_from_raw(out[:, K:].reshape(-1, K, 4))


def _scan(rng, n=3000):
    xyz = rng.uniform(-30, 30, (n, 3)) * np.array([1, 1, 0.1])
    return np.column_stack([xyz, rng.uniform(0, 1, n)]).astype(np.float32)


def test_fused_control_is_the_inverse_variance_mean_over_distance_bins():
    rng = np.random.default_rng(0)
    rt = Runtime(StandIn(), fusion="evidential", prepare=PREP)
    history = []
    for i in range(8):  # 10 m/s at 10 Hz: one lookahead bin (1 m) per frame
        u = rt.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.0))
        info = rt.last
        assert math.isfinite(u) and info.d == pytest.approx(i, abs=0.05)
        history.append((info.prediction, info.variance))
        xs = [history[i - k][0][k] for k in range(K) if i - k >= 0]
        lam = [1 / history[i - k][1][k] for k in range(K) if i - k >= 0]
        assert info.n == min(i + 1, K)
        assert u == pytest.approx(np.dot(lam, xs) / np.sum(lam), rel=1e-9)
        ages = [k for k in range(K) if i - k >= 0]  # metres back, one bin a frame
        assert info.fusion_age_m == pytest.approx(np.dot(lam, ages) / np.sum(lam), rel=1e-9)
        assert info.latency_s > 0


def test_uniform_and_none_modes():
    rng = np.random.default_rng(1)
    scans = [_scan(rng) for _ in range(5)]
    out = {}
    for mode in ("none", "uniform"):
        rt = Runtime(StandIn(), fusion=mode, prepare=PREP)
        preds = []
        for i, s in enumerate(scans):
            u = rt.step(s, Odometry(0.1 * i, 10.0, 0.0))
            preds.append(rt.last.prediction)
        out[mode] = (u, preds)
    u, preds = out["none"]
    assert u == pytest.approx(preds[-1][0])
    u, preds = out["uniform"]
    assert u == pytest.approx(np.mean([preds[4 - k][k] for k in range(K)]))


def test_lead_commands_the_prediction_for_where_the_car_will_be():
    rng = np.random.default_rng(2)
    scan = _scan(rng)
    rt = Runtime(StandIn(), fusion="none", prepare=PREP, lead_s=0.2)
    assert rt.step(scan, Odometry(0.0, 10.0, 0.0)) == pytest.approx(rt.last.prediction[2])  # 2 m on
    capped = Runtime(StandIn(), fusion="none", prepare=PREP, lead_s=5.0)
    assert capped.step(scan, Odometry(0.0, 10.0, 0.0)) == pytest.approx(capped.last.prediction[K - 1])
    with pytest.raises(ValueError, match="lead_s"):
        Runtime(StandIn(), prepare=PREP, lead_s=-0.1)


def test_blackout_and_reset():
    rng = np.random.default_rng(2)
    rt = Runtime(StandIn(), prepare=PREP)
    for i in range(5):
        rt.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.01))
    u = rt.step(np.zeros((0, 4), np.float32), Odometry(0.5, 10.0, 0.01))  # blackout
    assert math.isfinite(u) and rt.last.voxels == 0 and rt.last.n == K
    near = np.array([[1.0, 0.5, -0.3, 0.2]], np.float32)  # only points within 3 m
    assert math.isfinite(rt.step(near, Odometry(0.6, 10.0, 0.01))) and rt.last.voxels == 0
    rt.reset()
    u = rt.step(_scan(rng), Odometry(5.0, 10.0, 0.0))
    assert math.isfinite(u) and rt.last.n == 1 and rt.last.d == 0.0


def test_repeated_scan_gets_no_weight_when_asked():
    rng = np.random.default_rng(4)
    scans = [_scan(rng) for _ in range(3)]
    frames = scans + [scans[-1].copy(), scans[-1]]  # a stalled driver re-sends its last scan twice
    runs = {}
    for skip in (False, True):
        rt = Runtime(StandIn(), prepare=PREP, skip_repeated=skip)
        runs[skip] = [(rt.step(s, Odometry(0.1 * i, 10.0, 0.0)), rt.last) for i, s in enumerate(frames)]
    assert [info.repeated for _, info in runs[True]] == [False, False, False, True, True]
    assert not any(info.repeated for _, info in runs[False])
    for (u_plain, a), (u_skip, b) in zip(runs[False][:3], runs[True][:3]):
        assert u_plain == u_skip
    # the repeats' predictions are the same as the original's, but only the plain runtime
    # counts them as evidence: with skipping, frame 3 fuses frames 0..2's predictions for it
    history = [info for _, info in runs[True]]
    xs = [history[3 - k].prediction[k] for k in range(1, K)]
    lam = [1 / history[3 - k].variance[k] for k in range(1, K)]
    assert runs[True][3][0] == pytest.approx(np.dot(lam, xs) / np.sum(lam), rel=1e-9)
    assert runs[True][3][0] != pytest.approx(runs[False][3][0], rel=1e-6)
    # an empty scan is a blackout, whose variance speaks for itself: never a repeat
    rt = Runtime(StandIn(), prepare=PREP, skip_repeated=True)
    for i in range(2):
        rt.step(np.zeros((0, 4), np.float32), Odometry(0.1 * i, 10.0, 0.0))
        assert not rt.last.repeated


def test_scan_prepared_as_for_training():
    rng = np.random.default_rng(3)
    scan = _scan(rng, 5000)
    scan[::50, 0] = np.nan
    policy = StandIn()
    Runtime(policy, prepare=PREP).step(scan, Odometry(0.0, 5.0, 0.0))
    ok = np.isfinite(scan).all(1) & (np.linalg.norm(scan[:, :3], axis=1) >= 3.0)
    expected = len(np.unique(np.floor(scan[ok, :3] / 0.2).astype(np.int64), axis=0))
    assert policy.seen[-1][0] == expected


def _straight_route(tmp_path):
    proj = LocalProjection(48.2, 16.37)
    xs = np.arange(-200.0, 201.0, 10.0)
    lat, lon = proj.to_latlon(xs, np.zeros_like(xs))
    nodes = [OsmNode(i + 1, float(a), float(o)) for i, (a, o) in enumerate(zip(lat, lon))]
    ways = [OsmWay(1, [n.id for n in nodes], {"highway": "residential", "width": "7"})]
    la, lo = proj.to_latlon(np.array([-250.0, 250.0]), np.array([-250.0, 250.0]))
    osm = write_osm(tmp_path / "map.osm", nodes, ways, (float(la[0]), float(lo[0]), float(la[1]), float(lo[1])))
    return RouteMapper(osm, np.stack([lat, lon], 1)), proj


@pytest.fixture(scope="module")
def straight_route(tmp_path_factory):
    return _straight_route(tmp_path_factory.mktemp("route"))


def test_route_map_follows_the_gps_fix(tmp_path):
    route, proj = _straight_route(tmp_path)
    policy = StandIn(uses_map=True)
    rt = Runtime(policy, prepare=PREP, localise=False)
    rng = np.random.default_rng(4)
    for i in range(3):
        lat, lon = proj.to_latlon(np.array(10.0 * i), np.array(0.0))
        rt.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.0), GpsFix(float(lat), float(lon), 0.0), route)
    image = policy.seen[-1][1][0, 1].numpy()  # route channel, heading east along the route
    assert rt.last.progress == pytest.approx(220.0, abs=0.5)  # 200 m of route behind x = 0, then 20 m
    assert image.shape == (64, 64) and image.max() == 1.0
    assert image[:20, 31:33].mean() == 1.0  # the route runs straight ahead
    assert image[-8:].max() == 0.0  # drawn from 20 m behind the car only (the map covers 40 m back)
    blind = StandIn(uses_map=True)
    Runtime(blind, prepare=PREP, show_route=False).step(
        _scan(rng), Odometry(0.0, 10.0, 0.0), GpsFix(float(lat), float(lon), 0.0), route)
    roads, no_route = blind.seen[-1][1][0].numpy()
    assert no_route.max() == 0.0 and roads.max() == 1.0  # roads drawn, the route left out
    assert np.array_equal(roads, policy.seen[-1][1][0, 0].numpy())
    thin = StandIn(uses_map=True)  # trained on maps of another size and stroke: drawn as its cache was
    cache_map = MapConfig(size=32, extent=40.0, route_width=1.0)
    Runtime(thin, prepare=replace(PREP, map=cache_map), localise=False).step(
        _scan(rng), Odometry(0.0, 10.0, 0.0), GpsFix(float(lat), float(lon), 0.0), route)
    ahead = thin.seen[-1][1][0, 1, :12].numpy()
    assert ahead.shape == (12, 32) and (ahead.sum(axis=1) == 1.0).all()  # one pixel wide, against three
    assert (image[:20].sum(axis=1) == 3.0).all()
    rt.step(_scan(rng), Odometry(0.3, 10.0, 0.0), None, route)  # GPS lost: a black map
    assert policy.seen[-1][1].max() == 0.0
    with pytest.raises(ValueError, match="route"):
        rt.step(_scan(rng), Odometry(0.4, 10.0, 0.0), None, None)


def test_route_points_given_to_a_policy_that_reads_them(tmp_path):
    route, proj = _straight_route(tmp_path)
    torch.manual_seed(0)
    policy = Policy(PolicyConfig(k=K, hidden=(32,), route_points=6))
    seen = []
    policy.route_encoder.register_forward_hook(lambda module, args, out: seen.append(args[0]))
    prepare = replace(PREP, map=MapConfig(route_points=6, route_step=3.0))
    rt = Runtime(policy, prepare=prepare, localise=False)
    lat, lon = proj.to_latlon(np.array(10.0), np.array(0.5))  # 0.5 m left of the route, heading east along it
    gps = GpsFix(float(lat), float(lon), 0.0)
    assert math.isfinite(rt.step(_scan(np.random.default_rng(6)), Odometry(0.0, 10.0, 0.0), gps, route))
    np.testing.assert_allclose(seen[-1][0].numpy(), [[3.0 * i, -0.5] for i in range(6)], atol=0.01)
    Runtime(policy, prepare=prepare, localise=False, show_route=False).step(
        _scan(np.random.default_rng(6)), Odometry(0.0, 10.0, 0.0), gps, route)
    assert not seen[-1].any()  # no route shown: no points either, as in training's route dropout
    with pytest.raises(ValueError, match="route points"):
        Runtime(policy, prepare=PREP)


def test_mismatched_lookaheads_are_refused_at_construction():
    with pytest.raises(ValueError, match="lookaheads"):
        Runtime(Policy(PolicyConfig(map=False, k=10)), prepare=PREP)


def _twins(n_good=4):
    """Two runtimes that saw the same good frames."""
    rng = np.random.default_rng(5)
    scans = [_scan(rng) for _ in range(n_good + 1)]
    pair = [Runtime(StandIn(), prepare=PREP, lead_s=0.3) for _ in range(2)]
    for rt in pair:
        for i, scan in enumerate(scans[:-1]):
            rt.step(scan, Odometry(0.1 * i, 10.0, 0.01))
    return pair, scans[-1], 0.1 * n_good


def test_corrupt_returns_are_dropped_and_counted():
    (faulty, clean), scan, t = _twins()
    bad = np.vstack([scan, [[1e6, 0.0, 0.0, 0.5], [np.nan, 1.0, 1.0, 0.5], [np.inf, 0.0, 0.0, 0.1],
                            [0.0, 0.0, 3e38, 0.2]]]).astype(np.float32)
    u = faulty.step(bad, Odometry(t, 10.0, 0.01))
    assert u == clean.step(scan, Odometry(t, 10.0, 0.01))
    assert faulty.last.points_dropped == 4 and "4 return(s)" in faulty.last.degraded[0]
    assert clean.last.degraded == () and clean.last.points_dropped == 0


def test_a_scan_of_the_wrong_shape_or_type_is_a_frame_without_lidar():
    for bad in (np.zeros((10, 3), np.float32), np.zeros(7), "not a scan", [[1.0, 2.0], [3.0]]):
        (faulty, clean), _, t = _twins()
        u = faulty.step(bad, Odometry(t, 10.0, 0.01))
        assert u == clean.step(np.zeros((0, 4), np.float32), Odometry(t, 10.0, 0.01))
        assert faulty.last.voxels == 0 and "no LiDAR this frame" in faulty.last.degraded[0]
    (faulty, clean), scan, t = _twins()  # float64 is converted, not refused
    assert faulty.step(scan.astype(np.float64), Odometry(t, 10.0, 0.01)) == clean.step(scan, Odometry(t, 10.0, 0.01))
    assert faulty.last.degraded == ()


def test_missing_or_bad_odometry_gives_a_finite_command_and_says_why():
    rng = np.random.default_rng(6)
    (faulty, _), scan, t = _twins()
    d = faulty.last.d
    for odometry, said in ((Odometry(t, None, None), "speed not measured"), (Odometry(t + 0.1, math.nan, 0.01), "speed not finite"),
                           (Odometry(t + 0.2, 10.0, math.inf), "yaw_rate not finite")):
        assert math.isfinite(faulty.step(_scan(rng), odometry)) and said in " ".join(faulty.last.degraded)
    assert faulty.last.d > d  # predicted on from the last good speed
    d = faulty.last.d
    for stamp in (t + 0.2, t - 5.0, math.nan):  # a repeated, a backward and a missing time
        assert math.isfinite(faulty.step(_scan(rng), Odometry(stamp, 10.0, 0.01)))
        assert "does not advance" in faulty.last.degraded[-1] and faulty.last.d == d
    faulty.step(_scan(rng), Odometry(t + 0.3, 10.0, 0.01))
    assert faulty.last.degraded == () and faulty.last.d == pytest.approx(d + 1.0, abs=0.05)


def test_real_policy_and_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = Policy(PolicyConfig(map=False, k=K, hidden=(32,)))
    path = tmp_path / "policy.pt"
    save_checkpoint(policy_record(policy, prepare_config=PREP.to_json()), path)
    scan = _scan(np.random.default_rng(5))
    a = Runtime(policy, prepare=PREP).step(scan, Odometry(0.0, 8.0, 0.0))
    loaded = Runtime(path)
    assert loaded.prepare == PREP
    b = loaded.step(scan, Odometry(0.0, 8.0, 0.0))
    assert math.isfinite(a) and a == pytest.approx(b, rel=1e-6)
    assert math.isfinite(loaded.step(np.zeros((0, 4), np.float32), Odometry(0.1, 8.0, 0.0)))
    torch.save({"weights": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="checkpoint"):
        Runtime(tmp_path / "bad.pt")


def test_averaged_checkpoint_holds_the_mean_weights_and_deploys(tmp_path):
    paths, states = [], []
    for seed in (0, 1):
        torch.manual_seed(seed)
        policy = Policy(PolicyConfig(map=False, k=K, hidden=(32,)))
        for bn in (m for m in policy.modules() if isinstance(m, nn.BatchNorm1d)):  # as training leaves them
            nn.init.normal_(bn.weight, 1.0, 0.1)
            nn.init.normal_(bn.bias)
            bn.running_mean.normal_()
            bn.running_var.uniform_(0.5, 2.0)
            bn.num_batches_tracked.fill_(10 + seed)
        paths.append(save_checkpoint(policy_record(policy, prepare_config=PREP.to_json()), tmp_path / f"p{seed}.pt"))
        states.append({k: v.clone() for k, v in policy.state_dict().items()})
    assert lidarnav_main(["average", *map(str, paths), "--out", str(tmp_path / "mean.pt")]) == 0
    mean = read_checkpoint(tmp_path / "mean.pt")
    for key, value in mean["state_dict"].items():
        a, b = states[0][key], states[1][key]
        expected = (a + b) / 2 if value.is_floating_point() else b
        assert torch.equal(value, expected), key
    assert all(not torch.equal(states[0][k], states[1][k]) for k in states[0])  # every entry is put to the test
    assert [a["path"] for a in mean["averaged_from"]] == [str(p) for p in paths]
    scan = _scan(np.random.default_rng(5))
    assert math.isfinite(Runtime(tmp_path / "mean.pt").step(scan, Odometry(0.0, 8.0, 0.0)))
    same = average_checkpoints([paths[0], paths[0]])["state_dict"]  # a policy averaged with itself is itself
    assert all(torch.allclose(v.float(), states[0][k].float()) for k, v in same.items())
    torch.manual_seed(0)
    other = save_checkpoint(policy_record(Policy(PolicyConfig(map=False, k=K, hidden=(16,))),
                                          prepare_config=PREP.to_json()), tmp_path / "other.pt")
    with pytest.raises(ValueError, match="another policy_config"):
        average_checkpoints([paths[0], other])
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints([paths[0]])


def test_map_is_placed_by_the_localiser_which_a_reset_keeps(tmp_path):
    route, proj = _straight_route(tmp_path)
    policy = StandIn(uses_map=True)
    rt = Runtime(policy, prepare=PREP)  # PrepareConfig's default: maps placed by the LiDAR
    rng = np.random.default_rng(5)
    lat, lon = proj.to_latlon(np.array(0.0), np.array(0.0))
    rt.step(_scan(rng), Odometry(0.0, 10.0, 0.0), GpsFix(float(lat), float(lon), 0.0), route)
    localiser = rt._localiser
    assert localiser is not None and localiser.position is not None
    before = localiser.position
    rt.reset(np.array([0.5, -1.0]))  # a takeover whose move the odometry logged: the position goes along
    assert rt._localiser is localiser and np.allclose(localiser.position, before + [0.5, -1.0])
    rt.reset()  # the safety driver moved the car: the position restarts, the filter (and its GPS error) stays
    assert rt._localiser is localiser and localiser.position is None
    assert Runtime(policy, prepare=PREP, localise=False)._localiser is None


def test_fusion_window_keeps_only_the_recent_predictions():
    rng = np.random.default_rng(3)
    full = Runtime(StandIn(), fusion="uniform", prepare=PREP)
    short = Runtime(StandIn(), fusion="uniform", prepare=PREP, fusion_window_s=0.15)
    preds = []
    for i in range(6):  # 10 m/s at 10 Hz: one bin a frame
        scan = _scan(rng)
        full.step(scan, Odometry(0.1 * i, 10.0, 0.0))
        u = short.step(scan, Odometry(0.1 * i, 10.0, 0.0))
        preds.append(short.last.prediction)
    assert full.last.n == K and short.last.n == 2  # this frame's x_0 and the last frame's x_1
    assert u == pytest.approx((preds[-1][0] + preds[-2][1]) / 2)


def test_command_is_kept_within_the_cars_curvature_limit():
    rng = np.random.default_rng(7)
    rt = Runtime(StandIn(steer=5.0), fusion="none", prepare=PREP)
    limit = CarLimits().max_curvature
    for i in range(5):
        u = rt.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.0))
        assert u == rt.last.command == np.clip(rt.last.control, -limit, limit)
    assert abs(rt.last.control) > limit  # the policy asks for more than the car can steer


def test_the_runtime_judges_by_the_limits_the_simulated_car_has():
    assert VehicleParams().limits == CarLimits() == Runtime(StandIn(), prepare=PREP).limits
    with pytest.raises(ValueError, match="finite and positive"):
        CarLimits(max_speed=math.inf)


def test_impossible_speeds_and_yaw_rates_are_rejected_and_counted():
    (faulty, clean), scan, t = _twins()
    for odometry, said in ((Odometry(t, 500.0, 0.01), "beyond the car's 60 m/s"),
                           (Odometry(t + 0.1, 25.0, 0.01), "beyond the car's acceleration"),
                           (Odometry(t + 0.2, 10.0, 3.0), "beyond the car's steering lock")):
        u = faulty.step(scan, odometry)
        assert u == pytest.approx(clean.step(scan, replace(odometry, speed=10.0, yaw_rate=0.01)), rel=1e-6)
        assert said in faulty.last.degraded[0] and faulty.last.failed == ()
        assert faulty.last.d == pytest.approx(clean.last.d, abs=1e-3)  # predicted on, not jumped 50 m
    assert faulty.faults == {"speed": 2, "yaw_rate": 1} and not clean.faults
    for i in range(1, 11):  # speeds the car can reach are taken: it brakes at 3.5 m/s^2 for a second
        faulty.step(scan, Odometry(t + 0.2 + 0.1 * i, 10.0 - 0.35 * i, 0.01))
        assert faulty.last.degraded == ()


def test_a_wrong_first_speed_is_outvoted_by_the_readings_that_agree():
    rng = np.random.default_rng(8)
    rt = Runtime(StandIn(), prepare=PREP)
    rt.step(_scan(rng), Odometry(0.0, 40.0, 0.0))  # nothing to judge the first reading by
    said = []
    for i in range(1, 5):
        rt.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.0))
        said.append(rt.last.degraded)
    assert all("rejected" in d[0] for d in said[:2]) and "the last good one was the outlier" in said[2][0]
    assert said[3] == () and rt.odometry.estimate().speed == pytest.approx(10.0, abs=0.01)


def test_odometry_is_predicted_for_a_bounded_time_then_the_command_is_unfused():
    (faulty, clean), _, t = _twins()
    rng = np.random.default_rng(9)
    frames = int(PREDICT_S / 0.1 + 1e-9)
    for i in range(frames + 3):
        scan = _scan(rng)
        u = faulty.step(scan, Odometry(t + 0.1 * i, None, 0.01))
        clean.step(scan, Odometry(t + 0.1 * i, 10.0, 0.01))
        info = faulty.last
        assert math.isfinite(u) and "speed not measured: predicted" in info.degraded[0]
        if i < frames:  # within the bound: fused as ever, the distance predicted on
            assert info.failed == () and u == pytest.approx(clean.last.command, rel=1e-6)
        else:  # past it: this frame's own prediction for the place lead_s on (0.3 s at 10 m/s: 3 m)
            assert info.failed == ("speed",) and "past 0.5 s: failed" in info.degraded[0]
            assert u == pytest.approx(info.prediction[3], rel=1e-6)
    assert faulty.faults["speed"] == frames + 3


def test_a_clock_that_steps_back_is_corrected_once_past_the_bound():
    (faulty, clean), _, t = _twins()
    rng = np.random.default_rng(10)
    d = faulty.last.d
    for i in range(12):  # the clock stepped back by 100 s and runs on from there
        scan = _scan(rng)
        faulty.step(scan, Odometry(t + 0.1 * i - 100.0, 10.0, 0.01))
        clean.step(scan, Odometry(t + 0.1 * i, 10.0, 0.01))
        info = faulty.last
        if i < 5:  # up to 0.5 s: the frames' odometry rejected
            assert "does not advance" in info.degraded[0] and info.d == d and info.failed == ()
        if i == 5:  # 0.6 s since the last good time: corrected, the distance predicted over the gap
            assert "the clock is taken to have stepped by -100 s" in info.degraded[0] and info.failed == ("time",)
            assert info.d == pytest.approx(clean.last.d, abs=1e-3)
        if i > 5:
            assert info.degraded == () and info.d == pytest.approx(clean.last.d, abs=1e-3)
    assert faulty.last.command == pytest.approx(clean.last.command, rel=1e-9)


def test_a_gps_fix_kilometres_off_is_rejected_and_a_wrong_first_fix_outvoted(tmp_path):
    route, proj = _straight_route(tmp_path)
    rng = np.random.default_rng(11)

    def fix(x, y=0.0):
        lat, lon = proj.to_latlon(np.array(x), np.array(y))
        return GpsFix(float(lat), float(lon), 0.0)

    policy = StandIn(uses_map=True)
    rt = Runtime(policy, prepare=PREP, localise=False)
    for i, (x, y) in enumerate([(0.0, 0.0), (1.0, 0.0), (1.0, 5000.0), (3.0, 0.0)]):
        rt.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.0), fix(x, y), route)
        assert (i == 2) == bool(rt.last.degraded)
        if i == 2:  # 5 km off: rejected, the map drawn as with no fix
            assert "rejected" in rt.last.degraded[0] and policy.seen[-1][1].max() == 0.0
    assert rt.faults == {"gps": 1} and rt.last.progress == pytest.approx(203.0, abs=0.5)
    wrong = Runtime(StandIn(uses_map=True), prepare=PREP, localise=False)
    for i, x in enumerate([4000.0, 0.0, 1.0, 2.0, 3.0]):  # the first fix 4 km off, then good ones
        wrong.step(_scan(rng), Odometry(0.1 * i, 10.0, 0.0), fix(x), route)
        if i in (1, 2):
            assert "rejected" in wrong.last.degraded[0]
        if i == 3:
            assert "the last good one was the outlier" in wrong.last.degraded[0]
    assert wrong.last.degraded == ()
    assert wrong.last.progress == pytest.approx(203.0, abs=0.5)  # matched anew on the route


def test_the_closed_loops_odometry_failures_are_flagged_and_steered_through():
    config = OdometryFaultConfig(every_m=20.0)
    injector = OdometryFaultInjector(config, seed=3)
    faulty, clean = (Runtime(StandIn(), prepare=PREP, lead_s=0.3) for _ in range(2))
    rng = np.random.default_rng(12)
    kinds = []
    for i in range(200):  # 10 m/s: 200 m, a failure at 10, 30, ... 190 m
        scan, t = _scan(rng, 500), 0.1 * i
        stamp, speed, kind = injector.apply(t, 10.0, float(i))
        u = faulty.step(scan, Odometry(stamp, speed, 0.01))
        v = clean.step(scan, Odometry(t, 10.0, 0.01))
        assert math.isfinite(u) and bool(kind) <= bool(faulty.last.degraded)
        assert faulty.last.failed in ((), ("time",))  # no input predicted past the bound but after a clock step
        kinds.append(kind)
        if kind is None and kinds[-K - 2:-1] == [None] * (K + 1):  # the fusion's history flushed
            assert u == pytest.approx(v, rel=1e-6)
    assert set(kinds) == {None, *ODOMETRY_FAULT_KINDS} and kinds.count(None) == 200 - 10 * config.frames


SCAN_FAULTS = st.sampled_from(["nan", "inf", "huge", "empty", "shape", "float64", "duplicated"])
ODOMETRY_FAULTS = st.sampled_from(["no speed", "no yaw rate", "nan speed", "text speed", "speed spike", "speed jump",
                                   "yaw spike", "repeated time", "time back", "nan time"])
GPS_FAULTS = st.sampled_from(["no fix", "nan fix", "nan heading", "far fix"])
# faults that always leave a mark on the named input (others, like an empty scan, need not)
MARKS = {"nan": "returns", "inf": "returns", "huge": "returns", "shape": "scan", "no speed": "speed",
         "nan speed": "speed", "text speed": "speed", "speed spike": "speed", "speed jump": "speed",
         "no yaw rate": "yaw_rate", "yaw spike": "yaw_rate", "repeated time": "time", "time back": "time",
         "nan time": "time", "no fix": "gps", "nan fix": "gps", "nan heading": "gps", "far fix": "gps"}
# good frames after the faults: enough good readings to outvote a wrong reference (at least
# REANCHOR_READINGS, and more than the faulty readings that agreed with it: at most one a frame
# of the faults), then K frames flush the fusion's history, then the commands are compared on a few
COMPARED_FRAMES = 3
SPEED, YAW_RATE = 10.0, 0.01  # 1 m a frame at 10 Hz: one lookahead bin a frame


def _faulty_scan(scan: np.ndarray, fault: str):
    if fault == "nan":
        return np.vstack([scan, [[np.nan, 0.0, 0.0, 0.5]]])
    if fault == "inf":
        return np.vstack([scan, [[0.0, -np.inf, 0.0, 0.5]]])
    if fault == "huge":
        return np.vstack([scan, [[1e6, 1e6, 0.0, 0.5]]]).astype(np.float32)
    if fault == "empty":
        return np.zeros((0, 4), np.float32)
    if fault == "shape":
        return scan[:, :3]
    if fault == "float64":
        return scan.astype(np.float64)
    return np.vstack([scan, scan])


def _faulty_odometry(t: float, taken: float, fault: str) -> Odometry:
    """Odometry at time t with one fault: the clock faults read the last time the runtime took
    (`taken`), a second before it, or none (a glitch of that frame, or, repeated, a clock that
    stalls or steps back)."""
    return {"no speed": Odometry(t, None, YAW_RATE), "no yaw rate": Odometry(t, SPEED, None),
            "nan speed": Odometry(t, math.nan, YAW_RATE), "text speed": Odometry(t, "10 m/s", YAW_RATE),
            "speed spike": Odometry(t, 500.0, YAW_RATE), "speed jump": Odometry(t, 3.0 * SPEED, YAW_RATE),
            "yaw spike": Odometry(t, SPEED, 50.0), "repeated time": Odometry(taken, SPEED, YAW_RATE),
            "time back": Odometry(taken - 1.0, SPEED, YAW_RATE), "nan time": Odometry(math.nan, SPEED, YAW_RATE)}[fault]


def _faulty_gps(good: GpsFix, fault: str, frame: int, proj) -> GpsFix | None:
    if fault == "no fix":
        return None
    if fault == "nan fix":
        return GpsFix(math.nan, math.nan, good.heading)
    if fault == "nan heading":
        return replace(good, heading=math.nan)
    lat, lon = proj.to_latlon(np.array(5000.0 * math.cos(frame)), np.array(5000.0 * math.sin(frame)))
    return GpsFix(float(lat), float(lon), good.heading)  # 5 km off, each time elsewhere


FAULT_RUNS = st.lists(st.tuples(st.one_of(st.none(), SCAN_FAULTS), st.one_of(st.none(), ODOMETRY_FAULTS),
                                st.one_of(st.none(), GPS_FAULTS), st.integers(1, 8)), min_size=1, max_size=6)


def _drive_through_faults(make_policy, runs, fusion, route=None, proj=None):
    """Drive a runtime through `runs` of (scan, odometry, GPS fault, frames) and then good frames
    beside one that sees only the good frames; both LiDAR-only and navigation policies."""
    rng = np.random.default_rng(len(runs))
    faulty, clean = (Runtime(make_policy(), fusion, prepare=PREP, lead_s=0.3, localise=False) for _ in range(2))
    frames = [fault for *fault, n in runs for _ in range(n)]
    frames += [(None, None, None)] * (max(REANCHOR_READINGS, len(frames) + 1) + K + COMPARED_FRAMES)
    limit = CarLimits().max_curvature
    for i, (scan_fault, odometry_fault, gps_fault) in enumerate(frames):
        t = 0.1 * i
        scan = _scan(rng, 500)
        odometry = Odometry(t, SPEED, YAW_RATE)
        gps = None
        if route is not None:
            lat, lon = proj.to_latlon(np.array(-100.0 + SPEED * t), np.array(0.0))
            gps = GpsFix(float(lat), float(lon), 0.0)
        if faulty.odometry.t is None and odometry_fault in ("repeated time", "time back"):
            odometry_fault = None  # no time before it to repeat or go back to
        taken_t = t if faulty.odometry.t is None else faulty.odometry.t - faulty.clock_offset  # on the sensor's clock
        taken = faulty._speed_gate.reference  # the speed a jump is judged against, if any
        placed = faulty._gps_gate.reference  # the fix a far one is judged against, if any
        u = faulty.step(scan if scan_fault is None else _faulty_scan(scan, scan_fault),
                        odometry if odometry_fault is None else _faulty_odometry(t, taken_t, odometry_fault),
                        gps if gps_fault is None or route is None else _faulty_gps(gps, gps_fault, i, proj), route)
        info = faulty.last
        assert math.isfinite(u) and abs(u) <= limit and u == info.command
        assert len(info.inputs) == len(info.degraded) and set(info.failed) <= set(info.inputs)
        marks = {MARKS.get(f) for f in (scan_fault, odometry_fault, gps_fault if route else None)} - {None}
        if "time" in marks:  # the frame's odometry is not read at all
            marks -= {"speed", "yaw_rate"}
        if odometry_fault == "speed jump" and (taken is None or taken[0] != SPEED):
            marks -= {"speed"}  # nothing to judge it by, or the jump itself was taken (the first speed)
        if gps_fault == "far fix" and placed is None:
            marks -= {"gps"}  # the first fix: nothing to judge it by
        assert marks <= set(info.inputs), (marks, info.degraded)
        v = clean.step(scan, odometry, gps, route)
        if i >= len(frames) - COMPARED_FRAMES:  # the faults forgotten
            assert info.degraded == () and info.failed == ()
            assert u == pytest.approx(v, rel=1e-6, abs=1e-12)
            assert info.control == pytest.approx(clean.last.control, rel=1e-6, abs=1e-12)


@settings(max_examples=150, deadline=None)
@given(runs=FAULT_RUNS, fusion=st.sampled_from(["none", "uniform", "evidential", "evidential-aged"]))
def test_any_sequence_of_sensor_faults_gives_bounded_commands_and_is_forgotten_lidar_only(runs, fusion):
    _drive_through_faults(lambda: StandIn(steer=1.0), runs, fusion)


@settings(max_examples=150, deadline=None)
@given(runs=FAULT_RUNS, fusion=st.sampled_from(["none", "uniform", "evidential", "evidential-aged"]))
def test_any_sequence_of_sensor_faults_gives_bounded_commands_and_is_forgotten_navigation(straight_route, runs, fusion):
    route, proj = straight_route
    _drive_through_faults(lambda: StandIn(uses_map=True, steer=1.0), runs, fusion, route, proj)
