"""Zenoh sessions and key names for the distributed runtime.

The world server hosts the Zenoh router (router mode, listening on loopback by default); robots
join as clients. Multicast scouting is off everywhere so nothing leaks onto a LAN. Sessions are
context managers: a session with callback subscribers left open hangs the interpreter at exit.
"""

from __future__ import annotations

import json
import queue
import socket
import time
from contextlib import contextmanager
from typing import Iterator

import zenoh

PREFIX = "bw"


def key_scan(i: int) -> str:
    return f"{PREFIX}/robot/{i}/scan"  # world -> robot i: pose and scan


def key_outbox(i: int) -> str:
    return f"{PREFIX}/robot/{i}/outbox"  # robot i -> channel: its broadcast message


def key_inbox(i: int) -> str:
    return f"{PREFIX}/robot/{i}/inbox"  # channel -> robot i: what the link model delivered


def key_action(i: int) -> str:
    return f"{PREFIX}/robot/{i}/action"  # robot i -> world: chosen waypoint


def key_alive(i: int) -> str:
    return f"{PREFIX}/alive/robot/{i}"  # liveliness token of robot i


KEY_CONTROL = f"{PREFIX}/control"  # world -> all: step announcements and the end of the run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_in_use(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def make_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None,
                lease_ms: int | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


@contextmanager
def open_session(conf: zenoh.Config, retry_s: float = 30.0) -> Iterator[zenoh.Session]:
    """Open a session; a client retries for ``retry_s`` while its router is still starting."""
    t_end = time.monotonic() + retry_s
    while True:
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.2)
    try:
        yield session
    finally:
        session.close()


class Inbox:
    """A subscriber whose samples land in a thread-safe queue, read from the main thread."""

    def __init__(self, session: zenoh.Session, key: str):
        self.q: queue.Queue = queue.Queue()
        self.sub = session.declare_subscriber(key, lambda s: self.q.put((str(s.key_expr), s.payload.to_bytes())))

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None
