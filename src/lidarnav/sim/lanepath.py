"""The lane path: the line the expert drives along a route, along the right lane centre.

`lane_path` turns a route (graph nodes, `sim.route`) into the path the expert drives: each road's
centre line shifted right to the middle of the right lane (two-way roads; one-way roads are
driven on their centre), joined at each junction by a transition curve (clothoid-arc-clothoid, or
a quintic for an S-bend) between points `corner_m` back and ahead of it whose curvature rises
from zero and falls back to zero (see `_bridge`), so a car can drive it; roads of a few metres
inside a junction are bridged over, and what still bends sharper than the car steers (the kinks
of OSM polylines) is smoothed (`_ease`). The path records where it passes each junction and how
sharply it turns there (`Junction`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lidarnav.sim import polyline
from lidarnav.sim.route import road_edge, road_turn


@dataclass(frozen=True)
class Junction:
    """Where the route passes an intersection: arc length s (m) on the path, node, turn (rad, left +)."""

    s: float
    node: int
    turn: float


@dataclass
class LanePath:
    """A densely sampled driving path: points [M, 2], arc length s [M], heading and curvature [M].

    `centreline` [P, 2] is the route along the road centre lines (what a route planner outputs).
    """

    nodes: list[int]
    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    junctions: list[Junction]
    centreline: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: float) -> tuple[np.ndarray, float]:
        """Point and heading at arc length s (clamped to the path)."""
        i = int(np.clip(np.searchsorted(self.s, s), 1, len(self.s) - 1))
        f = float(np.clip((s - self.s[i - 1]) / (self.s[i] - self.s[i - 1]), 0.0, 1.0))
        return self.xy[i - 1] + f * (self.xy[i] - self.xy[i - 1]), float(self.heading[i - 1])

    def project(self, x: float, y: float, s_hint: float | None = None,
                window: tuple[float, float] = (-10.0, 40.0)) -> tuple[float, float, float]:
        """(s, lateral offset, path heading) of the point nearest to (x, y); offset left +.

        With s_hint only the stretch [s_hint + window[0], s_hint + window[1]] is searched, so a
        path that passes near itself is not confused.
        """
        lo, hi = 0, len(self.s) - 1
        if s_hint is not None:
            lo = max(int(np.searchsorted(self.s, s_hint + window[0])) - 1, 0)
            hi = min(int(np.searchsorted(self.s, s_hint + window[1])) + 1, len(self.s) - 1)
            lo = min(lo, hi - 1)  # a hint past either end still searches the nearest stretch
        a, b = self.xy[lo:hi], self.xy[lo + 1:hi + 1]
        ab = b - a
        seg2 = np.maximum((ab ** 2).sum(1), 1e-12)
        p = np.array([x, y])
        t = np.clip(((p - a) * ab).sum(1) / seg2, 0.0, 1.0)
        foot = a + t[:, None] * ab
        i = int(np.argmin(((foot - p) ** 2).sum(1)))
        d = ab[i] / math.sqrt(seg2[i])
        rel = p - foot[i]
        return (float(self.s[lo + i] + t[i] * math.sqrt(seg2[i])),
                float(d[0] * rel[1] - d[1] * rel[0]), math.atan2(d[1], d[0]))


_TANGENTS = np.linspace(0.6, 2.0, 29)  # quintic tangent lengths tried, in chords
_RAMP_SHARES = np.linspace(0.2, 1.0, 17)  # shares of a turn taken in its spiral ramps, tried
_RAMP_M = 1.0  # a bridge's cost: its peak curvature + this x its steepest curvature change
# a junction's cut takes at most this share of each road, so that the cuts at a road's two ends
# leave a few metres of it between them; a smaller share (0.4 before) bound the sharpest corners
# (cuts of 33-35 m on roads of 75-80 m) and turned them tighter than corner_m
_MAX_CUT_SHARE = 0.48
# the lane path is eased (`_ease`) where it turns sharper than this over EASE_WINDOW_M m: above the
# bridges' own peaks (0.145 1/m at 145 deg, 0.156 over 4 m resampled), so that the paths of the
# procedural towns stay as they are, and under the car's 0.2 (VehicleParams.max_curvature), the
# rest left for the pursuit to catch up
EASE_CURVATURE = 0.165
EASE_WINDOW_M = 4.0
# a road shorter than this between two others (a link inside a junction of a dual carriageway, a
# node a few metres off: real OSM) is no lane: one bridge spans it, and its junctions are one passage
SHORT_ROAD_M = 9.0


def _quintic_bridge(p0, d0, p1, d1, step: float) -> tuple[np.ndarray, float]:
    """A quintic Hermite curve from p0 (direction d0) to p1 (direction d1) with zero second
    derivative at both ends, and its cost; points p0 to p1, dense enough that resampling the
    path at `step` by straight segments keeps the curvature. Any end geometry (an S-bend too)."""
    chord = float(np.linalg.norm(p1 - p0))
    n = max(int(math.ceil(6.0 * chord / step)), 2)
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    t2, t3, t4, t5 = t ** 2, t ** 3, t ** 4, t ** 5
    # basis of p0 (h0), chord-scaled d0 (g0) and d1 (g1); p1's is 1 - h0
    h0 = (1 - 10 * t3 + 15 * t4 - 6 * t5, -30 * t2 + 60 * t3 - 30 * t4, -60 * t + 180 * t2 - 120 * t3)
    g0 = (t - 6 * t3 + 8 * t4 - 3 * t5, 1 - 18 * t2 + 32 * t3 - 15 * t4, -36 * t + 96 * t2 - 60 * t3)
    g1 = (-4 * t3 + 7 * t4 - 3 * t5, -12 * t2 + 28 * t3 - 15 * t4, -24 * t + 84 * t2 - 60 * t3)

    def curve(k: int, tangent: float) -> np.ndarray:  # k-th derivative
        return (h0[k] * p0 + (float(k == 0) - h0[k]) * p1
                + tangent * chord * (g0[k] * d0 + g1[k] * d1))

    def cost(tangent: float) -> float:
        v, a = curve(1, tangent), curve(2, tangent)
        speed = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
        kappa = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / speed ** 3
        slope = np.gradient(kappa, t[:, 0]) / speed  # d kappa / d s
        return float(np.abs(kappa).max() + _RAMP_M * np.abs(slope).max())

    score, best = min((cost(tangent), tangent) for tangent in _TANGENTS)
    return curve(0, best), score


def _unit_spiral_turn(turn: float, share: float, n: int) -> tuple[np.ndarray, float]:
    """A left spiral-arc-spiral of peak curvature 1 turning by turn rad (> 0), its ramps taking
    `share` of it: n + 1 points from the origin heading +x, and its tangent length (start to the
    crossing of its end tangents; the curve is symmetric)."""
    ramp = share * turn  # each ramp's length: the curvature rises 0 -> 1 and turns it ramp / 2
    s = np.linspace(0.0, turn + ramp, n + 1)
    kappa = np.minimum.reduce([s / ramp, np.ones_like(s), (s[-1] - s) / ramp])
    ds = np.diff(s)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    xy = np.zeros((n + 1, 2))
    xy[1:, 0] = np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)
    xy[1:, 1] = np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)
    return xy, float(xy[-1, 0] - xy[-1, 1] * math.cos(turn) / math.sin(turn))


def _spiral_bridge(p0, d0, p1, d1, step: float) -> tuple[np.ndarray, float] | None:
    """A clothoid-arc-clothoid turn (the road designer's transition curve: the curvature ramps
    linearly with arc length, holds, ramps back) from p0 (direction d0) to p1 (direction d1), and
    its cost; None where the lanes' lines do not cross ahead of p0 and behind p1 (an S-bend).
    The turn is symmetric on the shorter tangent, the longer one continues straight."""
    turn = math.atan2(d0[0] * d1[1] - d0[1] * d1[0], float(d0 @ d1))
    if not math.radians(1.0) < abs(turn) < math.radians(170.0):
        return None
    # the corner where the lanes' lines cross: p0 + ahead d0 = p1 - behind d1
    ahead, behind = np.linalg.solve(np.stack([d0, d1], axis=1), p1 - p0)
    tangent = min(ahead, behind)
    if tangent <= 0.0:
        return None

    def peak(share: float) -> float:  # of the turn scaled to this tangent
        return _unit_spiral_turn(abs(turn), share, 256)[1] / tangent

    def cost(share: float) -> float:  # slope: the peak reached over the ramp's scaled length
        kappa = peak(share)
        return kappa + _RAMP_M * kappa ** 2 / (share * abs(turn))

    score, share = min((cost(share), share) for share in _RAMP_SHARES)
    radius = 1.0 / peak(share)
    n = max(int(math.ceil(6.0 * radius * abs(turn) * (1 + share) / step)), 2)
    unit, _ = _unit_spiral_turn(abs(turn), share, n)
    left = np.array([-d0[1], d0[0]]) * math.copysign(1.0, turn)
    corner = p0 + ahead * d0
    start = corner - tangent * d0
    turn_xy = start + radius * (unit[:, :1] * d0 + unit[:, 1:] * left)
    before, after = [p0] if ahead > tangent else [], [p1] if behind > tangent else []  # the straight
    return np.vstack(before + [turn_xy] + after), score


def _bridge(p0, d0, p1, d1, step: float) -> np.ndarray:
    """Interior points of a G2 bridge from p0 (direction d0) to p1 (direction d1).

    Its curvature is zero where it meets the straight lanes and rises continuously to its peak,
    so a car with a finite steering rate can follow it. (A cubic Hermite jumps to its highest
    curvature at the ends: 0.22 1/m into a right-angle right turn, beyond the car's 0.2.) Of a
    clothoid-arc-clothoid turn and a quintic, the one of least peak curvature + `_RAMP_M` x its
    steepest change: the spiral keeps a sharp turn's peak lowest (0.145 against the quintic's
    0.19 1/m at 145 deg, which puts a long turn into its middle), the quintic bridges S-bends.
    """
    candidates = [b for b in (_spiral_bridge(p0, d0, p1, d1, step), _quintic_bridge(p0, d0, p1, d1, step))
                  if b is not None]
    return min(candidates, key=lambda b: b[1])[0][1:-1]


def _ease(xy: np.ndarray, step: float, max_curvature: float, window: float, rounds: int = 1500) -> np.ndarray:
    """An evenly sampled polyline (spacing `step`) smoothed where it bends sharper than a car steers:
    while the heading turns by more than `max_curvature` x `window` over some `window` m, the
    points there (and `window` m either side) are averaged with their neighbours (1/4, 1/2, 1/4),
    which spreads a kink over the metres the curvature limit needs; the end points stay. A path
    within the limit is returned as it is. OSM ways are polylines with kinks at their vertices and
    junctions of very short roads, where real carriageways are smooth."""
    n = max(int(round(window / step)), 1)
    original = xy
    for _ in range(rounds):
        if len(xy) <= n + 2:
            break
        d = np.diff(xy, axis=0)
        h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        sharp = np.abs(h[n:] - h[:-n]) > max_curvature * n * step  # segment windows i .. i + n
        if not sharp.any():
            break
        hit = np.zeros(len(xy), dtype=bool)
        hit[np.flatnonzero(sharp) + n // 2 + 1] = True
        hit = np.convolve(hit, np.ones(3 * n + 1), mode="same") > 0
        hit[[0, -1]] = False
        i = np.flatnonzero(hit)
        xy = xy.copy() if xy is original else xy
        xy[i] = 0.25 * xy[i - 1] + 0.5 * xy[i] + 0.25 * xy[i + 1]
    return xy


def lane_offset(edge: dict) -> float:
    """Distance (m) from the road centre line to the driven lane centre, right positive."""
    return 0.0 if edge["oneway"] else edge["width"] / 4.0


def lane_path(graph, nodes: list[int], step: float = 0.5, corner_m: float = 9.0,
              smooth_m: float = 3.0) -> LanePath:
    """The right-lane path of a route given as graph nodes; see the module docstring.

    At a junction each road is cut `corner_m` m (at most `_MAX_CUT_SHARE` of its length) from the node, and
    the gap is bridged by `_bridge`; a sharper turn gets a longer bridge (corner_m scales
    with tan(turn / 2), so the turn radius stays about corner_m, on the inside lane of a right
    turn too). Roads shorter than `SHORT_ROAD_M` inside the route are spanned by the bridge of
    their junction, which counts as one passage. Where the path still turns sharper than
    `EASE_CURVATURE` (kinks of OSM polylines), it is eased (`_ease`).
    """
    if len(nodes) < 2:
        raise ValueError("a route needs at least two nodes")
    edges = [road_edge(graph, u, v) for u, v in zip(nodes[:-1], nodes[1:])]
    lengths = [float(np.linalg.norm(np.diff(e["geometry"], axis=0), axis=1).sum()) for e in edges]
    # the roads driven as lanes: a road under SHORT_ROAD_M between two others is bridged over
    kept = [i for i, length in enumerate(lengths) if i in (0, len(edges) - 1) or length >= SHORT_ROAD_M]
    roads = [edges[i] for i in kept]
    lanes = [polyline.offset_right(e["geometry"], lane_offset(e)) for e in roads]
    turns = [road_turn(a, b) for a, b in zip(roads[:-1], roads[1:])]
    # a right turn's lane lies inside the corner: cut further back, so that it keeps the radius
    inside = [0.5 * (lane_offset(a) + lane_offset(b)) if t < 0 else 0.0
              for a, b, t in zip(roads[:-1], roads[1:], turns)]
    cut = [(corner_m + d) * max(1.0, math.tan(min(abs(t), 2.6) / 2.0)) for t, d in zip(turns, inside)]
    pieces, junctions = [], []
    for i, lane in enumerate(lanes):
        length = lengths[kept[i]]
        start = min(cut[i - 1], _MAX_CUT_SHARE * length) if i > 0 else 0.0
        end = length - (min(cut[i], _MAX_CUT_SHARE * length) if i < len(turns) else 0.0)
        # the lane polyline's length differs from the centre line's by the offset at bends
        scale = float(np.linalg.norm(np.diff(lane, axis=0), axis=1).sum()) / length
        piece = polyline.cut(lane, start * scale, end * scale)
        if pieces:
            prev = pieces[-1]
            bridge = _bridge(prev[-1], polyline.end_direction(prev, True, 2.0), piece[0],
                             polyline.end_direction(piece, False, 2.0), step)
            pieces.append(bridge)
        pieces.append(piece)
    centre = np.vstack([edges[0]["geometry"]] + [e["geometry"][1:] for e in edges[1:]])
    joined = np.vstack(pieces)
    s_joined = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(joined, axis=0), axis=1))])
    xy, s = polyline.resample(joined, step)
    eased = _ease(xy, step, EASE_CURVATURE, EASE_WINDOW_M)
    if eased is not xy:  # smoothed: its spacing is no longer even
        xy, s = polyline.resample(eased, step)
    d = np.diff(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.append(heading, heading[-1])
    path = LanePath(list(nodes), xy, s, heading, np.zeros(len(s)), [], centre)
    # arc length along the built path at the middle of each bridge (pieces alternate lane, bridge):
    # the centre-line lengths overstate it, since every corner is cut
    along = s_joined[np.cumsum([len(p) for p in pieces]) - 1]
    for k, (a, b) in enumerate(zip(kept[:-1], kept[1:])):
        # one passage per bridge, placed at its junction's node (the middle of several joined by short roads)
        group = nodes[a + 1:b + 1]
        node = group[(len(group) - 1) // 2]
        nx_, ny_ = graph.nodes[node]["x"], graph.nodes[node]["y"]
        s_hint = min(0.5 * (along[2 * k] + along[2 * k + 1]), float(s[-1]))
        sj, _, _ = path.project(nx_, ny_, s_hint, window=(-30.0, 30.0))
        junctions.append(Junction(sj, node, turns[k]))
    path.junctions = junctions
    unwrapped = np.unwrap(heading)
    kappa = np.gradient(unwrapped, s)
    width = max(int(round(smooth_m / step)), 1)
    path.curvature = np.convolve(kappa, np.ones(width) / width, mode="same")
    return path

