"""How much of learned's extra distance in buildings is not knowing what team mates saw?

A probe, not a planner: in-process episodes of the learned planner where, after every step, each
robot's graph is told exactly which cells its team mates know (the union of their beliefs), in
place of what it presumes from where it heard them (``InformativeGraph.presume_seen``). It gets no
walls and no paths from them (its belief and graph stay its own), only which frontiers are no
longer worth a visit. That is the most a message that names what its sender has seen (cells,
nodes or rooms) could tell; the gap left to mtsp is then the policy's or the map's.

    python tools/probe_team_sight.py --style office --seeds 0-9 --robots 4

Prints D per map and the means for: learned, learned with exact team sight, mtsp (ideal link,
theta 0.95, 128 steps, the same settings as the buildings bench).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from world.buildings import generate_building
from world.geometry import UNKNOWN
from world.world import WorldConfig


def exact_team_sight(ep: Episode, rec) -> None:
    """Each robot's presumed-seen cells := cells any team mate knows; its utilities recomputed."""
    known = [r.belief.grid != UNKNOWN for r in ep.robots]
    for i, r in enumerate(ep.robots):
        g = r.graph
        if not g.presumes:
            g.utility_raw = g.utility.copy()
            g.presumes = True
        others = np.zeros_like(known[i])
        for j, k in enumerate(known):
            if j != i:
                others |= k
        g.team_seen[:] = others
        g._utilities(r.belief.grid, np.arange(g.lattice.n_nodes, dtype=np.int64))
        r.obs = None


def episode(gmap, planner: str, n: int, seed: int, exact: bool) -> dict:
    ep = Episode(gmap, lambda i: make_planner(planner), EpisodeConfig(n_robots=n, seed=seed, world=WorldConfig()))
    if exact:
        for r in ep.robots:  # no position-based guesses on top of the exact sight
            r.presumes_team_sight = False
        ep.on_step.append(exact_team_sight)
        exact_team_sight(ep, None)
    return ep.run()


PLANS = (("learned", "learned", False), ("learned+sight", "learned", True), ("learned-global", "learned-global", False),
         ("learned-global-delta", "learned-global-delta", False), ("mtsp", "mtsp", False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--style", default="office", choices=("office", "warehouse"))
    ap.add_argument("--seeds", default="0-9", help="map seeds, A-B (the bench's seeds: map index)")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--runs", default="learned,learned+sight,mtsp", help="which of: " + ", ".join(p[0] for p in PLANS))
    a = ap.parse_args()
    a.runs = a.runs.split(",")
    lo, hi = (int(v) for v in a.seeds.split("-"))
    rows = []
    t0 = time.time()
    for s in range(lo, hi + 1):
        gmap = generate_building(a.style, s).grid()
        runs = {name: episode(gmap, p, a.robots, s, exact) for name, p, exact in
                [(name, p, exact) for name, p, exact in PLANS if name in a.runs]}
        rows.append({k: (v["distance_max_m"], v["success"]) for k, v in runs.items()})
        print(f"{a.style} {s}: " + "  ".join(f"{k} {d:.1f}{'' if ok else ' (fail)'}" for k, (d, ok) in rows[-1].items()),
              f"[{time.time() - t0:.0f} s]", flush=True)
    for k in rows[0]:
        d = np.array([r[k][0] for r in rows])
        ratio = f"  vs mtsp {d.mean() / np.mean([r['mtsp'][0] for r in rows]):.2f}x" if "mtsp" in rows[0] else ""
        print(f"{k:14s} mean D {d.mean():7.1f} m  success {sum(r[k][1] for r in rows)}/{len(rows)}{ratio}")


if __name__ == "__main__":
    main()
