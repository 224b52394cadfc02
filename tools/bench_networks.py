"""Benchmark (not a test): policy network speed on this machine.

    python tools/bench_networks.py [--threads 2]

Prints forward + backward + Adam samples per second for batches of real graphs (padded to the
batch's largest graph, attention masked to graph neighbours), against the same batch padded to
the original code's fixed 360 nodes, and the greedy inference time of one decision.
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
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
            rec, m = team_messages(mu, torch.arange(64) // 4)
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
