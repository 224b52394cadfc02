"""`bwexplore run`: the world server and N robot processes on this machine, cleaned up always.

Every child is started in its own process group and registered before anything else can fail;
on normal exit, error, Ctrl-C or SIGTERM all of them are terminated, then killed if they linger,
so no run leaves orphan processes.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import msgpack
import setproctitle

from comms import zenoh_io as Z
from comms.security import ENV_PASSWORD, ENV_USER, OPERATOR, client_auth, make_credentials, robot_user
from launch import signals
from launch.settings import RunSettings

if TYPE_CHECKING:
    from agent.node import RobotProcessConfig
    from world.server import WorldServer


@dataclass
class Faults:
    kill: dict[int, int] = field(default_factory=dict)  # robot -> step
    stall: dict[int, tuple[int, float]] = field(default_factory=dict)  # robot -> (step, seconds)


def fault_report(faults: Faults, fired: dict[tuple[str, int], int], summary: dict) -> dict:
    """The injected faults as data for the summary: each with when it was asked for, when it fired
    (None: the episode ended first) and what it did; and per robot the missed deadlines a stall
    explains (the run of missed steps from the step the stall fired), so the rest, if any, are
    the ones this machine's load caused."""
    missed_steps = summary.get("missed_steps") or [[] for _ in range(summary.get("robots", 0))]
    lost = set(summary.get("lost_robots") or [])
    rows, by_fault = [], [0] * len(missed_steps)
    for i, at in sorted(faults.kill.items()):
        f = fired.get(("kill", i))
        rows.append({"fault": "kill", "robot": i, "at_step": at, "fired_step": f,
                     "effect": "robot lost" if i in lost else ("not fired: the episode ended first" if f is None else "killed")})
    for i, (at, secs) in sorted(faults.stall.items()):
        f = fired.get(("stall", i))
        run = 0
        if f is not None:  # the stall's unbroken run of missed steps, from the step it fired (or the next)
            steps = set(missed_steps[i])
            start = f if f in steps else f + 1
            end = start
            while end in steps:
                end += 1
            run = sum(1 for x in missed_steps[i] if start <= x < end)  # a step may miss both phases
        by_fault[i] += run
        rows.append({"fault": "stall", "robot": i, "at_step": at, "seconds": secs, "fired_step": f,
                     "missed_deadlines": run, "effect": "not fired: the episode ended first" if f is None else
                     (f"missed {run} deadline(s) in {len({x for x in missed_steps[i] if x >= f})} step(s), holding"
                      if run else "no deadline missed")})
    total = summary.get("missed_deadlines") or [0] * len(missed_steps)
    return {"faults": rows, "missed_deadlines_from_faults": by_fault,
            "missed_deadlines_from_load": [max(0, t - b) for t, b in zip(total, by_fault)]}


class ForkedChild:
    """A child OS process forked from this (already imported) launcher, running one function.

    Forking skips each child's interpreter start and imports (numpy, numba kernels, Zenoh, ...):
    five fresh interpreters on two cores cost seconds before the first step. The child gets its own
    session (process group), its own log file, its own environment and its own name in ``ps``
    (e.g. ``bwexplore robot 2``), and it receives its settings as objects, not as argv to parse.
    With ``cpu``, the child runs on that CPU only (see ``cpu_plan``).
    """

    def __init__(self, target: Callable[[], None], title: str, log_path: Path, env: dict[str, str],
                 cpu: int | None = None):
        self.title = title
        self.pid = os.fork()
        if self.pid == 0:  # child
            code = 1
            try:
                os.setsid()
                fd = os.open(str(log_path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                null = os.open(os.devnull, os.O_RDONLY)
                os.dup2(null, 0)
                # the streams Python writes to are the log file, whatever the parent had put there
                sys.stdout = open(1, "w", buffering=1, closefd=False)
                sys.stderr = open(2, "w", buffering=1, closefd=False)
                signal.signal(signal.SIGINT, signal.default_int_handler)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                os.environ.update(env)
                setproctitle.setproctitle(title)
                if cpu is not None:
                    with contextlib.suppress(OSError):  # a container may forbid it: then the OS places us
                        os.sched_setaffinity(0, {cpu})
                try:
                    target()
                    code = 0
                except SystemExit as exc:
                    code = exc.code if isinstance(exc.code, int) else 1
                except BaseException as exc:
                    import traceback

                    traceback.print_exc()
                    print(f"{title} failed: {type(exc).__name__}: {exc}", flush=True)  # last line: the one-line cause
                    code = 1
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        t_end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if t_end is not None and time.monotonic() > t_end:
                raise subprocess.TimeoutExpired(str(self.pid), timeout)
            time.sleep(0.01)
        return self.returncode


class ProcessGroup:
    def __init__(self) -> None:
        self.procs: list[ForkedChild] = []

    def start(self, target: Callable[[], None], title: str, log_path: Path, env: dict[str, str] | None = None,
              cpu: int | None = None) -> ForkedChild:
        p = ForkedChild(target, title, log_path, env or {}, cpu)
        self.procs.append(p)
        return p

    def stop(self, grace_s: float = 3.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                _signal_group(p.pid, signal.SIGCONT)
                _signal_group(p.pid, signal.SIGTERM)
        t_end = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.05, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(p.pid, signal.SIGKILL)
                p.wait()


def world_server(s: RunSettings, listen: list[str], connect: list[str] | None, users: Path | None,
                 recorder, gmap=None, tls: Path | None = None, live=None):
    """The world server of these settings, built but not yet serving (no session, no recorder)."""
    from world.server import ServerConfig, WorldServer

    scfg = ServerConfig(listen=tuple(listen), connect=tuple(connect) if connect else None, deadline_s=s.deadline_s,
                        lease_ms=int(s.lease_s * 1000) if s.lease_s else None,
                        users_file=users, tls=tls, recorder=recorder, settings={"command": "run", **s.describe()},
                        live=live)
    return WorldServer(gmap if gmap is not None else s.map.load(), s.team.robots, s.world, s.link, s.seed, scfg)


def serve_world(s: RunSettings, listen: list[str], connect: list[str] | None, users: Path | None,
                recorder, summary_path: Path | None, gmap=None, tls: Path | None = None) -> dict:
    """`bwexplore world`: the settings tree in (and the map, when the launcher has already loaded
    it), the summary out (``world_main``)."""
    return world_main(world_server(s, listen, connect, users, recorder, gmap, tls), summary_path)


def world_main(server: WorldServer, summary_path: Path | None) -> dict:
    """A world process's main (``bwexplore world``, and the world ``launch`` forks): the built
    server serves under the process's signal policy (``launch.signals.closing_on_signals``)."""
    with signals.closing_on_signals(server.scfg.recorder is not None):
        return server.serve(summary_path)


def robot_main(cfg: RobotProcessConfig) -> int:
    """A robot process's main (``bwexplore robot``, and each robot ``launch`` forks): ``run_robot``
    under the process's signal policy (``launch.signals.closing_on_signals``)."""
    from agent.node import run_robot

    with signals.closing_on_signals(cfg.recorder is not None):
        return run_robot(cfg)


def cpu_plan(n_procs: int) -> list[int | None]:
    """The CPU for each of a run's processes (the world first, then robot i): when they outnumber
    the CPUs this process may use, each is pinned to one of them, round-robin; otherwise none is
    (the OS places them). On an oversubscribed machine (5 processes on 2 cores) the scheduler
    otherwise keeps moving the robots between cores, and a robot that wakes on a cold core pays
    for it every phase of every step: pinned, the step loop measured 10-25 % faster
    (tools/bench_runtime.py, N = 4 and 16 on 2 cores), with the same results (placement changes
    no decision)."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return [None] * n_procs
    if len(allowed) >= n_procs:
        return [None] * n_procs
    return [allowed[k % len(allowed)] for k in range(n_procs)]


def warm_robot_code(server) -> None:
    """Sense, compose and decide once with a throwaway greedy robot on the world's start, in this
    process, before the robots are forked from it: the numba kernels of beliefs and graphs are
    then loaded, and pure caches (ray tables) filled, once for all robots instead of once in each
    (on two cores, sixteen robots loading them cost a noticeable step 0). Nothing of it is kept but
    those caches: the greedy planner draws no random numbers, the world is only read (a scan of
    the true map at robot 0's start node, not the world's sensing, which would grow its explored
    area), and the run's own planner is not loaded here (its libraries stay out of this process)."""
    from agent.planners import make_planner
    from agent.robot import RobotAgent
    w, g, spec = server.world, server.gmap, server.spec
    agent = RobotAgent(0, server.n, w.lattice, make_planner("greedy"), spec)
    agent.sense(w.sensor.scan(g.occupied, w.cell_of(0)), int(w.nodes[0]), 0)
    agent.compose().encode()
    agent.graph.presume_seen(agent.belief.grid, [agent.node])  # the presumed-seen kernel (robots that do not share maps)
    agent.decide(agent.receive([]))


def launch(s: RunSettings, port: int, faults: Faults, timeout_s: float, workdir: Path | None = None,
           log=print, secure: bool = True, gmap=None, progress: Callable[[int, dict], None] | None = None,
           tls: bool = False, ros2: bool = False) -> dict:
    """Run world + robots; returns the world's summary dict. ``gmap``: the run's map, if the caller
    loaded it already (the forked world inherits it instead of loading it again)."""
    tl = Z.timeline("launcher")  # debug timestamps (BWEXPLORE_TIMING_DIR), else a no-op timeline
    tl.mark("launch")
    import world.server  # noqa: F401  (imported once here, inherited by the forked world)
    from agent.inference import limit_blas_threads
    from agent.node import RobotProcessConfig
    from launch.options import recorder_config

    limit_blas_threads()  # before forking: the world and every robot process inherit one BLAS thread

    n = s.team.robots
    tmp = Path(workdir or tempfile.mkdtemp(prefix="bwexplore-run-"))
    tmp.mkdir(parents=True, exist_ok=True)
    summary_path = tmp / "summary.json"
    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    certs = None
    if tls:  # fresh certificates for this run, in its temp folder (removed with it)
        from comms.tls import make_certs

        certs = make_certs(tmp / "certs", ["127.0.0.1"], n).folder
    group = ProcessGroup()
    creds: dict[str, str] = {}
    users_file = None
    if secure:
        users_file, creds = make_credentials(n, tmp)

    # One recording per run: every process logs its own part under one shared recording id (to a
    # viewer directly, and/or to a part file); the parts are merged into ``record`` at the end.
    record, viewer = s.recording.record, s.recording.viewer
    rec_id = f"bwexplore-{os.getpid()}-{int(time.time())}"
    parts = [tmp / "world.rrd"] + [tmp / f"robot{i}.rrd" for i in range(n)]

    def rec_cfg(k: int):
        if not (record or viewer):
            return None
        v = None
        if viewer:
            v = "spawn" if viewer == "spawn" and k == 0 else (
                "rerun+http://127.0.0.1:9876/proxy" if viewer == "spawn" else viewer)
        return recorder_config(parts[k] if record else None, v, rec_id)

    def env_for(user: str) -> dict[str, str]:
        return {ENV_USER: user, ENV_PASSWORD: creds[user]} if secure else {}

    replaced = signals.raise_on(signals.interrupt, signal.SIGTERM)  # SIGTERM takes Ctrl-C's cleanup path
    watcher = None
    try:
        # The world (true map, ground-truth graph, ray tables) is built here, before forking: the
        # world child starts serving at once, and numba's start-up and kernel loads happen once, in
        # this process, for all children (each forked robot would otherwise pay ~0.5 s of CPU for
        # them at step 0).
        live_world = live_robot = None
        if ros2:  # made in each child (rclpy must not be started before the fork)
            from launch.ros2.live import RobotHook, WorldHook

            g = gmap if gmap is not None else s.map.load()
            live_world, live_robot = WorldHook(g.shape, g.cell_size, g.origin_xy, n), RobotHook(g.origin_xy, n)
        server = world_server(s, [endpoint], None, users_file, rec_cfg(0), gmap, tls=certs, live=live_world)
        warm_robot_code(server)
        tl.mark("world_built")
        cpus = cpu_plan(n + 1)
        world = group.start(lambda: world_main(server, summary_path), "bwexplore world", tmp / "world.log", cpu=cpus[0])
        robots = [group.start(
            lambda i=i: robot_main(RobotProcessConfig(i, n, s.team.planner, s.seed, (endpoint,), s.team.checkpoint,
                                                      recorder=rec_cfg(i + 1),
                                                      message_ablation=s.team.message_ablation,
                                                      message_format=s.team.message_format,
                                                      lease_ms=int(s.lease_s * 1000) if s.lease_s else None,
                                                      tls=str(certs) if certs else None, live=live_robot,
                                                      send_policy=s.team.send_policy)),
            f"bwexplore robot {i}", tmp / f"robot{i}.log", env_for(robot_user(i)), cpus[i + 1]) for i in range(n)]
        tl.mark("forked")
        print(f"processes: world={world.pid} " + " ".join(f"robot{i}={p.pid}" for i, p in enumerate(robots))
              + f" (logs in {tmp})", file=sys.stderr, flush=True)
        watcher = (_FaultWatcher(endpoint, robots, faults, log, creds.get(OPERATOR), progress)
                   if (faults.kill or faults.stall or progress) else None)
        t_end = time.monotonic() + timeout_s
        while world.poll() is None:
            if time.monotonic() > t_end:
                raise TimeoutError(f"run did not finish within {timeout_s} s (logs in {tmp})")
            for i, p in enumerate(robots):  # a robot that crashed fails the run (a killed one is only lost)
                if p.poll() not in (None, 0) and not (watcher and ("kill", i) in watcher.done):
                    raise RuntimeError(f"robot {i} crashed (exit {p.returncode}): {_last_line(tmp / f'robot{i}.log')} "
                                       f"(logs in {tmp})")
            time.sleep(0.01)  # the run's end is noticed within 10 ms (polling costs next to nothing)
        tl.mark("world_exit")
        if world.returncode != 0 or not summary_path.exists():
            raise RuntimeError(f"world server failed (exit {world.returncode}): {_last_line(tmp / 'world.log')} "
                               f"(logs in {tmp})")
        for p in robots:  # robots leave on the world's 'done'; give them a moment
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)
        tl.mark("robots_exit")
        summary = json.loads(summary_path.read_text())
        summary.update(fault_report(faults, watcher.fired if watcher else {}, summary))
    except BaseException as exc:
        # a failed or interrupted run still keeps what was recorded: merge the parts that exist
        group.stop()
        if record:
            note = salvage_recording(parts, record)
            if isinstance(exc, (RuntimeError, TimeoutError)):
                raise RuntimeError(f"{exc}; {note}") from None
            print(note, file=sys.stderr, flush=True)
        if not isinstance(exc, (RuntimeError, TimeoutError)) and workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)  # interrupted: nothing failed, nothing to keep (a failure's
            # error names its logs folder, kept on purpose)
        raise
    finally:
        if watcher is not None:
            watcher.close()  # its session and any pending --stall resume
        group.stop()  # every child is gone (recordings closed on SIGTERM) before parts are merged
        signals.restore(replaced)
        if users_file is not None:
            users_file.unlink(missing_ok=True)  # the run's passwords never outlive it
    if record:
        from launch.recording import merge, verify

        try:
            merge([p for p in parts if p.exists()], record)
            ok, msg = verify(record)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            ok, msg = False, str(exc)
        if not ok:  # a part cut off (a killed robot) spoils the plain merge: keep the parts that verify
            note = salvage_recording(parts, record)
            if not note.startswith("partial recording written"):
                raise RuntimeError(f"{record}: {note} (merge: {msg[-200:]}; logs in {tmp})")
            summary["recording_note"] = note
        summary["recording"] = str(record)
    if workdir is None:  # a run that succeeded leaves nothing behind; a failed one keeps its logs (path in the error)
        shutil.rmtree(tmp, ignore_errors=True)
        summary["logs"] = None
    else:
        summary["logs"] = str(tmp)
    tl.mark("end")
    tl.dump()
    return summary


def salvage_recording(parts: list[Path], record: Path) -> str:
    """Merge the recording parts that exist and verify each (a part cut off by a crash is left out);
    returns what was written and what is missing."""
    from launch.recording import merge, verify

    good, missing = [], []
    for p in parts:
        if p.exists() and p.stat().st_size > 0 and verify(p)[0]:
            good.append(p)
        else:
            missing.append(p.stem)
    if not good:
        return f"no recording written: no readable part (parts were in {parts[0].parent})"
    try:
        merge(good, record)
        ok, msg = verify(record)
    except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
        return f"recording not written: merging the parts failed ({exc}); parts in {parts[0].parent}"
    if not ok:
        return f"recording {record} does not verify ({msg[-200:]}); parts in {parts[0].parent}"
    gone = f"; missing or unreadable: {', '.join(missing)}" if missing else ""
    return f"partial recording written to {record} ({len(good)} of {len(parts)} parts{gone})"


def _last_line(log: Path) -> str:
    lines = log.read_text(errors="replace").strip().splitlines() if log.exists() else []
    return lines[-1] if lines else "(no output)"


def _signal_group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, sig)


class _FaultWatcher:
    """Follows the world's step announcements and injects kill / stall faults into robot processes."""

    def __init__(self, endpoint: str, robots: list[ForkedChild], faults: Faults, log,
                 password: str | None, progress: Callable[[int, dict], None] | None = None) -> None:
        self.robots, self.faults, self.log, self.progress = robots, faults, log, progress
        self._stack = contextlib.ExitStack()
        conf = client_auth(Z.make_config("client", connect=[endpoint]), OPERATOR if password else None, password)
        self.session = self._stack.enter_context(Z.open_session(conf))
        self.done: set[tuple[str, int]] = set()
        self.fired: dict[tuple[str, int], int] = {}  # (kind, robot) -> the step it fired at
        self.timers: list[threading.Timer] = []
        self._warned = False
        self.sub = self.session.declare_subscriber(Z.KEY_CONTROL, self._on_control)  # last: it may fire at once

    @staticmethod
    def _parse(data: bytes) -> tuple[str, int, dict] | None:
        """The world's ``["step" | "done", STEP]`` (a step may carry a third element, a progress
        dict), or None for anything else (garbage, trailing bytes, other shapes or types): a
        callback that raised would only print a traceback."""
        try:
            msg = msgpack.unpackb(data)
        except Exception:  # msgpack's ExtraData, FormatError, StackError, OutOfData, ...
            return None
        if (isinstance(msg, list) and len(msg) in (2, 3) and msg[0] in ("step", "done")
                and isinstance(msg[1], int) and not isinstance(msg[1], bool)
                and (len(msg) == 2 or isinstance(msg[2], dict))):
            return msg[0], msg[1], (msg[2] if len(msg) == 3 else {})
        return None

    def _on_control(self, sample) -> None:
        msg = self._parse(sample.payload.to_bytes())
        if msg is None:  # not the world's [kind, step]: ignored (without --users anyone may put here)
            if not self._warned:
                self._warned = True
                self.log("fault injector: ignored a malformed message on the control key")
            return
        step = msg[1]
        if self.progress is not None and msg[0] == "step" and msg[2]:
            self.progress(step, msg[2])
        for i, at in self.faults.kill.items():
            if step >= at and ("kill", i) not in self.done:
                self.done.add(("kill", i))
                self.fired[("kill", i)] = step
                _signal_group(self.robots[i].pid, signal.SIGKILL)
        for i, (at, secs) in self.faults.stall.items():
            if step >= at and ("stall", i) not in self.done:
                self.done.add(("stall", i))
                self.fired[("stall", i)] = step
                _signal_group(self.robots[i].pid, signal.SIGSTOP)
                timer = threading.Timer(secs, _signal_group, (self.robots[i].pid, signal.SIGCONT))
                timer.daemon = True  # never keeps the launcher alive
                self.timers.append(timer)
                timer.start()

    def close(self) -> None:
        for t in self.timers:  # a stalled robot is resumed (and then stopped with the group), never left frozen
            if t.is_alive():
                t.cancel()
                t.function(*t.args)
        self.sub.undeclare()
        self._stack.close()

