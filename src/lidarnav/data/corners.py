"""Paved junction corners: where neighbouring carriageways meet, the inside corner out to a kerb arc.

Real kerbs are rounded at junctions (radii of 5-15 m), so a turning car keeps to the asphalt; two
road strips that simply end at their shared node leave the inside of a sharp turn unpaved. The
world builder (`sim.world`) paves these corners and the localiser (`data.localise`) draws them
into its map of the carriageways, both from the OSM roads alone and with the same radius.
"""

from __future__ import annotations

import math

import numpy as np

from lidarnav.data.osm import Road, node_uses

KERB_RADIUS_M = 10.0  # holds the expert's sharpest right turns (about 150 deg) with the car's width


class JunctionCorner:
    """The paved corner between two neighbouring roads at a node, out to a kerb arc.

    The edges of the roads facing each other meet at `corner`; the kerb is the circle of `radius`
    about `centre` tangent to both edges, and `arc` runs along it from the first road's edge to
    the second's. Paved is the triangle (corner, arc[0], arc[-1]) outside that circle: where the
    two carriageways alone would leave the inside of a turn unpaved. `roads` are the indices of
    the two roads in the list the corner was found in.
    """

    def __init__(self, corner: np.ndarray, centre: np.ndarray, radius: float, arc: np.ndarray,
                 roads: tuple[int, int]):
        self.corner, self.centre, self.radius, self.arc = corner, centre, float(radius), arc
        self.roads = roads
        tri = np.stack([corner, arc[0], arc[-1]])
        self.reach = float(np.linalg.norm(tri - corner, axis=1).max())
        # outward unit normals and offsets of the triangle's sides, the two road edges first
        sides = []
        for i, j, k in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
            d = tri[j] - tri[i]
            n = np.array([d[1], -d[0]]) / np.linalg.norm(d)
            n = -n if n @ (tri[k] - tri[i]) > 0 else n
            sides.append((n, float(n @ tri[i])))
        self._sides = sides

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """A lower bound of the distance to the paved corner, < 0 on it. Points on a road edge count
        as paved (by 0.1 m), so that the roads' own curbs across the corner are dropped."""
        d = [xy @ n - o - (0.1 if i < 2 else 0.0) for i, (n, o) in enumerate(self._sides)]
        return np.maximum(np.maximum.reduce(d), self.radius - np.linalg.norm(xy - self.centre, axis=1))


def _lead(piece: np.ndarray, span: float) -> np.ndarray:
    """Unit direction from a polyline's first point to its point `span` m along (or its end)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(piece, axis=0), axis=1))])
    at = min(span, s[-1])
    v = np.array([np.interp(at, s, piece[:, 0]), np.interp(at, s, piece[:, 1])]) - piece[0]
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _corner(a: np.ndarray, hw_a: float, b: np.ndarray, hw_b: float, radius: float, step: float,
            roads: tuple[int, int]) -> JunctionCorner | None:
    """The paved corner between arm `a` and the next arm counter-clockwise, `b` (polylines from the
    shared node outward, with half widths, of the roads numbered `roads`); None where they leave
    no inside corner.

    Arms are taken as straight lines along their first metres, and again along the distance to
    the kerb's tangent points, so that a curved street's edge meets the arc where it leaves it.
    The radius shrinks where a tangent point would lie beyond 90 % of an arm.
    """
    node = a[0]
    length = [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in (a, b)]
    span = (10.0, 10.0)
    for _ in range(2):
        ua, ub = _lead(a, span[0]), _lead(b, span[1])
        angle = math.atan2(ua[0] * ub[1] - ua[1] * ub[0], float(ua @ ub)) % (2 * math.pi)
        if not math.radians(10.0) < angle < math.radians(170.0):
            return None
        na, nb = np.array([-ua[1], ua[0]]), np.array([-ub[1], ub[0]])
        lines = np.column_stack([ua, -ub])
        # centre: radius beyond both edges, i.e. node + (hw_a + r) na + s ua = node - (hw_b + r) nb + t ub
        s, t = np.linalg.solve(lines, -(hw_b + radius) * nb - (hw_a + radius) * na)
        if s <= 0 or t <= 0:
            return None
        fit = min(1.0, 0.9 * length[0] / s, 0.9 * length[1] / t)
        if fit < 1.0:
            radius *= fit
            s, t = np.linalg.solve(lines, -(hw_b + radius) * nb - (hw_a + radius) * na)
        span = (max(s, 5.0), max(t, 5.0))
    centre = node + (hw_a + radius) * na + s * ua
    k = np.linalg.solve(lines, -hw_b * nb - hw_a * na)
    corner = node + hw_a * na + k[0] * ua
    start, end = -na, nb  # directions from the centre to the tangent points
    a0 = math.atan2(start[1], start[0])
    sweep = (math.atan2(end[1], end[0]) - a0 + math.pi) % (2 * math.pi) - math.pi
    th = a0 + np.linspace(0.0, sweep, max(int(math.ceil(radius * abs(sweep) / step)), 2) + 1)
    return JunctionCorner(corner, centre, radius, centre + radius * np.column_stack([np.cos(th), np.sin(th)]),
                          roads)


def junction_corners(roads: list[Road], radius: float, step: float = 1.0) -> list[JunctionCorner]:
    """The paved inside corners at every node that several roads (or both ends of one) share."""
    if radius <= 0:
        return []
    uses = node_uses(roads)
    arms: dict[int, list[tuple[np.ndarray, float, int]]] = {}  # node: (polyline outward, half width, road)
    for ri, r in enumerate(roads):
        for i, n in enumerate(r.nodes.tolist()):
            if uses[n] > 1:
                arms.setdefault(n, []).extend((p, r.width / 2, ri) for p in (r.xy[i:], r.xy[i::-1]) if len(p) > 1)
    corners = []
    for out in arms.values():
        heading = [math.atan2(*_lead(p, 10.0)[::-1]) for p, _, _ in out]
        order = np.argsort(heading)
        for i, j in zip(order, np.roll(order, -1)):
            if i == j:
                continue
            (a, hw_a, ra), (b, hw_b, rb) = out[i], out[j]
            c = _corner(a, hw_a, b, hw_b, radius, step, (ra, rb))
            if c is not None:
                corners.append(c)
    return corners
