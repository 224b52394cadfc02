"""The explore node's radio: bwexplore messages over Zenoh, one mechanism for both set-ups.

Every robot listens on its own inbox key. Against ``bwexplore ros2 sim`` (mode ``world``) a robot
puts its message on its outbox key and the simulator's channel (the link model, shaped and
authenticated as ``run``'s) delivers to the inboxes. On a real team with no world (mode
``peer``) a robot delivers to its team mates' inboxes itself, through its own copy of the link
model (``comms.link.Channel``, ideal unless a link is set: a shaper that emulates a radio in
field tests), over a Zenoh session that connects to its team mates' endpoints or to a router.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field

import msgpack

from comms import zenoh_io as Z
from comms.link import Channel, LinkConfig
from comms.schema import MessageError, RobotMessage, decode_inbox, decode_message, encode_inbox
from comms.security import client_auth

MODES = ("world", "peer")


@dataclass(frozen=True)
class RadioConfig:
    mode: str = "world"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    link: LinkConfig = field(default_factory=LinkConfig)  # peer mode: the sender-side shaper
    seed: int = 0
    lease_s: float = 3.0


@dataclass(frozen=True)
class Sync:
    """A lockstep simulator's sync, as this robot reads it: act at simulated time ``t_s`` once the
    map and pose stamped ``map_stamp`` / ``pose_stamp`` (or later) and ``inboxes`` inboxes have come."""

    k: int
    t_s: float
    map_stamp: float
    pose_stamp: float
    inboxes: int


@dataclass(frozen=True)
class Graph:
    """The simulator's waypoint graph: where the world's nodes stand on its planning grid."""

    shape: tuple[int, int]
    cell_size: float
    spacing_m: float
    cells: "object"  # (n, 2) int32 numpy array
    origin_xy: tuple[float, float]

    @classmethod
    def parse(cls, v) -> "Graph | None":
        """``["graph", [H, W], cell_size, spacing_m, cells bytes, [x0, y0]]``; None when it is not a
        well-formed one (whoever may put on the control key: a node never fails on it)."""
        import math

        import numpy as np

        try:
            tag, shape, cs, spacing, raw, origin = v
            h, w, cs, spacing, x0, y0 = int(shape[0]), int(shape[1]), float(cs), float(spacing), float(origin[0]), float(origin[1])
            if (tag != "graph" or len(shape) != 2 or h < 1 or w < 1 or not all(map(math.isfinite, (cs, spacing, x0, y0)))
                    or cs <= 0 or spacing <= 0 or not isinstance(raw, bytes) or len(raw) % 8):
                return None
            return cls((h, w), cs, spacing, np.frombuffer(raw, "<i4").reshape(-1, 2).copy(), (x0, y0))
        except Exception:  # noqa: BLE001 -- anything malformed is not a graph
            return None


class Radio:
    def __init__(self, robot: int, n: int, cfg: RadioConfig):
        self.robot, self.n, self.cfg = robot, n, cfg
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.done = False
        self.sent = self.heard = self.malformed = 0
        self.inboxes = 0  # inbox samples taken off the queue (malformed ones too)
        self.sync: Sync | None = None  # world mode, a lockstep simulator: its latest sync
        self.graph: Graph | None = None  # world mode: the simulator's waypoint graph
        self.shaper = Channel(n, cfg.link, seed=cfg.seed * 1000 + robot) if cfg.mode == "peer" else None
        self.t0 = time.monotonic()
        self.router_seen = time.monotonic()  # world mode: when the simulator's router was last connected
        self.gone = False  # world mode: the router has been away for a lease: the simulator is gone

    def __enter__(self) -> "Radio":
        mode = "client" if self.cfg.mode == "world" else "peer"
        conf = client_auth(Z.make_config(mode, listen=list(self.cfg.listen) or None, connect=list(self.cfg.connect),
                                         lease_ms=int(self.cfg.lease_s * 1000)))
        self._ctx = Z.open_session(conf)
        self.session = self._ctx.__enter__()
        self.subs = [
            self.session.declare_subscriber(Z.key_inbox(self.robot), lambda s: self.q.put(("inbox", s.payload.to_bytes()))),
            self.session.declare_subscriber(Z.KEY_CONTROL, lambda s: self.q.put(("control", s.payload.to_bytes()))),
        ]
        self.token = self.session.liveliness().declare_token(Z.key_alive(self.robot))
        return self

    def __exit__(self, *exc) -> None:
        for x in (self.token, *self.subs):
            try:
                x.undeclare()
            except Exception:  # noqa: BLE001 -- a session already closing
                pass
        self._ctx.__exit__(*exc)

    def send(self, data: bytes) -> None:
        self.sent += 1
        if self.shaper is None:
            self.session.put(Z.key_outbox(self.robot), data)
            return
        self.shaper.send(self.robot, data, time.monotonic() - self.t0)
        self.tick()

    def tick(self) -> None:
        """Peer mode: hand on what the shaper has let through by now. World mode: notice a router that
        is gone (a simulator that ended, its last word lost with its session) and end too."""
        if self.shaper is None:
            now = time.monotonic()
            if self.session.info.routers_zid():
                self.router_seen = now
            elif now - self.router_seen > 2 * self.cfg.lease_s:
                self.gone = self.done = True
            return
        for r, deliveries in self.shaper.advance(time.monotonic() - self.t0).items():
            self.session.put(Z.key_inbox(r), encode_inbox(0, [d.data for d in deliveries]))
        self.shaper.drain_events()

    def poll(self) -> list[RobotMessage]:
        """Team mates' messages delivered since the last poll; notes the simulator's end."""
        out: list[RobotMessage] = []
        while True:
            try:
                tag, data = self.q.get_nowait()
            except queue.Empty:
                return out
            if tag == "control":
                try:
                    v = msgpack.unpackb(data)
                except Exception:  # noqa: BLE001 -- not ours
                    continue
                self.done = self.done or (isinstance(v, list) and v[:1] == ["done"])
                if isinstance(v, list) and v[:1] == ["graph"]:
                    self.graph = Graph.parse(v) or self.graph
                    continue
                self._note_sync(v)
                continue
            self.inboxes += 1
            try:
                _, raw = decode_inbox(data)
                for b in raw:
                    m = decode_message(b)
                    if m.sender != self.robot:
                        out.append(m)
                        self.heard += 1
            except MessageError:
                self.malformed += 1

    def _note_sync(self, v) -> None:
        """``["tick", k, t, [[map_stamp, pose_stamp, inboxes] per robot]]``: the latest sync is kept
        (a re-sent one, for a node that came back, is the same)."""
        try:
            tag, k, t, per_robot = v
            m, p, n = per_robot[self.robot]
            sync = Sync(int(k), float(t), float(m), float(p), int(n))
        except (TypeError, ValueError, IndexError):
            return
        if tag == "tick" and (self.sync is None or sync.k > self.sync.k):
            self.sync = sync

    def counts(self) -> dict:
        out = {"sent": self.sent, "heard": self.heard, "malformed": self.malformed}
        if self.shaper is not None:
            out["shaper"] = self.shaper.summary()
        return out
