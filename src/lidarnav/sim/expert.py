"""The expert driver: pure pursuit along a lane path, with a human's disturbances, labelling every frame.

The expert is a pure-pursuit controller aiming at the lane centre (`sim.lanepath.LanePath`) whose
steering carries an Ornstein-Uhlenbeck disturbance (a human's hand is not exact): the car drifts
off the centre and the expert steers it back, so the logged curvature holds the recoveries a
policy must learn. (A disturbance of the pursuit *target* instead would make the car follow an
unobservable offset path: its labels carry almost no centring signal, and a policy trained on
them ignores lateral offset.) The speed follows a profile that slows for the path's curvature
(lateral-acceleration limit, braking ahead).

Every frame gets a maneuver label, as an annotator would give it: `turn` from `turn_before` m
before to `turn_after` m after a junction where the route turns by more than `turn_angle`;
`junk` where the car is off the lane centre by more than `junk_offset` m, heads off by more than
`junk_heading` rad or crawls under 1 m/s (lane-stable training data must not hold such frames);
`lane_stable` otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lidarnav.sim.lanepath import LanePath
from lidarnav.sim.vehicle import VehicleState


@dataclass(frozen=True)
class DriverParams:
    """Pure pursuit, speed profile, steering disturbance and labelling knobs (m, s, m/s, rad)."""

    cruise_speed: float = 10.0
    lat_accel: float = 1.8
    brake: float = 2.0
    lookahead_time: float = 0.8
    min_lookahead: float = 4.0
    max_lookahead: float = 12.0
    steer_noise_std: float = 0.012  # of the executed curvature (1/m): 0.2 m lateral std
    steer_noise_tau: float = 0.5
    # Swerves: every ~swerve_every m (0: never), outside turns, the driver holds a curvature of
    # up to +-swerve_curvature for swerve_s, then steers back: the log holds recoveries from
    # offsets and headings that the gentle disturbance never reaches. The swerve itself and the
    # swerve_margin m before it (whose future labels contain it) are labelled junk, and so are the
    # frames after it while the car still turns away from the path: the steering unwinds at its
    # rate limit, and until it has, the logged path (the label) goes on with the swerve.
    # With swerve_in_turns, a swerve that falls in a turn steers the pursuit's curvature times a
    # factor instead: U(0, 0.5) (turning late) or U(1.5, 2) (turning tight), so that the log also
    # holds recoveries inside turns.
    swerve_every: float = 0.0
    swerve_curvature: float = 0.03
    swerve_s: float = 1.0
    swerve_margin: float = 12.0
    swerve_in_turns: bool = False
    # Drifts: every ~drift_every m (0: never), outside turns, the driver steers for a line up to
    # drift_offset m left of the lane centre (towards the middle of the road) and holds it for
    # drift_m m, then steers back. The log then holds returns from a standing offset with the
    # heading straight, which swerves, already turning back as they pass through it, do not.
    # With drift_right_offset > 0, half the drifts go right instead, up to that much (the kerb is
    # nearer on that side). The drift and the swerve_margin m before it are junk.
    drift_every: float = 0.0
    drift_offset: float = 2.0
    drift_right_offset: float = 0.0
    drift_m: float = 20.0
    dt: float = 0.1
    turn_angle: float = math.radians(30.0)
    turn_before: float = 15.0
    turn_after: float = 10.0
    junk_offset: float = 2.5  # beyond these the car is off its lane: not driving to learn from
    junk_heading: float = 0.6

    def __post_init__(self) -> None:
        if not self.cruise_speed > 0:  # the speed profile would stop the car before it starts
            raise ValueError(f"the cruise speed must be positive, got {self.cruise_speed} m/s")
        if self.drift_every > 0 and not (self.drift_offset > 0 and self.drift_m > 0 and self.drift_right_offset >= 0):
            raise ValueError(f"a drift needs a positive offset and length, got {self.drift_offset} m "
                             f"(right {self.drift_right_offset} m) for {self.drift_m} m")


@dataclass(frozen=True)
class Command:
    """One frame of the expert: curvature (1/m), speed (m/s), maneuver label, path position s (m)."""

    curvature: float
    speed: float
    maneuver: str
    s: float
    lateral: float


class ExpertDriver:
    """Pure pursuit along a LanePath with a steering disturbance; `act(state)` once per frame."""

    def __init__(self, path: LanePath, rng: np.random.Generator, params: DriverParams = DriverParams()) -> None:
        self.path, self.rng, self.params = path, rng, params
        self.steer_noise = 0.0
        self.s = 0.0
        self.speed_profile = self._speed_profile()
        self._swerve_frames, self._swerve_kappa, self._swerve_factor = 0, 0.0, None
        self._unwinding, self._heading_err = False, 0.0
        self._drift_end, self._drift_offset = -math.inf, 0.0
        self._next_drift = self._schedule(params.drift_every, 0.0)
        self._next_swerve = self._schedule(params.swerve_every, 0.0)
        turn = np.zeros(len(path.s), dtype=bool)
        for j in path.junctions:
            if abs(j.turn) > params.turn_angle:
                turn |= (path.s >= j.s - params.turn_before) & (path.s <= j.s + params.turn_after)
        self._turn = turn

    def _speed_profile(self) -> np.ndarray:
        p = self.params
        v = np.minimum(p.cruise_speed, np.sqrt(p.lat_accel / np.maximum(np.abs(self.path.curvature), 1e-6)))
        ds = np.diff(self.path.s)
        for i in range(len(v) - 2, -1, -1):  # brake in time for what lies ahead
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * p.brake * ds[i]))
        return v

    def _schedule(self, every: float, after: float) -> float:
        """Where the next disturbance (swerve or drift) of one about every `every` m starts."""
        if every <= 0:
            return math.inf
        return after + self.params.swerve_margin + every * self.rng.uniform(0.5, 1.5)

    def _in_turn(self, s: float) -> bool:
        return bool(self._turn[min(int(np.searchsorted(self.path.s, s)), len(self._turn) - 1)])

    @property
    def finished(self) -> bool:
        return self.s >= self.path.length - self.params.max_lookahead

    def act(self, state: VehicleState) -> Command:
        """Curvature and speed commands for this frame, and its maneuver label."""
        p = self.params
        s, lateral, heading = self.path.project(state.x, state.y, self.s)
        self.s = max(self.s, s)
        keep = math.exp(-p.dt / p.steer_noise_tau)
        self.steer_noise = keep * self.steer_noise + p.steer_noise_std * math.sqrt(1 - keep * keep) * self.rng.normal()
        look = min(max(p.lookahead_time * state.speed, p.min_lookahead), p.max_lookahead)
        if self.s >= self._next_drift:  # scheduled past the last drift's end, so never inside one
            if self._in_turn(self.s) or self._in_turn(self.s + p.drift_m + look):
                self._next_drift = self.s + p.swerve_margin  # wait for a straight stretch
            else:
                self._drift_end = self.s + p.drift_m
                right = p.drift_right_offset > 0 and self.rng.random() < 0.5
                self._drift_offset = (-p.drift_right_offset if right else p.drift_offset) * self.rng.uniform(0.5, 1.0)
                self._next_drift = self._schedule(p.drift_every, self._drift_end)
        drifting = self.s < self._drift_end
        target, target_heading = self.path.at(self.s + look)
        if drifting:  # the line _drift_offset m left of the lane centre (negative: right)
            target = target + self._drift_offset * np.array([-math.sin(target_heading), math.cos(target_heading)])
        dx, dy = target[0] - state.x, target[1] - state.y
        c, n = math.cos(state.yaw), math.sin(state.yaw)
        fwd, left = c * dx + n * dy, -n * dx + c * dy
        pursuit = 2.0 * left / max(fwd * fwd + left * left, 1e-6)
        kappa = pursuit + self.steer_noise
        if self._swerve_frames == 0 and self.s >= self._next_swerve:
            in_turn = self._in_turn(self.s)
            if in_turn and not p.swerve_in_turns:  # wait for the next straight stretch
                self._next_swerve = self.s + p.swerve_margin
            else:
                self._swerve_frames = max(round(p.swerve_s / p.dt), 1)
                self._swerve_kappa = p.swerve_curvature * self.rng.uniform(0.4, 1.0) * self.rng.choice((-1.0, 1.0))
                self._swerve_factor = (self.rng.uniform(0.0, 0.5) if self.rng.random() < 0.5
                                       else self.rng.uniform(1.5, 2.0)) if in_turn else None
        heading_err = math.remainder(state.yaw - heading, 2 * math.pi)
        if self._unwinding and abs(heading_err) < abs(self._heading_err):
            self._unwinding = False  # turning back: the labels from here on are the recovery
        self._heading_err = heading_err
        swerving = self._swerve_frames > 0
        if swerving:
            kappa = self._swerve_kappa if self._swerve_factor is None else pursuit * self._swerve_factor
            self._swerve_frames -= 1
            if self._swerve_frames == 0:
                self._next_swerve = self._schedule(p.swerve_every, self.s)
                self._unwinding = True
        # speed: the profile a little ahead, to cover the actuation latency
        i = min(int(np.searchsorted(self.path.s, self.s + state.speed * 0.5)), len(self.path.s) - 1)
        if (swerving or self._unwinding or drifting or self.s >= self._next_swerve - p.swerve_margin
                or self.s >= self._next_drift - p.swerve_margin
                or abs(lateral) > p.junk_offset or abs(heading_err) > p.junk_heading or state.speed < 1.0):
            label = "junk"
        elif self._in_turn(self.s):
            label = "turn"
        else:
            label = "lane_stable"
        return Command(kappa, float(self.speed_profile[i]), label, self.s, lateral)
