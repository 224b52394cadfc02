"""Benchmark of the simulation core (not a test): per-phase medians and whole episodes.

    python tools/bench_sim.py [--map FILE] [--steps 40] [--episodes greedy learned] [--repeats 3]

1. Phases, for N = 4 and 8 robots driven by the greedy planner through ``Episode.step`` (the one
   step loop): one scan + belief update, the frontier update, the graph update (nodes, edges,
   utilities; steps where the belief grew), marking what team mates presumably saw (receive; steps
   where a team mate was heard on a new node), building the observation, and the whole team step.
2. Whole in-process episodes per planner (wall seconds, median of ``--repeats``, after a warm-up),
   using only ``Episode(gmap, factory, EpisodeConfig(...)).run()``, so the same script times an
   older checkout too: ``PYTHONPATH=/path/to/old python tools/bench_sim.py --only-episodes``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from world.maps import generate_dungeon, load_map


def stats(xs: list[float]) -> str:
    a = np.array(xs) * 1e3
    return f"median {np.median(a):7.3f} ms   p90 {np.percentile(a, 90):7.3f} ms   (n={len(a)})"


def bench_phases(gmap, n: int, steps: int) -> dict[str, list[float]]:
    ep = Episode(gmap, lambda i: make_planner("greedy"), EpisodeConfig(n_robots=n, seed=1))
    for r in ep.robots:
        r.timings = {}
    team: list[float] = []
    while not ep.done and len(team) < steps:
        t0 = time.perf_counter()
        ep.step()
        team.append(time.perf_counter() - t0)
    out: dict[str, list[float]] = {}
    for r in ep.robots:
        for k, v in r.timings.items():
            out.setdefault(k, []).extend(v)
    out["team step (greedy)"] = team
    return out


def episode_wall(gmap, planner: str, n: int, seed: int) -> tuple[float, int]:
    t0 = time.perf_counter()
    ep = Episode(gmap, lambda i: make_planner(planner), EpisodeConfig(n_robots=n, seed=seed))
    s = ep.run()
    return time.perf_counter() - t0, s["steps"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", help="map file (default: generated dungeon, seed 0)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--episodes", nargs="*", default=["greedy", "learned"], help="planners for whole-episode timings")
    ap.add_argument("--robots", type=int, default=4, help="robots in the whole-episode timings")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only-episodes", action="store_true", help="skip the phase table")
    a = ap.parse_args()
    gmap = load_map(a.map) if a.map else generate_dungeon(0)
    print(f"map {gmap.name} {gmap.shape[1]}x{gmap.shape[0]} cells")
    if not a.only_episodes:
        bench_phases(gmap, 2, 3)  # warm up the compiled kernels
        for n in (4, 8):
            print(f"\nN = {n} robots")
            for k, v in bench_phases(gmap, n, a.steps).items():
                print(f"  {k:30s} {stats(v)}")
    print(f"\nwhole in-process episodes, N = {a.robots} (median of {a.repeats}, after one warm-up)")
    for p in a.episodes:
        episode_wall(gmap, p, a.robots, 0)
        runs = [episode_wall(gmap, p, a.robots, k) for k in range(a.repeats)]
        walls = [w for w, _ in runs]
        steps = sum(s for _, s in runs)
        print(f"  {p:10s} {np.median(walls):7.3f} s per episode   {sum(walls) / max(steps, 1) * 1e3:7.2f} ms per step "
              f"({steps} steps in {a.repeats} episodes)")


if __name__ == "__main__":
    main()
