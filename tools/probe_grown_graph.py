"""Where the `ros2 explore` nodes' waypoints stand (``--graph``), compared on `ros2 sim`'s world
without ROS processes (``launch.ros2.dry``: continuous time, paths at 1 m/s, scans every 0.8 m and
on arrival, an ideal link): the simulator's graph (placed on the true map), a graph placed on each
robot's own map as it grows (a real team with no world), and the paper's plain 4 m lattice.

    python tools/probe_grown_graph.py --style office --seeds 0 1 2 --robots 3 --planner learned-global-delta

Prints, per map and graph source: success, explored, D (the longest robot's path, m), done reason,
decisions and wall time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from launch.ros2.dry import dry_run
from world.buildings import generate_building
from world.maps import start_region


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--style", default="office", choices=("office", "warehouse"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--planner", default="learned-global-delta")
    ap.add_argument("--message-format", default="f32")
    ap.add_argument("--graphs", nargs="+", default=["sim", "map", "lattice"], choices=("sim", "map", "lattice"))
    ap.add_argument("--start", default=None, help="X,Y in metres (map frame) for every map, e.g. 2.5,3")
    args = ap.parse_args()
    rows = {g: [] for g in args.graphs}
    for seed in args.seeds:
        gmap = generate_building(args.style, seed).grid()
        if args.start:
            gmap = start_region(gmap, tuple(float(v) for v in args.start.split(",")), 5.0, f"{args.style} {seed}")
        for g in args.graphs:
            t0 = time.perf_counter()
            out = dry_run(gmap, args.robots, args.planner, g, seed, message_format=args.message_format)
            rows[g].append(out)
            print(f"{args.style} {seed} {g:8s} success={out['success']!s:5s} explored={out['explored']:.3f} "
                  f"D={out['D']:7.1f} m {out['reason']:12s} decisions={out['decisions']:4d} "
                  f"wall={time.perf_counter() - t0:5.1f} s", flush=True)
    for g, rs in rows.items():
        print(f"mean {g:8s} success {np.mean([r['success'] for r in rs]) * 100:5.1f} %  explored "
              f"{np.mean([r['explored'] for r in rs]):.3f}  D {np.mean([r['D'] for r in rs]):7.1f} m")


if __name__ == "__main__":
    main()
