"""Routes over the road graph: walks over `RoadNetwork.graph()` nodes, and the turns they take.

A route is a list of graph nodes; consecutive nodes are joined by a road (`road_edge`). `random_route`
draws one: a random walk inside the graph's 2-core (`drivable_core`) that never turns back, kept
straight through junctions (lane-stable) or led through the town's sharp corners. `junction_turn`
is the turn a route takes at a node, from the directions of the roads into and out of it.
"""

from __future__ import annotations

import math

import numpy as np

from lidarnav.sim.polyline import end_direction


def road_edge(graph, u: int, v: int) -> dict:
    """The shortest of the parallel edges u -> v."""
    data = graph.get_edge_data(u, v)
    if not data:
        raise ValueError(f"the route has no road from node {u} to node {v}")
    return min(data.values(), key=lambda e: e["length"])


def road_turn(into: dict, out_of: dict) -> float:
    """The turn (rad, left +) from road `into` onto road `out_of`, from their end directions."""
    din, dout = end_direction(into["geometry"], True), end_direction(out_of["geometry"], False)
    return math.atan2(din[0] * dout[1] - din[1] * dout[0], float(din @ dout))


def junction_turn(graph, u: int, v: int, w: int) -> float:
    """The turn (rad, left +) of a route u -> v -> w at node v."""
    return road_turn(road_edge(graph, u, v), road_edge(graph, v, w))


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
