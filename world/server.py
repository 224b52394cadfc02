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

import json
import queue
import re
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from comms import zenoh_io as Z
from comms.link import Channel, LinkConfig
from comms.security import secure_router
from comms.schema import MessageError, decode_action, decode_message, encode_inbox, encode_scan
from world.maps import GridMap
from world.world import World, WorldConfig

_ROBOT_KEY = re.compile(r"/robot/(\d+)/")


@dataclass
class ServerConfig:
    listen: list[str]
    connect: list[str] | None = None
    deadline_s: float = 10.0  # wall seconds a robot has for its message and for its action
    startup_timeout_s: float = 60.0
    decision_window_s: float = 1.0  # simulated seconds between publishing and deciding
    lease_ms: int | None = None
    users_file: Path | None = None  # user:password dictionary: enables authentication + access control
    recorder: object | None = None  # world.viz.RecorderConfig: log the world side to Rerun
    settings: dict | None = None  # the run's settings, for the recording's text document


def _robot_of(key: str) -> int:
    m = _ROBOT_KEY.search(key)
    return int(m.group(1)) if m else -1


def serve(gmap: GridMap, n: int, wcfg: WorldConfig, link: LinkConfig, seed: int, scfg: ServerConfig,
          summary_path: Path | None = None, log=print) -> dict:
    world = World(gmap, n, wcfg, seed)
    channel = Channel(n, link, seed=seed + 7919)
    planning = [0.0] * n
    viz = None
    if scfg.recorder is not None:
        from world.viz import Recorder, WorldViz

        rec = Recorder(scfg.recorder, n)
        rec.close_on_signals()
        viz = WorldViz(rec, gmap.cell_size, n)
        viz.static(gmap.occupied, scfg.settings or {})
    events: queue.Queue = queue.Queue()
    conf = Z.make_config("router", listen=scfg.listen, connect=scfg.connect, lease_ms=scfg.lease_ms)
    if scfg.users_file is not None:
        secure_router(conf, n, scfg.users_file)
    with Z.open_session(conf) as s:
        outbox = Z.Inbox(s, f"{Z.PREFIX}/robot/*/outbox")
        actions = Z.Inbox(s, f"{Z.PREFIX}/robot/*/action")

        def on_alive(sample) -> None:
            events.put((_robot_of(str(sample.key_expr) + "/"), sample.kind == zenoh.SampleKind.PUT))

        live_sub = s.liveliness().declare_subscriber(f"{Z.PREFIX}/alive/robot/*", on_alive, history=True)
        up: set[int] = set()
        lost: list[int] = []
        t_end = time.monotonic() + scfg.startup_timeout_s
        while len(up) < n:
            try:
                i, alive = events.get(timeout=max(0.0, t_end - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"only robots {sorted(up)} of {n} came up within {scfg.startup_timeout_s} s") from None
            if alive and 0 <= i < n:
                up.add(i)
        log(f"world: {n} robots up")

        def check_liveliness() -> None:
            while True:
                try:
                    i, alive = events.get_nowait()
                except queue.Empty:
                    return
                if not alive and 0 <= i < n and world.alive[i]:
                    world.kill(i)
                    channel.set_alive(i, False)
                    lost.append(i)
                    log(f"world: robot {i} lost at step {world.step_count}")

        def send_scans(done: bool = False) -> None:
            for i in range(n):
                if world.alive[i]:
                    sc = world.sense(i) if not done else None
                    if sc is None:
                        s.put(Z.key_scan(i), encode_scan(i, world.step_count, world.nodes[i], (0, 0), (0, 0),
                                                         np.zeros((0, 0), np.int8), gmap.shape,
                                                         gmap.cell_size, done=True))
                    else:
                        s.put(Z.key_scan(i), encode_scan(i, world.step_count, world.nodes[i], sc.origin, sc.cell,
                                                         sc.window, gmap.shape, gmap.cell_size))

        def collect(box: Z.Inbox, parse) -> dict[int, object]:
            got: dict[int, object] = {}
            deadline = time.monotonic() + scfg.deadline_s
            while True:
                check_liveliness()
                want = {i for i in range(n) if world.alive[i]}
                if want <= set(got):
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    return got
                item = box.get(timeout=min(left, 0.05))
                if item is None:
                    continue
                key, data = item
                i = _robot_of(key)
                if i in want and i not in got:
                    val = parse(i, data)
                    if val is not None:
                        got[i] = val

        def parse_outbox(i: int, data: bytes):
            """The first valid message of this step from robot i's outbox. Garbage or forgeries
            go to the channel at once, which drops and counts them as malformed; a message of an
            earlier step (a stalled robot catching up) is stale and ignored."""
            try:
                msg = decode_message(data)
            except MessageError:
                msg = None
            if msg is None or msg.sender != i:
                channel.send(i, data, world.clock_s)
                return None
            return data if msg.step == world.step_count else None

        def parse_action(i: int, data: bytes):
            try:
                r, step, node, plan = decode_action(data)
            except MessageError:
                return None
            if r != i or step != world.step_count:
                return None  # stale (a stalled robot's late answer) or forged
            planning[i] = plan
            return node

        s.put(Z.KEY_CONTROL, msgpack.packb(["step", 0]))
        send_scans()
        link_events: list[dict] = []

        def log_step() -> None:
            if viz is not None:
                viz.step(world.step_count, world.clock_s, world.node_xy[world.nodes], world.alive, world.explored,
                         world.explored_rate, link_events, channel.counters)

        log_step()
        wall0 = time.perf_counter()
        while not world.done:
            step = world.step_count
            msgs = collect(outbox, parse_outbox)
            t = world.clock_s
            channel.set_positions({i: tuple(world.node_xy[world.nodes[i]]) for i in range(n) if world.alive[i]})
            for i in sorted(msgs):
                channel.send(i, msgs[i], t)
            delivered = channel.advance(t + scfg.decision_window_s)
            for i in range(n):
                if world.alive[i]:
                    s.put(Z.key_inbox(i), encode_inbox(step, delivered.get(i, [])))
            acts = collect(actions, parse_action)
            targets = [acts.get(i) for i in range(n)]
            world.move(targets)
            link_events = channel.drain_events()
            s.put(Z.KEY_CONTROL, msgpack.packb(["step", world.step_count]))
            if not world.done:
                send_scans()
            log_step()
        send_scans(done=True)
        s.put(Z.KEY_CONTROL, msgpack.packb(["done", world.step_count]))
        wall = time.perf_counter() - wall0
        log(f"world: {world.step_count} steps in {wall:.2f} s ({wall / max(world.step_count, 1) * 1e3:.1f} ms/step)")
        live_sub.undeclare()
    if viz is not None:
        viz.rec.close()
    summary = world.metrics()
    c = channel.counters
    summary.update(
        robots=n, threshold=wcfg.threshold, planning_time_s_per_robot=[round(p, 6) for p in planning],
        upload_bytes=[k.upload_bytes for k in c], download_bytes=[k.download_bytes for k in c],
        messages=channel.summary(), messages_per_robot=[k.to_dict() for k in c],
        drops_per_robot=[sum(k.dropped.values()) for k in c], lost_robots=sorted(lost),
        channel=link.describe(), trajectories=[list(map(int, t)) for t in world.trajectories],
        step_loop_s=round(wall, 3),
    )
    if summary_path is not None:
        summary_path.write_text(json.dumps(summary, indent=2))
    return summary
