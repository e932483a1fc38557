"""How much of the expert's junction paths runs off the carriageway, for given kerb radii.

The test track's junction tours (one per seed) are planned as the intersection suite drives them;
for each kerb radius the world is built again (`WorldConfig.kerb_radius`, 0: the road strips
alone) and `eval.scenarios.junction_surface` casts down from the lane path and from the car's
sides. Printed per junction turn, the worst passage, in metres within 20 m of the node.

    python benchmarks/junction_surface.py --seeds 8 --radius 0 6 10 14 --json bench-results/junction_surface.json
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--radius", type=float, nargs="+", default=[0.0, 10.0], help="kerb radii, m")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()

    from lidarnav.eval.closed_loop import Town
    from lidarnav.eval.scenarios import intersection_scenarios, junction_surface
    from lidarnav.files import write_json
    from lidarnav.sim.world import WorldConfig, build_world

    scs = list(intersection_scenarios(args.seeds))
    with tempfile.TemporaryDirectory() as tmp:
        town = Town.load(scs[0].write_town(Path(tmp)))
    graph = town.network.graph()
    plans = [p for sc in scs for p, _ in sc.plan(graph)]
    out = {"seeds": args.seeds, "radii": {}}
    for radius in args.radius:
        world = build_world(town.network, seed=town.world.seed, config=WorldConfig(kerb_radius=radius))
        worst = junction_surface(world, plans)
        off = {f"{node} {turn:+d} deg": m for (node, turn), m in sorted(worst.items(), key=lambda kv: -kv[1]) if m > 0}
        out["radii"][str(radius)] = {"passages_off": off, "metres_off_total": sum(off.values()),
                                     "junction_turns": len(worst), "over_5m": sum(m > 5.0 for m in off.values())}
        print(f"kerb radius {radius:4.1f} m: {sum(off.values()):6.1f} m off over {len(worst)} junction turns, "
              f"{sum(m > 5.0 for m in off.values())} over 5 m; worst: "
              + ", ".join(f"{k} {m:.1f}" for k, m in list(off.items())[:5]))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
