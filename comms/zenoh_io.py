"""Zenoh sessions and key names for the distributed runtime.

The world server hosts the Zenoh router (router mode, listening on loopback by default); robots
join as clients. Multicast scouting is off everywhere so nothing leaks onto a LAN. Sessions are
context managers: a session with callback subscribers left open hangs the interpreter at exit.
"""

from __future__ import annotations

import json
import os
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


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def _split_endpoint(endpoint: str) -> tuple[str, str, str]:
    """``PROTO/HOST:PORT[#config]`` -> (proto, host, port); host without IPv6 brackets."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("#", 1)[0].rpartition(":")
    return proto, host.strip("[]"), port


def endpoint_clash(endpoint: str) -> str | None:
    """Why a listen endpoint (``tcp/HOST:PORT``, ``tls/...``, ``udp/...``) cannot be listened on now,
    or None: checked before the router starts, since a router whose port is taken starts, says
    nothing and listens nowhere."""
    proto, host, port = _split_endpoint(endpoint)
    if proto not in ("tcp", "tls", "udp", "quic") or not port.isdigit() or not host:
        return f"{endpoint}: not a PROTOCOL/HOST:PORT endpoint (e.g. tcp/127.0.0.1:7447)"
    if proto in ("tcp", "tls") and int(port) != 0:
        import errno

        try:
            socket.getaddrinfo(host, int(port))
        except socket.gaierror:
            return f"{endpoint}: {host} is not a host name or address"
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(fam) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free to listen on
            try:
                s.bind((host, int(port)))
            except OSError as exc:
                if exc.errno == errno.EADDRNOTAVAIL:
                    return f"{endpoint}: {host} is not an address of this machine"
                return f"{endpoint}: port {port} is in use on {host} (another world or router?); pick another port"
    return None


def make_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None,
                lease_ms: int | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # With no multicast scouting there is nothing to wait for: Zenoh's default 500 ms scouting
    # delay would only hold up a router's (and a peer's) open; connect endpoints are dialled anyway.
    conf.insert_json5("scouting/delay", "0")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


class ConnectError(ConnectionError):
    """A session that could not be opened, with what failed in one line."""


AUTH_GRACE_S = 3.0  # a router that accepts TCP but refuses the session is up: no use waiting longer


def _tcp_accepts(endpoint: str) -> bool | None:
    """Does something accept TCP at a tcp/tls endpoint? None for other protocols."""
    proto, host, port = _split_endpoint(endpoint)
    if proto not in ("tcp", "tls") or not port.isdigit():
        return None
    try:
        with socket.create_connection((host, int(port)), timeout=1.0):
            return True
    except OSError:
        return False


def _connect_failure(endpoints: list[str], accepted: bool) -> str:
    up = [e for e in endpoints if _tcp_accepts(e)] or (endpoints if accepted else [])
    if up:
        tls = (" (over TLS: or the world's certificate is not signed by this --tls ca.pem for the name dialled)"
               if any(e.startswith("tls/") for e in up) else "")
        return (f"the router at {', '.join(up)} accepted the connection but refused the session: its "
                f"authentication (BWEXPLORE_ZENOH_USER / BWEXPLORE_ZENOH_PASSWORD) or transport settings do not match{tls}")
    return f"nothing is listening at {', '.join(endpoints) or 'the configured endpoints'} (wrong endpoint, or the world is not running)"


@contextmanager
def open_session(conf: zenoh.Config, retry_s: float = 30.0) -> Iterator[zenoh.Session]:
    """Open a session; a client retries for ``retry_s`` while its router is still starting. When it
    cannot, a ConnectError says what failed: nothing listening, or a router that refused the
    session (authentication), the latter within AUTH_GRACE_S of the first refusal."""
    t0 = time.monotonic()
    t_end = t0 + retry_s
    try:
        endpoints = json.loads(conf.get_json("connect/endpoints")) or []
    except Exception:  # noqa: BLE001 -- a config without connect endpoints (a router, a peer)
        endpoints = []
    refused_since = None
    while True:
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError:
            now = time.monotonic()
            if endpoints and refused_since is None and any(_tcp_accepts(e) for e in endpoints):
                refused_since = now  # the router is up and said no: give it a moment (still binding keys), then stop
            if now > t_end or (refused_since is not None and now - refused_since > AUTH_GRACE_S):
                if not endpoints:
                    raise
                failure = _connect_failure(endpoints, refused_since is not None)
                raise ConnectError(f"could not open a Zenoh session: {failure}") from None
            time.sleep(0.02)  # a refused connect fails in about a millisecond: poll the router briskly
    try:
        yield session
    finally:
        session.close()


class Inbox:
    """A subscriber whose samples land in a thread-safe queue, read from the main thread. With
    ``stamp``, each item also carries the wall-clock time it arrived (``time.perf_counter()`` in
    the subscriber's thread), for the debug timeline."""

    def __init__(self, session: zenoh.Session, key: str, stamp: bool = False):
        self.q: queue.SimpleQueue = queue.SimpleQueue()  # the C queue: about 15 us less per sample than Queue
        self.stamp = stamp
        put = self.q.put
        if stamp:
            cb = lambda s: put((str(s.key_expr), s.payload.to_bytes(), time.perf_counter()))  # noqa: E731
        else:
            cb = lambda s: put((str(s.key_expr), s.payload.to_bytes()))  # noqa: E731
        self.sub = session.declare_subscriber(key, cb)

    def get(self, timeout: float | None) -> tuple | None:
        """(key, bytes), or (key, bytes, arrival time) with ``stamp``; None when nothing came."""
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None


TIMING_ENV = "BWEXPLORE_TIMING_DIR"


class Timeline:
    """Debug timestamps of one process (``tools/bench_runtime.py`` reads them): events
    ``(label, step, robot, t)`` with ``t = time.perf_counter()`` (CLOCK_MONOTONIC on Linux, so the
    processes of one machine share the clock), written to ``DIR/NAME.json`` by ``dump``. Made
    only when the environment variable ``BWEXPLORE_TIMING_DIR`` names a folder (``timeline``); else
    ``timeline`` gives a :class:`NullTimeline`, whose marks do nothing, so no call site asks."""

    enabled = True

    def __init__(self, name: str, directory: str):
        self.path = os.path.join(directory, f"{name}.json")
        self.events: list[tuple[str, int, int, float]] = []

    def mark(self, label: str, step: int = -1, robot: int = -1, t: float | None = None) -> None:
        self.events.append((label, step, robot, time.perf_counter() if t is None else t))

    def mark_cpu(self, label: str, robot: int = -1) -> None:
        """``("cpu:LABEL", -1, robot, CPU seconds of this process so far, all threads)``."""
        self.events.append((f"cpu:{label}", -1, robot, time.process_time()))

    def dump(self) -> None:
        """Write the events, the last one ``("cpu:end", -1, -1, CPU seconds of this process)``."""
        self.mark_cpu("end")
        with open(self.path, "w") as f:
            json.dump(self.events, f)


class NullTimeline:
    """The timeline of a normal run: every mark a no-op."""

    enabled = False

    def mark(self, label: str, step: int = -1, robot: int = -1, t: float | None = None) -> None:
        pass

    def mark_cpu(self, label: str, robot: int = -1) -> None:
        pass

    def dump(self) -> None:
        pass


def timeline(name: str) -> "Timeline | NullTimeline":
    d = os.environ.get(TIMING_ENV)
    return Timeline(name, d) if d else NullTimeline()
