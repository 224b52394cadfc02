"""The robot process: one RobotAgent behind Zenoh. It hears only its own scan and inbox keys."""

from __future__ import annotations

import queue
import time

from agent.planners import make_planner
from agent.robot import RobotAgent
from comms import zenoh_io as Z
from comms.security import client_auth
from comms.schema import MessageError, decode_inbox, decode_message, decode_scan, encode_action
from world.lattice import Lattice
from world.sensing import Scan


def run_robot(robot: int, n: int, planner: str, seed: int, connect: list[str], spacing_m: float = 4.0,
              utility_radius_m: float = 16.0, idle_timeout_s: float = 120.0, log=print, recorder=None,
              checkpoint: str | None = None) -> int:
    """Serve robot ``robot`` until the world says done; returns the number of decisions made."""
    q: queue.Queue = queue.Queue()
    conf = client_auth(Z.make_config("client", connect=connect))  # credentials from the environment
    agent: RobotAgent | None = None
    malformed = 0
    rec = None
    if recorder is not None:
        from world.viz import Recorder

        rec = Recorder(recorder, n, send_blueprint=False)
        rec.close_on_signals()
    with Z.open_session(conf) as s:
        subs = [s.declare_subscriber(k, lambda smp, tag=tag: q.put((tag, smp.payload.to_bytes())))
                for tag, k in (("scan", Z.key_scan(robot)), ("inbox", Z.key_inbox(robot)))]
        token = s.liveliness().declare_token(Z.key_alive(robot))
        last = time.monotonic()
        while True:
            try:
                tag, data = q.get(timeout=1.0)
            except queue.Empty:
                if time.monotonic() - last > idle_timeout_s:
                    log(f"robot {robot}: no word from the world for {idle_timeout_s} s, leaving")
                    break
                continue
            last = time.monotonic()
            try:
                if tag == "scan":
                    m = decode_scan(data)
                    if m.done:
                        break
                    if agent is None:
                        lat = Lattice(m.map_shape, m.cell_size, spacing_m)
                        agent = RobotAgent(robot, n, lat, make_planner(planner, checkpoint), utility_radius_m,
                                           seed=seed * 1000 + robot)
                    agent.sense(Scan(m.window, m.origin, m.cell), m.node, m.step)
                    if rec is not None:
                        from agent.viz import log_robot

                        log_robot(rec, agent, m.step)
                        rec.flush()  # a robot may be SIGKILLed at any step: keep what it logged
                    s.put(Z.key_outbox(robot), agent.compose().encode())
                elif tag == "inbox" and agent is not None:
                    step, raw = decode_inbox(data)
                    msgs = []
                    for b in raw:
                        try:
                            msgs.append(decode_message(b))
                        except MessageError:
                            malformed += 1
                    target = agent.decide(msgs)
                    s.put(Z.key_action(robot), encode_action(robot, step, target,
                                                             agent.planning_time_s / max(agent.decisions, 1)))
            except MessageError as exc:
                malformed += 1
                log(f"robot {robot}: dropped a malformed {tag} message ({exc})")
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    if rec is not None:
        rec.close()
    return agent.decisions if agent else 0
