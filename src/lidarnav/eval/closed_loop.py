"""Closed-loop evaluation: the simulator's world, LiDAR, car and sensors drive a controller.

Each frame (10 Hz) the car's sensors are read as on a real car: the LiDAR scan (with a failure
injected by travelled distance, `sim.faults`), wheel speed and time stamp (with an odometry
failure injected likewise, when asked), the IMU yaw rate and the coarse GPS/INS fix of the OXTS
packet. The controller turns them into a curvature command; the car's speed follows the route's
curvature speed profile (the policy steers only, as in the paper). The safety driver watches the
car: when it is more than `max_offset` m from the lane centre or heads off by more than
`max_heading` (metrics.needs_intervention), it puts the car back on the centre line, aligned
with the lane and its wheels turned to the lane's curvature (as a driver hands back in a bend),
and resets the controller (fusion and EKF), telling it how far the car was moved, as a real
car's odometry logs the takeover drive (the map localiser carries its estimate along); driving
goes on (or the episode ends, for recovery trials).

Controllers: `PolicyController` wraps the deployment `Runtime` and sees only the sensors.
`ExpertReference` is the simulator's own pure-pursuit expert steering from the true pose and the
lane path; it is a reference that shows the harness works, not a learned model.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from lidarnav.data.osm import RoadNetwork, read_osm
from lidarnav.data.routemap import MapConfig, RouteMapper
from lidarnav.deploy.runtime import GpsFix, Odometry, Runtime, StepInfo
from lidarnav.eval import metrics
from lidarnav.sim.expert import DriverParams, ExpertDriver
from lidarnav.sim.faults import FaultConfig, FaultInjector, OdometryFaultConfig, OdometryFaultInjector
from lidarnav.sim.lanepath import LanePath
from lidarnav.sim.lidar import LidarConfig, LidarSensor
from lidarnav.sim.sensors import GPS_SIGMA_M, CoarseGps, OxtsSensor, WheelOdometry
from lidarnav.sim.vehicle import Vehicle, VehicleParams, VehicleState
from lidarnav.sim.world import World, build_world

NO_RETURNS = np.zeros((0, 4), dtype=np.float32)  # the scan handed to a controller that reads none
NO_LOOKAHEADS = np.zeros(0)  # the per-lookahead trace of a controller without a policy (the reference)
REFERENCE_LOOKAHEAD_M = 6.0  # the expert reference's shortest pursuit lookahead (ExpertReference)


@dataclass(frozen=True)
class Frame:
    """What the car's sensors give at time t. `truth` is the simulator's state: only the
    reference controller reads it."""

    t: float
    scan: np.ndarray
    odometry: Odometry
    gps: GpsFix
    truth: VehicleState


class Controller(Protocol):
    """Something that steers: told the episode's route, reset by the safety driver, asked each frame.
    A controller whose `reads_lidar` is False (default True) is handed an empty scan: none is cast."""

    label: str

    def begin(self, route: RouteMapper, path: LanePath) -> None: ...

    def reset(self, moved: np.ndarray | None = None) -> None: ...

    def control(self, frame: Frame) -> float: ...


class PolicyController:
    """A learned policy through the deployment Runtime: sensors and route in, curvature out."""

    def __init__(self, runtime: Runtime, label: str) -> None:
        self.runtime, self.label = runtime, label
        self.route: RouteMapper | None = None

    def begin(self, route: RouteMapper, path: LanePath) -> None:
        self.route = route  # the lane path is the simulator's: the policy never sees it
        self.runtime.reset()

    def reset(self, moved: np.ndarray | None = None) -> None:
        self.runtime.reset(moved)

    def control(self, frame: Frame) -> float:
        return self.runtime.step(frame.scan, frame.odometry, frame.gps, self.route)


class Shadow:
    """A policy riding beside the driver: `driver` steers; `rider`, a PolicyController, sees the
    same sensors every frame and its commands are recorded (the episode's `policy` column, its
    prediction and variance too) but not driven. With the expert at the wheel, the car keeps the
    expert's line, so the two commands can be compared frame by frame: where a policy turns into a
    corner against where the expert does (`metrics.turn_in`). The label names the driver as the
    expert, whom `lidarnav drive --shadow` puts at the wheel."""

    def __init__(self, driver: Controller, rider: PolicyController) -> None:
        self.driver, self.rider = driver, rider
        self.label = f"{rider.label} (beside the expert)"
        self.runtime = rider.runtime  # what run_episode records

    def begin(self, route: RouteMapper, path: LanePath) -> None:
        self.driver.begin(route, path)
        self.rider.begin(route, path)

    def reset(self, moved: np.ndarray | None = None) -> None:
        self.driver.reset(moved)
        self.rider.reset(moved)

    def control(self, frame: Frame) -> float:
        self.rider.control(frame)
        return self.driver.control(frame)


class ExpertReference:
    """The reference row: the simulator's expert (pure pursuit on the true pose, exact steering).

    timing_sigma > 0 (m) makes it steer from a position shifted along its heading by an error
    that wanders slowly over distance (Ornstein-Uhlenbeck, standard deviation timing_sigma,
    correlation length timing_length m): an expert that places its turns that much early or late,
    which shows how precisely a controller must know where a junction is (a map placed by the
    GPS alone knows it to about the GPS error). It steers by the true pose alone, so no LiDAR scan
    is cast for it. Its pursuit looks at least `REFERENCE_LOOKAHEAD_M` ahead: with the drives' 4 m,
    at the recovery suite's 5 m/s, the car's steering-rate limit turns a 30 deg start into a weave
    of +-30 deg that never settles (0 of 12 recovered on six towns; 12 of 12 at 6 m).
    """

    reads_lidar = False

    def __init__(self, params: DriverParams = DriverParams(steer_noise_std=0.0, min_lookahead=REFERENCE_LOOKAHEAD_M),
                 timing_sigma: float = 0.0,
                 timing_length: float = 30.0) -> None:
        if timing_sigma < 0 or not timing_length > 0:
            raise ValueError("timing_sigma must be >= 0 m and timing_length > 0 m")
        self.params, self.timing_sigma, self.timing_length = params, timing_sigma, timing_length
        self.label = ("expert (reference: true pose, not learned)" if not timing_sigma else
                      f"expert (reference: true pose placed {timing_sigma:g} m along the road, not learned)")
        self.driver: ExpertDriver | None = None

    def begin(self, route: RouteMapper, path: LanePath) -> None:
        self.driver = ExpertDriver(path, np.random.default_rng(0), self.params)
        self._started = False
        self._rng = np.random.default_rng([abs(int(n)) for n in path.nodes[:3]])  # the same error on the same route
        self._error = self._rng.normal(0.0, self.timing_sigma)
        self._distance = 0.0

    def reset(self, moved: np.ndarray | None = None) -> None:
        pass  # pure pursuit keeps no state worth forgetting

    def steering_pose(self, truth: VehicleState) -> VehicleState:
        """The pose the expert steers from: the true one, moved on by the timing error."""
        if not self.timing_sigma:
            return truth
        keep = math.exp(-max(truth.distance - self._distance, 0.0) / self.timing_length)  # exact OU step
        self._error = keep * self._error + self._rng.normal(0.0, self.timing_sigma * math.sqrt(1.0 - keep * keep))
        self._distance = truth.distance
        return replace(truth, x=truth.x + self._error * math.cos(truth.yaw), y=truth.y + self._error * math.sin(truth.yaw))

    def control(self, frame: Frame) -> float:
        pose = self.steering_pose(frame.truth)
        if not self._started:  # the episode may start anywhere along the path
            self.driver.s = self.driver.path.project(pose.x, pose.y)[0]
            self._started = True
        return self.driver.act(pose).curvature


@dataclass
class Town:
    """A simulated town ready to drive: its OSM file, road network, world mesh and LiDAR."""

    osm: Path
    network: RoadNetwork
    world: World
    lidar: LidarSensor

    @classmethod
    def load(cls, osm: str | Path, lidar: LidarConfig = LidarConfig(), seed: int = 0) -> Town:
        network = read_osm(osm)
        world = build_world(network, seed=seed)
        return cls(Path(osm), network, world, LidarSensor(world, lidar))

    def route_mapper(self, path: LanePath, config: MapConfig = MapConfig()) -> RouteMapper:
        """The route as a navigation system hands it over: the centre-line polyline in lat/lon."""
        lat, lon = self.network.projection.to_latlon(path.centreline[:, 0], path.centreline[:, 1])
        return RouteMapper(self.osm, np.stack([lat, lon], axis=1), config)


@dataclass(frozen=True)
class LoopConfig:
    """Safety-driver thresholds, failures (LiDAR, and odometry: none unless asked), the car, the
    speed profile and the GPS error (m per axis, sensors.CoarseGps) of the closed loop."""

    faults: FaultConfig | None = FaultConfig()
    max_offset: float = metrics.MAX_OFFSET
    max_heading: float = metrics.MAX_HEADING
    stop_on_intervention: bool = False
    stop_when_stable: bool = False  # end once stable for metrics.STABLE_HOLD s: a recovery trial is decided
    vehicle: VehicleParams = VehicleParams()
    speed: DriverParams = DriverParams()  # speed profile only (cruise, lateral-acceleration limit)
    map: MapConfig = MapConfig()
    gps_sigma: float = GPS_SIGMA_M
    odometry_faults: OdometryFaultConfig | None = None


@dataclass(frozen=True)
class Step:
    """One frame of an episode as an observer sees it: the sensors' frame (with the simulator's
    true state), where the car is on the route (s, offset, heading_error), the command it drove, the
    controller's latency, the runtime's StepInfo (None for the reference), the failures injected
    ("+"-joined, "" for none), and whether the safety driver had just stepped in."""

    frame: Frame
    s: float
    offset: float
    heading_error: float
    command: float
    latency: float
    info: StepInfo | None
    fault: str
    intervened: bool


class Observer(Protocol):
    """Watches an episode frame by frame (`run_episode`'s observers): the episode's start (the
    town, the lane path and the controller), every Step, and the finished Episode."""

    def begin(self, town: Town, path: LanePath, controller: Controller) -> None: ...

    def step(self, step: Step) -> None: ...

    def end(self, episode: Episode) -> None: ...


class _Trace:
    """The observer whose rows make the Episode: one value per frame of each trace field."""

    FIELDS = ("t", "x", "y", "s", "offset", "heading_error", "distance", "curvature", "policy", "prediction",
              "variance", "fusion_age", "latency", "fault", "degraded", "failed", "predictions", "variances")
    PER_FRAME = ("fault", "degraded", "failed", "predictions", "variances")  # kept as lists, not one array

    def __init__(self) -> None:
        self.rows: dict[str, list] = {k: [] for k in self.FIELDS}

    def step(self, step: Step) -> None:
        state, info = step.frame.truth, step.info
        for key, value in (("t", state.t), ("x", state.x), ("y", state.y), ("s", step.s),
                           ("offset", step.offset), ("heading_error", step.heading_error),
                           ("distance", state.distance), ("curvature", step.command),
                           ("policy", info.command if info else math.nan),
                           ("prediction", info.prediction[0] if info else math.nan),
                           ("variance", info.variance[0] if info else math.nan),
                           ("fusion_age", info.fusion_age_m if info else math.nan),
                           ("latency", info.latency_s if info else step.latency), ("fault", step.fault),
                           ("degraded", "+".join(dict.fromkeys(info.inputs)) if info else ""),
                           ("failed", "+".join(info.failed) if info else ""),
                           ("predictions", info.prediction if info else NO_LOOKAHEADS),
                           ("variances", info.variance if info else NO_LOOKAHEADS)):
            self.rows[key].append(value)


@dataclass
class Episode:
    """Per-frame record of one closed-loop run, and its interventions.

    Arrays [F]: t, x, y (rear axle, m), s (route position, m), offset (m, left +), heading_error
    (rad), distance (travelled, m), curvature (command driven, 1/m), policy (the policy's fused
    command within the car's curvature limit, `StepInfo.command`: the curvature when it steers,
    its own when it rides beside the driver (Shadow); NaN for the reference), prediction (x_0 of
    the policy; NaN for the reference), variance (of x_0; NaN without one), fusion_age (m: how
    far back the fused predictions were made, `Fused.age_m`; NaN for the reference), latency
    (controller's s), fault (the LiDAR and odometry failure kinds active, "+"-joined, or "").
    interventions: (t, s, x, y) each. wall_s: wall time of the loop.
    degraded [F]: the inputs the runtime dropped or replaced that frame, "+"-joined in the order
    it said them, each once (`StepInfo.inputs`, e.g. "returns+speed"; "" for none and for the
    reference); failed [F]: likewise the odometry inputs predicted past the runtime's bound
    (`StepInfo.failed`).
    """

    controller: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    s: np.ndarray
    offset: np.ndarray
    heading_error: np.ndarray
    distance: np.ndarray
    curvature: np.ndarray
    policy: np.ndarray
    prediction: np.ndarray
    variance: np.ndarray
    fusion_age: np.ndarray
    latency: np.ndarray
    fault: list[str]
    interventions: list[tuple[float, float, float, float]]
    wall_s: float
    junctions: list[tuple[float, float, int]] = field(default_factory=list)  # (s, turn, node)
    degraded: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    predictions: list[np.ndarray] = field(default_factory=list)  # [F] of [K]: every lookahead's x_k ([0] for the reference)
    variances: list[np.ndarray] = field(default_factory=list)  # [F] of [K]: their variances (NaN without a NIG head)

    @property
    def distance_m(self) -> float:
        return float(self.distance[-1]) if len(self.distance) else 0.0

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) + 0.1 if len(self.t) else 0.0

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.nan


def run_episode(town: Town, path: LanePath, controller: Controller, seed: int,
                config: LoopConfig = LoopConfig(), start_s: float = 0.0, rotation: float = 0.0,
                distance_m: float | None = None, duration_s: float | None = None,
                observers: Sequence[Observer] = ()) -> Episode:
    """Drive `controller` along `path` from arc length start_s, yaw rotated by `rotation` rad
    (CCW +), until `distance_m` metres of route progress or `duration_s` seconds (or the route's
    end). `seed` fixes all sensor noise and the failures: the same arguments give the same run.
    `observers` see every frame (Observer; a recording, eval.recording), after the episode's own
    trace, which is one of them."""
    if distance_m is None and duration_s is None:
        raise ValueError("give distance_m or duration_s")
    rng_speed, rng_imu, rng_gps, rng_wheel, rng_lidar, rng_fault, rng_odometry_fault = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(7))  # the first six as before
    params = config.vehicle
    speed_driver = ExpertDriver(path, rng_speed, config.speed)  # its speed profile only
    speed_driver.s = start_s
    (x0, y0), yaw0 = path.at(start_s)
    start_speed = float(speed_driver.speed_profile[int(np.searchsorted(path.s, start_s))])
    car = Vehicle(params, x=float(x0), y=float(y0), yaw=yaw0 + rotation, speed=start_speed)
    ins = OxtsSensor(town.network.projection, rng_imu, gps=CoarseGps(rng_gps, sigma=config.gps_sigma))
    wheel = WheelOdometry(rng_wheel)
    faults = FaultInjector(config.faults, int(rng_fault.integers(2**31))) if config.faults else None
    odometry_faults = (OdometryFaultInjector(config.odometry_faults, int(rng_odometry_fault.integers(2**31)))
                       if config.odometry_faults else None)
    controller.begin(town.route_mapper(path, config.map), path)
    trace = _Trace()
    for observer in observers:
        observer.begin(town, path, controller)
    end_s = min(start_s + (distance_m if distance_m is not None else math.inf),
                path.length - config.speed.max_lookahead)
    t_end = math.inf if duration_s is None else duration_s
    interventions: list[tuple[float, float, float, float]] = []
    progress, stable_since = start_s, None
    wall = time.perf_counter()
    while True:
        state = car.state
        s, offset, lane_heading = path.project(state.x, state.y, progress)
        progress = max(progress, s)
        if progress >= end_s or state.t >= t_end:
            break
        heading_error = metrics.wrap_angle(state.yaw - lane_heading)
        intervened = metrics.needs_intervention(offset, heading_error, config.max_offset, config.max_heading)
        if intervened:
            interventions.append((state.t, progress, state.x, state.y))
            if config.stop_on_intervention:
                break
            (px, py), th = path.at(progress)
            moved = np.array([px - state.x, py - state.y])
            state = car.place(float(px), float(py), th, curvature=float(np.interp(progress, path.s, path.curvature)))
            controller.reset(moved)
            offset, heading_error = 0.0, 0.0
        stable_since = (state.t if stable_since is None else stable_since) \
            if metrics.is_stable(offset, heading_error) else None
        speed = speed_driver.act(state).speed
        pose = town.world.sensor_pose(state.x, state.y, state.yaw, params.wheelbase)
        scan = town.lidar.scan(pose, rng_lidar) if getattr(controller, "reads_lidar", True) else NO_RETURNS
        fault = None
        if faults is not None:
            scan, fault = faults.apply(scan, state.distance)
        packet = ins.packet(state, z=pose[2], roll=pose[5], pitch=pose[4])
        stamp, wheel_speed, odometry_fault = state.t, wheel.measure(state.speed), None
        if odometry_faults is not None:
            stamp, wheel_speed, odometry_fault = odometry_faults.apply(stamp, wheel_speed, state.distance)
        fault = "+".join(k for k in (fault, odometry_fault) if k) or None
        frame = Frame(state.t, scan, Odometry(stamp, wheel_speed, float(packet["wz"])),
                      GpsFix(float(packet["lat"]), float(packet["lon"]), float(packet["yaw"])), state)
        tic = time.perf_counter()
        kappa = controller.control(frame)
        latency = time.perf_counter() - tic
        info = getattr(getattr(controller, "runtime", None), "last", None)
        step = Step(frame, progress, offset, heading_error, kappa, latency, info, fault or "", intervened)
        for observer in (trace, *observers):
            observer.step(step)
        if config.stop_when_stable and stable_since is not None and state.t - stable_since >= metrics.STABLE_HOLD - 1e-9:
            break  # metrics.recovery_time sees the hold in the record
        car.step(kappa, speed)
    wall = time.perf_counter() - wall
    rows = trace.rows
    arrays = {k: np.asarray(v, dtype=float) for k, v in rows.items() if k not in _Trace.PER_FRAME}
    junctions = [(j.s, j.turn, j.node) for j in path.junctions if start_s <= j.s <= progress]
    episode = Episode(controller.label, fault=rows["fault"], interventions=interventions, wall_s=wall,
                      junctions=junctions, degraded=rows["degraded"], failed=rows["failed"],
                      predictions=rows["predictions"], variances=rows["variances"], **arrays)
    for observer in observers:
        observer.end(episode)
    return episode


def episode_metrics(ep: Episode) -> dict[str, float]:
    """The lane-keeping figures of an episode (metrics.py definitions), and how many of its frames
    the runtime degraded (`Episode.degraded`) and had its odometry failed in (`Episode.failed`)."""
    mean_off, max_off = metrics.offset_stats(ep.offset)
    after_reset = {round(t, 6) for t, *_ in ep.interventions}
    valid = np.array([round(t, 6) not in after_reset for t in ep.t[1:]], dtype=bool)
    return {
        "distance_m": ep.distance_m,
        "duration_s": ep.duration_s,
        "interventions": len(ep.interventions),
        "interventions_per_km": metrics.interventions_per_km(len(ep.interventions), ep.distance_m),
        "mean_offset_m": mean_off,
        "max_offset_m": max_off,
        "smoothness": metrics.curvature_smoothness(ep.curvature, valid),
        "realtime_factor": ep.realtime_factor,
        "latency_ms_median": float(np.median(ep.latency) * 1000) if len(ep.latency) else math.nan,
        "degraded_frames": sum(map(bool, ep.degraded)),
        "failed_frames": sum(map(bool, ep.failed)),
    }
