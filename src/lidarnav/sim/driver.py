"""The expert driver: follows a route through the road graph along the right lane centre.

A route is a walk over `RoadNetwork.graph()` nodes. `lane_path` turns it into the path the
expert drives: each road's centre line shifted right to the middle of the right lane (two-way
roads; one-way roads are driven on their centre), joined at each junction by a transition curve
(clothoid-arc-clothoid, or a quintic for an S-bend) between points `corner_m` back and ahead of
it whose curvature rises from zero and falls back to zero (see `_bridge`), so a car can drive
it; roads of a few metres inside a junction are bridged over, and what still bends sharper than
the car steers (the kinks of OSM polylines) is smoothed (`_ease`). The expert is a pure-pursuit
controller aiming at the lane centre whose steering carries an Ornstein-Uhlenbeck disturbance
(a human's hand is not exact): the car drifts off the centre and the expert steers it back, so
the logged curvature holds the recoveries a policy must learn. (A disturbance of the pursuit
*target* instead would make the car follow an unobservable offset path: its labels carry almost
no centring signal, and a policy trained on them ignores lateral offset.) The speed follows a profile that slows for the path's curvature (lateral-acceleration
limit, braking ahead).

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

from lidarnav.sim.vehicle import VehicleState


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


def road_edge(graph, u: int, v: int) -> dict:
    """The shortest of the parallel edges u -> v."""
    data = graph.get_edge_data(u, v)
    if not data:
        raise ValueError(f"the route has no road from node {u} to node {v}")
    return min(data.values(), key=lambda e: e["length"])


def _cut(xy: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of polyline xy between arc lengths start and end (interpolated end points)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    inner = xy[(s > start) & (s < end)]
    ends = [np.array([np.interp(v, s, xy[:, 0]), np.interp(v, s, xy[:, 1])]) for v in (start, end)]
    return np.vstack([ends[0], inner, ends[1]])


def _offset_right(xy: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted `offset` m to its right (mitred vertices, miter length capped at 2x)."""
    d = np.diff(xy, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    vert = np.vstack([right[:1], right[:-1] + right[1:], right[-1:]])
    vert /= np.maximum(np.linalg.norm(vert, axis=1, keepdims=True), 1e-12)
    cos_half = np.vstack([[1.0], (vert[1:-1] * right[1:]).sum(1, keepdims=True), [1.0]])
    return xy + offset * vert / np.maximum(cos_half, 0.5)


def _direction(xy: np.ndarray, at_end: bool, span: float = 10.0) -> np.ndarray:
    """Unit travel direction over the last (at_end) or first `span` metres of a polyline."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    total = float(seg.sum())
    piece = _cut(xy, max(total - span, 0.0), total) if at_end else _cut(xy, 0.0, min(span, total))
    v = piece[-1] - piece[0]
    return v / max(float(np.linalg.norm(v)), 1e-12)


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


def _resample(xy: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    si = np.arange(0.0, s[-1], step)
    si = np.append(si, s[-1]) if s[-1] - si[-1] > 1e-6 else si
    return np.stack([np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])], axis=1), si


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
    lanes = [_offset_right(e["geometry"], lane_offset(e)) for e in roads]
    turns = [_turn(a, b) for a, b in zip(roads[:-1], roads[1:])]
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
        piece = _cut(lane, start * scale, end * scale)
        if pieces:
            prev = pieces[-1]
            bridge = _bridge(prev[-1], _direction(prev, True, 2.0), piece[0],
                             _direction(piece, False, 2.0), step)
            pieces.append(bridge)
        pieces.append(piece)
    centre = np.vstack([edges[0]["geometry"]] + [e["geometry"][1:] for e in edges[1:]])
    joined = np.vstack(pieces)
    s_joined = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(joined, axis=0), axis=1))])
    xy, s = _resample(joined, step)
    eased = _ease(xy, step, EASE_CURVATURE, EASE_WINDOW_M)
    if eased is not xy:  # smoothed: its spacing is no longer even
        xy, s = _resample(eased, step)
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


def _turn(into: dict, out_of: dict) -> float:
    """The turn (rad, left +) from road `into` onto road `out_of`, from their end directions."""
    din, dout = _direction(into["geometry"], True), _direction(out_of["geometry"], False)
    return math.atan2(din[0] * dout[1] - din[1] * dout[0], float(din @ dout))


def junction_turn(graph, u: int, v: int, w: int) -> float:
    """The turn (rad, left +) of a route u -> v -> w at node v."""
    return _turn(road_edge(graph, u, v), road_edge(graph, v, w))


def drivable_core(graph):
    """The 2-core of the undirected road graph: the nodes a walk can reach without a dead end."""
    import networkx as nx

    simple = nx.Graph(graph.to_undirected())
    simple.remove_edges_from(list(nx.selfloop_edges(simple)))  # closed ways (a loop road)
    core = nx.k_core(simple, 2)
    if core.number_of_nodes() == 0:
        raise ValueError("the road graph has no loop to drive around")
    return core


SEEK_SIDES = {"both": 0.0, "left": 1.0, "right": -1.0}  # the sign of the turns a corner-seeking route takes


def random_route(graph, rng: np.random.Generator, length_m: float, start: int | None = None,
                 max_turn: float | None = None, seek_turn: float | None = None,
                 seek_side: str = "both") -> list[int]:
    """A random walk over the graph's nodes of at least length_m metres, never turning back.

    Runs inside the 2-core of the undirected graph (no dead-end branches), so a next road other
    than the one just driven always exists; on a one-way trap the walk ends early. With
    `max_turn` (rad) it goes on only where exactly one road turns by at most that, and ends
    elsewhere: a lane-stable route, straight through junctions, never a left, a right or a fork
    (where a policy without a route could not know the way).

    With `seek_turn` (rad) it is a drive planned through the town's sharp corners, which a random
    walk seldom takes: it heads for the nearest corner move (u, v, w) turning by at least that,
    takes it, and goes on to the next, each once before any again (ties drawn from rng).
    `seek_side` ("left", "right" or "both") keeps only the corners turning that way.
    """
    import networkx as nx

    core = drivable_core(graph)
    allowed = set(core.nodes)
    corners: set[tuple[int, int, int]] = set()
    if seek_side not in SEEK_SIDES:
        raise ValueError(f"seek_side must be one of {', '.join(SEEK_SIDES)}, got {seek_side!r}")
    if seek_turn is not None:
        sign = SEEK_SIDES[seek_side]
        corners = {(u, v, w) for v in allowed for u in graph.predecessors(v) for w in graph.successors(v)
                   if u in allowed and w in allowed and len({u, v, w}) == 3
                   and abs(turn := junction_turn(graph, u, v, w)) >= seek_turn and turn * sign >= 0}
        if not corners:
            side = "" if seek_side == "both" else f" {seek_side}"
            raise ValueError(f"the town has no{side} corner turning by {math.degrees(seek_turn):.0f} deg or more")
        hops = dict(nx.all_pairs_shortest_path_length(core))
    todo = set(corners)
    nodes_sorted = sorted(allowed)
    node = start if start is not None else nodes_sorted[int(rng.integers(len(nodes_sorted)))]
    if node not in allowed:
        raise ValueError(f"start node {node} is on a dead-end branch")
    route, total, prev = [node], 0.0, None
    while total < length_m:
        options = sorted(v for v in graph.successors(node) if v in allowed and v not in (prev, node))
        if max_turn is not None and prev is not None:
            options = [v for v in options if abs(junction_turn(graph, prev, node, v)) <= max_turn]
            if len(options) > 1:
                break
        if not options:
            break
        if corners:
            options = _towards_corner(options, prev, node, todo, hops)
            todo = todo or set(corners)
        nxt = options[int(rng.integers(len(options)))]
        total += road_edge(graph, node, nxt)["length"]
        prev, node = node, nxt
        route.append(node)
    return route


def _towards_corner(options: list[int], prev: int | None, node: int, todo: set, hops: dict) -> list[int]:
    """The next nodes of a corner-seeking walk at `node` (coming from `prev`): the corner's exit when
    a corner still to take starts here (it is taken off `todo`), else its first node when the walk
    stands at a corner's entry, else the options nearest to an entry."""
    here = sorted(c for c in todo if c[0] == prev and c[1] == node and c[2] in options)
    if here:
        todo.discard(here[0])
        return [here[0][2]]
    entry = sorted(c[1] for c in todo if c[0] == node and c[1] in options)
    if entry:
        return entry[:1]
    near = [min((hops[v].get(c[0], math.inf) for c in todo), default=math.inf) for v in options]
    return [v for v, d in zip(options, near) if d == min(near)]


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
