"""D of `bwexplore ros2 sim` + N `ros2 explore` nodes (asynchronous, continuous time) against the
step-synchronous episode (`sim`, equal to `run`) on the same maps, seeds and link.

    python tools/ros2_vs_run.py --maps 7 --seeds 0 1 2 3 --robots 3 --bandwidth 9.6kbps --loss 0.1 --send-period 1000
    taskset -c 0 python tools/ros2_vs_run.py ... --size 60   # a loaded machine: every process on one core

``--size``: a generated dungeon of that many metres (as tests/test_ros2.py uses), written as a PNG
and loaded the same way on both sides; ``--clock realtime`` runs the simulator's free-running clock.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def ros2_episode(world: list[str], seed: int, n: int, link: list[str], scale: float, domain: int,
                 node_args: list[str] = (), sim_args: list[str] = ()) -> dict:
    """One `ros2 sim` episode (insecure, its own domain and port) with n explore nodes; its summary."""
    from comms.zenoh_io import free_port

    env = os.environ | {"ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "CI": "1"}
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "s.json"
        cli = [sys.executable, "-m", "launch.cli", "ros2"]
        sim = subprocess.Popen(cli + ["sim", "--robots", str(n), *world, "--seed", str(seed), "--insecure",
                                      "--listen", f"tcp/127.0.0.1:{port}", "--time-scale", str(scale), "--summary-json",
                                      str(out), *link, *sim_args], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE)
        nodes = [subprocess.Popen(cli + ["explore", "--robot", str(i), "--robots", str(n), "--seed", str(seed), "--connect",
                                         f"tcp/127.0.0.1:{port}", *node_args], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL) for i in range(n)]
        _, err = sim.communicate(timeout=900)
        for p in nodes:
            p.wait(timeout=60)
        if sim.returncode != 0:
            raise RuntimeError(err[-2000:])
        return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, nargs="+", default=[7], help="generated map seeds")
    ap.add_argument("--size", type=float, default=None, help="generated map size in metres (default: the 100 m one)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--repeat", type=int, default=1, help="ros2 episodes per map and seed (the spread of one seed)")
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--bandwidth", default=None, help="e.g. 9.6kbps")
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--time-scale", type=float, default=10.0, help="simulated seconds per wall second")
    ap.add_argument("--clock", default=None, help="the simulator's --clock (lockstep, its default, or realtime)")
    ap.add_argument("--send-period", type=float, default=None,
                    help="the explore nodes' --send-period in seconds (a large one: messages only on new decisions)")
    ap.add_argument("--sim-args", default="", help="more `ros2 sim` flags, e.g. '--scan-every 1000' (scans on arrival only)")
    ap.add_argument("--node-args", default="", help="more `ros2 explore` flags")
    a = ap.parse_args()
    from agent.episode import Episode, EpisodeConfig
    from agent.inference import limit_blas_threads
    from agent.planners import make_planner
    from comms.link import LinkConfig, parse_rate
    from world.maps import generate_dungeon, load_map
    from world.world import WorldConfig

    limit_blas_threads()  # the in-process reference episodes plan here, as `bwexplore sim`

    link_flags = (["--bandwidth", a.bandwidth] if a.bandwidth else []) + ["--loss", str(a.loss)]
    link = LinkConfig(bandwidth_bps=parse_rate(a.bandwidth), loss=a.loss)
    node_args = (["--send-period", str(a.send_period)] if a.send_period else []) + a.node_args.split()
    sim_args = (["--clock", a.clock] if a.clock else []) + a.sim_args.split()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for gen in a.maps:
            if a.size is None:
                gmap, world = generate_dungeon(gen), ["--generate", str(gen)]
            else:
                png = Path(tmp) / f"dungeon-{gen}-{a.size:g}m.png"
                generate_dungeon(gen, size_m=a.size).to_paper_png(png)
                gmap, world = load_map(png), ["--map", str(png)]
            for seed in a.seeds:
                ref = Episode(gmap, lambda i: make_planner("learned"),
                              EpisodeConfig(n_robots=a.robots, seed=seed, world=WorldConfig(), link=link)).run()
                for _ in range(a.repeat):
                    t0 = time.perf_counter()
                    r = ros2_episode(world, seed, a.robots, link_flags, a.time_scale, 30 + len(rows) % 30, node_args,
                                     sim_args)
                    ratio = r["distance_max_m"] / ref["distance_max_m"]
                    rows.append(ratio)
                    print(f"map {gen} seed {seed}: run D {ref['distance_max_m']:.1f} m ({ref['success']}), ros2 D "
                          f"{r['distance_max_m']:.1f} m ({r['done_reason']}, {r['sim_time_s']:.0f} sim s, clock "
                          f"{r.get('clock')}, hold timeouts {r.get('clock_hold_timeouts')}, triggers "
                          f"{r.get('decisions_by_trigger')}), ratio {ratio:.3f} [{time.perf_counter() - t0:.0f} s, load "
                          f"{os.getloadavg()[0]:.1f}]", flush=True)
    import statistics as st

    print(f"ratio ros2/run over {len(rows)} episodes: mean {st.mean(rows):.3f}, min {min(rows):.3f}, max {max(rows):.3f}")


if __name__ == "__main__":
    main()
