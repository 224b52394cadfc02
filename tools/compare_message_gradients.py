"""Experiment (not a test): do gradients through the messages help? (the --detach-messages flag)

    python tools/compare_message_gradients.py --data runs/train/data/iter_000.pt [--batches 150]

Trains two policies from the same initialisation on the same imitation data, one letting the
receivers' losses flow into the senders' message layers, one detaching the messages (as the
original code did), and reports held-out expert agreement, with all messages delivered and with
every message lost.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from agent.networks import NetConfig, PolicyNet
from agent.training.imitation import batch_loss, team_logp


@torch.no_grad()
def agreement(net: PolicyNet, teams: list[dict], drop_all: bool) -> float:
    hits = total = 0
    for k in range(0, len(teams), 16):
        logp, y = team_logp(net, teams[k:k + 16], False, 0.0 if drop_all else None, None)
        hits += int((logp.argmax(-1) == y).sum())
        total += len(y)
    return hits / total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="runs/train/data/iter_000.pt")
    ap.add_argument("--batches", type=int, default=150)
    ap.add_argument("--layers", type=int, default=6)
    a = ap.parse_args()
    torch.set_num_threads(1)
    data = torch.load(a.data, weights_only=False)
    rng = np.random.default_rng(0)
    order = rng.permutation(len(data))
    test, train = [data[i] for i in order[:400]], [data[i] for i in order[400:]]
    torch.manual_seed(0)
    init = PolicyNet(NetConfig(layers=a.layers)).state_dict()
    for detach in (False, True):
        net = PolicyNet(NetConfig(layers=a.layers))
        net.load_state_dict(init)
        opt = torch.optim.Adam(net.parameters(), 3e-4)
        r = np.random.default_rng(1)
        for _ in range(a.batches):
            idx = r.choice(len(train), 16, replace=False)
            loss, _ = batch_loss(net, [train[i] for i in idx], detach, 0.2, r)
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        print(f"detach_messages={detach!s:5}: held-out expert agreement {agreement(net, test, False):.3f} "
              f"(all messages lost: {agreement(net, test, True):.3f}) after {a.batches} batches")


if __name__ == "__main__":
    main()
