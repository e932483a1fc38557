"""The evaluation suites: lane-stable driving, recovery from near-crash rotations, intersections.

Each suite drives the towns it is given (`sim.splits`: a split's towns, named towns or OSM files),
every seed on every town; without towns, the dev towns it always drove (`DEFAULT_TOWNS`).

  lane           lane-stable routes straight through every junction (a LiDAR-only policy cannot
                 know where a route turns; turns are the intersections suite's), `lane_m` metres
                 each, with or without a LiDAR failure every 50 m;
  recovery       start on the lane centre of a straight stretch clear of junctions, wide enough
                 to recover on (`recovery_start`), rotated clockwise (-) or counter-clockwise (+)
                 by 10, 20 and 30 degrees, at 5 m/s; 12 s each. The heading rule would fire at
                 once (the start is beyond pi/10 by construction), so the safety driver steps in
                 only when the car leaves the road (2.5 m off the lane centre) or turns across it
                 (pi/2); a trial succeeds when the car is stable within 10 s (metrics.recovery_success),
                 and ends once it has been stable for 2 s (its outcome is decided);
  intersections  a tour of the town's junctions (at most `TOUR_JUNCTIONS` of them, a fixed
                 subset where the town has more), turning left, right or going straight, greedily
                 towards the nearest junction not yet passed.

A town that cannot hold a suite (no lane-stable route of `lane_m`, no junction, no start to
recover from) is refused by `Scenario.plan` with a message naming the town and the suite.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidarnav.data.osm import say_left_out, street_count
from lidarnav.eval import metrics
from lidarnav.eval.closed_loop import LoopConfig
from lidarnav.sim.expert import DriverParams
from lidarnav.sim.faults import FaultConfig
from lidarnav.sim.lanepath import LanePath, lane_path
from lidarnav.sim.route import drivable_core, junction_turn, random_route, road_edge
from lidarnav.sim.vehicle import VehicleParams
from lidarnav.sim import splits

SUITES = ("lane", "recovery", "intersections")
DEFAULT_TOWNS = {"lane": ("dev-0", "dev-1", "dev-2"), "recovery": ("dev-0", "dev-1", "dev-2"),
                 "intersections": ("track",)}  # seed i drives town i % len, when no town is named
LEG_NODES = 6
TOUR_JUNCTIONS = 20  # a tour's targets: a fixed subset of a town's junctions where it has more
TOUR_MAX_M = 3000.0  # and its length, at most (about)
TOUR_MAX_TURN = math.radians(135.0)  # a sharper junction move (a hairpin) is left out of tours
RECOVERY_AHEAD_M = 60.0  # the straight stretch a recovery start needs ahead of it
RECOVERY_BEHIND_M = 15.0  # and clear of junctions behind it
RECOVERY_MAX_CURVATURE = 0.02  # 1/m, the stretch's peak: a radius of 50 m
RECOVERY_MIN_WIDTH = 5.0  # m, the road's: a car 2.5 m off its lane centre is still on a road this wide
RECOVERY_CANDIDATES = 16  # random routes whose straightest start is a candidate
RECOVERY_ANGLES_DEG = (10.0, 20.0, 30.0)
RECOVERY_CONFIG = LoopConfig(faults=None, max_offset=2.5, max_heading=math.pi / 2, stop_on_intervention=True,
                             stop_when_stable=True, speed=DriverParams(cruise_speed=5.0))


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: which town, which route, where and how it starts, how long it lasts."""

    suite: str
    name: str
    town: str  # a town's name (sim.splits) or an OSM file
    seed: int  # route and sensor noise
    loop: LoopConfig = field(default_factory=LoopConfig)
    distance_m: float | None = None
    duration_s: float | None = None
    rotation: float = 0.0  # rad, counter-clockwise positive
    straight_start: bool = False  # start where the route runs straightest (recovery)

    def write_town(self, folder: Path) -> Path:
        """This scenario's town as OSM: the file itself, or generated into `folder` (once per name)."""
        return splits.write_town(self.town, folder)

    @property
    def plan_key(self) -> tuple:
        """What `planned` reads: scenarios with equal keys (a recovery start's rotations) share a plan."""
        return self.town, self.suite, self.seed, self.distance_m, self.straight_start

    def plan(self, graph) -> list[tuple[LanePath, float]]:
        """The legs to drive: lane paths and the arc length to start each at (`planned`)."""
        return self.planned(graph)[0]

    def planned(self, graph) -> tuple[list[tuple[LanePath, float]], dict | None]:
        """The legs to drive, and for a recovery scenario the census of its candidate starts
        (`recovery_start`; None for other suites). ValueError, naming the town and the suite,
        where the town cannot hold the suite.

        The junction tour is driven in legs of `LEG_NODES` roads, overlapping by one road so that
        every junction is inside some leg (lane_path places junctions by the summed road lengths,
        a guess that drifts on long routes).
        """
        rng = np.random.default_rng([self.seed, SUITES.index(self.suite)])
        try:
            if self.suite == "intersections":
                tour = junction_tour(graph, rng, tour_targets(graph, self.town), town=self.town)
                starts = range(0, max(len(tour) - 2, 1), LEG_NODES - 1)
                return [(lane_path(graph, tour[i:i + LEG_NODES + 1]), 0.0) for i in starts], None
            length = self.distance_m if self.distance_m is not None else 200.0
            if self.suite == "lane":  # run_episode stops max_lookahead (12 m) short of the path's end
                return [(lane_stable_path(graph, rng, length + 20.0), 0.0)], None
            if not self.straight_start:
                return [(lane_path(graph, random_route(graph, rng, length + 100.0)), 0.0)], None
            path, start, census = recovery_start(graph, rng, length + 100.0)
            return [(path, start)], census
        except ValueError as e:
            raise ValueError(f"town {self.town} cannot hold the {self.suite} suite: {e}") from None


def lane_stable_path(graph, rng: np.random.Generator, length_m: float, tries: int = 64) -> LanePath:
    """A route that goes through junctions without turning (at most metrics.TURN_ANGLE), so that
    it asks for lane keeping only: the first of `tries` random walks at least `length_m` m
    long; ValueError, saying how long the longest was, when none is."""
    best = None
    for _ in range(tries):
        nodes = random_route(graph, rng, length_m, max_turn=metrics.TURN_ANGLE)
        if len(nodes) < 2:
            continue
        path = lane_path(graph, nodes)
        if best is None or path.length > best.length:
            best = path
        if best.length >= length_m:
            return best
    if best is None:
        raise ValueError("the road graph has no road to drive straight along")
    raise ValueError(f"no lane-stable route of {length_m:.0f} m (the longest of {tries} tries: {best.length:.0f} m)")


def _distance_to(xy: np.ndarray, p: np.ndarray) -> float:
    """Distance (m) from point p to the polyline xy [N, 2]."""
    a, ab = xy[:-1], np.diff(xy, axis=0)
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab ** 2).sum(1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


def recovery_start(graph, rng: np.random.Generator, length_m: float) -> tuple[LanePath, float, dict]:
    """A start to recover from: (path, arc length, census). Each of `RECOVERY_CANDIDATES` random
    routes of `length_m` offers its straightest start (`straightest_start`); a candidate is
    rejected when a junction lies within `RECOVERY_BEHIND_M` m before it or `RECOVERY_AHEAD_M` m
    after it ("junction"), the stretch curves more than `RECOVERY_MAX_CURVATURE` ("curved"), its
    road is narrower than `RECOVERY_MIN_WIDTH` ("narrow") or the route ends within the stretch
    ("short"). The first candidate kept is the start; the census counts the candidates offered,
    kept and rejected for each reason. ValueError when none is kept."""
    census = {"offered": 0, "kept": 0, "rejected": {"junction": 0, "curved": 0, "narrow": 0, "short": 0}}
    chosen = None
    for _ in range(RECOVERY_CANDIDATES):
        census["offered"] += 1
        nodes = random_route(graph, rng, length_m)
        if len(nodes) < 2:  # a one-way trap at its first node
            census["rejected"]["short"] += 1
            continue
        path = lane_path(graph, nodes)
        ends = [(0.0, path.nodes[0]), (path.length, path.nodes[-1])]
        junctions = [s for s, node in ends + [(j.s, j.node) for j in path.junctions] if street_count(graph, node) >= 3]
        start = straightest_start(path, RECOVERY_AHEAD_M, avoid=junctions, behind=RECOVERY_BEHIND_M)
        stretch = (path.s >= start) & (path.s <= start + RECOVERY_AHEAD_M)
        roads = [road_edge(graph, u, v) for u, v in zip(path.nodes[:-1], path.nodes[1:])]
        at = path.at(start)[0]  # the route's road the start lies on: the one whose centre line is nearest
        road = min(roads, key=lambda e: _distance_to(e["geometry"], at))
        if start + RECOVERY_AHEAD_M > path.length - 12.0:
            reason = "short"
        elif any(start - RECOVERY_BEHIND_M <= s <= start + RECOVERY_AHEAD_M for s in junctions):
            reason = "junction"
        elif np.abs(path.curvature[stretch]).max() > RECOVERY_MAX_CURVATURE:
            reason = "curved"
        elif road["width"] < RECOVERY_MIN_WIDTH:
            reason = "narrow"
        else:
            census["kept"] += 1
            chosen = chosen or (path, start)
            continue
        census["rejected"][reason] += 1
    if chosen is None:
        why = ", ".join(f"{k} {v}" for k, v in census["rejected"].items() if v)
        raise ValueError(f"none of its {census['offered']} candidate recovery starts is clear ({why})")
    return (*chosen, census)


def straightest_start(path: LanePath, ahead: float, avoid: Sequence[float] = (), behind: float = 15.0) -> float:
    """The arc length (m) whose next `ahead` metres have the least peak |curvature|, among the starts
    with no position of `avoid` (junctions, m) from `behind` m before them to `ahead` m on; among
    all starts when none is clear. A start inside a junction is no straight stretch: a policy
    without a route cannot know which of its roads the lane follows."""
    step = float(path.s[1] - path.s[0])
    n = max(int(ahead / step), 1)
    k = np.abs(path.curvature)
    if len(k) <= n:
        return 0.0
    starts = np.arange(0, len(k) - n, 4)
    peak = np.array([k[i:i + n].max() for i in starts])
    s, marks = path.s[starts], np.asarray(avoid, dtype=float)[None, :]
    clear = ~((marks >= s[:, None] - behind) & (marks <= s[:, None] + ahead)).any(axis=1)
    if clear.any():
        peak = np.where(clear, peak, np.inf)
    return float(s[int(np.argmin(peak))])


def tour_area(graph) -> set[int]:
    """The nodes a junction tour may drive through: the largest part of the drivable core in which
    every node can reach every other along the roads' directions (one-way streets can trap a walk
    elsewhere; a town of two-way streets keeps its whole core)."""
    import networkx as nx

    directed = nx.DiGraph(graph.subgraph(drivable_core(graph).nodes))
    return max(nx.strongly_connected_components(directed), key=len)


def tour_targets(graph, town: str) -> set[int]:
    """The junctions (>= 3 streets in the drivable core) of the tour area a tour of `town` visits:
    all of them, or where there are more than `TOUR_JUNCTIONS`, a subset of that many fixed by
    the town's name. ValueError for a town without a junction."""
    core, area = drivable_core(graph), tour_area(graph)
    junctions = sorted(n for n in area if core.degree(n) >= 3)
    if not junctions:
        raise ValueError("its road graph has no junction")
    if len(junctions) <= TOUR_JUNCTIONS:
        return set(junctions)
    fixed = np.random.default_rng(zlib.crc32(Path(town).name.encode()))
    return {junctions[i] for i in fixed.choice(len(junctions), TOUR_JUNCTIONS, replace=False)}


def hairpins(graph, area: set[int], max_turn: float = TOUR_MAX_TURN,
             max_curvature: float = VehicleParams.max_curvature) -> list[tuple[int, int, int]]:
    """The junction moves (u, v, w) within `area` that turn by more than `max_turn` rad and whose
    lane path, within metrics.JUNCTION_REACH of the junction, bends more tightly than the car can
    steer (`max_curvature`, 1/m): hairpins a car takes only by reversing, as on Monaco's hill
    streets. A procedural town's acute junctions are wide enough to take in one sweep."""
    out = []
    for v in area:
        for u in graph.predecessors(v):
            for w in graph.successors(v):
                if not (u in area and w in area and len({u, v, w}) == 3 and abs(junction_turn(graph, u, v, w)) > max_turn):
                    continue
                path = lane_path(graph, [u, v, w])
                at = next((j.s for j in path.junctions if j.node == v), path.length / 2)
                near = np.abs(path.s - at) <= metrics.JUNCTION_REACH
                if np.abs(path.curvature[near]).max() > max_curvature:
                    out.append((u, v, w))
    return sorted(out)


def junction_tour(graph, rng: np.random.Generator, targets: set[int] | None = None,
                  max_m: float = TOUR_MAX_M, max_turn: float = TOUR_MAX_TURN, town: str = "") -> list[int]:
    """A walk over the tour area (`tour_area`) that passes every junction of `targets` (default:
    every junction there, a node of >= 3 streets) that it can reach, never turning back nor by
    more than `max_turn` rad at a junction (`hairpins`, left out with the reason logged for
    `town`), in at most about `max_m` metres.

    At each node it takes the next road towards the nearest target not yet passed, by the roads'
    directions (ties drawn from rng); a target no next road can reach (without turning back) is
    given up. The walk ends when all are passed, one road beyond the last junction, or past `max_m`.
    """
    import networkx as nx

    core, area = drivable_core(graph), tour_area(graph)
    junctions = {n for n in area if core.degree(n) >= 3}
    targets = junctions if targets is None else set(targets) & area
    sharp = set(hairpins(graph, area, max_turn))
    if sharp:
        say_left_out(f"of the junction tour{f' of {town}' if town else ''}",
                     f"junction move(s) turning by more than {math.degrees(max_turn):.0f} deg, bent more tightly "
                     "than the car can steer (hairpins), at node(s)", sorted({v for _, v, _ in sharp}))
    dist = dict(nx.all_pairs_shortest_path_length(nx.DiGraph(graph.subgraph(area))))
    node = min(targets or area)
    route, prev, todo, metres = [node], None, targets - {node}, 0.0
    # junction passages are interior route nodes: keep going one road past the last junction
    while metres < max_m:
        options = sorted(v for v in graph.successors(node)
                         if v in area and v not in (prev, node) and (prev, node, v) not in sharp)
        todo = {j for j in todo if any(j in dist[v] for v in options)}
        if not options or (not todo and route[-1] not in junctions):
            break
        if todo:
            near = [min(dist[v].get(j, math.inf) for j in todo) for v in options]
            options = [v for v, d in zip(options, near) if d == min(near)]
        prev, node = node, options[int(rng.integers(len(options)))]
        metres += road_edge(graph, prev, node)["length"]
        route.append(node)
        todo.discard(node)
    return route


def junction_surface(world, paths: Sequence[LanePath], half_width: float = 0.9,
                     within_m: float = 20.0, step: float = 0.5) -> dict[tuple[int, int], float]:
    """Metres of each junction passage where the expert's lane path, or a car's side `half_width`
    off it, is not on asphalt or marking, within `within_m` of the junction; keyed by (node, turn
    in whole degrees, left +), the worst passage of each. A check of the world against the expert."""
    from lidarnav.sim.world import Material

    worst: dict[tuple[int, int], float] = {}
    for path in paths:
        s = np.arange(0.0, path.length, step)
        xy = np.array([path.at(v)[0] for v in s])
        h = np.interp(s, path.s, np.unwrap(path.heading))
        off = np.zeros(len(s), bool)
        for side in (-half_width, 0.0, half_width):
            q = xy + side * np.column_stack([-np.sin(h), np.cos(h)])
            off |= ~np.isin(world.ground_material(q[:, 0], q[:, 1]), [Material.ASPHALT, Material.MARKING])
        for j in path.junctions:
            key = (j.node, round(math.degrees(j.turn)))
            worst[key] = max(worst.get(key, 0.0), step * float(off[np.abs(s - j.s) <= within_m].sum()))
    return worst


def failure_tag(faults: FaultConfig | None) -> str:
    """How a run's LiDAR failures are named in scenarios and tables: none, every50m, every50m-10f
    (the failure length in frames, when it is not the default), every50m-blackout (the kinds,
    when not all)."""
    if faults is None:
        return "none"
    tag = f"every{faults.every_m:g}m"
    if faults.frames != FaultConfig.frames:
        tag += f"-{faults.frames}f"
    if faults.kinds != FaultConfig.kinds:
        tag += "-" + "+".join(faults.kinds)
    return tag


def seed_range(seeds: int | range) -> range:
    """Seeds 0 .. seeds - 1 for a count, or the range itself (more seeds of an evaluation already run)."""
    return range(seeds) if isinstance(seeds, int) else seeds


def _towns_seeds(suite: str, seeds: int | range, towns: Sequence[str] | None) -> Iterator[tuple[str, int, str]]:
    """(town, seed, the scenario name's town part) of a suite: every seed on every town named, or
    without towns seed i on DEFAULT_TOWNS[suite][i % len] (its name then carries the seed only)."""
    for town in towns or (None,):
        for seed in seed_range(seeds):
            if town is None:
                default = DEFAULT_TOWNS[suite]
                yield default[seed % len(default)], seed, ""
            else:
                yield splits.check_town(town), seed, f"-{Path(town).name}"


def lane_scenarios(seeds: int | range, faults: FaultConfig | None, lane_m: float = 500.0,
                   towns: Sequence[str] | None = None) -> Iterator[Scenario]:
    """Lane-stable runs with `faults` (None: no failures), each seed on each town."""
    loop = LoopConfig(faults=faults)
    tag = failure_tag(faults)
    for town, seed, part in _towns_seeds("lane", seeds, towns):
        yield Scenario("lane", f"lane-{tag}{part}-seed{seed}", town, seed, loop, distance_m=lane_m)


def recovery_scenarios(seeds: int | range, angles_deg=RECOVERY_ANGLES_DEG,
                       towns: Sequence[str] | None = None) -> Iterator[Scenario]:
    """Recovery trials: each seed on each town, each angle, clockwise and counter-clockwise."""
    for town, seed, part in _towns_seeds("recovery", seeds, towns):
        for angle in angles_deg:
            for sign, direction in ((-1.0, "cw"), (1.0, "ccw")):
                yield Scenario("recovery", f"recovery-{direction}-{angle:g}deg{part}-seed{seed}",
                               town, seed, RECOVERY_CONFIG, distance_m=200.0,
                               duration_s=12.0, rotation=sign * math.radians(angle), straight_start=True)


def intersection_scenarios(seeds: int | range, faults: FaultConfig | None = None,
                           towns: Sequence[str] | None = None) -> Iterator[Scenario]:
    """The junction tour of each town, once per seed (sensor noise and tie-breaks differ)."""
    loop = LoopConfig(faults=faults)
    for town, seed, part in _towns_seeds("intersections", seeds, towns):
        yield Scenario("intersections", f"intersections{part}-seed{seed}", town, seed, loop, distance_m=math.inf)


def suite_scenarios(suite: str, seeds: int | range, faults: FaultConfig | None, lane_m: float = 500.0,
                    towns: Sequence[str] | None = None) -> list[Scenario]:
    """The scenarios of one suite ("lane", "recovery", "intersections") or of "all" on `towns`
    (default: DEFAULT_TOWNS); recovery trials have no failures whatever `faults` says."""
    if suite == "all":
        return [s for name in SUITES for s in suite_scenarios(name, seeds, faults, lane_m, towns)]
    if suite == "lane":
        return list(lane_scenarios(seeds, faults, lane_m, towns))
    if suite == "recovery":
        return list(recovery_scenarios(seeds, towns=towns))
    if suite == "intersections":
        return list(intersection_scenarios(seeds, faults, towns))
    raise ValueError(f"unknown suite {suite!r}; choose from {SUITES + ('all',)}")
