"""Benchmark (not a test): the same seeded episode in-process and distributed over Zenoh.

    python tools/bench_runtime.py [--robots 4] [--planner greedy] [--generate 7] [--seed 0]
                                  [--repeats 3] [--json OUT] [--no-loopback]

Each repeat runs, one after the other (interleaved, so load drifts hit both alike),
``bwexplore sim`` and ``bwexplore run`` with the same settings, each a fresh process. It prints:

- both wall times as a user sees them (process start to exit), their ratio, and the same for the
  step loops alone (steps 1..end; step 0 holds the robots' start-up and is counted there);
- a phase table, median milliseconds per step over steps 1..end and over repeats. The distributed
  rows follow the world's critical path (world puts scans -> waits for every outbox -> link model
  -> puts inboxes -> waits for every action -> moves and senses -> announces the step), and they
  add up to the step; the indented rows split the two waits into the robots' side (Zenoh transit
  from put to the receiving process's subscriber callback, the robots' own compute, the put call)
  and the world's queue wait (callback to the world's main thread picking the sample up). Per
  robot rows are the median over robots; "slowest robot" is the maximum over robots;
- a start-up / shut-down table (ms): interpreter and imports, building the world, forks,
  sessions, robots up, step 0 (the robots' first scan builds their lattice and planner state),
  and shutting down;
- CPU time (all threads): per run and per process kind, and per step of the step loop (on two
  cores the distributed step loop is CPU-bound: its CPU per step, halved, is about its wall);
- the wall-clock one-way delivery of a message-sized put over Zenoh on loopback (median, p99).

Timestamps come from the processes themselves: ``bwexplore run`` with ``BWEXPLORE_TIMING_DIR``
set makes the launcher, world and robots record ``comms.zenoh_io.Timeline`` events (nothing is
recorded without it); ``time.perf_counter`` is CLOCK_MONOTONIC on Linux, shared by the processes
of one machine. The in-process run is the real CLI in a child with its step phases wrapped by
timers (a few microseconds per call). To time another tree (e.g. ``git worktree add /tmp/old
HEAD``), run this script with ``PYTHONPATH=/tmp/old``: the children run in a temporary folder
and import that tree; a tree without the timeline gives wall times only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path


# --------------------------------------------------------------------------- in-process child
def _child_sim(timing_out: str, argv: list[str]) -> None:
    """Run ``bwexplore sim ARGV`` in this process with its step phases timed; dump them as JSON."""
    import functools

    from agent.episode import Episode
    from agent.robot import RobotAgent
    from world.core import WorldStep

    pc = time.perf_counter
    cur: dict[str, float] = defaultdict(float)
    rec: dict = {"steps": [], "marks": {}}

    def timed(cls, name: str, phase: str) -> None:
        f = getattr(cls, name)

        @functools.wraps(f)
        def w(*a, **k):
            t0 = pc()
            try:
                return f(*a, **k)
            finally:
                cur[phase] += pc() - t0
        setattr(cls, name, w)

    timed(RobotAgent, "compose", "robots compose")
    timed(RobotAgent, "receive", "robots receive+decide")
    timed(RobotAgent, "decide", "robots receive+decide")
    timed(RobotAgent, "follow", "robots receive+decide")
    timed(Episode, "_prepare_team", "robots receive+decide")
    timed(RobotAgent, "sense", "robots sense")
    timed(WorldStep, "deliver", "link model")
    timed(WorldStep, "move", "world move+sense")
    init, step = Episode.__init__, Episode.step

    def init_w(self, *a, **k):
        rec["marks"]["episode"] = pc()
        init(self, *a, **k)
        rec["marks"]["stepping"] = pc()

    def step_w(self, *a, **k):
        cur.clear()
        t0, c0 = pc(), time.process_time()
        r = step(self, *a, **k)
        d = {k: v * 1e3 for k, v in cur.items()}
        d["step"] = (pc() - t0) * 1e3
        d["cpu"] = (time.process_time() - c0) * 1e3
        rec["steps"].append(d)
        return r
    Episode.__init__, Episode.step = init_w, step_w
    from launch import cli

    sys.argv = ["bwexplore", *argv]
    try:
        cli.main()
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
    finally:
        rec["marks"]["end"] = pc()
        rec["cpu_s"] = time.process_time()
        Path(timing_out).write_text(json.dumps(rec))


# --------------------------------------------------------------------------- timelines
def _load_timelines(d: Path) -> dict[str, list]:
    return {p.stem: json.loads(p.read_text()) for p in d.glob("*.json")}


def distributed_phases(tls: dict[str, list]) -> tuple[dict[str, float], dict[str, float]] | None:
    """Per-step phase medians (ms) over steps 1..end, and start-up marks (absolute times), from
    the processes' timelines; None when the run had no timeline (an older tree)."""
    if "world" not in tls:
        return None
    ev: dict[tuple[str, int, int], float] = {}
    first: dict[str, float] = {}
    for name, events in tls.items():
        for label, step, robot, t in events:
            key = (label, step, robot)
            if label in ("outbox_rx", "action_rx", "outbox_got", "action_got"):
                ev.setdefault(key, t)
            else:
                ev[key] = t
            first.setdefault(f"{name}:{label}", t)
            first[f"{name}:{label}:last"] = t
            if name == "world" and label == "scans" and step == 1:
                first["step1"] = t
    w = {(lab, st): t for (lab, st, rb), t in ev.items() if rb == -1 and lab in
         ("scans", "outbox_all", "delivered", "action_all", "moved")}
    per_robot: dict[tuple[str, int], dict[int, float]] = defaultdict(dict)
    for (lab, st, rb), t in ev.items():
        if rb >= 0:
            per_robot[(lab, st)][rb] = t
    steps = sorted(st for (lab, st) in w if lab == "moved" and st >= 1)
    rows: dict[str, list[float]] = defaultdict(list)

    def span(a, b):
        return (b - a) * 1e3 if a is not None and b is not None else None

    for k in steps:
        scans = w.get(("scans", k))
        puts = per_robot.get(("scan_put", k), {})
        last_scan = max(puts.values()) if puts else scans
        ob_all, dl = w.get(("outbox_all", k)), w.get(("delivered", k))
        ac_all, mv = w.get(("action_all", k)), w.get(("moved", k))
        ip = per_robot.get(("inbox_put", k), {})
        last_inbox = max(ip.values()) if ip else dl
        nxt = w.get(("scans", k + 1))
        parts = {
            "world: encode + put scans (to the last put)": span(scans, last_scan),
            "world: wait for all outboxes": span(last_scan, ob_all),
            "world: link model": span(ob_all, dl),
            "world: encode + put inboxes (to the last put)": span(dl, last_inbox),
            "world: wait for all actions": span(last_inbox, ac_all),
            "world: move + sense": span(ac_all, mv),
            "world: step announce": span(mv, nxt),
        }
        for name, v in parts.items():
            if v is not None:
                rows[name].append(v)
        if all(v is not None for v in parts.values()):
            rows["step (sum of the above)"].append(sum(parts.values()))

        for name, (a_lab, b_lab) in {
            "  scan transit (world put -> robot rx)": ("scan_put", "scan_rx"),
            "  robot sense + compose": ("scan_rx", "outbox_put"),
            "  robot outbox put() call": ("outbox_put", "outbox_sent"),
            "  outbox transit (robot put -> world callback)": ("outbox_put", "outbox_rx"),
            "  world queue wait, outboxes (callback -> main thread)": ("outbox_rx", "outbox_got"),
            "  inbox transit (world put -> robot rx)": ("inbox_put", "inbox_rx"),
            "  robot receive + decide": ("inbox_rx", "action_put"),
            "  robot action put() call": ("action_put", "action_sent"),
            "  action transit (robot put -> world callback)": ("action_put", "action_rx"),
            "  world queue wait, actions (callback -> main thread)": ("action_rx", "action_got"),
        }.items():
            a_t, b_t = per_robot.get((a_lab, k), {}), per_robot.get((b_lab, k), {})
            xs = [span(a_t[i], b_t[i]) for i in a_t if i in b_t]
            if xs:
                rows[name].append(statistics.median(xs))
                if name in ("  robot sense + compose", "  robot receive + decide"):
                    rows[name.replace("  robot", "  slowest robot")].append(max(xs))
        # the outbox that came last: how long after the slowest robot's put did the world have it
        ob_put = per_robot.get(("outbox_put", k), {})
        if ob_put and ob_all is not None:
            rows["  last outbox put -> world has all"].append(span(max(ob_put.values()), ob_all))
        ac_put = per_robot.get(("action_put", k), {})
        if ac_put and ac_all is not None:
            rows["  last action put -> world has all"].append(span(max(ac_put.values()), ac_all))
    med = {k: statistics.median(v) for k, v in rows.items() if v}
    med["steps timed"] = len(steps)
    return med, first


def startup_rows(first: dict[str, float], t_spawn: float, t_exit: float, n: int) -> dict[str, float]:
    """Start-up and shut-down of a distributed run, in ms, from the timelines' first/last marks."""
    def g(k):
        return first.get(k)

    def span(a, b):
        return round((b - a) * 1e3, 1) if a is not None and b is not None else None

    def last_robot(label):
        ts = [g(f"robot{i}:{label}") for i in range(n)]
        return max((t for t in ts if t is not None), default=None)

    up = g("world:up")
    f0 = g("launcher:world_built") or g("launcher:launch")  # the launcher starts forking
    return {
        "interpreter + imports + map (spawn -> launcher)": span(t_spawn, g("launcher:launch")),
        "launcher builds the world (+ warms robot code)": span(g("launcher:launch"), g("launcher:world_built")),
        "fork world + robots (all forked)": span(f0, g("launcher:forked")),
        "world: set-up in its process (fork -> serving)": span(f0, g("world:start")),
        "world: router session open": span(g("world:start"), g("world:session")),
        "robots: planner made (fork -> last robot)": span(f0, last_robot("planner")),
        "robots: session + token (fork -> last robot)": span(f0, last_robot("session")),
        "world sees all robots up (fork -> up)": span(f0, up),
        "step 0: robots build lattice + agent (up -> last robot)": span(up, last_robot("agent")),
        "step 0 in all (up -> step 1 starts)": span(up, g("step1")),
        "world closes (last step done -> session closed)": span(g("world:moved:last"), g("world:closed")),
        "world writes its summary": span(g("world:closed"), g("world:summary")),
        "launcher sees world exit": span(g("world:summary") or g("world:closed"), g("launcher:world_exit")),
        "robots exit (-> launcher saw all)": span(g("launcher:world_exit"), g("launcher:robots_exit")),
        "launcher end -> process exit": span(g("launcher:end"), t_exit),
    }


# --------------------------------------------------------------------------- loopback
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


# --------------------------------------------------------------------------- main
def _fmt(v) -> str:
    return "" if v is None else f"{v:8.2f}"


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--child-sim":
        _child_sim(sys.argv[2], sys.argv[3:])
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--planner", default="greedy")
    ap.add_argument("--generate", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None, help="Write every number to this JSON file.")
    ap.add_argument("--no-loopback", action="store_true", help="Skip the Zenoh loopback latency probe.")
    a = ap.parse_args()
    common = ["--robots", str(a.robots), "--planner", a.planner, "--generate", str(a.generate), "--seed", str(a.seed)]
    walls: dict[str, list[float]] = defaultdict(list)
    loops: dict[str, list[float]] = defaultdict(list)
    sim_rows: dict[str, list[float]] = defaultdict(list)
    run_rows: dict[str, list[float]] = defaultdict(list)
    start_rows: dict[str, list[float]] = defaultdict(list)
    sim_start: dict[str, list[float]] = defaultdict(list)
    cpu: dict[str, list[float]] = defaultdict(list)
    cpu_step: dict[str, list[float]] = defaultdict(list)
    same, steps = True, 0
    with tempfile.TemporaryDirectory() as d:
        for rep in range(a.repeats):
            # in-process: the CLI, its steps timed
            out, tj = Path(d) / f"sim{rep}.json", Path(d) / f"sim{rep}.timing.json"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, __file__, "--child-sim", str(tj), "sim", *common, "--quiet",
                            "--summary-json", str(out)], check=True, capture_output=True, cwd=d)
            t1 = time.perf_counter()
            s = json.loads(out.read_text())
            walls["sim"].append(t1 - t0)
            t = json.loads(tj.read_text())
            later = t["steps"][1:]
            loops["sim"].append(sum(x["step"] for x in later) / 1e3)
            for key in sorted({k for x in later for k in x} - {"cpu"}):
                sim_rows[key].append(statistics.median(x.get(key, 0.0) for x in later))
            cpu_step["in-process: the one process"].append(statistics.mean(x["cpu"] for x in later))
            m = t["marks"]
            sim_start["interpreter + imports + map (spawn -> episode)"].append((m["episode"] - t0) * 1e3)
            sim_start["episode set-up (world, lattice, robots, first scans)"].append((m["stepping"] - m["episode"]) * 1e3)
            sim_start["step 0"].append(t["steps"][0]["step"] if t["steps"] else 0.0)
            sim_start["after the episode -> process exit"].append((t1 - m["end"]) * 1e3)
            cpu["in-process: the one process"].append(t["cpu_s"])
            # distributed: the CLI, with the processes' timelines
            out, td = Path(d) / f"run{rep}.json", Path(d) / f"run{rep}"
            td.mkdir()
            env = {**os.environ, "BWEXPLORE_TIMING_DIR": str(td)}
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "launch.cli", "run", *common, "--quiet", "--summary-json", str(out)],
                               capture_output=True, text=True, env=env, cwd=d)
            t1 = time.perf_counter()
            if p.returncode != 0:
                sys.exit(f"bwexplore run failed:\n{p.stderr[-2000:]}")
            r = json.loads(out.read_text())
            walls["run"].append(t1 - t0)
            same = same and s["trajectories"] == r["trajectories"] and s["upload_bytes"] == r["upload_bytes"]
            steps = r["steps"]
            if any(r.get("missed_deadlines") or []):
                print(f"repeat {rep}: missed deadlines {r['missed_deadlines']}", file=sys.stderr)
            tls = _load_timelines(td)
            got = distributed_phases(tls)
            if got is None:
                loops["run"].append(r.get("step_loop_s", float("nan")))
                continue
            med, first = got
            c: dict[tuple[str, str], float] = {}
            for name, ev in tls.items():
                for label, _, _, t in ev:
                    if label.startswith("cpu:"):
                        c.setdefault((name, label[4:]), t)  # the first of each
            robots_cpu = [t for (name, label), t in c.items() if name.startswith("robot") and label == "end"]
            cpu["distributed: launcher"].append(c.get(("launcher", "end"), float("nan")))
            cpu["distributed: world"].append(c.get(("world", "end"), float("nan")))
            cpu["distributed: robots (sum)"].append(sum(robots_cpu))
            cpu["distributed: all processes"].append(c.get(("launcher", "end"), 0.0) + c.get(("world", "end"), 0.0)
                                                     + sum(robots_cpu))
            if ("world", "step1") in c:  # steps 1..end, as the in-process per-step CPU
                n_loop = max(steps - 1, 1)
                cpu_step["distributed: world"].append((c[("world", "loop_end")] - c[("world", "step1")]) / n_loop * 1e3)
                per_robot = [(c[(f"robot{i}", "loop_end")] - c[(f"robot{i}", "step1")]) / n_loop * 1e3
                             for i in range(a.robots) if (f"robot{i}", "loop_end") in c and (f"robot{i}", "step1") in c]
                cpu_step["distributed: robots (sum)"].append(sum(per_robot))
                cpu_step["distributed: world + robots"].append(cpu_step["distributed: world"][-1] + sum(per_robot))
            for k, v in med.items():
                run_rows[k].append(v)
            s1 = first.get("step1")
            moved_last = first.get("world:moved:last")
            if s1 is not None and moved_last is not None:
                loops["run"].append(moved_last - s1)
            for k, v in startup_rows(first, t0, t1, a.robots).items():
                if v is not None:
                    start_rows[k].append(v)

    def med(xs):
        return statistics.median(xs) if xs else float("nan")

    ts, tr = med(walls["sim"]), med(walls["run"])
    print(f"N={a.robots} planner={a.planner} map=generated:{a.generate} seed={a.seed} steps={steps} "
          f"repeats={a.repeats} (medians) identical trajectories and bytes: {same}")
    print(f"whole process   in-process {ts:6.2f} s   distributed {tr:6.2f} s   ratio {tr / ts:4.2f}x   "
          f"overhead {(tr - ts) / max(steps, 1) * 1e3:6.1f} ms/step (start-up included)")
    ls, lr = med(loops["sim"]), med(loops["run"])
    n_loop = max(steps - 1, 1)
    print(f"steps 1..end    in-process {ls:6.2f} s   distributed {lr:6.2f} s   ratio {lr / ls:4.2f}x   "
          f"overhead {(lr - ls) / n_loop * 1e3:6.1f} ms/step")
    print()
    print("per step, median ms (steps 1..end)")
    if run_rows:
        print(f"{'distributed (the world critical path; indented: inside the waits)':56s} {'ms':>8s}")
        order = ["world: encode + put scans (to the last put)", "  scan transit (world put -> robot rx)",
                 "world: wait for all outboxes",
                 "  robot sense + compose", "  slowest robot sense + compose", "  robot outbox put() call",
                 "  outbox transit (robot put -> world callback)", "  world queue wait, outboxes (callback -> main thread)",
                 "  last outbox put -> world has all", "world: link model", "world: encode + put inboxes (to the last put)",
                 "  inbox transit (world put -> robot rx)", "world: wait for all actions", "  robot receive + decide",
                 "  slowest robot receive + decide", "  robot action put() call",
                 "  action transit (robot put -> world callback)", "  world queue wait, actions (callback -> main thread)",
                 "  last action put -> world has all", "world: move + sense", "world: step announce",
                 "step (sum of the above)"]
        for k in order:
            if k in run_rows:
                print(f"{k.rstrip():56s} {_fmt(med(run_rows[k]))}")
    print(f"{'in-process (sums over robots)':56s} {'ms':>8s}")
    for k in ("robots compose", "link model", "robots receive+decide", "world move+sense", "robots sense", "step"):
        if k in sim_rows:
            print(f"{k:56s} {_fmt(med(sim_rows[k]))}")
    print()
    print("start-up and shut-down, median ms")
    for k, v in sim_start.items():
        print(f"  in-process  {k:58s} {_fmt(med(v))}")
    for k, v in start_rows.items():
        print(f"  distributed {k:58s} {_fmt(med(v))}")
    print("\nCPU (user + system, all threads), median: seconds per run, and ms per step of the step loop")
    for k, v in cpu.items():
        print(f"  {k:70s} {med(v):8.2f} s")
    for k, v in cpu_step.items():
        print(f"  {k + ', per step':70s} {med(v):8.2f} ms")
    lat = None
    if not a.no_loopback:
        lat = loopback_latency()
        print(f"\nZenoh loopback delivery of a 270-byte message (one way, wall clock): median {lat[0]:.3f} ms, "
              f"p99 {lat[1]:.3f} ms")
    if a.json is not None:
        a.json.write_text(json.dumps({
            "robots": a.robots, "planner": a.planner, "steps": steps, "identical": same,
            "wall_s": dict(walls), "loop_s": dict(loops), "distributed_ms": {k: med(v) for k, v in run_rows.items()},
            "in_process_ms": {k: med(v) for k, v in sim_rows.items()},
            "startup_ms": {k: med(v) for k, v in start_rows.items()},
            "in_process_startup_ms": {k: med(v) for k, v in sim_start.items()},
            "cpu_s": {k: med(v) for k, v in cpu.items()}, "cpu_ms_per_step": {k: med(v) for k, v in cpu_step.items()},
            "loopback_ms": lat}, indent=2))


if __name__ == "__main__":
    main()
