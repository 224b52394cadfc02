"""The robot process: one RobotAgent behind Zenoh. It hears only its own scan and inbox keys.

The world's first scan tells the robot the map's shape and cell size and the lattice spec (node
spacing, utility radius): the robot has no defaults of its own for them.
"""

from __future__ import annotations

import contextlib
import queue
import time
from pathlib import Path
from dataclasses import dataclass
from typing import Callable

from agent.planners import make_planner
from agent.robot import RobotAgent
from comms import zenoh_io as Z
from comms.security import client_auth
from comms.schema import MessageError, decode_inbox, decode_message, decode_scan, encode_action
from world.core import seeds_for
from world.lattice import Lattice, LatticeSpec
from world.sensing import Scan


@dataclass(frozen=True)
class RobotProcessConfig:
    robot: int
    n_robots: int
    planner: str
    seed: int  # the run's seed (the robot's own stream is derived in world.core.seeds_for)
    connect: tuple[str, ...]
    checkpoint: str | None = None
    idle_timeout_s: float = 120.0
    recorder: object | None = None  # world.viz.RecorderConfig
    message_ablation: str | None = None
    message_format: str = "f32"
    lease_ms: int | None = None  # the Zenoh lease (as the world's)
    tls: str | None = None  # folder with the run's ca.pem (comms.tls): connect over tls/ endpoints
    live: object | None = None  # (robot, map shape, cell size) -> a publisher with publish_robot(i, agent, t), close()
    send_policy: str = "always"  # agent.send_policy


def _decoded(data: bytes):
    """A delivered message, or None for bytes that do not decode (the channel validated what it
    delivered; a robot never crashes on bytes)."""
    try:
        return decode_message(data)
    except MessageError:
        return None


def run_robot(cfg: RobotProcessConfig, log: Callable[[str], None] = print) -> int:
    """Serve robot ``cfg.robot`` until the world says done; returns the number of decisions made.
    Its recording part is closed however it leaves: the world's done, a failure, or a signal the
    process's launcher turned into an exception (``launch.signals``; a robot sets no signal policy)."""
    tl = Z.timeline(f"robot{cfg.robot}")  # debug timestamps (BWEXPLORE_TIMING_DIR), else a no-op timeline
    tl.mark("start", robot=cfg.robot)
    q: queue.SimpleQueue = queue.SimpleQueue()  # the C queue: about 15 us less per message than Queue
    conf = client_auth(Z.make_config("client", connect=list(cfg.connect), lease_ms=cfg.lease_ms))  # credentials from the environment
    if cfg.tls is not None:
        from comms.tls import TlsFiles, apply_tls

        apply_tls(conf, TlsFiles(Path(cfg.tls)), router=False, robot=cfg.robot)
    robot, n = cfg.robot, cfg.n_robots
    planner = make_planner(cfg.planner, cfg.checkpoint, cfg.message_ablation, cfg.message_format)  # a bad checkpoint fails here, before joining
    tl.mark("planner", robot=robot)
    agent: RobotAgent | None = None
    live = None
    rec = None
    if cfg.recorder is not None:
        from world.viz import Recorder

        rec = Recorder(cfg.recorder, n, send_blueprint=False)
    with contextlib.closing(rec) if rec is not None else contextlib.nullcontext(), Z.open_session(conf) as s:
        subs = [s.declare_subscriber(k, lambda smp, tag=tag: q.put((tag, smp.payload.to_bytes())))
                for tag, k in (("scan", Z.key_scan(robot)), ("inbox", Z.key_inbox(robot)))]
        token = s.liveliness().declare_token(Z.key_alive(robot))
        tl.mark("session", robot=robot)
        last = time.perf_counter()  # when the world was last heard (also the timeline's arrival time)
        while True:
            try:
                tag, data = q.get(timeout=1.0)
            except queue.Empty:
                if time.perf_counter() - last > cfg.idle_timeout_s:
                    log(f"robot {robot}: no word from the world for {cfg.idle_timeout_s} s, leaving")
                    break
                continue
            last = time.perf_counter()
            try:
                if tag == "scan":
                    m = decode_scan(data)
                    tl.mark("scan_rx", m.step, robot, last)
                    if m.step == 1:
                        tl.mark_cpu("step1", robot)  # the step loop's CPU, start-up (step 0) left out
                    if m.done:
                        tl.mark_cpu("loop_end", robot)
                        break
                    if agent is None:
                        if m.node_cells is None:
                            # only the world writes scans: a robot that cannot build its graph fails its run at once
                            raise RuntimeError("the first scan carries no node placement (a world of another version?)")
                        lat = Lattice.placed(m.map_shape, m.cell_size, m.spacing_m, m.node_cells)
                        agent = RobotAgent(robot, n, lat, planner, LatticeSpec(m.spacing_m, m.utility_radius_m),
                                           seed=seeds_for(cfg.seed, n).robot(robot), send_policy=cfg.send_policy)
                        if cfg.live is not None:
                            live = cfg.live(robot, m.map_shape, m.cell_size)
                        tl.mark("agent", m.step, robot)
                    agent.sense(Scan(m.window, m.origin, m.cell), m.node, m.step)
                    if live is not None:
                        live.publish_robot(robot, agent, first=m.step == 0)
                    if rec is not None:
                        from agent.viz import log_robot

                        log_robot(rec, agent, m.step)
                        rec.flush()  # a robot may be SIGKILLed at any step: keep what it logged
                    out = agent.compose().encode()
                    tl.mark("outbox_put", m.step, robot)
                    s.put(Z.key_outbox(robot), out)
                    tl.mark("outbox_sent", m.step, robot)
                elif tag == "inbox" and agent is not None:
                    step, raw = decode_inbox(data)
                    tl.mark("inbox_rx", step, robot, last)
                    msgs = [m for m in map(_decoded, raw) if m is not None]
                    target = agent.decide(agent.receive(msgs))
                    out = encode_action(robot, step, target, agent.mean_planning_time_s(), agent.planner_events())
                    tl.mark("action_put", step, robot)
                    s.put(Z.key_action(robot), out)
                    tl.mark("action_sent", step, robot)
            except MessageError as exc:
                log(f"robot {robot}: dropped a malformed {tag} message ({exc})")
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    tl.mark("closed", robot=robot)
    tl.dump()
    if live is not None:
        live.close()
    return agent.decisions if agent else 0
