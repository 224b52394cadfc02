"""Benchmark (not a test): the same seeded episode in-process and distributed over Zenoh.

    python tools/bench_runtime.py [--robots 4] [--planner greedy] [--generate 7]

Prints both wall times (process start-up included for the distributed run, as a user sees it),
their ratio, the per-step overhead of the distributed run, and the wall-clock delivery latency of
a message-sized put over Zenoh on loopback (median and p99).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def loopback_latency(n: int = 500, size: int = 270) -> tuple[float, float]:
    """Wall-clock one-way delivery of a learned-message-sized put, client -> router -> client (ms):
    median and p99, measured as half the round trip through an echo client."""
    import threading

    import numpy as np

    from comms import zenoh_io as Z

    ep = f"tcp/127.0.0.1:{Z.free_port()}"
    rtts = []
    with Z.open_session(Z.make_config("router", listen=[ep])), \
         Z.open_session(Z.make_config("client", connect=[ep])) as a, \
         Z.open_session(Z.make_config("client", connect=[ep])) as b:
        b.declare_subscriber("bench/ping", lambda s: b.put("bench/pong", s.payload.to_bytes()))
        got = threading.Event()
        a.declare_subscriber("bench/pong", lambda s: got.set())
        time.sleep(0.5)
        payload = bytes(size)
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter()
            a.put("bench/ping", payload)
            if got.wait(2.0):
                rtts.append(time.perf_counter() - t0)
    one_way = np.array(rtts) / 2 * 1e3
    return float(np.median(one_way)), float(np.percentile(one_way, 99))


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
    med, p99 = loopback_latency()
    print(f"Zenoh loopback delivery of a 270-byte message (one way, wall clock): median {med:.3f} ms, p99 {p99:.3f} ms")


if __name__ == "__main__":
    main()
