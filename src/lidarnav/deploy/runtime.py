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
from dataclasses import dataclass, field

import numpy as np
import torch

from lidarnav.data.localise import MapLocaliser, localiser_for
from lidarnav.data.points import prepare_points
from lidarnav.data.prepare import PrepareConfig
from lidarnav.data.routemap import ROUTE_CHANNEL, RouteMapper, match_to_route
from lidarnav.deploy.fusion import EvidentialFusion, FusionMode, VarianceKind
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
    repeated: the scan was the previous one again (see Runtime's skip_repeated).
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


NO_RETURNS = np.zeros((0, 4), np.float32)
# The HDL-64E ranges to 120 m (datasheet); its returns near that range scatter a few centimetres
# beyond it (range noise), so the cut lies well past it: no genuine return is dropped and a clean
# scan is read bit for bit as before, while a corrupt one (a point 1,000 km out) is.
CORRUPT_RANGE_M = 200.0


def clean_scan(scan, max_range: float = CORRUPT_RANGE_M) -> tuple[np.ndarray, int, str | None]:
    """A scan as the policy may read it: float32 [N, 4] (x y z reflectance), the rows that are
    finite and within `max_range` m of the sensor; the number of rows dropped; and why the whole
    scan was dropped (not numeric, not [N, >= 4]: a frame without LiDAR), else None."""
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
    HDL-64E's 120 m by more than its range noise).
    """

    def __init__(self, policy: torch.nn.Module | str | os.PathLike, fusion: FusionMode = "evidential",
                 prepare: PrepareConfig | None = None, variance: VarianceKind = "epistemic",
                 odometry: OdometryEKF | None = None, show_route: bool = True, skip_repeated: bool = False,
                 lead_s: float = 0.0, localise: bool | None = None, fusion_window_s: float | None = None,
                 max_range: float = CORRUPT_RANGE_M) -> None:
        if not lead_s >= 0:
            raise ValueError(f"lead_s must be >= 0 s, got {lead_s}")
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

    def reset(self, moved: np.ndarray | None = None) -> None:
        """Forget the past (start-up, or after the safety driver handed back): fusion, EKF, route match.

        moved: how far (world m, east / north) a takeover moved the car, as its odometry logged the
        human's drive; the map localiser, the car's and not the policy's, carries its position
        along. Without it the localiser starts again from the next GPS fix (what it learnt of the
        GPS error stays).
        """
        self.fusion.reset()
        self.odometry.reset()
        self._track = None
        if self._localiser is not None:
            self._localiser.reset(moved)
        self.last = None
        self._last_scan = None

    def _map(self, gps: GpsFix | None, route: RouteMapper | None, scan: np.ndarray,
             odometry: Odometry) -> tuple[tuple[torch.Tensor, ...], float | None]:
        """The policy's map inputs: the route map [1, 2, S, S] in [0, 1] (black without a position)
        and, for a policy that reads them, the route points [1, P, 2]; and the route progress."""
        if route is None:
            raise ValueError("this policy takes route maps: step() needs a route")
        if self._track is None or self._track.mapper is not route:
            self._track = _RouteTrack(route)
        if self.localise and self._localised_route is not route:  # one filter a route: a reset keeps it
            self._localiser, self._localised_route = localiser_for(route.network), route
        heading = math.nan if gps is None else gps.heading
        position = None
        if gps is not None and all(math.isfinite(v) for v in (gps.lat, gps.lon)):
            position = route.fixes(gps.lat, gps.lon)[()]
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

    def _odometry(self, odometry: Odometry, degraded: list[str]):
        """The EKF advanced by this frame's odometry, and the wheel speed it took (None where it
        took none): a speed or yaw rate that is missing or not
        finite is left out (the filter predicts it from its motion model); a time that does not
        advance past the last one, or is not finite, is rejected for the filter (the estimate
        stays where it was). Each is said in `degraded`."""
        measured = []
        for name in ("speed", "yaw_rate"):
            value = getattr(odometry, name)
            ok = value is not None and math.isfinite(value)
            if not ok:
                degraded.append(f"{name} {'not measured' if value is None else 'not finite'}: predicted")
            measured.append(float(value) if ok else None)
        last = self.odometry.t
        if not math.isfinite(odometry.t) or (last is not None and odometry.t <= last):
            degraded.append(f"time {odometry.t} does not advance past {last}: odometry not used")
            return self.odometry.estimate(), measured[0]
        return self.odometry.step(odometry.t, *measured), measured[0]

    @torch.no_grad()
    def step(self, scan: np.ndarray, odometry: Odometry, gps: GpsFix | None = None,
             route: RouteMapper | None = None) -> float:
        """The fused curvature command for this frame; details of the step in `self.last`.

        scan: [N, >=4] points (x y z reflectance) in the sensor frame, possibly empty (a blackout).
        Bad sensor input degrades the step instead of stopping it, said in `self.last.degraded`:
        returns that are not finite or lie beyond `max_range` are dropped, a scan that is not
        [N, >= 4] numbers counts as a frame without LiDAR, and bad odometry is handled as
        `_odometry` says.
        """
        start = time.perf_counter()
        degraded: list[str] = []
        scan, dropped, lost = clean_scan(scan, self.max_range)
        if lost:
            degraded.append(lost)
        elif dropped:
            degraded.append(f"{dropped} return(s) not finite or beyond {self.max_range:g} m: dropped")
        repeated = (self.skip_repeated and len(scan) > 0 and self._last_scan is not None
                    and np.array_equal(scan, self._last_scan))
        if self.skip_repeated:
            self._last_scan = scan.copy()  # the caller may refill its buffer
        cfg = self.prepare
        coords, feats = prepare_points(scan[:, :4], cfg.voxel_size, cfg.min_range)
        lidar = sparse_collate([coords], [feats])
        est, speed = self._odometry(odometry, degraded)
        speed = est.speed if speed is None else speed
        checked = Odometry(est.t, speed, odometry.yaw_rate)  # what the map localiser may move by
        maps, progress = self._map(gps, route, scan, checked) if self.uses_map else ((None,), None)
        x, nig = self.policy(lidar, *maps)
        x = x.reshape(-1).double().numpy()
        nig_np = None if nig is None else tuple(p.reshape(-1).double().numpy() for p in nig)
        if not np.isfinite(x).all():
            raise RuntimeError(f"the policy returned a non-finite control {x}")
        ahead = min(self.lead_s * max(speed, 0.0), (self.fusion.lookaheads - 1) * self.fusion.spacing)
        fused = self.fusion.update(est.d, x, nig_np, evidence=not repeated, ahead=ahead, t=est.t)
        variance = np.full_like(x, np.nan) if nig_np is None else self._variance(*nig_np[1:])
        self.last = StepInfo(odometry.t, est.d, len(coords), x, variance, fused.control,
                             fused.variance, fused.n, progress, time.perf_counter() - start, repeated, fused.age_m,
                             tuple(degraded), dropped)
        return fused.control
