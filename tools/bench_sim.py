"""Benchmark of the simulation core's hot paths (not a test): prints median / p90 milliseconds.

    python tools/bench_sim.py [--map FILE] [--steps 40]

Times, for N = 4 and 8 robots on a 250 x 250 map, driven by the greedy planner so the beliefs grow
as in a real episode: one scan + belief update, the frontier update, the graph update (nodes,
edges, utilities), building the observation, and one whole team step without planning.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.episode import Episode, EpisodeConfig  # noqa: E402
from agent.planners.greedy import GreedyPlanner  # noqa: E402
from world.maps import generate_dungeon, load_map  # noqa: E402


def stats(xs: list[float]) -> str:
    a = np.array(xs) * 1e3
    return f"median {np.median(a):7.3f} ms   p90 {np.percentile(a, 90):7.3f} ms   (n={len(a)})"


def bench(gmap, n: int, steps: int) -> dict[str, list[float]]:
    """Run a greedy episode, timing each robot's sensing pipeline at its new pose every step."""
    ep = Episode(gmap, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=n, seed=1))
    t = {k: [] for k in ("scan+belief", "frontier", "graph (nodes+edges+utility)", "observation",
                         "team step (no planning)")}
    w = ep.world
    for _ in range(steps):
        if ep.done:
            break
        msgs = [r.compose() for r in ep.robots]
        targets = [r.decide([m for m in msgs if m.sender != r.robot]) for r in ep.robots]
        w.move(targets)
        t_team = time.perf_counter()
        for i, r in enumerate(ep.robots):
            t0 = time.perf_counter()
            scan = w.sense(i)
            bbox = r.belief.apply(scan)
            r.node, r.step, r._obs = w.nodes[i], w.step_count, None
            t1 = time.perf_counter()
            parts = {"frontier": 0.0, "graph": 0.0}
            r.graph.update(r.belief.grid, bbox, parts)
            t3 = time.perf_counter()
            r.observe()
            t4 = time.perf_counter()
            t["scan+belief"].append(t1 - t0)
            if bbox is not None:  # frontier and graph work only happens when the belief grew
                t["frontier"].append(parts["frontier"])
                t["graph (nodes+edges+utility)"].append(parts["graph"])
            t["observation"].append(t4 - t3)
        t["team step (no planning)"].append(time.perf_counter() - t_team)
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", help="map file (default: generated dungeon, seed 0)")
    ap.add_argument("--steps", type=int, default=40)
    a = ap.parse_args()
    gmap = load_map(a.map) if a.map else generate_dungeon(0)
    bench(gmap, 2, 3)  # warm up the compiled kernels
    print(f"map {gmap.name} {gmap.shape[1]}x{gmap.shape[0]} cells")
    for n in (4, 8):
        print(f"\nN = {n} robots")
        for k, v in bench(gmap, n, a.steps).items():
            print(f"  {k:30s} {stats(v)}")


if __name__ == "__main__":
    main()
