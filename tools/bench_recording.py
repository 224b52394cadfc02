"""Benchmark (not a test): the cost of ``--record`` on a whole ``bwexplore sim`` process.

    python tools/bench_recording.py [--generate 7 | --map FILE] [--robots 4] [--planner greedy]
                                    [--repeats 5] [--old-tree DIR]

Runs the same seeded episode without and with ``--record``, alternating, each a fresh process,
and prints every wall time, the medians and minima, and their ratios. ``--old-tree DIR`` (e.g. a
``git worktree add /tmp/old COMMIT``) runs the same pair from that tree too (``PYTHONPATH=DIR``),
interleaved with ours, so old and new are compared under the same load: on this two-vCPU machine
any busy neighbour process slows a run by ~20 %, so only interleaved ratios mean anything.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--generate", type=int, default=7)
    ap.add_argument("--map", help="a map file (e.g. one of the paper's); else --generate")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--old-tree", type=Path, help="another checkout to measure the same way, interleaved")
    a = ap.parse_args()
    where = ["--map", a.map] if a.map else ["--generate", str(a.generate)]
    base = [sys.executable, "-m", "launch.cli", "sim", *where, "--robots", str(a.robots), "--planner", a.planner]
    trees = {"new": Path(__file__).resolve().parents[1]}
    if a.old_tree:
        trees["old"] = a.old_tree.resolve()
    times: dict[tuple[str, bool], list[float]] = {(t, r): [] for t in trees for r in (False, True)}
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.repeats):
            for (tree, recorded), bucket in times.items():
                extra = ["--record", str(Path(d) / f"{tree}{k}.rrd")] if recorded else []
                env = os.environ | {"PYTHONPATH": str(trees[tree]), "CI": "1"}
                t0 = time.perf_counter()
                subprocess.run(base + extra, check=True, capture_output=True, env=env, cwd=trees[tree])
                bucket.append(time.perf_counter() - t0)
        size = (Path(d) / "new0.rrd").stat().st_size
    for tree in trees:
        p, r = times[(tree, False)], times[(tree, True)]
        print(f"{tree}: without " + " ".join(f"{v:.2f}" for v in p) + " | with " + " ".join(f"{v:.2f}" for v in r))
        print(f"{tree}: median {np.median(p):.2f} -> {np.median(r):.2f} s (ratio {np.median(r) / np.median(p):.2f}x); "
              f"min {min(p):.2f} -> {min(r):.2f} s (ratio {min(r) / min(p):.2f}x)")
    print(f"recording {size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
