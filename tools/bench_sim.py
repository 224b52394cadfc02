"""Benchmark of the simulation core (not a test): per-phase medians and whole episodes.

    python tools/bench_sim.py [--map FILE] [--steps 40] [--episodes greedy learned] [--repeats 3]

1. Phases, for N = 4 and 8 robots driven by the greedy planner through ``Episode.step`` (the one
   step loop): one scan + belief update, the frontier update, the graph update (nodes, edges,
   utilities; steps where the belief grew), marking what team mates presumably saw (receive; steps
   where a team mate was heard on a new node), building the observation, and the whole team step.
2. Whole in-process episodes per planner (wall seconds, median of ``--repeats``, after a warm-up),
   using only ``Episode(gmap, factory, EpisodeConfig(...)).run()``, so the same script times an
   older checkout too: ``PYTHONPATH=/path/to/old python tools/bench_sim.py --only-episodes``.
3. ``--scaling [--out docs/scaling]``: team step time (mtsp and learned) against the size of a
   generated office (50 to 400 m a side, N = 4) and against team size (4 to 64 robots, a 100 m
   office), over the first ``--scaling-steps`` steps of an episode, each beside the area the team
   had explored by then: a robot's work grows with what it knows (its belief, graph and frontiers),
   not with the map. Writes ``scaling.csv`` and ``scaling.png`` (with the commit and checkpoint).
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


def scaling_row(gmap, planner: str, n: int, steps: int) -> dict:
    """Mean team step wall time over the first ``steps`` steps, and what the team knew by then."""
    t0 = time.perf_counter()
    ep = Episode(gmap, lambda i: make_planner(planner), EpisodeConfig(n_robots=n, seed=0))
    setup = time.perf_counter() - t0
    walls = []
    while not ep.done and len(walls) < steps:
        t = time.perf_counter()
        ep.step()
        walls.append(time.perf_counter() - t)
    w = ep.world
    return {"planner": planner, "robots": n, "map_side_m": round(gmap.size_m[0]), "map_cells": int(gmap.occupied.size),
            "free_m2": round(gmap.free_count * gmap.cell_size ** 2), "steps": len(walls),
            "explored_m2": round(w.explored.sum() * gmap.cell_size ** 2), "setup_s": round(setup, 3),
            "step_ms_mean": round(float(np.mean(walls)) * 1e3, 2), "step_ms_median": round(float(np.median(walls)) * 1e3, 2)}


def scaling(out: str, steps: int, sizes: list[int], teams: list[int], planners: list[str]) -> None:
    import csv
    import hashlib
    import subprocess
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agent.planners import DEFAULT_CHECKPOINT
    from world.buildings import generate_office

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip() or "?"
    ck = hashlib.sha256(Path(DEFAULT_CHECKPOINT).read_bytes()).hexdigest()[:12]
    rows = []
    maps = {side: generate_office(1, (float(side), float(side))).grid() for side in sorted(set(sizes) | {100})}
    scaling_row(maps[min(maps)], planners[0], 2, 2)  # warm up the compiled kernels
    for side in sizes:
        for p in planners:
            rows.append({"sweep": "size", **scaling_row(maps[side], p, 4, steps)})
            print(rows[-1], flush=True)
    for n in teams:
        for p in planners:
            rows.append({"sweep": "team", **scaling_row(maps[100], p, n, steps)})
            print(rows[-1], flush=True)
    with open(folder / "scaling.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, sweep, key, label in ((axes[0], "size", "map_side_m", "office side (m), N = 4"),
                                  (axes[1], "team", "robots", "robots N, 100 m office")):
        for p in planners:
            rs = [r for r in rows if r["sweep"] == sweep and r["planner"] == p]
            ax.plot([r[key] for r in rs], [r["step_ms_mean"] for r in rs], "o-", label=p)
            for r in rs:
                ax.annotate(f"{r['explored_m2']} m2", (r[key], r["step_ms_mean"]), fontsize=7, alpha=0.7)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel(f"team step (ms, mean of the first {steps} steps)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"team step time on generated offices (labels: area explored by then); commit {commit}, "
                 f"checkpoint {ck}, 2-core CPU", fontsize=9)
    fig.tight_layout()
    fig.savefig(folder / "scaling.png", dpi=110)
    print(f"wrote {folder}/scaling.csv and scaling.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", help="map file (default: generated dungeon, seed 0)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--episodes", nargs="*", default=["greedy", "learned"], help="planners for whole-episode timings")
    ap.add_argument("--robots", type=int, default=4, help="robots in the whole-episode timings")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only-episodes", action="store_true", help="skip the phase table")
    ap.add_argument("--scaling", action="store_true", help="team step time against building size and team size")
    ap.add_argument("--scaling-steps", type=int, default=15)
    ap.add_argument("--sizes", type=int, nargs="*", default=[50, 100, 200, 400], help="office sides in metres")
    ap.add_argument("--teams", type=int, nargs="*", default=[4, 8, 16, 32, 64])
    ap.add_argument("--planners", nargs="*", default=["mtsp", "learned"])
    ap.add_argument("--out", default="docs/scaling")
    a = ap.parse_args()
    try:  # one BLAS thread, as `bwexplore sim` sets at its entry
        from agent.inference import limit_blas_threads
    except ImportError:  # an older tree (PYTHONPATH): loading its policy set the limit
        pass
    else:
        limit_blas_threads()
    if a.scaling:
        scaling(a.out, a.scaling_steps, a.sizes, a.teams, a.planners)
        return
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
