"""The deployment runtime: scan + odometry + GPS + route -> policy -> fusion -> curvature command.

`Runtime.step` is all a car (or the closed-loop simulator, which drives the same object) calls
once per LiDAR frame. It prepares the scan exactly as `lidarnav prepare` did for training
(`data.points.prepare_points` at the cache's voxel size and range filter), renders the
heading-up route map when the policy takes maps (`data.routemap`, the same renderer and the same
in-order route matching as the cache) at the position the cache drew it at: the LiDAR-localised
one (`data.localise`, the same filter stepped once per frame) or the GPS fix, runs the policy on the batch of one,
advances the odometry EKF to get the travelled distance d, and feeds the fusion buffer keyed by d
(Algorithm 1). It knows nothing of simulators or training.

The policy is a `lidarnav.models.Policy` (or any module honouring its contract:
`policy(lidar: SparseTensor, route_map: Tensor [1, 2, S, S] in [0, 1] | None)` returns
`(x [1, K], nig)`, nig None for a deterministic head or (gamma, nu, alpha, beta) each [1, K]; a
truthy `uses_map` says it takes maps; a policy whose config has route_points > 0 is also given
the route ahead, `route` [1, P, 2], as a third argument) or a checkpoint file or role (`nav`:
`models.checkpoint.resolve_checkpoint`; read by `models.checkpoint.load_policy`; `stored_prepare`
gives the PrepareConfig it was trained with).
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from lidarnav.car import CarLimits
from lidarnav.data.drive import CORRUPT_RANGE_M
from lidarnav.data.localise import MapLocaliser, localiser_for
from lidarnav.data.points import prepare_points
from lidarnav.data.prepare import PrepareConfig
from lidarnav.data.routemap import ROUTE_CHANNEL, RouteMapper, match_to_route
from lidarnav.deploy.fusion import EvidentialFusion, Fused, FusionMode, VarianceKind
from lidarnav.deploy.odometry import OdometryEKF
from lidarnav.models.checkpoint import load_policy, resolve_checkpoint
from lidarnav.models.evidential import epistemic_var, predictive_var
from lidarnav.sparse import sparse_collate


@dataclass(frozen=True)
class Odometry:
    """One frame's proprioception: time (s), wheel speed (m/s), gyro yaw rate (rad/s); None = not measured."""

    t: float
    speed: float | None
    yaw_rate: float | None


@dataclass(frozen=True)
class GpsFix:
    """A GPS/INS reading: latitude, longitude (degrees) and INS heading (rad from east, CCW)."""

    lat: float
    lon: float
    heading: float


@dataclass(frozen=True)
class StepInfo:
    """What one step saw and did, for reports.

    prediction [K] and variance [K] (NaN for a deterministic head) are the policy's raw outputs;
    control / fused_variance / n / fusion_age_m come from the fusion (`Fused`: age_m, how far back
    the fused predictions were made); latency_s is the whole step's wall time;
    repeated: the scan was the previous one again (see Runtime's skip_repeated);
    degraded: the inputs dropped or replaced this frame and why, one sentence each, and `inputs`
    which input each is about ("scan", "returns", "time", "speed", "yaw_rate", "gps");
    failed: the odometry inputs ("time", "speed", "yaw_rate") predicted for longer than the
    runtime trusts a prediction (Runtime's predict_s): with "time" or "speed" among them the
    travelled distance is not trusted, and the command is this frame's own prediction, unfused;
    command: what `step` returned, the control within the car's curvature limit.
    """

    t: float
    d: float
    voxels: int
    prediction: np.ndarray
    variance: np.ndarray
    control: float
    fused_variance: float
    n: int
    progress: float | None
    latency_s: float
    repeated: bool = False
    fusion_age_m: float = 0.0
    degraded: tuple[str, ...] = ()  # the inputs dropped or replaced this frame, and why (Runtime.step)
    points_dropped: int = 0  # returns non-finite or beyond the LiDAR's range
    inputs: tuple[str, ...] = ()  # the input each `degraded` sentence is about
    failed: tuple[str, ...] = ()
    command: float = math.nan
    route_map: np.ndarray | None = None  # the route map [2, S, S] in [0, 1] the policy was given; None without


NO_RETURNS = np.zeros((0, 4), np.float32)
# How long the odometry EKF's prediction stands in for a missing or rejected wheel speed or yaw
# rate, or for a clock that does not advance, before the frame counts as an odometry failure:
# five frames at 10 Hz, over which a constant-speed prediction errs by at most
# max_decel t^2 / 2 = 0.5 m at the car's 4 m/s^2 (`lidarnav.car.CarLimits`), half a lookahead bin.
PREDICT_S = 0.5
# How far a wheel speed may change beyond what the car's acceleration allows since the last good
# one (m/s): the sensor's noise (a few cm/s) and wheel spin or lock-up, which the car's body does
# not follow; a 500 m/s spike, or 20 m/s in a frame, is still rejected.
SPEED_MARGIN = 1.0
# How far a yaw rate may exceed the steering lock driven at the speed (rad/s): the gyro's noise and
# bias (a few mrad/s) and the slip the kinematic model leaves out.
YAW_RATE_MARGIN = 0.1
# The largest error of a GPS fix (m): the paper's +-30 m, the coarse GPS the simulator models.
# Two fixes lie at most the distance driven between them plus twice this apart.
GPS_ERROR_M = 30.0
# The fewest rejected readings in a row, each plausible from the one before it, that are taken
# instead of the reference they were judged against (when they also outnumber the readings that
# agreed with it): the reference, not they, was the outlier (a first reading that was wrong). One
# reading is an outlier; three that agree are a state of things.
REANCHOR_READINGS = 3
TIME_ROUNDING_S = 1e-9  # below any frame time step: five steps of 0.1 s are 0.5 s, not past it


def clean_scan(scan, max_range: float = CORRUPT_RANGE_M) -> tuple[np.ndarray, int, str | None]:
    """A scan as the policy may read it: float32 [N, 4] (x y z reflectance), the rows that are
    finite and within `max_range` m of the sensor; the number of rows dropped; and why the whole
    scan was dropped (not numeric, not [N, >= 4]: a frame without LiDAR), else None.

    The default range, data.drive.CORRUPT_RANGE_M, lies past the HDL-64E's 120 m by more than its
    range noise: a clean scan is read bit for bit as before while a point 1,000 km out is dropped
    (a drive's reader refuses a frame with one)."""
    try:
        points = np.asarray(scan, dtype=np.float32)
    except (TypeError, ValueError):
        return NO_RETURNS, 0, f"scan not numeric ({type(scan).__name__}): no LiDAR this frame"
    if points.ndim != 2 or points.shape[1] < 4:
        return NO_RETURNS, 0, f"scan of shape {points.shape}, not [N, >= 4]: no LiDAR this frame"
    points = points[:, :4]
    with np.errstate(over="ignore", invalid="ignore"):  # a huge coordinate squares to inf: dropped
        kept = np.isfinite(points).all(axis=1) & ((points[:, :3] ** 2).sum(axis=1) <= max_range ** 2)
    dropped = int(len(points) - kept.sum())
    return (points[kept] if dropped else points), dropped, None


def _reading(value) -> tuple[float | None, str | None]:
    """A sensor reading as a finite float, or None and why not (not measured, not a number, not finite)."""
    if value is None:
        return None, "not measured"
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None, f"not a number ({type(value).__name__})"
    return (number, None) if math.isfinite(number) else (None, "not finite")


@dataclass
class _Gate:
    """Readings judged against the last one accepted, the reference: `plausible(reading, earlier)`
    says whether the car could have gone from the earlier reading to this one (a reading is a
    tuple whose last entry is the clock, time or distance, it was read at). A run of rejected
    readings, each plausible from the one before it, is accepted once it is REANCHOR_READINGS
    long and longer than the run of readings that agreed with the reference (`support`): the
    reference was the outlier (a wrong first reading). A reference that long readings agreed with
    is not outvoted: a fault that lasts is rejected while it lasts."""

    plausible: Callable[[tuple, tuple], bool]
    reference: tuple | None = None
    support: int = 0  # readings in a row that agreed with one another up to the reference
    run: list = field(default_factory=list)

    def check(self, reading: tuple) -> str:
        """"accepted", "rejected", or "re-anchored" (accepted after a run of rejected readings)."""
        if self.reference is None or self.plausible(reading, self.reference):
            self.reference, self.support, self.run = reading, self.support + 1, []
            return "accepted"
        self.run = self.run + [reading] if self.run and self.plausible(reading, self.run[-1]) else [reading]
        if len(self.run) < max(REANCHOR_READINGS, self.support + 1):
            return "rejected"
        self.reference, self.support, self.run = reading, len(self.run), []
        return "re-anchored"

    def reset(self) -> None:
        self.reference, self.support, self.run = None, 0, []


@dataclass
class _RouteTrack:
    """In-order matching of fixes to one route, as the cache matched a drive's fixes."""

    mapper: RouteMapper
    arc: np.ndarray = field(init=False)
    progress: float | None = None

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.mapper.route, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(seg)])

    def advance(self, xy: np.ndarray, window: float = 60.0) -> float:
        """Match a fix within `window` m of the previous match (the first over the whole route)."""
        route = self.mapper.route
        if self.progress is None:
            self.progress = float(match_to_route(xy[None], route)[0])
        else:
            lo = max(int(np.searchsorted(self.arc, self.progress - window)) - 1, 0)
            hi = min(int(np.searchsorted(self.arc, self.progress + window)) + 1, len(route) - 1)
            self.progress = float(self.arc[lo] + match_to_route(xy[None], route[lo:hi + 1])[0])
        return self.progress


def stored_prepare(record: dict) -> PrepareConfig | None:
    """The PrepareConfig of the training cache that a checkpoint dict (`models.checkpoint`) stored, if any."""
    prepare = record.get("prepare_config")
    return None if prepare is None else PrepareConfig.from_json(prepare)


class Runtime:
    """The deployed driver: `step(scan, odometry, gps, route)` -> curvature (1/m) once per frame.

    policy: a policy module (module docstring; put in eval mode here), a checkpoint path or a role
    of the checkpoint index (`lidar`, `nav`, ...);
    fusion: "none" (instantaneous control), "uniform", "evidential" or "evidential-aged" (the
    fusion's modes, passed on to fusion.EvidentialFusion at its default process noise); prepare: the
    PrepareConfig of the training cache (voxel size, range filter, K and spacing, map image;
    default: the checkpoint's, else PrepareConfig()); variance: which NIG variance weights the
    fusion; show_route=False blanks the route channel of the map (roads only: a navigation
    model asked to drive with no route, as in training's route dropout). K and the spacing come
    from the policy's config when it has one. skip_repeated=True (not the paper's) gives a scan
    identical to the previous one no weight in evidential fusion: a real scan never repeats to
    the bit, so it is a stalled driver re-sending its last message, whose prediction the variance
    cannot flag (the network is as sure of it as of the original). lead_s > 0 (not the paper's)
    commands the fused control for the place the car reaches lead_s seconds on, at the wheel
    speed: the curvature labels are what the car drove, and the steering's latency and rate limit
    drive a command that much later (fusion.EvidentialFusion, `ahead`; capped at the last lookahead).
    localise: draw the map at the LiDAR-localised position (True) or the GPS fix (False); default
    the cache's setting, as the policy was trained. fusion_window_s (not the paper's): fuse only
    the predictions of the last that many seconds (fusion.EvidentialFusion's window_s; None: all K).
    max_range: returns farther than this (m) are dropped as corrupt (`clean_scan`; default past the
    HDL-64E's 120 m by more than its range noise). limits: the car's (`lidarnav.car.CarLimits`):
    odometry the car cannot produce is rejected, and the command is kept within its curvature
    limit. predict_s: how long (s) the odometry's prediction stands in for missing or rejected
    readings before the frame is an odometry failure (`PREDICT_S`; `step`). gps_error_m: the
    largest error of a GPS fix (m), by which a fix is judged against the last (`GPS_ERROR_M`).
    `faults` counts, per input, the frames in which it was dropped or replaced since construction;
    `clock_offset` (s) is what the runtime adds to the sensor's times since their clock stepped (`_odometry`).
    """

    def __init__(self, policy: torch.nn.Module | str | os.PathLike, fusion: FusionMode = "evidential",
                 prepare: PrepareConfig | None = None, variance: VarianceKind = "epistemic",
                 odometry: OdometryEKF | None = None, show_route: bool = True, skip_repeated: bool = False,
                 lead_s: float = 0.0, localise: bool | None = None, fusion_window_s: float | None = None,
                 max_range: float = CORRUPT_RANGE_M, limits: CarLimits = CarLimits(),
                 predict_s: float = PREDICT_S, gps_error_m: float = GPS_ERROR_M) -> None:
        if not lead_s >= 0:
            raise ValueError(f"lead_s must be >= 0 s, got {lead_s}")
        if not (predict_s > 0 and gps_error_m >= 0):
            raise ValueError(f"predict_s must be > 0 s and gps_error_m >= 0 m, got {predict_s}, {gps_error_m}")
        if isinstance(policy, (str, os.PathLike)):
            policy, record = load_policy(resolve_checkpoint(policy))
            prepare = prepare or stored_prepare(record)
        self.prepare = prepare = prepare or PrepareConfig()
        self.policy = policy.eval()
        self.uses_map = bool(getattr(policy, "uses_map", False))
        self.uses_route = self.uses_map and bool(getattr(getattr(policy, "config", None), "route_points", 0))
        self.show_route = show_route
        self.skip_repeated = skip_repeated
        self.lead_s = lead_s
        self.max_range = max_range
        self.limits, self.predict_s, self.gps_error_m = limits, predict_s, gps_error_m
        self.faults: Counter[str] = Counter()
        self.localise = prepare.localise if localise is None else localise
        self._last_scan: np.ndarray | None = None
        config = getattr(policy, "config", None)
        k = getattr(config, "k", prepare.labels.k)
        spacing = getattr(config, "spacing", prepare.labels.spacing)
        if (k, spacing) != (prepare.labels.k, prepare.labels.spacing):
            raise ValueError(f"the policy predicts {k} lookaheads {spacing} m apart but the samples "
                             f"were prepared for {prepare.labels.k} at {prepare.labels.spacing} m")
        if self.uses_route and config.route_points != prepare.map.route_points:
            raise ValueError(f"the policy reads {config.route_points} route points but the samples were "
                             f"prepared with {prepare.map.route_points}")
        self.fusion = EvidentialFusion(k, spacing, fusion, variance, window_s=fusion_window_s)
        self._variance = epistemic_var if variance == "epistemic" else predictive_var
        self.odometry = odometry if odometry is not None else OdometryEKF()
        self.last: StepInfo | None = None
        self._track: _RouteTrack | None = None
        self._localiser: MapLocaliser | None = None
        self._localised_route: RouteMapper | None = None
        self._speed_gate = _Gate(self._speed_plausible)
        self._gps_gate = _Gate(self._fix_plausible)
        self._reset_odometry()

    def _reset_odometry(self) -> None:
        """Forget the odometry's past: the times of the last good readings, the clock's correction."""
        self._speed_gate.reset()
        self._gps_gate.reset()
        self._good_t = {"speed": None, "yaw_rate": None}  # (corrected) time of the last good reading
        self.clock_offset = 0.0  # added to the sensor's time after the clock stepped back or stalled
        self._frame_dt: float | None = None  # the last time step between frames, s
        self._stuck = 0  # frames in a row whose time did not advance

    def _speed_plausible(self, reading: tuple[float, float], earlier: tuple[float, float]) -> bool:
        """Whether the car's acceleration can take its speed from `earlier` to `reading` (speed, t)."""
        return abs(reading[0] - earlier[0]) <= self.limits.max_speed_change * (reading[1] - earlier[1]) + SPEED_MARGIN

    def _fix_plausible(self, reading: tuple[np.ndarray, float], earlier: tuple[np.ndarray, float]) -> bool:
        """Whether two GPS fixes (position m, travelled distance d m) lie no farther apart than the car
        drove between them and twice the GPS error."""
        return float(np.linalg.norm(reading[0] - earlier[0])) <= reading[1] - earlier[1] + 2.0 * self.gps_error_m

    def reset(self, moved: np.ndarray | None = None) -> None:
        """Forget the past (start-up, or after the safety driver handed back): fusion, EKF, route match.

        moved: how far (world m, east / north) a takeover moved the car, as its odometry logged the
        human's drive; the map localiser, the car's and not the policy's, carries its position
        along. Without it the localiser starts again from the next GPS fix (what it learnt of the
        GPS error stays).
        """
        self.fusion.reset()
        self.odometry.reset()
        self._reset_odometry()
        self._track = None
        if self._localiser is not None:
            self._localiser.reset(moved)
        self.last = None
        self._last_scan = None

    def _map(self, gps: GpsFix | None, route: RouteMapper | None, scan: np.ndarray,
             odometry: Odometry, d: float,
             notes: list[tuple[str, str]]) -> tuple[tuple[torch.Tensor, ...], float | None]:
        """The policy's map inputs: the route map [1, 2, S, S] in [0, 1] (black without a position)
        and, for a policy that reads them, the route points [1, P, 2]; and the route progress.
        d: the travelled distance, by which the fix is judged (`_fix`)."""
        if route is None:
            raise ValueError("this policy takes route maps: step() needs a route")
        if self._track is None or self._track.mapper is not route:
            self._track = _RouteTrack(route)
            self._gps_gate.reset()  # fixes of another route's frame
        if self.localise and self._localised_route is not route:  # one filter a route: a reset keeps it
            self._localiser, self._localised_route = localiser_for(route.network), route
        heading, position = self._fix(gps, route, d, notes)
        if self._localiser is not None and math.isfinite(odometry.t):  # no time yet: nothing to move by
            position = self._localiser.step(odometry.t, odometry.speed, heading, position, scan)
        progress = self._track.progress
        config = self.prepare.map
        points = np.zeros((config.route_points, 2), np.float32)
        if position is None or not math.isfinite(heading):
            image = np.zeros((2, config.size, config.size), np.uint8)  # GPS lost: what the cache renders then
        else:
            progress = self._track.advance(position)
            image = route.render_frame(position, heading, progress, config=config)
            if not self.show_route:
                image[ROUTE_CHANNEL] = 0
            elif self.uses_route:
                points = route.route_ahead(position, heading, progress, config=config)
        inputs = (torch.from_numpy(image)[None].to(torch.float32) / 255.0,)
        return inputs + ((torch.from_numpy(points)[None],) if self.uses_route else ()), progress

    def _fix(self, gps: GpsFix | None, route: RouteMapper, d: float,
             notes: list[tuple[str, str]]) -> tuple[float, np.ndarray | None]:
        """The GPS heading (NaN when lost) and the fix's position in the route's frame (None when
        lost or rejected), each loss said in `notes`. A fix farther from the last good one than
        the car drove since (d) and twice gps_error_m is rejected (`_Gate`: a run of them that
        agree is taken instead; the route is then matched anew, the old match having followed
        the outlier)."""
        if gps is None:
            notes.append(("gps", "gps not received: the map has no position"))
            return math.nan, None
        heading, why = _reading(gps.heading)
        if why:
            notes.append(("gps", f"gps heading {why}: the map is not drawn"))
        (lat, lat_why), (lon, lon_why) = _reading(gps.lat), _reading(gps.lon)
        if lat_why or lon_why:
            notes.append(("gps", f"gps fix {lat_why or lon_why}: the map has no position"))
            return math.nan if heading is None else heading, None
        position = route.fixes(lat, lon)[()]
        heading = math.nan if heading is None else heading
        if not np.isfinite(position).all():
            notes.append(("gps", f"gps fix ({lat:g}, {lon:g}) off the map's projection: the map has no position"))
            return heading, None
        reference = self._gps_gate.reference
        verdict = self._gps_gate.check((position, d))
        if verdict == "rejected":
            notes.append(("gps", f"gps fix {np.linalg.norm(position - reference[0]):.0f} m from the last good one, "
                                 f"farther than the {d - reference[1]:.0f} m driven since and twice the "
                                 f"{self.gps_error_m:g} m GPS error: rejected"))
            return heading, None
        if verdict == "re-anchored":
            notes.append(("gps", f"gps fix taken after {self._gps_gate.support} rejected fixes that agree: "
                                 "the last good one was the outlier; the route is matched anew"))
            self._track.progress = None
        return heading, position

    def _odometry(self, odometry: Odometry, notes: list[tuple[str, str]], failed: list[str]):
        """The EKF advanced by this frame's odometry; the wheel speed and the yaw rate it took
        (None where it took none).

        A time that is not finite, or does not advance past the last one, is rejected for the
        filter (the estimate stays where it was). When that has gone on for longer than predict_s
        (counted in frames of the last time step), the clock is taken to have stepped (back, or
        stalled): it is corrected to run on from the last time by the frames that passed, and
        stays corrected; before a first time step, or while the time is not finite, the frames
        fail the time instead. A gap of more than predict_s between times fails the time: the filter
        predicts over it.
        A speed or yaw rate that is missing or not finite, or that the car cannot produce, is left
        out, and the filter predicts it from its motion model: a speed beyond the car's
        max_speed, one its acceleration cannot reach from the last good one (`_Gate`, within
        SPEED_MARGIN), a yaw rate beyond its steering lock at the speed (within YAW_RATE_MARGIN).
        Past predict_s since its last good reading (or with none yet) the input has failed.
        Each of these is said in `notes`, each failure in `failed`."""
        ekf = self.odometry
        last = ekf.t
        t, why = _reading(odometry.t)
        t = None if t is None else t + self.clock_offset
        if t is None or (last is not None and t <= last):
            self._stuck += 1
            stuck_s = math.inf if self._frame_dt is None else self._stuck * self._frame_dt
            said = (f"time {odometry.t}" + (f" ({why})" if why else "")
                    + ("" if last is None else f" does not advance past the last, {last - self.clock_offset}"))
            if t is None or self._frame_dt is None or not self._past_bound(stuck_s):  # no step to correct by
                notes.append(("time", f"{said}: odometry not used"))
                if self._past_bound(stuck_s):
                    failed.append("time")
                return ekf.estimate(), None, None
            step = last + stuck_s - t  # the clock stepped back or stalls: on from the last time
            self.clock_offset += step
            t += step
            notes.append(("time", f"{said} for {self._stuck} frames: the clock is taken to have stepped by "
                                  f"{-step:+.3g} s and corrected"))
        self._stuck = 0
        if last is not None:
            if self._past_bound(t - last):
                notes.append(("time", f"time jumps {t - last:.3g} s, more than the {self.predict_s:g} s the odometry "
                                      "predicts over: failed"))
                failed.append("time")
            else:
                self._frame_dt = t - last
        speed, speed_why = _reading(odometry.speed)
        if speed is not None and abs(speed) > self.limits.max_speed:
            speed, speed_why = None, f"{speed:g} m/s is beyond the car's {self.limits.max_speed:g} m/s, rejected"
        elif speed is not None:
            reference = self._speed_gate.reference
            verdict = self._speed_gate.check((speed, t))
            if verdict == "rejected":
                speed, speed_why = None, (f"{speed:g} m/s is {abs(speed - reference[0]):.3g} m/s from the last good "
                                          f"one {t - reference[1]:.3g} s before, beyond the car's acceleration, "
                                          "rejected")
            elif verdict == "re-anchored":
                notes.append(("speed", f"speed {speed:g} m/s taken after {self._speed_gate.support} rejected speeds "
                                       "that agree: the last good one was the outlier"))
        moving = abs(ekf.estimate().speed if speed is None else speed)
        yaw_rate, yaw_why = _reading(odometry.yaw_rate)
        bound = self.limits.max_yaw_rate(moving) + YAW_RATE_MARGIN
        if yaw_rate is not None and abs(yaw_rate) > bound:
            yaw_rate, yaw_why = None, (f"{yaw_rate:g} rad/s is beyond the car's steering lock at {moving:.3g} m/s "
                                       f"({bound:.3g} rad/s with the margin), rejected")
        for name, value, why in (("speed", speed, speed_why), ("yaw_rate", yaw_rate, yaw_why)):
            good = self._good_t[name]
            if value is not None:
                self._good_t[name] = t
            elif good is not None and not self._past_bound(t - good):
                notes.append((name, f"{name} {why}: predicted"))
            else:
                since = "none measured yet" if good is None else f"{t - good:.3g} s since the last good one"
                notes.append((name, f"{name} {why}: predicted, {since}, past {self.predict_s:g} s: failed"))
                failed.append(name)
        return ekf.step(t, speed, yaw_rate), speed, yaw_rate

    def _past_bound(self, seconds: float) -> bool:
        """Whether a prediction over `seconds` is past predict_s (beyond the rounding of summed frame times)."""
        return seconds > self.predict_s + TIME_ROUNDING_S

    def _unfused(self, x: np.ndarray, variance: np.ndarray, ahead: float) -> Fused:
        """This frame's own prediction for the place `ahead` m on, interpolated between its
        lookaheads (what fusion "none" commands): the command when the distance is not trusted."""
        reach = np.arange(len(x)) * self.fusion.spacing
        return Fused(float(np.interp(ahead, reach, x)), float(np.interp(ahead, reach, variance)), 1)

    @torch.no_grad()
    def step(self, scan: np.ndarray, odometry: Odometry, gps: GpsFix | None = None,
             route: RouteMapper | None = None) -> float:
        """The fused curvature command for this frame; details of the step in `self.last`.

        scan: [N, >=4] points (x y z reflectance) in the sensor frame, possibly empty (a blackout).
        Bad sensor input degrades the step instead of stopping it, said in `self.last.degraded`:
        returns that are not finite or lie beyond `max_range` are dropped, a scan that is not
        [N, >= 4] numbers counts as a frame without LiDAR, bad odometry is handled as
        `_odometry` says and bad GPS fixes as `_fix` says. While the time or the speed has failed
        (`StepInfo.failed`) the travelled distance that keys the fusion is not trusted: the
        fusion is neither fed nor asked, and the command is this frame's own prediction
        (`_unfused`), as a LiDAR-only car without odometry would steer. The command is kept
        within the car's curvature limit.
        """
        start = time.perf_counter()
        notes: list[tuple[str, str]] = []  # (input, what happened to it)
        failed: list[str] = []
        scan, dropped, lost = clean_scan(scan, self.max_range)
        if lost:
            notes.append(("scan", lost))
        elif dropped:
            notes.append(("returns", f"{dropped} return(s) not finite or beyond {self.max_range:g} m: dropped"))
        repeated = (self.skip_repeated and len(scan) > 0 and self._last_scan is not None
                    and np.array_equal(scan, self._last_scan))
        if self.skip_repeated:
            self._last_scan = scan.copy()  # the caller may refill its buffer
        cfg = self.prepare
        coords, feats = prepare_points(scan[:, :4], cfg.voxel_size, cfg.min_range)
        lidar = sparse_collate([coords], [feats])
        est, speed, yaw_rate = self._odometry(odometry, notes, failed)
        speed = est.speed if speed is None else speed
        # what the map localiser may move by
        checked = Odometry(est.t, speed, est.yaw_rate if yaw_rate is None else yaw_rate)
        maps, progress = (self._map(gps, route, scan, checked, est.d, notes) if self.uses_map
                          else ((None,), None))
        x, nig = self.policy(lidar, *maps)
        x = x.reshape(-1).double().numpy()
        nig_np = None if nig is None else tuple(p.reshape(-1).double().numpy() for p in nig)
        if x.shape != (self.fusion.lookaheads,) or not np.isfinite(x).all():
            raise RuntimeError(f"the policy returned {x}, not {self.fusion.lookaheads} finite controls")
        ahead = min(self.lead_s * max(speed, 0.0), (self.fusion.lookaheads - 1) * self.fusion.spacing)
        variance = np.full_like(x, np.nan) if nig_np is None else self._variance(*nig_np[1:])
        if "time" in failed or "speed" in failed:
            fused = self._unfused(x, variance, ahead)
        else:
            fused = self.fusion.update(est.d, x, nig_np, evidence=not repeated, ahead=ahead, t=est.t)
        command = float(np.clip(fused.control, -self.limits.max_curvature, self.limits.max_curvature))
        inputs = tuple(name for name, _ in notes)
        self.faults.update(set(inputs))
        self.last = StepInfo(odometry.t, est.d, len(coords), x, variance, fused.control,
                             fused.variance, fused.n, progress, time.perf_counter() - start, repeated, fused.age_m,
                             tuple(said for _, said in notes), dropped, inputs, tuple(failed), command,
                             None if maps[0] is None else maps[0][0].numpy())
        return command
