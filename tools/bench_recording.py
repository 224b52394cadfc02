"""Benchmark (not a test): the cost of ``--record`` on a whole ``bwexplore sim`` process.

    python tools/bench_recording.py [--generate 7 | --map FILE] [--robots 4] [--planner greedy]
                                    [--repeats 5] [--old-tree DIR] [--spin SECONDS]

Runs the same seeded episode without and with ``--record``, alternating, each a fresh process,
and prints every wall time, the medians and minima, and their ratios. ``--old-tree DIR`` (e.g. a
``git worktree add /tmp/old COMMIT``) runs the same pair from that tree too (``PYTHONPATH=DIR``),
interleaved with ours, so old and new are compared under the same load: on this two-vCPU machine
any busy neighbour process slows a run by ~20 %, so only interleaved ratios mean anything.
``--spin 1.2`` adds the plain run beside a process that only spins that long (about the recorder's
own CPU time): the cost of any neighbour, which no recorder design can go below here.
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
    ap.add_argument("--spin", type=float, default=0.0, metavar="SECONDS",
                    help="also run the plain sim beside a process that only spins this long: what any "
                         "neighbour costs a run on this machine, the recorder's floor")
    a = ap.parse_args()
    where = ["--map", a.map] if a.map else ["--generate", str(a.generate)]
    base = [sys.executable, "-m", "launch.cli", "sim", *where, "--robots", str(a.robots), "--planner", a.planner]
    trees = {"new": Path(__file__).resolve().parents[1]}
    if a.old_tree:
        trees["old"] = a.old_tree.resolve()
    times: dict[tuple[str, bool], list[float]] = {(t, r): [] for t in trees for r in (False, True)}
    spun: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.repeats):
            for (tree, recorded), bucket in times.items():
                extra = ["--record", str(Path(d) / f"{tree}{k}.rrd")] if recorded else []
                env = os.environ | {"PYTHONPATH": str(trees[tree]), "CI": "1"}
                t0 = time.perf_counter()
                subprocess.run(base + extra, check=True, capture_output=True, env=env, cwd=trees[tree])
                bucket.append(time.perf_counter() - t0)
            if a.spin:
                env = os.environ | {"PYTHONPATH": str(trees["new"]), "CI": "1"}
                spinner = subprocess.Popen([sys.executable, "-c", f"import time\nt = time.time()\nwhile time.time() - t < {a.spin}: pass"])
                t0 = time.perf_counter()
                subprocess.run(base, check=True, capture_output=True, env=env, cwd=trees["new"])
                spun.append(time.perf_counter() - t0)
                spinner.wait()
        size = (Path(d) / "new0.rrd").stat().st_size
    for tree in trees:
        p, r = times[(tree, False)], times[(tree, True)]
        print(f"{tree}: without " + " ".join(f"{v:.2f}" for v in p) + " | with " + " ".join(f"{v:.2f}" for v in r))
        print(f"{tree}: median {np.median(p):.2f} -> {np.median(r):.2f} s (ratio {np.median(r) / np.median(p):.2f}x); "
              f"min {min(p):.2f} -> {min(r):.2f} s (ratio {min(r) / min(p):.2f}x)")
    if spun:
        p = times[("new", False)]
        print(f"new, beside a {a.spin:g}-s spinner (no recording): " + " ".join(f"{v:.2f}" for v in spun)
              + f" | median {np.median(spun):.2f} s (ratio {np.median(spun) / np.median(p):.2f}x)")
    print(f"recording {size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
