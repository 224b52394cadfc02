"""Benchmark (not a test): the same seeded episode in-process and distributed over Zenoh.

    python tools/bench_runtime.py [--robots 4] [--planner greedy] [--generate 7]

Prints both wall times (process start-up included for the distributed run, as a user sees it),
their ratio, and the per-step overhead of the distributed run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--generate", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    common = ["--robots", str(a.robots), "--planner", a.planner, "--generate", str(a.generate), "--seed", str(a.seed)]
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for mode in ("sim", "run"):
            out = Path(d) / f"{mode}.json"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "launch.cli", mode, *common, "--summary-json", str(out)],
                           check=True, capture_output=True)
            res[mode] = (time.perf_counter() - t0, json.loads(out.read_text()))
    (ts, s), (tr, r) = res["sim"], res["run"]
    same = s["trajectories"] == r["trajectories"]
    steps = max(r["steps"], 1)
    print(f"N={a.robots} planner={a.planner} map=generated:{a.generate} steps={steps} identical trajectories: {same}")
    print(f"in-process  wall {ts:6.2f} s")
    print(f"distributed wall {tr:6.2f} s   ratio {tr / ts:4.2f}x   overhead {(tr - ts) / steps * 1e3:6.1f} ms/step")


if __name__ == "__main__":
    main()
