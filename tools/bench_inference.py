"""Benchmark (not a test): inference options for one team step of the learned policy on this CPU.

    python tools/bench_inference.py [--map FILE] [--robots 4] [--repeats 5] [--no-compile]

Records the observations of a real greedy-learned episode (the shipped checkpoint), then times one
team step's encoder + decisions, median over all recorded steps and repeats, for:
- torch eager, the padded batch (``PolicyNet.encode`` on ``collate``), 1 and 2 threads;
- torch under ``inference_mode`` (1 thread);
- ``torch.compile`` of the encoder (1 thread; compile time reported separately), unless --no-compile;
- the NumPy engine every planner runs (``agent.inference``: packed graphs, compiled sparse
  attention), one BLAS thread.
Every option's actions are checked against torch eager's (same argmax for every robot and step).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from agent.checkpoint import read_checkpoint


def record(gmap, n: int):
    from agent.episode import Episode, EpisodeConfig
    from agent.planners import make_planner
    from agent.planners.learned import LearnedPlanner

    steps = []
    orig = LearnedPlanner.prepare_team.__func__

    def spy(cls, planners, observations):
        steps.append(list(observations))
        return orig(cls, planners, observations)

    LearnedPlanner.prepare_team = classmethod(spy)
    try:
        Episode(gmap, lambda i: make_planner("learned"), EpisodeConfig(n_robots=n, seed=0)).run()
    finally:
        LearnedPlanner.prepare_team = classmethod(orig)
    return steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", help="map file (default: generated dungeon 7)")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-compile", action="store_true")
    a = ap.parse_args()
    from agent.inference import NumpyPolicy, limit_blas_threads
    from agent.networks import NetConfig, PolicyNet, collate, obs_item
    from agent.planners import DEFAULT_CHECKPOINT
    from agent.planners.learned import slot_offsets
    from world.maps import generate_dungeon, load_map

    limit_blas_threads()  # as every planning process (the NumPy engine's timings: one BLAS thread)
    gmap = load_map(a.map) if a.map else generate_dungeon(7)
    steps = record(gmap, a.robots)
    items = [[obs_item(o) for o in st] for st in steps]
    blob = read_checkpoint(DEFAULT_CHECKPOINT)
    net = PolicyNet(NetConfig(**blob["net_config"]))
    net.load_state_dict(blob["policy"])
    net.eval()
    npol = NumpyPolicy.load(DEFAULT_CHECKPOINT)
    sizes = [sum(len(f) for f, _, _ in st) for st in items]
    print(f"{len(items)} team steps of {a.robots} robots, {np.mean(sizes):.0f} graph nodes per team step on average")

    def torch_step(encode, st):
        g = collate(st)
        h, mu = encode(g)
        n = len(st)
        rec = mu[None].expand(n, -1, -1)
        keep = ~torch.eye(n, dtype=torch.bool)
        rel = torch.zeros(n, n, 2)  # senders' offsets (timing only: where they stand does not change the cost)
        return net.decide(g, h, mu, rec, keep, rel).argmax(-1).tolist()

    def numpy_step(st):
        out = npol.encode(st)
        mus = np.stack([m for _, m in out])
        rel = np.zeros((len(st) - 1, 2), np.float32)
        return [int(np.argmax(npol.decide(h, mu, sl, np.delete(mus, k, 0), rel, slot_offsets(it[0], sl))))
                for k, ((h, mu), it) in enumerate(zip(out, st)) for sl in [_slots_of(it)]]

    def _slots_of(it):
        _, nb, c = it
        row = nb[c]
        slots = np.full(len(row), -1)
        slots[:(row >= 0).sum()] = row[row >= 0]
        return slots

    def timed(fn) -> tuple[float, list]:
        fn(items[0])  # warm-up
        ts, acts = [], []
        for _ in range(a.repeats):
            for st in items:
                t0 = time.perf_counter()
                acts.append(fn(st))
                ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e3, acts[:len(items)]

    rows = []
    torch.set_num_threads(1)
    with torch.no_grad():
        ref_ms, ref = timed(lambda st: torch_step(net.encode, st))
    rows.append(("torch eager, padded batch, 1 thread", ref_ms, ref))
    torch.set_num_threads(2)
    with torch.no_grad():
        ms, acts = timed(lambda st: torch_step(net.encode, st))
    rows.append(("torch eager, padded batch, 2 threads", ms, acts))
    torch.set_num_threads(1)
    with torch.inference_mode():
        ms, acts = timed(lambda st: torch_step(net.encode, st))
    rows.append(("torch inference_mode, 1 thread", ms, acts))
    if not a.no_compile:
        try:
            t0 = time.perf_counter()
            enc = torch.compile(net.encode, dynamic=True)
            with torch.inference_mode():
                torch_step(enc, items[0])
            compile_s = time.perf_counter() - t0
            with torch.inference_mode():
                ms, acts = timed(lambda st: torch_step(enc, st))
            rows.append((f"torch.compile (dynamic; compile {compile_s:.0f} s), 1 thread", ms, acts))
        except Exception as exc:  # noqa: BLE001 -- a missing compiler toolchain is a result too
            print(f"torch.compile failed: {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
    ms, acts = timed(numpy_step)
    rows.append(("NumPy engine (agent.inference), packed, 1 BLAS thread", ms, acts))
    print(f"\n{'option':58s} {'ms / team step':>15s} {'vs eager':>9s}  same actions")
    for name, ms, acts in rows:
        print(f"{name:58s} {ms:15.2f} {ref_ms / ms:8.2f}x  {acts == ref}")


if __name__ == "__main__":
    main()
