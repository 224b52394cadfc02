"""Average the weights of several policy checkpoints of one run (not a test; stochastic weight
averaging over DAgger iterations).

    python tools/average_policies.py runs/train3/policies/iter_003.pt runs/train3/policies/iter_004.pt ... \
        --out runs/train3/swa_003_005.pt

DAgger iterates of a fine-tuned policy differ a lot from one iteration to the next (on held-out maps
one may fail maps its neighbours solve); the mean of a few neighbouring iterates is a policy of its
own, to be selected like any other (tools/select_policy.py). All inputs must share one network
configuration; the output records which files it averaged.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from agent.checkpoint import read_checkpoint, save_policy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    blobs = [read_checkpoint(p) for p in a.checkpoints]
    cfgs = {str(b["net_config"]) for b in blobs}
    if len(cfgs) != 1:
        sys.exit(f"error: the checkpoints have different network configurations: {sorted(cfgs)}")
    keys = blobs[0]["policy"].keys()
    mean = {k: torch.stack([b["policy"][k].float() for b in blobs]).mean(0).to(blobs[0]["policy"][k].dtype)
            for k in keys}
    last = blobs[-1].get("trained", {})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_policy(a.out, mean, blobs[0]["net_config"], {**last, "averaged": [str(p) for p in a.checkpoints]})
    print(f"{a.out}: mean of {len(blobs)} policies")


if __name__ == "__main__":
    main()
