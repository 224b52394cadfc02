"""Benchmark (not a test): the cost of Rerun logging on an in-process episode.

    python tools/bench_recording.py [--generate 7 | --map FILE] [--robots 4] [--planner greedy] [--repeats 3]

Runs the same seeded `bwexplore sim` episode without and with --record, alternating, and prints
the median wall times and their ratio (same process start-up in both).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--generate", type=int, default=7)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--map", help="a map file (e.g. one of the paper's); else --generate")
    a = ap.parse_args()
    where = ["--map", a.map] if a.map else ["--generate", str(a.generate)]
    base = [sys.executable, "-m", "launch.cli", "sim", *where, "--robots", str(a.robots), "--planner", a.planner,
            "--quiet"]
    plain, rec = [], []
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.repeats):
            for bucket, extra in ((plain, []), (rec, ["--record", str(Path(d) / f"r{k}.rrd")])):
                t0 = time.perf_counter()
                subprocess.run(base + extra, check=True, capture_output=True)
                bucket.append(time.perf_counter() - t0)
        size = (Path(d) / "r0.rrd").stat().st_size
    p, r = np.median(plain), np.median(rec)
    print("without:", " ".join(f"{v:.2f}" for v in plain))
    print("with:   ", " ".join(f"{v:.2f}" for v in rec))
    print(f"sim without recording: median {p:.2f} s; with --record: median {r:.2f} s; ratio {r / p:.2f}x; "
          f"recording {size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
