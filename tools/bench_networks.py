"""Benchmark (not a test): policy network speed on this machine.

    python tools/bench_networks.py [--threads 2] [--bucketing DATA.pt]

Prints forward + backward + Adam samples per second for batches of real graphs (padded to the
batch's largest graph, attention masked to graph neighbours), against the same batch padded to
the original code's fixed 360 nodes, and the greedy inference time of one decision.

``--bucketing DATA.pt`` (a DAgger shard, ``runs/NAME/data/iter_000.pt``) instead compares the
imitation trainer's batches of 16 team steps drawn at random with size-bucketed ones
(``agent.training.imitation.size_bucketed_batches``), interleaved: padding and samples per second.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from agent.episode import Episode, EpisodeConfig
from agent.networks import PolicyNet, collate, obs_item, team_messages
from agent.planners import make_planner
from world.maps import generate_dungeon


def graphs(n_steps: int = 40) -> list:
    ep = Episode(generate_dungeon(3), lambda i: make_planner("frontier"), EpisodeConfig(n_robots=4, seed=0))
    out = []
    for _ in range(n_steps):
        if ep.done:
            break
        ep.step()
        out += [obs_item(r.observe()) for r in ep.robots]
    return out


def pad_to(item, n):
    f, nb, c = item
    f2 = np.zeros((n, f.shape[1]), np.float32)
    f2[: len(f)] = f
    nb2 = np.full((n, nb.shape[1]), -1, nb.dtype)
    nb2[: len(nb)] = nb
    return f2, nb2, c


def bucketing(shard: str, bt: int = 16, batches: int = 6, repeats: int = 3) -> None:
    from agent.training.imitation import batch_loss, size_bucketed_batches

    data = torch.load(shard, weights_only=False)
    sizes = np.array([max(len(f) for f in t["feats"]) for t in data])
    rng = np.random.default_rng(0)
    net = PolicyNet()
    opt = torch.optim.Adam(net.parameters(), 3e-4)
    draws = {"random": lambda: [rng.permutation(len(data))[k * bt:(k + 1) * bt] for k in range(len(data) // bt)],
             "size-bucketed": lambda: size_bucketed_batches(sizes, bt, rng)}
    print(f"{len(data)} team steps; largest graph per team step: median {int(np.median(sizes))}, max {sizes.max()}")
    for name, draw in draws.items():
        pad = real = pad2 = real2 = 0
        for b in draw():
            ns = [len(f) for j in b for f in data[j]["feats"]]
            pad, real = pad + max(ns) * len(ns), real + sum(ns)
            pad2, real2 = pad2 + max(ns) ** 2 * len(ns), real2 + sum(n * n for n in ns)
        print(f"{name:14s}: padded nodes {pad / real:.2f}x the real ones, attention {pad2 / real2:.2f}x")
    rates: dict[str, list[float]] = {name: [] for name in draws}
    for _ in range(repeats):
        for name, draw in draws.items():
            t0, n = time.perf_counter(), 0
            for b in draw()[:batches]:
                teams = [data[j] for j in b]
                loss, _ = batch_loss(net, teams, False, 0.2, rng)
                opt.zero_grad()
                loss.backward()
                opt.step()
                n += sum(len(t["label"]) for t in teams)
            rates[name].append(n / (time.perf_counter() - t0))
    for name, r in rates.items():
        print(f"{name:14s}: {' '.join(f'{v:.1f}' for v in r)} samples/s (fwd+bwd+Adam, {batches} batches of {bt} team steps)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bucketing", help="a DAgger data shard: random against size-bucketed training batches")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.bucketing:
        return bucketing(a.bucketing)
    items = graphs()
    sizes = [len(f) for f, _, _ in items]
    print(f"{len(items)} graphs from a frontier episode: nodes median {int(np.median(sizes))}, max {max(sizes)}")
    net = PolicyNet()
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    rng = np.random.default_rng(0)
    for label, pad in (("padded to batch max", None), ("padded to 360 (original)", 360)):
        times = []
        for k in range(6):
            batch = [items[i] for i in rng.choice(len(items), 64, replace=False)]
            if pad:
                batch = [pad_to(b, pad) for b in batch]
            g = collate(batch)
            t0 = time.perf_counter()
            h, mu = net.encode(g)
            rec, m, _ = team_messages(mu, torch.arange(64) // 4)
            loss = -net.decide(g, h, mu, rec, m)[:, 0].mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if k:
                times.append(time.perf_counter() - t0)
        print(f"fwd+bwd+Adam, batch 64, {label:26s}: {np.median(times):.3f} s/batch = {64 / np.median(times):6.1f} samples/s")
    net.eval()
    torch.set_num_threads(1)
    with torch.no_grad():
        ts = []
        for f, nb, c in items[::7]:
            t0 = time.perf_counter()
            g = collate([(f, nb, c)])
            h, mu = net.encode(g)
            net.decide(g, h, mu, torch.zeros(1, 3, 64), torch.ones(1, 3, dtype=torch.bool)).argmax()
            ts.append(time.perf_counter() - t0)
    print(f"inference, one decision (1 thread): median {np.median(ts) * 1e3:.2f} ms, p90 {np.percentile(ts, 90) * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
