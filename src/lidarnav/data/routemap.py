"""Heading-up bird's-eye route maps around the GPS fix.

The drive's map.osm is read by `lidarnav.data.osm.read_osm` (roads as polylines in local metres);
the route (route.json, lat/lon) and the logged GPS fixes are projected with the same
`LocalProjection`; each fix is matched to the route (`match_to_route`) and the map around it is
drawn heading-up with the logged yaw.

Image convention (used by rendering and by augmentation): uint8 [2, H, W]; channel 0 every road,
channel 1 the route, 255 on black. The car is at the image centre, facing up: row r, column c
shows the point x = (cy - r) * res metres ahead and y = (cx - c) * res metres to the left, with
(cy, cx) = ((H - 1) / 2, (W - 1) / 2) and res metres per pixel.

Beside the image, `MapConfig.route_points` > 0 (not the paper's) also gives the policy the route
ahead as points (`RouteMapper.route_ahead`): float32 [P, 2], the route centre line every
`route_step` metres from the matched point on, in the same frame (x forward, y left, metres).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lidarnav.data.drive import MANEUVERS

ROAD_CHANNEL, ROUTE_CHANNEL = 0, 1
ROUTE_FLOOR = 64  # a faded route's brightness at MapConfig.route_fade metres ahead and beyond


def pixels_to_metres(
    rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (row, col) -> sensor-frame (x forward, y left) metres."""
    cy, cx = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    return (cy - np.asarray(rows)) * resolution, (cx - np.asarray(cols)) * resolution


def metres_to_pixels(
    x: np.ndarray, y: np.ndarray, shape: tuple[int, int], resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame (x forward, y left) metres -> fractional pixel (row, col)."""
    cy, cx = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    return cy - np.asarray(x) / resolution, cx - np.asarray(y) / resolution


@dataclass(frozen=True)
class MapConfig:
    """Map image: `size` pixels square covering `extent` metres (default 64 px, 80 m: 1.25 m/px).

    Roads are drawn `road_width` metres wide (at least one pixel) whatever their OSM width, so
    that the image shows the network, not carriageway detail the GPS noise would blur anyway.

    `route_fade` > 0 draws the route in the order it is driven: full brightness up to the car,
    then dimmer with every metre ahead, down to ROUTE_FLOOR at `route_fade` metres and beyond.
    Where a sharp corner's exit leg runs beside its approach, a binary route cannot say which
    stroke comes first, so where along the approach the corner is; the fade says it.

    `route_points` > 0 adds the route ahead as that many points `route_step` metres apart (module
    docstring): where the strokes of an acute corner's legs merge on the pixels, the points still
    say how far ahead the corner is and how sharp.
    """

    size: int = 64
    extent: float = 80.0
    road_width: float = 3.0
    route_width: float = 3.0
    route_fade: float = 0.0
    route_points: int = 0
    route_step: float = 2.0

    def __post_init__(self) -> None:
        if self.size < 8 or self.extent <= 0 or self.route_fade < 0 or self.route_points < 0 or self.route_step <= 0:
            raise ValueError(f"MapConfig needs size >= 8, extent > 0, route_fade >= 0, route_points >= 0 "
                             f"and route_step > 0: {self}")

    @property
    def resolution(self) -> float:
        """Metres per pixel."""
        return self.extent / self.size


def arc_lengths(line: np.ndarray) -> np.ndarray:
    """Arc length (m) at each vertex of a polyline [N, 2], 0 at the first."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


def point_at(line: np.ndarray, arc: np.ndarray, d: np.ndarray | float) -> np.ndarray:
    """Points [..., 2] at arc lengths `d` along a polyline [N, 2] whose vertices' arc lengths are
    `arc` (clamped to its ends)."""
    return np.stack([np.interp(d, arc, line[:, 0]), np.interp(d, arc, line[:, 1])], axis=-1)


def match_to_route(fixes: np.ndarray, route: np.ndarray, window: float = 60.0) -> np.ndarray:
    """Arc length (m) along the route polyline [R, 2] of the closest point to each fix [F, 2].

    Fixes are taken in driving order: after the first (matched over the whole route), each one is
    matched within `window` metres before or after the previous match, so a route that passes the
    same place twice is followed, not jumped. Non-finite fixes keep the previous match.
    """
    seg_a, seg_b = route[:-1], route[1:]
    seg_len = np.linalg.norm(seg_b - seg_a, axis=1)
    start = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    out = np.zeros(len(fixes))
    prev = None
    for i, p in enumerate(np.asarray(fixes, dtype=np.float64)):
        if not np.isfinite(p).all():
            out[i] = 0.0 if prev is None else prev
            continue
        d = seg_b - seg_a
        t = np.clip(((p - seg_a) * d).sum(1) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
        dist = np.linalg.norm(seg_a + t[:, None] * d - p, axis=1)
        s = start + t * seg_len
        if prev is not None:
            dist = np.where(np.abs(s - prev) <= window, dist, np.inf)
        prev = float(s[np.argmin(dist)])
        out[i] = prev
    return out


def route_turns(route: np.ndarray, junctions: np.ndarray, turn_angle: float = math.radians(30.0), reach: float = 15.0, snap: float = 5.0) -> np.ndarray:
    """Arc lengths (m) along the route [R, 2] where it turns at a junction [J, 2] (metres).

    A route vertex within `snap` m of a junction is a crossing; the route turns there when its
    direction `reach` m before and after differs by more than `turn_angle`.
    """
    if len(junctions) == 0:
        return np.zeros(0)
    arc = arc_lengths(route)
    near = np.linalg.norm(route[:, None, :] - junctions[None, :, :], axis=2).min(axis=1) <= snap
    s = arc[near]
    before, here, after = (point_at(route, arc, d) for d in (s - reach, s, s + reach))
    h_in = np.arctan2(*(here - before)[:, ::-1].T)
    h_out = np.arctan2(*(after - here)[:, ::-1].T)
    turn = np.abs((h_out - h_in + math.pi) % (2 * math.pi) - math.pi) > turn_angle
    return np.unique(s[turn])


def to_car_frame(xy: np.ndarray, position: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 2] (east, north m) -> (x forward, y left) metres of a car at `position`
    facing `yaw` (rad from east, CCW)."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(xy, dtype=np.float64) - position
    return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]


def heading_up_pixels(xy: np.ndarray, position: np.ndarray, yaw: float, shape: tuple[int, int],
                      resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 2] (east, north m) -> fractional (row, col) of a heading-up image around
    `position` facing `yaw` (rad from east, CCW)."""
    return metres_to_pixels(*to_car_frame(xy, position, yaw), shape, resolution)


class Polylines:
    """Polylines [N_i, 2] (m) drawn again and again around a moving position: `near` picks, in one
    vectorised test over all their vertices, those that may pass within `reach` (m, per axis) of
    it: some vertex lies within reach plus the line's longest segment (a line of fewer than two
    vertices never does)."""

    def __init__(self, lines: Sequence[np.ndarray]) -> None:
        self.lines = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
        self._kept = np.array([i for i, line in enumerate(self.lines) if len(line) >= 2], dtype=np.int64)
        kept = [self.lines[i] for i in self._kept]
        self._vertices = np.concatenate(kept) if kept else np.zeros((0, 2))
        self._starts = np.cumsum([0] + [len(line) for line in kept[:-1]], dtype=np.int64)
        self._longest = np.array([np.abs(np.diff(line, axis=0)).max() for line in kept])

    def __len__(self) -> int:
        return len(self.lines)

    def near(self, position: np.ndarray, reach: float) -> list[int]:
        """Indices of the lines that may pass within `reach` of `position` (east, north m)."""
        if not len(self._kept):
            return []
        gap = np.minimum.reduceat(np.abs(self._vertices - position).max(axis=1), self._starts)
        return self._kept[gap <= reach + self._longest].tolist()


def render_map(
    roads: Polylines | Sequence[np.ndarray], route: np.ndarray | None, position: np.ndarray, yaw: float, config: MapConfig,
    car_arc: float = 0.0,
) -> np.ndarray:
    """Heading-up image uint8 [2, size, size] around `position` (east, north m), facing yaw (0 east, CCW).

    `roads` and `route` are polylines in the same metres; see the module docstring for the frame.
    `car_arc` is the car's arc length (m) along `route`, where a faded route (MapConfig.route_fade)
    starts to dim.
    """
    from PIL import Image, ImageDraw

    shape = (config.size, config.size)
    reach = config.extent * 0.75  # beyond the image corners (extent / sqrt(2))
    out = np.zeros((2, *shape), dtype=np.uint8)
    roads = roads if isinstance(roads, Polylines) else Polylines(roads)
    routes = Polylines([] if route is None else [route])
    for channel, lines, width in ((ROAD_CHANNEL, roads, config.road_width), (ROUTE_CHANNEL, routes, config.route_width)):
        image = Image.new("L", (config.size, config.size), 0)
        draw = ImageDraw.Draw(image)
        px = _stroke_px(width, config.resolution)
        for i in lines.near(position, reach):
            rows, cols = heading_up_pixels(lines.lines[i], position, yaw, shape, config.resolution)
            draw.line(list(zip(cols.tolist(), rows.tolist())), fill=255, width=px, joint="curve")
        out[channel] = np.asarray(image)
    if route is not None and config.route_fade > 0:
        _fade(out[ROUTE_CHANNEL], np.asarray(route, dtype=np.float64), position, yaw, config, car_arc)
    return out


def _stroke_px(width: float, resolution: float) -> int:
    """Pixels wide a stroke of `width` m is drawn: odd, so that it is centred on the line."""
    return 2 * max(0, round((width / resolution - 1) / 2)) + 1


def _fade(image: np.ndarray, route: np.ndarray, position: np.ndarray, yaw: float, config: MapConfig,
          car_arc: float) -> None:
    """Dim the drawn route pixels of `image` [H, W] in place by how far ahead along the route they
    lie: each takes the brightness of the nearest-driven route point within its stroke, so where
    two legs' strokes touch, the leg driven first stays on top."""
    rows, cols = np.nonzero(image)
    if not len(rows):
        return
    arc = arc_lengths(route)
    step = config.resolution / 2
    along = np.linspace(0.0, arc[-1], max(2, int(math.ceil(arc[-1] / step)) + 1))
    points = point_at(route, arc, along)
    seen = np.abs(points - position).max(axis=1) <= config.extent * 0.75
    r, c = heading_up_pixels(points[seen], position, yaw, image.shape, config.resolution)
    fill = 255 - (255 - ROUTE_FLOOR) * np.clip((along[seen] - car_arc) / config.route_fade, 0.0, 1.0)
    reach = _stroke_px(config.route_width, config.resolution) / 2 + 0.75  # px: a lit pixel's centre to its line
    gap = np.hypot(rows[:, None] - r[None, :], cols[:, None] - c[None, :])
    near = gap <= np.maximum(reach, gap.min(axis=1, keepdims=True))  # a stray pixel takes its nearest point
    image[rows, cols] = np.rint(np.where(near, fill[None, :], 0.0).max(axis=1)).astype(np.uint8)


def _pose(position: np.ndarray, yaw: float) -> np.ndarray | None:
    """The position as float64 [2], or None where it or the heading is not finite (a frame
    without GPS: no map, no route points)."""
    p = np.asarray(position, dtype=np.float64)
    return p if np.isfinite(p).all() and np.isfinite(yaw) else None


class RouteMapper:
    """Route maps for the frames of a drive: its map.osm, route.json and logged GPS and yaw."""

    def __init__(self, map_path: str | os.PathLike, route_latlon: np.ndarray, config: MapConfig = MapConfig()) -> None:
        from lidarnav.data.osm import read_osm, street_count

        self.network = read_osm(map_path)
        self.config = config
        proj = self.network.projection
        self.roads = Polylines([road.xy for road in self.network.roads])
        self.route = np.stack(proj.to_xy(route_latlon[:, 0], route_latlon[:, 1]), axis=1)
        graph = self.network.graph()
        self.junctions = np.array(
            [[graph.nodes[n]["x"], graph.nodes[n]["y"]] for n in graph if street_count(graph, n) >= 3]
        ).reshape(-1, 2)
        self._arc = arc_lengths(self.route)

    def fixes(self, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        """GPS fixes (degrees) -> [..., 2] east/north metres in the map's frame."""
        return np.stack(self.network.projection.to_xy(lat, lon), axis=-1)

    def maneuvers(self, progress: np.ndarray, before: float = 20.0, after: float = 10.0) -> np.ndarray:
        """Maneuver codes (drive.MANEUVERS) from the route and map: turn from `before` metres ahead of
        a junction where the route turns until `after` metres past it, lane-stable elsewhere."""
        turns = route_turns(self.route, self.junctions)
        d = turns[None, :] - np.asarray(progress)[:, None]
        turning = ((d <= before) & (d >= -after)).any(axis=1)
        return np.where(turning, MANEUVERS.index("turn"), MANEUVERS.index("lane_stable")).astype(np.int8)

    def render_frame(self, position: np.ndarray, yaw: float, progress: float, behind: float = 20.0,
                     config: MapConfig | None = None) -> np.ndarray:
        """The map uint8 [2, size, size] at `position` (east, north m: the GPS fix or the localised
        estimate, `lidarnav.data.localise`), heading yaw (rad) and route progress (m), drawn as
        `config` says (default this mapper's: a policy's runtime passes the map its cache had).

        The route channel shows the route from `behind` metres before the matched point onwards,
        so the part already driven does not compete with the way ahead. A frame without a
        position or heading gets a black map, as when GPS is lost.
        """
        config = config or self.config
        p = _pose(position, yaw)
        if p is None:
            return np.zeros((2, config.size, config.size), dtype=np.uint8)
        cut = progress - behind
        route = np.concatenate([[point_at(self.route, self._arc, cut)], self.route[self._arc > cut]])
        return render_map(self.roads, route, p, float(yaw), config, car_arc=progress - max(cut, 0.0))

    def route_ahead(self, position: np.ndarray, yaw: float, progress: float,
                    config: MapConfig | None = None) -> np.ndarray:
        """The route ahead, float32 [route_points, 2]: its points every route_step metres along the
        route from `progress` (m) on (the last repeated past the route's end), in the frame of a
        car at `position` facing `yaw` (x forward, y left, m); config as in `render_frame`. All
        zeros without a position or heading, as the map is black then."""
        config = config or self.config
        p = _pose(position, yaw)
        if p is None:
            return np.zeros((config.route_points, 2), np.float32)
        points = point_at(self.route, self._arc, progress + config.route_step * np.arange(config.route_points))
        return np.stack(to_car_frame(points.reshape(-1, 2), p, float(yaw)), axis=1).astype(np.float32)

    def render(self, lat: np.ndarray, lon: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Maps uint8 [F, 2, size, size] at GPS fixes in driving order (lat, lon degrees; yaw rad)."""
        fixes = self.fixes(lat, lon)
        progress = match_to_route(fixes, self.route)
        return np.stack([self.render_frame(*args) for args in zip(fixes, yaw, progress)])
