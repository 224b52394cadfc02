"""The world server process: true map, motion, sensing, the clock, and the radio channel.

The channel (the link model of ``comms.link``) runs inside this process. Reason: the world owns
the simulated clock and the robots' true positions, which the link model needs for timing and
range; keeping both in one process makes every step's delivery decision deterministic (same
seed, same bytes) without a clock protocol between two processes. Robots still cannot reach each
other except through it: each robot only publishes on its own outbox/action keys and only
listens to its own inbox/scan keys, and the channel rejects messages claiming another sender.

Step protocol (lockstep, wall-clock deadlines, simulated time on the clock):
  world -> robot i   scan   (pose + scan window; step 0 right after all robots are up)
  robot i -> channel outbox (its message for this step)
  channel -> robot i inbox  (what the link model delivered by the decision time; maybe nothing)
  robot i -> world   action (next waypoint); a robot missing the deadline holds position
A robot whose liveliness token disappears is reported lost and the run goes on without it.
"""

from __future__ import annotations

import contextlib
import json
import queue
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import msgpack
import numpy as np
import zenoh

from comms import zenoh_io as Z
from comms.link import LinkConfig
from comms.security import secure_router
from comms.schema import MessageError, decode_action, decode_message, encode_inbox, encode_scan
from world.core import WorldStep, progress, summarize
from world.maps import GridMap
from world.world import World, WorldConfig

_ROBOT_KEY = re.compile(r"/robot/(\d+)/")


@dataclass(frozen=True)
class ServerConfig:
    listen: tuple[str, ...]
    connect: tuple[str, ...] | None = None
    deadline_s: float = 10.0  # wall seconds a robot has for its message and for its action
    startup_timeout_s: float = 60.0
    decision_window_s: float = 1.0  # simulated seconds between publishing and deciding
    lease_ms: int | None = None
    users_file: Path | None = None  # user:password dictionary: enables authentication + access control
    tls: Path | None = None  # the run's certificates (comms.tls): listen on tls/ endpoints with them
    live: object | None = None  # made in the serving process: () -> a publisher with publish_world(world, events), close()
    recorder: object | None = None  # world.viz.RecorderConfig: log the world side to Rerun
    settings: dict | None = None  # the run's settings, for the recording's text document


def _robot_of(key: str) -> int:
    m = _ROBOT_KEY.search(key)
    return int(m.group(1)) if m else -1


class WorldServer:
    """The world's side of a distributed run: wait for robots, then per step send scans, collect
    messages, deliver through the channel, collect actions, move (``world.core`` does the world's
    phases, exactly as for the in-process episode); finish with the one summary."""

    def __init__(self, gmap: GridMap, n: int, wcfg: WorldConfig, link: LinkConfig, seed: int, scfg: ServerConfig,
                 log: Callable[[str], None] = print):
        self.gmap, self.n, self.scfg, self.log = gmap, n, scfg, log
        self.core = WorldStep(gmap, n, wcfg, link, seed, scfg.decision_window_s)
        self.world, self.channel = self.core.world, self.core.channel
        self.spec = wcfg.lattice_spec
        self.planning = [0.0] * n
        self.planner_events: list[dict[str, int]] = [{} for _ in range(n)]
        self._placement_sent: set[int] = set()  # robots whose first scan (with the node placement) went out
        self.missed = [0] * n  # phases (message or action) a live robot missed its deadline in
        self.missed_steps: list[list[int]] = [[] for _ in range(n)]  # the step of each (faults are matched to them)
        self.outages = [0] * n  # times a robot was lost (liveliness lapsed) and came back
        self._scanned_at: dict[int, int] = {}  # robot -> step of the last scan it was sent
        self.lost: list[int] = []
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.link_events: list[dict] = []
        self.viz = None  # the recorder starts in ``serve`` (its threads belong to the serving process)
        self.live = None  # live topics (``ServerConfig.live``), made in ``serve`` too
        self.tl = Z.NullTimeline()  # the timeline starts in ``serve``

    # ------------------------------------------------------------------ run
    def serve(self, summary_path: Path | None = None) -> dict:
        """Serve the run; the server may have been built in another process (the launcher builds
        it before forking, so the world's set-up overlaps nothing and is done once). The recording
        part is closed however serving ends: the world's done, a failure, or a signal the process's
        launcher turned into an exception (``launch.signals``; the world sets no signal policy)."""
        self.tl = Z.timeline("world")  # debug timestamps (BWEXPLORE_TIMING_DIR), else a no-op timeline
        rec = None
        if self.scfg.recorder is not None:
            from world.viz import Recorder, WorldViz

            rec = Recorder(self.scfg.recorder, self.n)
        with contextlib.closing(rec) if rec is not None else contextlib.nullcontext():
            if rec is not None:
                self.viz = WorldViz(rec, self.gmap.cell_size, self.n)
                self.viz.static(self.gmap.occupied, self.scfg.settings or {})
            wall = self._serve_session()
        tl = self.tl
        tl.mark("closed")
        if self.live is not None:
            self.live.close()
        summary = summarize(self.core, self.planning, self.planner_events, step_loop_s=round(wall, 3), missed_deadlines=self.missed, missed_steps=self.missed_steps,
                            outages=self.outages)
        if any(self.missed):
            self.log(f"world: WARNING missed deadlines per robot {self.missed}: robots held position, so D depends "
                     "on this machine's load")
        if summary_path is not None:
            summary_path.write_text(json.dumps(summary, indent=2))
        tl.mark("summary")
        tl.dump()
        return summary

    def _serve_session(self) -> float:
        """The router's session from the robots' arrival to the world's done; returns the step
        loop's wall seconds."""
        conf = Z.make_config("router", listen=list(self.scfg.listen),
                             connect=list(self.scfg.connect) if self.scfg.connect else None, lease_ms=self.scfg.lease_ms)
        if self.scfg.users_file is not None:
            secure_router(conf, self.n, self.scfg.users_file)
        if self.scfg.tls is not None:
            from comms.tls import TlsFiles, apply_tls

            apply_tls(conf, TlsFiles(self.scfg.tls), router=True)
        tl = self.tl
        tl.mark("start")
        with Z.open_session(conf) as s:
            self.session = s
            tl.mark("session")
            outbox = Z.Inbox(s, f"{Z.PREFIX}/robot/*/outbox", stamp=tl.enabled)
            actions = Z.Inbox(s, f"{Z.PREFIX}/robot/*/action", stamp=tl.enabled)
            live_sub = s.liveliness().declare_subscriber(f"{Z.PREFIX}/alive/robot/*", self._on_alive, history=True)
            self.wait_for_robots()
            wall0 = time.perf_counter()
            tl.mark("up", t=wall0)
            if self.scfg.live is not None:
                self.live = self.scfg.live()
            s.put(Z.KEY_CONTROL, msgpack.packb(["step", 0]))
            self.send_scans(self.core.scans())
            self.log_step()
            while not self.world.done:
                self.step(outbox, actions)
            tl.mark_cpu("loop_end")
            self.send_done()
            wall = time.perf_counter() - wall0
            self.log(f"world: {self.world.step_count} steps in {wall:.2f} s "
                     f"({wall / max(self.world.step_count, 1) * 1e3:.1f} ms/step)")
            live_sub.undeclare()
        return wall

    def step(self, outbox: "Z.Inbox", actions: "Z.Inbox") -> None:
        w, s, tl = self.world, self.session, self.tl
        step = w.step_count
        msgs = self.collect(outbox, self._parse_outbox, "outbox")
        delivered = self.core.deliver(msgs)
        tl.mark("delivered", step)
        for i in self.core.alive_robots():
            data = encode_inbox(step, [d.data for d in delivered.get(i, [])])
            tl.mark("inbox_put", step, i)  # as the put starts: its receiver may run before it returns
            s.put(Z.key_inbox(i), data)
        acts = self.collect(actions, self._parse_action, "action")
        rec, scans = self.core.move([acts.get(i) for i in range(self.n)])
        tl.mark("moved", step)
        self.link_events = rec.channel_events
        # the step, and its progress for the launcher's live line
        s.put(Z.KEY_CONTROL, msgpack.packb(["step", w.step_count, progress(self.core, sum(self.missed))]))
        if not w.done:
            self.send_scans(scans)
        self.log_step()

    # ------------------------------------------------------------------ robots
    def _on_alive(self, sample) -> None:
        self.events.put((_robot_of(str(sample.key_expr) + "/"), sample.kind == zenoh.SampleKind.PUT))

    def wait_for_robots(self) -> None:
        up: set[int] = set()
        t_end = time.monotonic() + self.scfg.startup_timeout_s
        while len(up) < self.n:
            try:
                i, alive = self.events.get(timeout=max(0.0, t_end - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"only robots {sorted(up)} of {self.n} came up within "
                                   f"{self.scfg.startup_timeout_s} s") from None
            if alive and 0 <= i < self.n:
                up.add(i)
        self.log(f"world: {self.n} robots up")

    def check_liveliness(self) -> None:
        while True:
            try:
                i, alive = self.events.get_nowait()
            except queue.Empty:
                return
            if not 0 <= i < self.n:
                continue
            if not alive and self.world.alive[i]:
                self.core.lose(i)
                self._placement_sent.discard(i)  # a robot that comes back may be a restarted process: resend it
                self.lost.append(i)
                self.log(f"world: robot {i} lost at step {self.world.step_count}")
            elif alive and not self.world.alive[i] and i in self.lost:
                self.core.rejoin(i)
                self.lost.remove(i)
                self.outages[i] += 1
                self.log(f"world: robot {i} rejoined at step {self.world.step_count}")
                if self._scanned_at.get(i) != self.world.step_count:  # this step's scan: it takes part again
                    self.send_scans({i: self.world.sense(i)})

    def send_scans(self, scans: dict) -> None:
        w, g, tl = self.world, self.gmap, self.tl
        tl.mark("scans", w.step_count)
        if w.step_count == 1:
            tl.mark_cpu("step1")  # the step loop's CPU, start-up (step 0) left out
        for i, sc in scans.items():
            self._scanned_at[i] = w.step_count
            if w.alive[i]:
                first = i not in self._placement_sent  # the node placement: with a robot's first scan (and after a loss)
                self._placement_sent.add(i)
                data = encode_scan(i, w.step_count, w.nodes[i], sc.origin, sc.cell, sc.window, g.shape, g.cell_size,
                                   spacing_m=self.spec.spacing_m, utility_radius_m=self.spec.utility_radius_m,
                                   node_cells=w.node_cells if first else None)
                tl.mark("scan_put", w.step_count, i)  # as the put starts: its receiver may run before it returns
                self.session.put(Z.key_scan(i), data)

    def send_done(self) -> None:
        w, g = self.world, self.gmap
        for i in self.core.alive_robots():
            self.session.put(Z.key_scan(i), encode_scan(i, w.step_count, w.nodes[i], (0, 0), (0, 0),
                                                        np.zeros((0, 0), np.int8), g.shape, g.cell_size, done=True,
                                                        spacing_m=self.spec.spacing_m,
                                                        utility_radius_m=self.spec.utility_radius_m))
        self.session.put(Z.KEY_CONTROL, msgpack.packb(["done", w.step_count]))

    def collect(self, box: "Z.Inbox", parse, phase: str = "") -> dict[int, object]:
        """Each live robot's first valid answer of this phase, until the deadline. The first step
        waits up to the start-up timeout instead: a robot's first decision includes its start-up
        (imports, policy load), which is not a missed deadline."""
        got: dict[int, object] = {}
        first = self.world.step_count == 0
        deadline = time.monotonic() + (max(self.scfg.deadline_s, self.scfg.startup_timeout_s) if first
                                       else self.scfg.deadline_s)
        tl = self.tl
        while True:
            self.check_liveliness()
            want = set(self.core.alive_robots())
            if want <= set(got):
                tl.mark(f"{phase}_all", self.world.step_count)
                return got
            left = deadline - time.monotonic()
            if left <= 0:
                for i in want - set(got):
                    self.missed[i] += 1
                    self.missed_steps[i].append(self.world.step_count)
                tl.mark(f"{phase}_all", self.world.step_count)
                return got
            item = box.get(timeout=min(left, 0.05))
            if item is None:
                continue
            key, data = item[0], item[1]
            i = _robot_of(key)
            if i in want and i not in got:
                val = parse(i, data)
                if val is not None:
                    got[i] = val
                    if tl.enabled:  # (stamped arrivals only when timing)
                        tl.mark(f"{phase}_rx", self.world.step_count, i, item[2])
                    tl.mark(f"{phase}_got", self.world.step_count, i)

    def _parse_outbox(self, i: int, data: bytes):
        """The first valid message of this step from robot i's outbox, as (bytes, decoded). Garbage
        or forgeries go to the channel at once, which drops and counts them as malformed; a
        message of an earlier step (a stalled robot catching up) is stale and ignored."""
        try:
            msg = decode_message(data)
        except MessageError:  # decode_message raises nothing else, whatever the bytes
            msg = None
        if msg is None or msg.sender != i:
            self.channel.send(i, data, self.world.clock_s)
            return None
        return (data, msg) if msg.step == self.world.step_count else None

    def _parse_action(self, i: int, data: bytes):
        try:
            r, step, node, plan, events = decode_action(data)
        except MessageError:
            return None
        if r != i or step != self.world.step_count:
            return None  # stale (a stalled robot's late answer) or forged
        self.planning[i] = plan
        self.planner_events[i] = events
        return node

    def log_step(self) -> None:
        if self.live is not None:
            self.live.publish_world(self.world, self.link_events)
        if self.viz is not None:
            w = self.world
            self.viz.step(w.step_count, w.clock_s, w.node_xy[w.nodes], w.alive, w.explored, w.explored_rate,
                          self.link_events, self.channel.counters)
            self.viz.rec.send()  # streamed a step at a time (a viewer watching sees each)
