"""Write the shipped checkpoint's model card from its metadata, the training metrics and a bench table.

    python tools/model_card.py --checkpoint agent/checkpoints/learned.pt --metrics runs/train/metrics.csv \
        --table runs/bench/table.md --out agent/checkpoints/README.md
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import torch
from agent.checkpoint import read_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default="agent/checkpoints/learned.pt")
    ap.add_argument("--metrics", default="runs/train/metrics.csv")
    ap.add_argument("--table", default=None)
    ap.add_argument("--command", default="", help="the training command, for the record")
    ap.add_argument("--out", default="agent/checkpoints/README.md")
    a = ap.parse_args()
    blob = read_checkpoint(a.checkpoint)
    meta = blob.get("trained", {})
    n_params = sum(v.numel() for v in blob["policy"].values())
    rows = list(csv.DictReader(open(a.metrics))) if Path(a.metrics).exists() else []
    lines = [
        "# learned.pt: the shipped attention policy",
        "",
        f"- Architecture: DESIGN.md s.3, config `{blob['net_config']}`, {n_params:,} parameters "
        f"({Path(a.checkpoint).stat().st_size / 1e6:.1f} MB float32).",
        "- Message: the 64-float current-state vector, 256 bytes on the wire.",
        f"- Training: {meta.get('method', '?')}; selected at DAgger iteration {meta.get('iteration', '?')}, "
        f"{meta.get('team_steps', '?')} team steps of data (x 4 robots), {float(meta.get('wall_s', 0)) / 60:.0f} min wall "
        "on the 2-core CPU machine (torch 2.13 CPU), N = 4 robots, maps from the paper's training set.",
        f"- Selection: greedy evaluation on 6 fixed training maps: {meta.get('eval', {})}.",
    ]
    if a.command:
        lines += [f"- Command: `{a.command}`"]
    if rows:
        lines += ["", "## Training curve (per DAgger iteration)", "",
                  "| iteration | beta | team steps | loss | expert agreement | eval success | eval explored | eval D (m) | wall (min) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            lines.append(f"| {r['iteration']} | {r['beta']} | {r['team_steps_total']} | {float(r['loss']):.3f} | "
                         f"{float(r['accuracy']):.3f} | {float(r['eval_success']):.2f} | {float(r.get('eval_explored', 'nan')):.3f} | "
                         f"{float(r['eval_D']):.1f} | {float(r['wall_s']) / 60:.0f} |")
    if a.table and Path(a.table).exists():
        lines += ["", "## Benchmark", "", Path(a.table).read_text()]
    lines += ["", "## Limits", "",
              "This is an imitation-trained policy (behaviour cloning + DAgger of the map-sharing mTSP expert or of a "
              "teacher policy on the union map, see its checkpoint's trained.method), "
              "not the paper's 20000-episode SAC run (108 GPU hours); `bwexplore train --mode sac --init` continues "
              "from it with the privileged critic."]
    Path(a.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
