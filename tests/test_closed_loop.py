import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")

from lidarnav.data.prepare import PrepareConfig  # noqa: E402
from lidarnav.data.localise import localiser_for  # noqa: E402
from lidarnav.data.osm import street_count  # noqa: E402
from lidarnav.data.labels import LabelConfig  # noqa: E402
from lidarnav.deploy import Runtime  # noqa: E402
from lidarnav.eval.closed_loop import (ExpertReference, LoopConfig, PolicyController, Shadow, Town,  # noqa: E402
                                       episode_metrics, run_episode)
from lidarnav.eval import metrics  # noqa: E402
from lidarnav.eval.commands import episode_record  # noqa: E402
from lidarnav.eval.report import write_report  # noqa: E402
from lidarnav.eval.staleness import traces  # noqa: E402
from lidarnav.eval.scenarios import Scenario, junction_tour, straightest_start  # noqa: E402
from lidarnav.files import json_safe  # noqa: E402
from lidarnav.models import nig_from_raw  # noqa: E402
from lidarnav.sim.faults import FaultConfig  # noqa: E402
from lidarnav.sim.lanepath import LanePath, lane_path  # noqa: E402
from lidarnav.sim.lidar import LidarConfig  # noqa: E402
from lidarnav.sim.route import random_route  # noqa: E402
from lidarnav.sim.town import TownSpec, write_town  # noqa: E402
from lidarnav.sim.vehicle import Vehicle, VehicleState  # noqa: E402
from lidarnav.sparse import global_avg_pool  # noqa: E402

THIN = LidarConfig(azimuth_steps=60)  # a thin scan keeps the loop quick


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    osm = write_town(tmp_path_factory.mktemp("town") / "tiny.osm", 0, "dev", TownSpec(cols=3, rows=3, houses=False))
    return Town.load(osm, THIN)


@pytest.fixture(scope="module")
def path(town):
    graph = town.network.graph()
    return lane_path(graph, random_route(graph, np.random.default_rng(0), 400.0))


class Constant:
    """Hand-made controller: always the same curvature (drives off a straight lane)."""

    label = "constant"

    def __init__(self, kappa):
        self.kappa, self.resets, self.moves = kappa, 0, []

    def begin(self, route, path):
        pass

    def reset(self, moved=None):
        self.resets += 1
        self.moves.append(moved)

    def control(self, frame):
        return self.kappa


def test_reference_controller_keeps_its_lane_with_failures_every_50m(town, path):
    ep = run_episode(town, path, ExpertReference(), seed=3, distance_m=150.0)
    m = episode_metrics(ep)
    assert m["interventions"] == 0 and m["distance_m"] > 140.0
    assert m["max_offset_m"] < 0.5
    # failures start at 50 and 100 m, five frames each
    faulty = np.asarray([bool(f) for f in ep.fault])
    assert faulty.sum() == 10 and ep.distance[faulty].min() >= 50.0
    assert m["realtime_factor"] > 0
    again = run_episode(town, path, ExpertReference(), seed=3, distance_m=150.0)
    assert np.array_equal(ep.x, again.x) and ep.fault == again.fault


def test_expert_timing_error_moves_its_pose_along_the_heading_as_an_ou_process(path):
    sigma, length = 2.0, 30.0
    states = [VehicleState(x=5.0, y=-3.0, yaw=0.7, speed=3.0, curvature=0.0, accel=0.0, t=0.1 * i, distance=float(i))
              for i in range(6000)]
    assert ExpertReference().steering_pose(states[0]) is states[0]

    def errors():
        expert = ExpertReference(timing_sigma=sigma, timing_length=length)
        expert.begin(None, path)
        poses = [expert.steering_pose(st) for st in states]
        dx, dy = np.array([p.x - 5.0 for p in poses]), np.array([p.y + 3.0 for p in poses])
        assert np.allclose(dx * math.sin(0.7) - dy * math.cos(0.7), 0.0, atol=1e-9)  # along the heading only
        return dx * math.cos(0.7) + dy * math.sin(0.7)

    e = errors()
    assert np.array_equal(e, errors())  # the same route gets the same error
    assert abs(e.std() - sigma) < 0.25 * sigma
    lag = int(length)  # 1 m steps: the correlation falls to 1/e over the correlation length
    assert abs(np.corrcoef(e[:-lag], e[lag:])[0, 1] - math.exp(-1.0)) < 0.15
    with pytest.raises(ValueError, match="timing_sigma"):
        ExpertReference(timing_sigma=-1.0)


def test_safety_driver_puts_the_car_back_on_the_centre_line(town, path):
    ctrl = Constant(0.05)  # a 20 m circle: leaves the lane within a few metres
    ep = run_episode(town, path, ctrl, seed=0, config=LoopConfig(faults=None), distance_m=80.0)
    assert len(ep.interventions) >= 3 and ctrl.resets == len(ep.interventions)
    for (t, s, x, y), moved in zip(ep.interventions, ctrl.moves):
        i = int(np.flatnonzero(np.isclose(ep.t, t))[0])
        assert ep.offset[i] == 0.0 and ep.heading_error[i] == 0.0
        assert abs(ep.offset[i - 1]) <= 1.0 and abs(ep.heading_error[i - 1]) <= math.pi / 10
        # the controller is told the move: from where the car was taken to where it was put back
        assert np.allclose([x, y] + moved, [ep.x[i], ep.y[i]])
        assert 1.0 < np.hypot(*moved) < 2.0  # the car was just outside the 1 m band
    # the loop went on to the end of the distance despite the interventions
    assert ep.s[-1] > ep.s[0] + 75.0
    stop = run_episode(town, path, Constant(0.05), seed=0,
                       config=LoopConfig(faults=None, stop_on_intervention=True), distance_m=80.0)
    assert len(stop.interventions) == 1 and len(stop.t) < len(ep.t)


def test_safety_driver_hands_back_in_a_bend_with_the_wheels_turned(town, path):
    """On a 25 m right-hand arc a car steering left is taken over; each hand-back leaves its
    wheels at the arc's curvature, so a controller that then steers the arc stays on it."""
    kappa = -1.0 / 25.0
    (x0, y0), yaw0 = path.at(0.0)
    s = np.arange(0.0, 60.0, 0.5)
    heading = yaw0 + kappa * s
    xy = np.column_stack([x0 + (np.sin(heading) - np.sin(yaw0)) / kappa, y0 - (np.cos(heading) - np.cos(yaw0)) / kappa])
    arc = LanePath(path.nodes, xy, s, heading, np.full(len(s), kappa), [], xy)

    class LeftThenArc(Constant):
        def __init__(self):
            super().__init__(0.05)
            self.wheels = []  # the car's curvature at the first frame after each hand-back

        def control(self, frame):
            if self.resets > len(self.wheels):
                self.wheels.append(frame.truth.curvature)
                self.kappa = kappa  # from the first hand-back on, steer the arc
            return self.kappa

    ctrl = LeftThenArc()
    ep = run_episode(town, arc, ctrl, seed=0, config=LoopConfig(faults=None), distance_m=40.0)
    assert len(ep.interventions) == 1 and ctrl.wheels == [pytest.approx(kappa)]
    after = np.flatnonzero(ep.t > ep.interventions[0][0])
    assert np.abs(ep.offset[after]).max() < 0.1  # on the arc from the hand-back on (to the path chords)


class StandIn(nn.Module):
    """A tiny untrained hybrid policy: only the wiring is under test here."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.lin = nn.Linear(4, 25)
        nn.init.zeros_(self.lin.weight)

    def forward(self, lidar, route_map=None):
        out = self.lin(global_avg_pool(lidar))
        return out[:, :5], nig_from_raw(out[:, 5:].reshape(-1, 5, 4))


def test_runtime_drives_through_blackouts_and_the_report_is_written(town, path, tmp_path):
    runtime = Runtime(StandIn(), "evidential", PrepareConfig(labels=LabelConfig(k=5)))
    loop = LoopConfig(faults=FaultConfig(kinds=("blackout",), every_m=10.0, frames=3))
    ep = run_episode(town, path, PolicyController(runtime, "stand-in"), seed=1, config=loop, distance_m=30.0)
    assert np.isfinite(ep.curvature).all() and np.isfinite(ep.variance).all()
    assert ((ep.fusion_age >= 0) & (ep.fusion_age <= 4.0)).all() and ep.fusion_age.max() > 0  # within K - 1 bins
    assert sum(f == "blackout" for f in ep.fault) >= 6
    sc = Scenario("lane", "lane-test", "tiny", 1, loop, distance_m=30.0)
    data = {"results": [episode_record(sc, ep, "evidential")],
            "towns": {"tiny": [r.xy.tolist() for r in town.network.roads]}}
    trace = data["results"][0]["trace"]
    assert np.shape(trace["predictions"]) == np.shape(trace["variances"]) == (len(ep.t), 5)
    assert [row[0] for row in trace["predictions"]] == trace["prediction"]
    assert [k.n > 0 for k in traces(data)] == [True] * 5  # every lookahead paired with where it aimed
    md = write_report(data, tmp_path / "report")
    text = md.read_text()
    assert "stand-in" in text and "interventions / km" in text and "![lane](lane.png)" in text
    pngs = {p.name for p in (tmp_path / "report").glob("*.png")}
    assert "lane.png" in pngs and sum(name.startswith("000-lane") for name in pngs) == 2


def test_junction_tour_passes_every_junction(town):
    graph = town.network.graph()
    tour = junction_tour(graph, np.random.default_rng(0))
    junctions = {n for n in graph if street_count(graph, n) >= 3}
    assert junctions <= set(tour[1:-1]) | {tour[0]}
    assert all(b != a2 for a2, b in zip(tour[:-2], tour[2:]))  # never turns back


def test_straightest_start_keeps_clear_of_junctions():
    s = np.arange(0.0, 300.0, 0.5)
    curvature = np.where((s >= 100.0) & (s <= 110.0), 0.01, 0.0)  # one bend; straight elsewhere
    xy = np.stack([s, np.zeros_like(s)], axis=1)
    path = LanePath([0, 1], xy, s, np.zeros_like(s), curvature, [], xy[[0, -1]])
    assert straightest_start(path, 60.0) == 0.0
    # junctions at 0 and 150 m: the first clear straight start lies more than 15 m past the
    # first, with 60 m of straight road before the bend
    start = straightest_start(path, 60.0, avoid=[0.0, 150.0])
    assert 15.0 < start <= 40.0
    assert 165.0 < straightest_start(path, 60.0, avoid=[0.0, 30.0, 150.0]) <= 240.0
    everywhere = np.arange(0.0, 300.0, 20.0)  # nothing is clear: the straightest start of all
    assert straightest_start(path, 60.0, avoid=everywhere) == 0.0


def _peak_offset(rotation: float, kappa: float, config: LoopConfig) -> float:
    """Peak lateral offset (m) of a car started on a straight lane rotated by `rotation` and
    steered back at a constant curvature `kappa` until it heads along the lane."""
    car = Vehicle(config.vehicle, x=0.0, y=0.0, yaw=rotation, speed=config.speed.cruise_speed)
    peak = 0.0
    for _ in range(600):  # 60 s: enough to turn back at any kappa the tests give
        if car.state.yaw <= 0.0:
            return peak
        peak = max(peak, car.state.y)
        car.step(-kappa, config.speed.cruise_speed)
    raise AssertionError(f"the car never turned back at {kappa} 1/m")


def test_largest_recovery_rotation_is_feasible_but_tight():
    from lidarnav.eval.scenarios import RECOVERY_ANGLES_DEG, RECOVERY_CONFIG

    rotation, lock = math.radians(max(RECOVERY_ANGLES_DEG)), RECOVERY_CONFIG.vehicle.max_curvature
    radius = 1.0 / lock
    # the arc alone (an ideal steering) stays within R (1 - cos theta) of the lane centre
    assert _peak_offset(rotation, lock, replace(RECOVERY_CONFIG, vehicle=replace(
        RECOVERY_CONFIG.vehicle, latency_frames=0, max_steer_rate=1e6))) == pytest.approx(
        radius * (1.0 - math.cos(rotation)), abs=0.15)
    # the steering's latency and rate limit carry the car most of the way to the takeover line
    # even at full lock from the first frame; a gentle constant command crosses it
    full_lock = _peak_offset(rotation, lock, RECOVERY_CONFIG)
    assert 1.5 < full_lock < RECOVERY_CONFIG.max_offset
    assert _peak_offset(rotation, 0.07, RECOVERY_CONFIG) > RECOVERY_CONFIG.max_offset


def test_recovery_trial_of_the_reference_is_scored_and_plotted(town, path, tmp_path):
    from lidarnav.eval.scenarios import RECOVERY_CONFIG

    rotation = math.radians(10.0)
    ep = run_episode(town, path, ExpertReference(), seed=0, config=RECOVERY_CONFIG,
                     start_s=straightest_start(path, 60.0), rotation=rotation, duration_s=8.0)
    assert ep.heading_error[0] == pytest.approx(rotation, abs=1e-6)
    sc = Scenario("recovery", "recovery-ccw-10deg-seed0", "tiny", 0, RECOVERY_CONFIG,
                  duration_s=8.0, rotation=rotation, straight_start=True)
    rec = episode_record(sc, ep, "n/a")
    assert rec["direction"] == "ccw" and rec["angle_deg"] == 10.0
    assert rec["recovery"]["success"] and 0.0 < rec["recovery"]["time_s"] < 6.0
    md = write_report({"results": [rec], "towns": {"tiny": []}}, tmp_path / "report")
    assert "## Recovery" in md.read_text() and (tmp_path / "report" / "recovery-00.png").exists()


def test_a_recovery_trial_ends_once_decided_and_is_scored_as_the_whole_trial(town, path):
    from lidarnav.eval.scenarios import RECOVERY_CONFIG

    start, rotation = straightest_start(path, 60.0), math.radians(10.0)
    short, whole = (run_episode(town, path, ExpertReference(), seed=0, config=config, start_s=start,
                                rotation=rotation, duration_s=12.0)
                    for config in (RECOVERY_CONFIG, replace(RECOVERY_CONFIG, stop_when_stable=False)))
    assert len(short.t) < len(whole.t) and np.array_equal(short.offset, whole.offset[:len(short.t)])
    time_s = metrics.recovery_time(whole.t, whole.offset, whole.heading_error)
    assert metrics.recovery_time(short.t, short.offset, short.heading_error) == time_s
    assert short.t[-1] - short.t[0] == pytest.approx(time_s + metrics.STABLE_HOLD)


TIMING = ("wall_s", "realtime_factor", "latency_ms_median")


def _without_timing(results):
    return [{k: v for k, v in r.items() if k not in TIMING}
            | {"metrics": {k: v for k, v in r["metrics"].items() if k not in TIMING}} for r in results]


def test_evaluation_gives_the_same_runs_in_worker_processes_and_resumes_from_its_journal(town, tmp_path, monkeypatch):
    from lidarnav.eval import commands

    scenarios = [Scenario("lane", f"lane-none-seed{seed}", str(town.osm), seed, LoopConfig(faults=None), distance_m=25.0)
                 for seed in (0, 1)]
    jobs = commands.drive_jobs(scenarios, [], [], expert=True)
    journal = tmp_path / "results.json.partial.jsonl"
    serial = commands.evaluate(jobs, THIN, progress=False, journal=journal)
    parallel = commands.evaluate(jobs, THIN, progress=False, workers=2)
    assert len(serial["results"]) == 2 and serial["results"][0]["seed"] == 0
    assert _without_timing(parallel["results"]) == _without_timing(serial["results"])
    assert str(town.osm) in serial["towns"]
    driven = serial["throughput"]["simulated_s"]
    assert driven == pytest.approx(sum(r["metrics"]["duration_s"] for r in serial["results"]))

    # the journal holds both runs; cut its last line short, as an interruption mid-write would
    lines = journal.read_text().splitlines()
    assert len(lines) == 2
    journal.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    ran = []
    real_run = commands._Driver.run
    monkeypatch.setattr(commands._Driver, "run", lambda self, job: ran.append(job.key(THIN)) or real_run(self, job))
    resumed = commands.evaluate(jobs, THIN, progress=False, journal=journal)
    assert ran == [jobs[1].key(THIN)]  # only the run whose line was cut short is driven again
    assert _without_timing(resumed["results"]) == _without_timing(serial["results"])
    assert resumed["throughput"]["simulated_s"] < driven  # counts only what this call drove
    longer = [Scenario(sc.suite, sc.name, sc.town, sc.seed, sc.loop, distance_m=30.0) for sc in scenarios]
    assert commands.drive_jobs(longer, [], [], expert=True)[0].key(THIN) != jobs[0].key(THIN)  # not reused
    late = commands.drive_jobs(scenarios, [], [], expert=True, expert_timing=2.0)[0]
    assert late.key(THIN) != jobs[0].key(THIN) and "2 m along" in commands._Driver(tmp_path, THIN).controller(late).label
    with pytest.raises(ValueError, match="window"):
        commands.drive_jobs(scenarios, [], [], expert=True, fusion_window_s=0.0)


def test_a_tour_is_driven_leg_by_leg_as_jobs_of_their_own_with_the_same_records(town):
    from lidarnav.eval import commands

    tour = Scenario("intersections", "tour", str(town.osm), 0, LoopConfig(faults=None), distance_m=200.0)
    job, = commands.drive_jobs([tour], [], [], expert=True)
    legs = tour.plan(town.network.graph())
    planned = commands.by_leg([job], {str(town.osm): town.network.graph()})
    assert len(legs) >= 2 and [(j.leg, m) for j, m in planned] == [(i, 200.0) for i in range(len(legs))]
    assert len({j.key(THIN) for j, _ in planned} | {job.key(THIN)}) == len(legs) + 1
    whole = commands._Driver(town.osm.parent, THIN).run(job)  # every leg in one job
    split = commands.evaluate([job], THIN, progress=False)["results"]
    assert [r["junctions"] for r in split] == [r["junctions"] for r in json_safe(whole)]
    assert _without_timing(split) == _without_timing(json_safe(whole))


class GpsRecorder(Constant):
    """Drives straight and keeps how far each GPS fix is from the car's true position."""

    def begin(self, route, path):
        self.route, self.errors = route, []

    def control(self, frame):
        fix = self.route.fixes(frame.gps.lat, frame.gps.lon)
        self.errors.append(float(np.hypot(fix[0] - frame.truth.x, fix[1] - frame.truth.y)))
        return 0.0


def test_loop_config_sets_the_gps_error(town, path):
    errors = {}
    for sigma in (0.0, 8.0):
        ctrl = GpsRecorder(0.0)
        run_episode(town, path, ctrl, seed=1, config=LoopConfig(faults=None, gps_sigma=sigma), duration_s=3.0)
        errors[sigma] = np.median(ctrl.errors)
    # sigma 0 leaves the white jitter (0.3 m per axis); sigma 8 m adds the wandering error
    assert errors[0.0] < 1.0 < errors[8.0]


class LocalisingExpert(ExpertReference):
    """The expert drives; a map localiser runs on the car's sensors beside it, scored against the truth."""

    reads_lidar = True  # the localiser does

    def begin(self, route, path):
        super().begin(route, path)
        self.route, self.localiser, self.errors = route, localiser_for(route.network), []

    def control(self, frame):
        fix = self.route.fixes(frame.gps.lat, frame.gps.lon)
        p = self.localiser.step(frame.odometry.t, frame.odometry.speed, frame.gps.heading, fix, frame.scan)
        truth = np.array([frame.truth.x, frame.truth.y])
        self.errors.append((np.linalg.norm(p - truth), np.linalg.norm(fix - truth)))
        return super().control(frame)


def test_localiser_places_the_car_by_its_scans_where_the_gps_is_metres_off(town, path):
    expert = LocalisingExpert()
    run_episode(town, path, expert, seed=2, config=LoopConfig(faults=None, gps_sigma=5.0), duration_s=20.0)
    errors = np.array(expert.errors)[20:]  # after two seconds to settle
    assert np.median(errors[:, 1]) > 2.0  # the GPS
    assert np.sqrt(np.mean(errors[:, 0] ** 2)) < 0.7  # the ray-cast scans' road surface against the map


def test_a_policy_beside_the_expert_is_stepped_on_the_same_frames_and_leaves_the_drive_to_it(town, path):
    def policy():
        return PolicyController(Runtime(StandIn(), "evidential", PrepareConfig(labels=LabelConfig(k=5))), "stand-in")

    loop = LoopConfig(faults=None)
    expert = run_episode(town, path, ExpertReference(), seed=2, config=loop, distance_m=40.0)
    beside = run_episode(town, path, Shadow(ExpertReference(), policy()), seed=2, config=loop, distance_m=40.0)
    for name in ("x", "y", "curvature", "offset"):  # the drive is the expert's, to the bit
        np.testing.assert_array_equal(getattr(beside, name), getattr(expert, name))
    assert beside.controller == "stand-in (beside the expert)"
    assert np.isnan(expert.policy).all() and np.isfinite(beside.policy).all() and np.isfinite(beside.variance).all()
    alone = run_episode(town, path, policy(), seed=2, config=loop, distance_m=10.0)
    np.testing.assert_array_equal(alone.policy, alone.curvature)  # at the wheel, its command is what is driven
    assert beside.policy[0] == alone.policy[0]  # the first frame is the same for both
    assert not np.array_equal(beside.policy[: len(alone.t)], beside.curvature[: len(alone.t)])


def test_drive_shadow_jobs_ride_a_checkpoint_beside_the_expert_and_time_its_turn_ins(town):
    from lidarnav.eval import commands

    tour = Scenario("intersections", "tour", str(town.osm), 0, LoopConfig(faults=None), distance_m=120.0)
    expert, = commands.drive_jobs([tour], [], [], expert=True)
    shadow, = commands.drive_jobs([tour], ["nav"], ["none"], expert=False, lead_s=0.3, shadow=True)
    assert shadow.key(THIN).endswith("| lead 0.3 s | shadow")
    driver = commands._Driver(town.osm.parent, THIN)
    (alone, *_), (beside, *_) = driver.run(replace(expert, leg=0)), driver.run(replace(shadow, leg=0))
    assert beside["shadow"] and beside["controller"] == "nav_hybrid_fan / none (lead 0.3 s) (beside the expert)"
    assert beside["trace"]["x"] == alone["trace"]["x"] and beside["trace"]["curvature"] == alone["trace"]["curvature"]
    turns = [j for j in beside["junctions"] if j["maneuver"] != "straight"]
    assert turns and all(j["turn_in_m"] == a["turn_in_m"] for j, a in zip(beside["junctions"], alone["junctions"]))
    assert all(math.isfinite(j["turn_in_m"]) and math.isnan(a["policy_turn_in_m"])
               for j, a in zip(turns, alone["junctions"]))
    # the degrees turned over each passage: the expert's the same in both, the policy's its own
    assert all(j["turned_deg"] == a["turned_deg"] and math.isnan(a["policy_turned_deg"])
               and math.isfinite(j["policy_turned_deg"]) for j, a in zip(beside["junctions"], alone["junctions"]))
    assert all(abs(j["turned_deg"]) > 30 for j in turns)
