"""Probe (not a test): what do a policy's messages carry? On labelled team steps the policy was not
trained on (e.g. the shard its own rollouts collected next), with the messages as deployed, with
every vector zeroed, with every sender's offset zeroed (a policy that reads message positions), and
with every link lost:

- expert agreement and the share of greedy decisions that differ from the deployed ones (does the
  decision use the messages?),
- the coverage head's cross-entropy (do the messages tell which nodes team mates have covered?),
  beside the cross-entropy of the base rate (what a head without information reaches).

    python tools/message_probe.py --checkpoint runs/train5/policies/iter_002.pt --data runs/train5/data/iter_003.pt
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from agent.networks import NetConfig, PolicyNet
from agent.training.imitation import coverage_loss, coverage_targets, team_logp


def load(checkpoint: str) -> PolicyNet:
    blob = torch.load(checkpoint, map_location="cpu", weights_only=False)
    net = PolicyNet(NetConfig(**blob["net_config"]))
    net.load_state_dict(blob["policy"])
    return net.eval()


@torch.no_grad()
def probe(net: PolicyNet, teams: list[dict], mode: str, batch: int = 16) -> dict:
    """mode: 'deployed' (every message heard), 'zero' (vectors zeroed, the null message and
    positions kept), 'here' (vectors kept, every sender's offset zeroed: only for a policy that reads
    message positions), 'lost' (every link dropped). Also counts how often the greedy decision
    differs from the deployed one."""
    hits = total = changed = 0
    cov_sum = cov_n = 0.0
    for k in range(0, len(teams), batch):
        part = teams[k:k + batch]
        logp, y, _, h, f_co = team_logp(net, part, False, 0.0 if mode == "lost" else None, None,
                                        with_context=True, zero_messages=mode == "zero", zero_offsets=mode == "here")
        ref = logp if mode == "deployed" else team_logp(net, part, False, None, None)[0]
        changed += int((logp.argmax(-1) != ref.argmax(-1)).sum())
        hits += int((logp.argmax(-1) == y).sum())
        total += len(y)
        if net.coverage is not None:
            cov = coverage_loss(net, part, h, f_co)
            if cov is not None:  # a mean over nodes: each batch weighs by its scored nodes
                n = len(coverage_targets(part)[2])
                cov_sum += float(cov) * n
                cov_n += n
    out = {"agreement": hits / max(total, 1), "changed": changed / max(total, 1)}
    if cov_n:
        out["coverage_bce"] = cov_sum / cov_n
    return out


def base_rate_bce(teams: list[dict]) -> float | None:
    """The cross-entropy of predicting the targets' mean everywhere: a head without information."""
    scored = coverage_targets(teams)
    if scored is None:
        return None
    ys = scored[2]
    p = float(np.clip(ys.mean(), 1e-6, 1 - 1e-6))
    return float(F.binary_cross_entropy(torch.full((len(ys),), p), torch.from_numpy(ys)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="policy checkpoint (.pt)")
    ap.add_argument("--data", required=True, nargs="+", help="labelled shards it was not trained on")
    ap.add_argument("--max-teams", type=int, default=2000, help="team steps probed (the first ones)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    teams = [t for d in a.data for t in torch.load(d, weights_only=False)][: a.max_teams]
    net = load(a.checkpoint)
    print(f"{len(teams)} team steps; coverage base-rate cross-entropy: {base_rate_bce(teams)}")
    print("| messages | expert agreement | decisions changed | coverage cross-entropy |\n|---|---|---|---|")
    modes = ("deployed", "zero", "here", "lost") if net.msg_pos is not None else ("deployed", "zero", "lost")
    for mode in modes:
        r = probe(net, teams, mode)
        print(f"| {mode} | {r['agreement']:.4f} | {r['changed']:.3f} | {r.get('coverage_bce', float('nan')):.4f} |",
              flush=True)


if __name__ == "__main__":
    main()
