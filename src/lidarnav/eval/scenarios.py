"""The evaluation suites: lane-stable driving, recovery from near-crash rotations, intersections.

  lane           lane-stable routes on held-out test towns (seed i drives test town i % towns),
                 straight through every junction (a LiDAR-only policy cannot know where a
                 route turns; turns are the intersections suite's), `lane_m` metres each
                 where the town has a road that long, with or without a LiDAR failure every 50 m;
  recovery       start on the lane centre of a straight stretch clear of junctions, rotated clockwise (-) or
                 counter-clockwise (+) by 10, 20 and 30 degrees, at 5 m/s; 12 s each. The
                 heading rule would fire at once (the start is beyond pi/10 by construction), so
                 the safety driver steps in only when the car leaves the road (2.5 m off the
                 lane centre) or turns across it (pi/2); a trial succeeds when the car is
                 stable within 10 s (metrics.recovery_success);
  intersections  one route on the test track through every junction, turning left, right or
                 going straight, greedily towards the nearest junction not yet passed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidarnav.data.osm import street_count
from lidarnav.eval import metrics
from lidarnav.eval.closed_loop import LoopConfig
from lidarnav.sim.driver import DriverParams, LanePath, drivable_core, lane_path, random_route
from lidarnav.sim.faults import FaultConfig
from lidarnav.sim.town import test_town, test_track

SUITES = ("lane", "recovery", "intersections")
LEG_NODES = 6
RECOVERY_ANGLES_DEG = (10.0, 20.0, 30.0)
RECOVERY_CONFIG = LoopConfig(faults=None, max_offset=2.5, max_heading=math.pi / 2,
                             stop_on_intervention=True, speed=DriverParams(cruise_speed=5.0))


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: which town, which route, where and how it starts, how long it lasts."""

    suite: str
    name: str
    town: str  # "test-<i>", "track" or an OSM file
    seed: int  # route and sensor noise
    loop: LoopConfig = field(default_factory=LoopConfig)
    distance_m: float | None = None
    duration_s: float | None = None
    rotation: float = 0.0  # rad, counter-clockwise positive
    straight_start: bool = False  # start where the route runs straightest (recovery)

    def write_town(self, folder: Path) -> Path:
        """This scenario's town as OSM: the file itself, or generated into `folder` (once per name)."""
        if self.town.endswith((".osm", ".osm.gz", ".osm.bz2", ".osm.pbf")):
            return Path(self.town)
        out = Path(folder) / f"{self.town}.osm"
        if not out.exists():
            if self.town == "track":
                test_track(out)
            else:
                test_town(int(self.town.split("-")[1]), out)
        return out

    def plan(self, graph) -> list[tuple[LanePath, float]]:
        """The legs to drive: lane paths and the arc length to start each at.

        The junction tour is driven in legs of `LEG_NODES` roads, overlapping by one road so that
        every junction is inside some leg (lane_path places junctions by the summed road lengths,
        a guess that drifts on long routes).
        """
        rng = np.random.default_rng([self.seed, SUITES.index(self.suite)])
        if self.suite == "intersections":
            tour = junction_tour(graph, rng)
            starts = range(0, max(len(tour) - 2, 1), LEG_NODES - 1)
            return [(lane_path(graph, tour[i:i + LEG_NODES + 1]), 0.0) for i in starts]
        length = self.distance_m if self.distance_m is not None else 200.0
        if self.suite == "lane":  # run_episode stops max_lookahead (12 m) short of the path's end
            return [(lane_stable_path(graph, rng, length + 20.0), 0.0)]
        path = lane_path(graph, random_route(graph, rng, length + 100.0))
        if not self.straight_start:
            return [(path, 0.0)]
        ends = [(0.0, path.nodes[0]), (path.length, path.nodes[-1])]
        junctions = [s for s, node in ends + [(j.s, j.node) for j in path.junctions] if street_count(graph, node) >= 3]
        return [(path, straightest_start(path, 60.0, avoid=junctions))]


def lane_stable_path(graph, rng: np.random.Generator, length_m: float, tries: int = 64) -> LanePath:
    """A route that goes through junctions without turning (at most metrics.TURN_ANGLE), so that
    it asks for lane keeping only: the first of `tries` random walks at least `length_m` m
    long, else the longest of them."""
    best = None
    for _ in range(tries):
        nodes = random_route(graph, rng, length_m, max_turn=metrics.TURN_ANGLE)
        if len(nodes) < 2:
            continue
        path = lane_path(graph, nodes)
        if best is None or path.length > best.length:
            best = path
        if best.length >= length_m:
            break
    if best is None:
        raise ValueError("the road graph has no road to drive straight along")
    return best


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


def junction_tour(graph, rng: np.random.Generator, max_steps: int = 400) -> list[int]:
    """A walk over the graph that passes every junction (>= 3 streets) it can reach, never turning back.

    At each node it takes the next road towards the nearest junction not yet passed (ties drawn
    from rng); the walk ends when all are passed, one road beyond the last.
    """
    import networkx as nx

    core = drivable_core(graph)
    junctions = {n for n in core if core.degree(n) >= 3}
    dist = dict(nx.all_pairs_shortest_path_length(core))
    node = min(junctions or core)
    route, prev, todo = [node], None, junctions - {node}
    # junction passages are interior route nodes: keep going one road past the last junction
    for _ in range(max_steps):
        options = sorted(v for v in graph.successors(node) if v in core and v not in (prev, node))
        if not options or (not todo and route[-1] not in junctions):
            break
        if todo:
            near = [min(dist[v].get(j, math.inf) for j in todo) for v in options]
            options = [v for v, d in zip(options, near) if d == min(near)]
        prev, node = node, options[int(rng.integers(len(options)))]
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


def lane_scenarios(seeds: int | range, faults: FaultConfig | None, lane_m: float = 500.0, towns: int = 3) -> Iterator[Scenario]:
    """Lane-stable runs, seed i on test town i % towns, with `faults` (None: no failures)."""
    loop = LoopConfig(faults=faults)
    tag = failure_tag(faults)
    for seed in seed_range(seeds):
        yield Scenario("lane", f"lane-{tag}-seed{seed}", f"test-{seed % towns}", seed, loop, distance_m=lane_m)


def recovery_scenarios(seeds: int | range, angles_deg=RECOVERY_ANGLES_DEG) -> Iterator[Scenario]:
    """Recovery trials: each seed and angle, clockwise and counter-clockwise."""
    for seed in seed_range(seeds):
        for angle in angles_deg:
            for sign, direction in ((-1.0, "cw"), (1.0, "ccw")):
                yield Scenario("recovery", f"recovery-{direction}-{angle:g}deg-seed{seed}",
                               f"test-{seed % 3}", seed, RECOVERY_CONFIG, distance_m=200.0,
                               duration_s=12.0, rotation=sign * math.radians(angle), straight_start=True)


def intersection_scenarios(seeds: int | range, faults: FaultConfig | None = None) -> Iterator[Scenario]:
    """The junction tour of the test track, once per seed (sensor noise differs)."""
    loop = LoopConfig(faults=faults)
    for seed in seed_range(seeds):
        yield Scenario("intersections", f"intersections-seed{seed}", "track", seed, loop, distance_m=math.inf)


def suite_scenarios(suite: str, seeds: int | range, faults: FaultConfig | None, lane_m: float = 500.0) -> list[Scenario]:
    """The scenarios of one suite ("lane", "recovery", "intersections") or of "all"; recovery
    trials have no failures whatever `faults` says."""
    if suite == "all":
        return [s for name in SUITES for s in suite_scenarios(name, seeds, faults, lane_m)]
    if suite == "lane":
        return list(lane_scenarios(seeds, faults, lane_m))
    if suite == "recovery":
        return list(recovery_scenarios(seeds))
    if suite == "intersections":
        return list(intersection_scenarios(seeds, faults))
    raise ValueError(f"unknown suite {suite!r}; choose from {SUITES + ('all',)}")
