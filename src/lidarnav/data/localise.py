"""Placing the route map by LiDAR: the scan's road surface registered to the map's carriageways.

A consumer GPS places the car to a few metres, and the error wanders slowly; a junction's
turn-in has to be placed to about a metre. Between junctions nothing along the road says where
the car is, but at a junction the side street's carriageway shows in the scan as a band of
asphalt, so the map can be slid onto it (the idea of map-based LiDAR localisation with
reflectivity, Levinson et al., RSS 2007, on OpenStreetMap carriageways instead of a prior
survey). Two parts:

- `RoadSurfaceRegistration.measure`: the scan's ground returns, their intensity corrected for
  the angle of incidence on flat ground, mark each cell of a heading-up grid as asphalt (dark)
  or not (sidewalk, verge, curb); the map's carriageways (each road at its OSM width, and the
  junction corners paved out to `kerb_radius_m`, `data.corners`) are drawn on the same grid;
  the correlation of the two over translations gives a likelihood, whose mean and covariance
  are the measurement. The heading comes from the INS (good to 0.1 deg), so only
  the translation is searched. Along a straight road the likelihood is flat along it and the
  covariance says so.
- `MapLocaliser`: a linear Kalman filter over the GPS reference point's position p and the GPS
  error b (an Ornstein-Uhlenbeck process per axis, as a receiver's error wanders): speed and
  heading move p, a fix measures p + b, a registration measures p. So a junction's registration
  carries along the road by odometry, and a GPS bias learnt there keeps the map placed after it.

The one data path: `lidarnav prepare` runs `localise_drive` over a drive's logged frames and draws
each sample's map at the result, and the deployment runtime steps the same filter once per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lidarnav.data.corners import KERB_RADIUS_M, JunctionCorner, junction_corners
from lidarnav.data.drive import Drive
from lidarnav.data.osm import RoadNetwork
from lidarnav.data.routemap import Polylines, heading_up_pixels, metres_to_pixels


@dataclass(frozen=True)
class LocaliserConfig:
    """Settings of the registration and the filter.

    Registration: a `grid_m` square grid of `cell_m` cells around the LiDAR; ground returns lie
    within `ground_band_m` of the road plane `mount_height_m` below the sensor, between
    `min_range_m` and `max_range_m`; a return whose incidence-corrected intensity is under
    `asphalt_below` is asphalt, up to `paint_above` it is not (paint and anything brighter is
    left out); translations up to `search_m` are searched; `temperature` scales the correlation
    into a log-likelihood (per unit of the score, a cell's agreement counting one).
    Filter: the GPS error has stationary `gps_sigma_m` per axis and correlation time `gps_tau_s`,
    plus white `gps_jitter_m`; odometry errs by `odometry_error` of the distance driven; a
    registration's covariance is at least `registration_floor_m` squared and is gated at a
    Mahalanobis distance of `gate`. `lever_arm_m`: the LiDAR stands that far ahead of the GPS
    reference point (the rear axle of the simulated car). `kerb_radius_m`: the map's junction
    corners are paved out to kerb arcs of this radius (0: the roads' strips alone).
    """

    cell_m: float = 0.5
    grid_m: float = 48.0
    search_m: float = 8.0
    mount_height_m: float = 1.73
    ground_band_m: float = 0.35
    min_range_m: float = 3.0
    max_range_m: float = 24.0
    asphalt_below: float = 0.16
    paint_above: float = 0.5
    temperature: float = 4.0
    kerb_radius_m: float = KERB_RADIUS_M
    gps_sigma_m: float = 3.0
    gps_tau_s: float = 60.0
    gps_jitter_m: float = 0.3
    odometry_error: float = 0.02
    registration_floor_m: float = 0.15
    gate: float = 4.0
    lever_arm_m: float = 1.35

    def __post_init__(self) -> None:
        positive = ("cell_m", "grid_m", "search_m", "mount_height_m", "ground_band_m", "max_range_m",
                    "temperature", "gps_sigma_m", "gps_tau_s", "gps_jitter_m", "registration_floor_m", "gate")
        bad = [name for name in positive if not getattr(self, name) > 0]
        if bad or not 0 <= self.min_range_m < self.max_range_m or self.odometry_error < 0:
            raise ValueError(f"LocaliserConfig needs positive {', '.join(positive)}, "
                             f"0 <= min_range_m < max_range_m and odometry_error >= 0: {self}")


@dataclass(frozen=True)
class Registration:
    """Where the scan says the LiDAR is: `xy` (world m) with covariance `cov` [2, 2] (m^2)."""

    xy: np.ndarray
    cov: np.ndarray


def road_surface(scan: np.ndarray, config: LocaliserConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Ground returns of a scan [N, >=4] (sensor frame) as (x, y, asphalt: bool), or None if too few."""
    scan = np.asarray(scan, dtype=np.float32)
    if scan.ndim != 2 or scan.shape[1] < 4 or len(scan) == 0:
        return None
    x, y, z, intensity = scan[:, 0], scan[:, 1], scan[:, 2], scan[:, 3]
    r = np.hypot(x, y)
    h = config.mount_height_m
    ground = (np.abs(z + h) < config.ground_band_m) & (r >= config.min_range_m) & (r <= config.max_range_m)
    ground &= np.isfinite(intensity)
    # a flat ground patch seen from height h at range r: cos(incidence) = h / sqrt(r^2 + h^2)
    reflectance = intensity[ground] * np.sqrt(r[ground] ** 2 + h * h) / h
    keep = reflectance <= config.paint_above
    if keep.sum() < 200:
        return None
    return x[ground][keep], y[ground][keep], reflectance[keep] < config.asphalt_below


class RoadSurfaceRegistration:
    """The LiDAR's position from one scan's road surface against the map's carriageways."""

    def __init__(self, roads: list[np.ndarray], widths: list[float], config: LocaliserConfig = LocaliserConfig(),
                 corners: list[JunctionCorner] = ()):
        if len(roads) != len(widths):
            raise ValueError(f"{len(roads)} roads but {len(widths)} widths")
        self.roads = Polylines(roads)
        self.widths = [float(w) for w in widths]
        self.corners = Polylines([np.vstack([c.corner, c.arc]) for c in corners])  # paved polygons
        self.config = config
        self.size = int(round(config.grid_m / config.cell_m))
        self.margin = int(round(config.search_m / config.cell_m))

    def evidence(self, scan: np.ndarray) -> np.ndarray | None:
        """Heading-up grid [size, size] around the LiDAR: +1 asphalt, -1 other ground, 0 unseen
        (the mean over a cell's returns), or None if the scan shows too little ground."""
        surface = road_surface(scan, self.config)
        if surface is None:
            return None
        x, y, asphalt = surface
        shape = (self.size, self.size)
        rows, cols = metres_to_pixels(x, y, shape, self.config.cell_m)
        rows, cols = np.round(rows).astype(np.int64), np.round(cols).astype(np.int64)
        inside = (rows >= 0) & (rows < self.size) & (cols >= 0) & (cols < self.size)
        cell = rows[inside] * self.size + cols[inside]
        vote = np.where(asphalt[inside], 1.0, -1.0)
        total = np.bincount(cell, minlength=self.size * self.size)
        score = np.bincount(cell, weights=vote, minlength=self.size * self.size)
        return (score / np.maximum(total, 1)).reshape(shape)

    def carriageways(self, position: np.ndarray, yaw: float) -> np.ndarray:
        """Heading-up grid [size + 2 margin]^2 around `position` (world m): +1 on a carriageway, -1 off."""
        from PIL import Image, ImageDraw

        n = self.size + 2 * self.margin
        shape = (n, n)
        image = Image.new("L", shape, 0)
        draw = ImageDraw.Draw(image)
        reach = n * self.config.cell_m * 0.75
        for i in self.roads.near(position, reach):
            rows, cols = heading_up_pixels(self.roads.lines[i], position, yaw, shape, self.config.cell_m)
            # PIL's pixel i spans [i, i + 1): its centre is at i + 0.5, ours at i
            draw.line(list(zip((cols + 0.5).tolist(), (rows + 0.5).tolist())), fill=255,
                      width=max(1, int(round(self.widths[i] / self.config.cell_m))), joint="curve")
        for i in self.corners.near(position, reach):
            rows, cols = heading_up_pixels(self.corners.lines[i], position, yaw, shape, self.config.cell_m)
            draw.polygon(list(zip((cols + 0.5).tolist(), (rows + 0.5).tolist())), fill=255)
        return np.where(np.asarray(image) > 0, 1.0, -1.0)

    def measure(self, scan: np.ndarray, guess: np.ndarray, yaw: float) -> Registration | None:
        """The LiDAR's world position near `guess` (m) at heading `yaw` (rad), or None without ground."""
        from scipy.signal import correlate

        evidence = self.evidence(scan)
        if evidence is None:
            return None
        seen = np.abs(evidence) > 0
        if seen.sum() < 50:
            return None
        score = correlate(self.carriageways(np.asarray(guess, dtype=np.float64), yaw), evidence, mode="valid", method="fft")
        loglik = (score - score.max()) / self.config.temperature
        weight = np.exp(loglik)
        weight /= weight.sum()
        # offset index (i, j) puts the map's cell (r + i, c + j) under the scan's (r + margin, c + margin):
        # the LiDAR stands (margin - i) cells ahead of the guess and (margin - j) cells to its left
        offsets = (self.margin - np.arange(score.shape[0])) * self.config.cell_m
        ahead, left = np.meshgrid(offsets, offsets, indexing="ij")
        mean = np.array([(weight * ahead).sum(), (weight * left).sum()])
        da, dl = ahead - mean[0], left - mean[1]
        cov = np.array([[(weight * da * da).sum(), (weight * da * dl).sum()],
                        [(weight * da * dl).sum(), (weight * dl * dl).sum()]])
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        floor = self.config.registration_floor_m ** 2 + self.config.cell_m ** 2 / 12.0
        return Registration(np.asarray(guess, dtype=np.float64) + rot @ mean, rot @ cov @ rot.T + floor * np.eye(2))


class MapLocaliser:
    """Kalman filter over [p, b]: the GPS reference point (world m) and the GPS error (m).

    Call `step` once per frame, in time order, with what arrived; `position` is the estimate of p
    to draw the map at. `reset` forgets the position (the car was moved, as by a safety driver)
    but keeps what it learnt of the GPS error; told how far the car was moved, it carries the
    position along instead.
    """

    def __init__(self, registration: RoadSurfaceRegistration | None, config: LocaliserConfig = LocaliserConfig()):
        self.registration = registration
        self.config = config
        self.state: np.ndarray | None = None
        self.cov: np.ndarray | None = None
        self._t: float | None = None
        self._motion: tuple[float | None, float] | None = None  # the last step's speed and heading
        self._gps_prior = (np.zeros(2), np.eye(2) * config.gps_sigma_m ** 2)  # b and its covariance
        self.last: Registration | None = None  # the last registration taken in, for reports

    @property
    def position(self) -> np.ndarray | None:
        return None if self.state is None else self.state[:2].copy()

    def reset(self, moved: np.ndarray | None = None) -> None:
        """The car was moved: by `moved` (world m, as its odometry logged the move), or unknown."""
        if self.state is not None and moved is not None:
            moved = np.asarray(moved, dtype=np.float64)
            self.state[:2] += moved
            self.cov[:2, :2] += np.eye(2) * (self.config.odometry_error * float(np.linalg.norm(moved))) ** 2
            self._motion, self.last = None, None  # placed anew: no motion from before the move
            return
        if self.state is not None:
            self._gps_prior = (self.state[2:].copy(), self.cov[2:, 2:].copy())
        self.state, self.cov, self._t, self._motion, self.last = None, None, None, None, None

    def _start(self, fix: np.ndarray) -> None:
        b, p_bb = self._gps_prior
        p_pp = p_bb + np.eye(2) * self.config.gps_jitter_m ** 2
        self.state = np.concatenate([fix - b, b])
        self.cov = np.block([[p_pp, -p_bb], [-p_bb, p_bb]])

    def _predict(self, dt: float, speed: float | None, heading: float) -> None:
        # The step runs from the last frame's motion to this one's: the mean speed and the mean
        # heading (the trapezoid rule, as labels.travelled_distance). This frame's speed alone
        # falls short all through a braking run-up to a junction (0.01 m a frame at 2 m/s^2).
        c = self.config
        last_speed, last_heading = self._motion if self._motion is not None else (speed, heading)
        speeds = [max(v, 0.0) for v in (speed, last_speed) if v is not None and math.isfinite(v)]
        moved = float(np.mean(speeds)) * dt if speeds else 0.0
        mean_heading = last_heading + 0.5 * math.remainder(heading - last_heading, 2.0 * math.pi)
        self.state[:2] += moved * np.array([math.cos(mean_heading), math.sin(mean_heading)])
        keep = math.exp(-dt / c.gps_tau_s)
        f = np.eye(4)
        f[2:, 2:] *= keep
        q = np.zeros((4, 4))
        q[:2, :2] = np.eye(2) * ((c.odometry_error * moved) ** 2 + 1e-6 * dt)
        q[2:, 2:] = np.eye(2) * c.gps_sigma_m ** 2 * (1.0 - keep * keep)
        self.state[2:] *= keep
        self.cov = f @ self.cov @ f.T + q

    def _update(self, z: np.ndarray, h: np.ndarray, r: np.ndarray, gate: float | None = None) -> bool:
        innovation = z - h @ self.state
        s = h @ self.cov @ h.T + r
        if gate is not None and innovation @ np.linalg.solve(s, innovation) > gate * gate:
            return False
        gain = self.cov @ h.T @ np.linalg.inv(s)
        self.state = self.state + gain @ innovation
        self.cov = (np.eye(4) - gain @ h) @ self.cov
        self.cov = (self.cov + self.cov.T) / 2.0
        return True

    def step(self, t: float, speed: float | None, heading: float, fix: np.ndarray | None,
             scan: np.ndarray | None = None) -> np.ndarray | None:
        """Advance to time t (s) by the speed (m/s) along the heading (rad from east, CCW), take in
        the GPS fix (world m, None or NaN when lost) and the scan's registration; returns the
        position estimate (None until a first fix)."""
        c = self.config
        if not math.isfinite(heading):
            return self.position  # nothing to move by; the next step covers the gap
        have_fix = fix is not None and bool(np.isfinite(fix).all())
        if self.state is None:
            if not have_fix:
                return None
            self._start(np.asarray(fix, dtype=np.float64))
        elif self._t is not None:
            if t < self._t:
                raise ValueError(f"localiser time went back: {t} after {self._t}")
            self._predict(t - self._t, speed, heading)
        self._t, self._motion = t, (speed, heading)
        gps_h = np.hstack([np.eye(2), np.eye(2)])
        if have_fix:
            self._update(np.asarray(fix, dtype=np.float64), gps_h, np.eye(2) * c.gps_jitter_m ** 2)
        self.last = None
        if scan is not None and self.registration is not None:
            forward = c.lever_arm_m * np.array([math.cos(heading), math.sin(heading)])
            found = self.registration.measure(scan, self.state[:2] + forward, heading)
            if found is not None and self._update(found.xy - forward, np.hstack([np.eye(2), np.zeros((2, 2))]),
                                                  found.cov, gate=c.gate):
                self.last = found
        return self.position


def localiser_for(network: RoadNetwork, config: LocaliserConfig = LocaliserConfig()) -> MapLocaliser:
    """A localiser registering scans to the carriageways of a `RoadNetwork` (osm.read_osm)."""
    roads = network.roads
    corners = junction_corners(roads, config.kerb_radius_m)
    return MapLocaliser(RoadSurfaceRegistration([r.xy for r in roads], [r.width for r in roads], config, corners),
                        config)


def localise_drive(drive: Drive, network: RoadNetwork, fixes: np.ndarray,
                   config: LocaliserConfig = LocaliserConfig()) -> np.ndarray:
    """Positions [len(drive), 2] (world m) of a logged drive's frames, from its GPS fixes [F, 2]
    (world m), OXTS forward speed and heading, and scans; NaN where a frame is unusable."""
    from tqdm import tqdm

    localiser = localiser_for(network, config)
    times, oxts = drive.oxts_timestamps, drive.oxts
    out = np.full((len(drive), 2), np.nan)
    for frame in tqdm(drive.frames(), total=len(drive), desc=f"localise {drive.name}", unit="frame", leave=False):
        i = frame.index
        position = localiser.step(float(times[i]), float(oxts["vf"][i]), float(oxts["yaw"][i]), fixes[i], frame.scan)
        if position is not None:
            out[i] = position
    return out
