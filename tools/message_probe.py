"""Probe (not a test): what do a policy's messages carry? On labelled team steps the policy was not
trained on (e.g. the shard its own rollouts collected next), with the messages as deployed, with
every vector zeroed, with every sender's offset zeroed (a policy that reads message positions), and
with every link lost:

- expert agreement and the share of greedy decisions that differ from the deployed ones (does the
  decision use the messages?),
- the coverage head's cross-entropy (do the messages tell which nodes team mates have covered?),
  beside the cross-entropy of the base rate (what a head without information reaches),
- with ``--ahead K`` (shards of a run trained with ``--intent-ahead K``): how much of where each
  sender stands K steps later its vector says, as the R^2 of a ridge-regression probe from the
  64 floats to that offset (standardised, the ridge weight cross-validated on the first half of
  the team steps), scored on the second half (any policy's vectors can be probed, not only one
  trained with that target).

    python tools/message_probe.py --checkpoint runs/train5/policies/iter_002.pt --data runs/train5/data/iter_003.pt
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from agent.checkpoint import read_checkpoint
from agent.networks import NetConfig, PolicyNet
from agent.training.imitation import coverage_loss, coverage_targets, team_logp


def load(checkpoint: str) -> PolicyNet:
    blob = read_checkpoint(checkpoint)
    net = PolicyNet(NetConfig(**blob["net_config"]))
    net.load_state_dict(blob["policy"])
    return net.eval()


MODES = {  # team_logp's arguments per probe mode
    "deployed": {},  # every message heard
    "zero": {"zero_messages": True},  # vectors zeroed, the null message and positions kept
    "here": {"zero_offsets": True},  # vectors kept, every sender's offset zeroed (a position-reading policy)
    "lost": {"keep_p": 0.0},  # every link dropped
}


@torch.no_grad()
def probe(net: PolicyNet, teams: list[dict], modes: tuple[str, ...], batch: int = 16) -> dict[str, dict]:
    """Per mode (``MODES``): expert agreement, the share of greedy decisions that differ from the
    deployed ones (each batch's deployed pass computed once and shared), and the coverage head's
    cross-entropy where it has one."""
    acc = {m: {"hits": 0, "changed": 0, "cov_sum": 0.0, "cov_n": 0} for m in modes}
    total = 0
    for k in range(0, len(teams), batch):
        part = teams[k:k + batch]
        deployed = None
        for mode in ("deployed", *(m for m in modes if m != "deployed")):
            args = MODES[mode]
            logp, y, _, h, f_co = team_logp(net, part, False, args.get("keep_p"), None, with_context=True,
                                            zero_messages=args.get("zero_messages", False),
                                            zero_offsets=args.get("zero_offsets", False))
            choice = logp.argmax(-1)
            deployed = choice if mode == "deployed" else deployed
            if mode not in acc:
                continue
            a = acc[mode]
            a["changed"] += int((choice != deployed).sum())
            a["hits"] += int((choice == y).sum())
            if net.coverage is not None:
                cov = coverage_loss(net, part, h, f_co)
                if cov is not None:  # a mean over nodes: each batch weighs by its scored nodes
                    n = len(coverage_targets(part)[2])
                    a["cov_sum"] += float(cov) * n
                    a["cov_n"] += n
        total += len(y)
    out = {}
    for mode, a in acc.items():
        out[mode] = {"agreement": a["hits"] / max(total, 1), "changed": a["changed"] / max(total, 1)}
        if a["cov_n"]:
            out[mode]["coverage_bce"] = a["cov_sum"] / a["cov_n"]
    return out


def base_rate_bce(teams: list[dict]) -> float | None:
    """The cross-entropy of predicting the targets' mean everywhere: a head without information."""
    scored = coverage_targets(teams)
    if scored is None:
        return None
    ys = scored[2]
    p = float(np.clip(ys.mean(), 1e-6, 1 - 1e-6))
    return float(F.binary_cross_entropy(torch.full((len(ys),), p), torch.from_numpy(ys)))


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ridge fit on standardised inputs: (input mean, input scale, weights, output mean)."""
    mx, sx = x.mean(0), x.std(0) + 1e-6
    a = (x - mx) / sx
    my = y.mean(0)
    w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ (y - my))
    return mx, sx, w, my


def _r2(fit, x: np.ndarray, y: np.ndarray) -> float:
    """The standard R^2 on (x, y): against the variance of y about its own mean."""
    mx, sx, w, my = fit
    pred = ((x - mx) / sx) @ w + my
    return float(1 - ((pred - y) ** 2).sum() / ((y - y.mean(0)) ** 2).sum())


def ahead_r2(net: PolicyNet, teams: list[dict], k: int, batch: int = 16) -> float:
    """R^2 on held-out team steps (the second half, in order) of a linear (ridge) map from each
    robot's vector to its offset K steps on (``intent_ahead_K``), the ridge weight picked by
    3-fold cross-validation on the first half: the share of that offset's variance the message
    says linearly."""
    from agent.networks import collate

    entry = f"intent_ahead_{k}"
    teams = [t for t in teams if entry in t]
    half = len(teams) // 2
    parts = []
    with torch.no_grad():
        for side in (teams[:half], teams[half:]):
            mus, ys = [], []
            for j in range(0, len(side), batch):
                part = side[j:j + batch]
                g = collate([(f, nb, c) for t in part for f, nb, c in zip(t["feats"], t["neigh"], t["current"])])
                mus.append(net.encode(g)[1].numpy())
                ys.append(np.stack([v for t in part for v in t[entry]]))
            parts.append((np.concatenate(mus), np.concatenate(ys)))
    (xa, ya), (xb, yb) = parts
    folds = np.array_split(np.arange(len(xa)), 3)  # contiguous: team steps of one episode stay together

    def cv(lam: float) -> float:
        return np.mean([_r2(_ridge(np.delete(xa, f, 0), np.delete(ya, f, 0), lam), xa[f], ya[f]) for f in folds])

    lam = max((1e-4, 1e-3, 1e-2, 1e-1, 1.0), key=cv)
    return _r2(_ridge(xa, ya, lam), xb, yb)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="policy checkpoint (.pt)")
    ap.add_argument("--data", required=True, nargs="+", help="labelled shards it was not trained on")
    ap.add_argument("--max-teams", type=int, default=2000, help="team steps probed (the first ones)")
    ap.add_argument("--ahead", type=int, default=0,
                    help="also probe how much of where each sender stands this many steps later its vector says")
    a = ap.parse_args()
    if a.ahead < 0:
        raise SystemExit(f"--ahead must be >= 0, got {a.ahead}")
    torch.set_num_threads(1)
    teams = [t for d in a.data for t in torch.load(d, weights_only=False)][: a.max_teams]
    if a.ahead and sum(f"intent_ahead_{a.ahead}" in t for t in teams) < 20:
        raise SystemExit(f"--ahead {a.ahead}: fewer than 20 of the team steps hold intent_ahead_{a.ahead} "
                         f"(collect them with bwexplore train --intent-ahead {a.ahead})")
    net = load(a.checkpoint)
    print(f"{len(teams)} team steps; coverage base-rate cross-entropy: {base_rate_bce(teams)}")
    print("| messages | expert agreement | decisions changed | coverage cross-entropy |\n|---|---|---|---|")
    modes = ("deployed", "zero", "here", "lost") if net.msg_pos is not None else ("deployed", "zero", "lost")
    for mode, r in probe(net, teams, modes).items():
        print(f"| {mode} | {r['agreement']:.4f} | {r['changed']:.3f} | {r.get('coverage_bce', float('nan')):.4f} |",
              flush=True)
    if a.ahead:
        print(f"R^2 of the sender's offset {a.ahead} steps on, from its vector (ridge probe, held-out half): "
              f"{ahead_r2(net, teams, a.ahead):.3f}")


if __name__ == "__main__":
    main()
