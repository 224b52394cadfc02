"""Start-up benchmark (not a test): import + set-up measured apart from stepping, in fresh processes.

    python tools/bench_startup.py [--repeats 5] [--robots 4] [--map-seed 7] [--planner greedy]
                                  [--cli] [--importtime] [--ray-table-from OLD_GEOMETRY.py] [--json OUT]

Every repeat is a new interpreter (nothing cached in memory; numba's on-disk cache as it is), and
each row is the median over repeats, in milliseconds:

- ``python -c pass``: the interpreter alone, to subtract by eye;
- ``import``: ``world.world, world.maps, agent.episode, agent.planners`` (what ``bwexplore sim``
  needs before it builds anything);
- ``generate_dungeon``: the map;
- ``first Episode``: ``Episode(generate_dungeon(SEED), make_planner(PLANNER), N robots)``, i.e. the
  world, the lattice, ray tables, the robots and their first scans (numba cache loads included);
- ``first step`` and ``later step`` (the median of steps 2-6), to tell set-up from stepping;
- ``ray_table, cold``: building the ray tables an Episode uses (sensor range and utility radius),
  in a process of its own; ``--ray-table-from FILE`` adds the same for the ``ray_table`` of another
  copy of ``world/geometry.py`` (e.g. ``git show HEAD:world/geometry.py > /tmp/old_geometry.py``);
- ``child process``: the whole child, spawn to exit;
- ``--cli``: the wall time of ``bwexplore sim --robots N --generate SEED --planner PLANNER``.

It also lists which heavy libraries (torch, ortools, ray, ...) the child had loaded after its
steps, and ``--importtime`` prints the largest cumulative entries of
``python -X importtime -c "import agent.node"`` (the robot process's module) and whether torch,
ortools or ray appear in it. Children run with ``python -P`` (no current directory on sys.path), so
the package is imported as installed (run this with the venv's python); to time another tree, e.g.
an unpacked ``git archive HEAD``, put it on PYTHONPATH.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

HEAVY = ("torch", "ortools", "ray", "numba", "scipy", "cv2", "zenoh", "rerun", "matplotlib", "typer", "rich")

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import world.world, world.maps, agent.episode, agent.planners
try:  # one BLAS thread, as `bwexplore sim` sets at its entry
    from agent.inference import limit_blas_threads
except ImportError:  # an older tree: loading its policy set the limit
    pass
else:
    limit_blas_threads()
t1 = time.perf_counter()
from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from world.maps import generate_dungeon
gmap = generate_dungeon(SEED)
t2 = time.perf_counter()
ep = Episode(gmap, lambda i: make_planner(PLANNER), EpisodeConfig(n_robots=ROBOTS))
t3 = time.perf_counter()
ep.step()
t4 = time.perf_counter()
later = []
for _ in range(5):
    if ep.done:
        break
    s = time.perf_counter(); ep.step(); later.append(time.perf_counter() - s)
later.sort()
out = {"import": t1 - t0, "generate_dungeon": t2 - t1, "first Episode": t3 - t2, "first step": t4 - t3,
       "later step": later[len(later) // 2] if later else float("nan"),
       "geometry": sys.modules["world.geometry"].__file__,
       "heavy": [m for m in HEAVY if m in sys.modules]}
print("RESULT " + json.dumps(out))
"""

RAYS = r"""
import json, math, time
t0 = time.perf_counter()
import world.geometry
from world.world import WorldConfig
t1 = time.perf_counter()
cfg = WorldConfig()
ranges = [cfg.sensor_range_m / 0.4, cfg.utility_radius_m / 0.4]  # what World and TruthGraph build
s = time.perf_counter()
for r in ranges:
    world.geometry.ray_table(float(r))
out = {"ray_table, cold": time.perf_counter() - s}
if OLD:
    import importlib.util
    spec = importlib.util.spec_from_file_location("old_geometry", OLD)
    old = importlib.util.module_from_spec(spec); spec.loader.exec_module(old)
    s = time.perf_counter()
    for r in ranges:
        old.ray_table(float(r))
    out["ray_table, cold (" + OLD + ")"] = time.perf_counter() - s
print("RESULT " + json.dumps(out))
"""


def run_child(code: str, timeout: float = 300) -> tuple[dict, float]:
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        sys.exit(f"child failed (rc {p.returncode}):\n{p.stderr[-4000:]}")
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):]), wall


def importtime_report(top: int) -> None:
    p = subprocess.run([sys.executable, "-P", "-X", "importtime", "-c", "import agent.node"],
                       capture_output=True, text=True, timeout=300)
    rows = []
    for ln in p.stderr.splitlines():
        if not ln.startswith("import time:") or "cumulative" in ln:
            continue
        self_us, cum_us, name = ln[len("import time:"):].split("|", 2)
        rows.append((int(cum_us), int(self_us), name.strip()))
    print(f"\npython -X importtime -c 'import agent.node': top {top} by cumulative time")
    print(f"{'cumulative ms':>14} {'self ms':>8}  module")
    for cum, own, name in sorted(rows, reverse=True)[:top]:
        print(f"{cum / 1e3:14.1f} {own / 1e3:8.1f}  {name}")
    names = {n.split(".")[0] for _, _, n in rows}
    print("torch / ortools / ray imported by agent.node:",
          {m: m in names for m in ("torch", "ortools", "ray")})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--map-seed", type=int, default=7)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--cli", action="store_true", help="also time the whole `bwexplore sim` process")
    ap.add_argument("--importtime", action="store_true", help="report `python -X importtime -c 'import agent.node'`")
    ap.add_argument("--top", type=int, default=25, help="rows of the importtime report")
    ap.add_argument("--ray-table-from", default=None, help="another world/geometry.py whose ray_table to time too")
    ap.add_argument("--json", default=None, help="also write every sample (seconds) and the settings here")
    a = ap.parse_args()

    child = f"HEAVY = {HEAVY!r}\nSEED = {a.map_seed}\nROBOTS = {a.robots}\nPLANNER = {a.planner!r}\n" + CHILD
    rays = f"OLD = {a.ray_table_from!r}\n" + RAYS
    samples: dict[str, list[float]] = {}
    info: dict = {}
    cli = shutil.which("bwexplore", path=os.path.dirname(sys.executable)) or shutil.which("bwexplore")
    cli_cmd = [cli, "sim", "--robots", str(a.robots), "--generate", str(a.map_seed), "--planner", a.planner]
    for _ in range(a.repeats):  # interleaved, so drifting load hits every row alike
        t = time.perf_counter()
        subprocess.run([sys.executable, "-P", "-c", "pass"], check=True)
        samples.setdefault("python -c pass", []).append(time.perf_counter() - t)
        res, wall = run_child(child)
        info = {"geometry": res.pop("geometry"), "heavy": res.pop("heavy")}
        for k, v in res.items():
            samples.setdefault(k, []).append(v)
        samples.setdefault("child process (spawn to exit)", []).append(wall)
        res, _ = run_child(rays)
        for k, v in res.items():
            samples.setdefault(k, []).append(v)
        if a.cli:
            t = time.perf_counter()
            p = subprocess.run(cli_cmd, capture_output=True, text=True, timeout=600)
            if p.returncode != 0:
                sys.exit(f"{' '.join(cli_cmd)} failed (rc {p.returncode}):\n{p.stderr[-4000:]}")
            samples.setdefault("bwexplore sim (whole process)", []).append(time.perf_counter() - t)

    print(f"{sys.executable}; world.geometry from {info['geometry']}")
    print(f"{a.robots} robots, planner {a.planner}, generate_dungeon({a.map_seed}); median of {a.repeats} fresh processes\n")
    w = max(len(k) for k in samples)
    print(f"{'phase':<{w}}  {'median ms':>10}  {'min ms':>8}  {'max ms':>8}")
    for k, v in samples.items():
        print(f"{k:<{w}}  {statistics.median(v) * 1e3:10.1f}  {min(v) * 1e3:8.1f}  {max(v) * 1e3:8.1f}")
    print(f"\nloaded in the child after its steps: {', '.join(info['heavy']) or 'none of ' + ', '.join(HEAVY)}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"settings": vars(a), "geometry": info["geometry"], "loaded": info["heavy"], "samples": samples}, f, indent=1)
    if a.importtime:
        importtime_report(a.top)


if __name__ == "__main__":
    main()
