"""Two real hosts: the world server in one Linux network namespace and the robots in another, joined
by a veth pair (real TCP between two network stacks, as on two machines), in secure mode, with
`bwexplore world --listen` / `bwexplore robot --connect`. Also `bwexplore world`'s secure default
and the fault injector's tolerance of malformed control messages.

The namespaces' addresses (10.231.7.0/30) exist only inside them; nothing is sent anywhere else.
"""

import contextlib
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from waiting import wait_for

from comms.security import ENV_PASSWORD, ENV_USER, make_credentials

ROOT = Path(__file__).resolve().parents[1]
WORLD_IP, ROBOT_IP, PREFIX = "10.231.7.1", "10.231.7.2", 30
PORT = 7447  # the namespaces are fresh: nothing else listens there
ENDPOINT = f"tcp/{WORLD_IP}:{PORT}"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _must(*args: str) -> None:
    r = _ip(*args)
    assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr.strip()}"


@pytest.fixture
def two_hosts():
    """Network namespaces (world, robots) joined by a veth pair; deleted afterwards, always."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("the 'ip' tool (iproute2) is not installed")
    tag = f"{os.getpid()}"
    world_ns, robot_ns = f"bwx-world-{tag}", f"bwx-robots-{tag}"
    made: list[str] = []
    try:
        for ns in (world_ns, robot_ns):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"network namespaces not permitted here: ip netns add: {r.stderr.strip()}")
            made.append(ns)
        # both ends are created inside the namespaces: no interface ever appears on this host
        r = _ip("link", "add", "bwx-w", "netns", world_ns, "type", "veth", "peer", "name", "bwx-r", "netns", robot_ns)
        if r.returncode != 0:
            pytest.skip(f"veth pairs not permitted here: ip link add: {r.stderr.strip()}")
        for ns, dev, addr in ((world_ns, "bwx-w", WORLD_IP), (robot_ns, "bwx-r", ROBOT_IP)):
            _must("-n", ns, "addr", "add", f"{addr}/{PREFIX}", "dev", dev)
            _must("-n", ns, "link", "set", dev, "up")
            _must("-n", ns, "link", "set", "lo", "up")
        yield world_ns, robot_ns
    finally:
        for ns in made:  # deleting a namespace deletes its end of the veth (and so the pair)
            _ip("netns", "del", ns)


class Procs:
    """Processes started inside a namespace, each in its own process group; all stopped at the end."""

    def __init__(self, folder: Path):
        self.folder, self.procs = folder, {}

    def start(self, name: str, ns: str, args: list[str], creds: tuple[str, str] | None = None) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if k not in (ENV_USER, ENV_PASSWORD)}
        if creds is not None:
            env[ENV_USER], env[ENV_PASSWORD] = creds
        log = open(self.folder / f"{name}.log", "w")
        p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "launch.cli", *args], cwd=ROOT,
                             env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True)
        log.close()
        self.procs[name] = p
        return p

    def log(self, name: str, lines: int = 15) -> str:
        text = (self.folder / f"{name}.log").read_text(errors="replace").strip().splitlines()
        return f"--- {name} log:\n" + "\n".join(text[-lines:])

    def logs(self) -> str:
        return "\n".join(self.log(n) for n in self.procs)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                _group(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                _group(p.pid, signal.SIGKILL)
                p.wait(timeout=10)


def _group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, sig)


def _tcp(pid: int) -> list[tuple[str, str, str]]:
    """(local, remote, state) of the TCP sockets in the network namespace of process ``pid``."""
    try:
        lines = Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]
    except (FileNotFoundError, ProcessLookupError):
        return []
    return [tuple(line.split()[1:4]) for line in lines]


def _hex(ip: str, port: int) -> str:
    """An address as /proc/net/tcp writes it (the IPv4 word in host byte order, then the port)."""
    return f"{struct.unpack('=I', socket.inet_aton(ip))[0]:08X}:{port:04X}"


LISTEN, ESTABLISHED = "0A", "01"


def test_world_and_robots_on_two_network_stacks(two_hosts, tmp_path):
    world_ns, robot_ns = two_hosts
    users, creds = make_credentials(2, tmp_path)
    summary = tmp_path / "summary.json"
    procs = Procs(tmp_path)
    world_addr = _hex(WORLD_IP, PORT)
    try:
        world = procs.start("world", world_ns, [
            "world", "--listen", ENDPOINT, "--users", str(users), "--robots", "2", "--generate", "3",
            "--max-steps", "10", "--summary-json", str(summary)])

        def listening() -> bool:
            assert world.poll() is None, f"the world exited ({world.returncode}) before listening\n{procs.logs()}"
            return (world_addr, "00000000:0000", LISTEN) in _tcp(world.pid)
        wait_for(listening, 90, f"the world to listen on {ENDPOINT} in its namespace", poll_s=0.1)

        robot = ["robot", "--robots", "2", "--planner", "greedy", "--connect", ENDPOINT]
        r0 = procs.start("robot0", robot_ns, [*robot, "--id", "0"], ("robot0", creds["robot0"]))

        def joined() -> bool:  # robot 0's TCP connection over the veth, seen from the robots' namespace
            assert r0.poll() is None, f"robot 0 exited ({r0.returncode})\n{procs.logs()}"
            return any(remote == world_addr and local.startswith(_hex(ROBOT_IP, 0)[:8]) and state == ESTABLISHED
                       for local, remote, state in _tcp(r0.pid))
        wait_for(joined, 90, "robot 0 to connect over the veth", poll_s=0.1)

        # While the world holds robot 0 and waits for robot 1, two impostors try to be robot 1: a
        # wrong password, and no credentials at all. Each is refused (it gives up a few seconds after
        # the router, plainly up, said no) and must fail, with the world still up and still waiting.
        bad = {"wrong-password": procs.start("wrong-password", robot_ns, [*robot, "--id", "1"], ("robot1", "0" * 32)),
               "no-credentials": procs.start("no-credentials", robot_ns, [*robot, "--id", "1"])}
        for name, p in bad.items():
            try:
                rc = p.wait(timeout=75)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{name}: not refused (still connected as robot 1 after 75 s)\n"
                                     f"{procs.logs()}") from None
            assert rc != 0, f"{name}: a robot without valid credentials was let in (exit {rc})\n{procs.logs()}"
            assert "refused the session" in procs.log(name, 1000), procs.log(name)  # says why (authentication)
        # robot 0 is still there after its own 30 s retry window: its session was accepted, so the
        # world was up and authenticating all along (the impostors were refused, not unanswered)
        assert world.poll() is None and r0.poll() is None, f"the world or robot 0 died meanwhile\n{procs.logs()}"

        r1 = procs.start("robot1", robot_ns, [*robot, "--id", "1"], ("robot1", creds["robot1"]))
        try:
            rc = world.wait(timeout=180)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the world did not finish within 180 s\n{procs.logs()}") from None
        assert rc == 0, f"world exit {rc}\n{procs.logs()}"
        for name, p in (("robot0", r0), ("robot1", r1)):
            try:
                assert p.wait(timeout=30) == 0, f"{name} exit {p.returncode}\n{procs.logs()}"
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{name} did not leave after the world's done\n{procs.logs()}") from None
        s = json.loads(summary.read_text())
        assert s["robots"] == 2 and 0 < s["steps"] <= 10, s
        assert len(s["trajectories"]) == 2 and all(len(t) >= 1 for t in s["trajectories"]), s["trajectories"]
        assert s["lost_robots"] == [], s["lost_robots"]
        assert s["explored_rate"] > 0 and s["distance_max_m"] > 0, s
    finally:
        procs.stop()


def bw(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in (ENV_USER, ENV_PASSWORD)}
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env=env)


def test_world_is_secure_by_default(tmp_path):
    """No --users and no --insecure, or a users file with a bad line: one line, exit 2, before
    anything listens (the port given here is never opened). In this process: nothing starts."""
    from clirun import cli as bw

    world = ["world", "--listen", "tcp/127.0.0.1:9", "--robots", "2", "--generate", "3", "--max-steps", "1"]
    r = bw(*world)
    assert r.returncode == 2 and "--users" in r.stderr and "--insecure" in r.stderr, r.stderr
    assert "robotI:PASSWORD" in r.stderr and "operator:PASSWORD" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "users.txt"
    bad.write_text("robot0:secret\nrobot1 secret\n")
    bad.chmod(0o600)
    r = bw(*world, "--users", str(bad))
    assert r.returncode == 2 and f"{bad} line 2" in r.stderr and "secret" not in r.stderr, r.stderr
    bad.write_text("robot0:secret\noperator:x\n")
    r = bw(*world, "--users", str(bad))
    assert r.returncode == 2 and "robot1" in r.stderr and "Traceback" not in r.stderr, r.stderr


class _Sample:
    def __init__(self, data: bytes):
        self.payload, self._data = self, data

    def to_bytes(self) -> bytes:
        return self._data


def test_fault_injector_ignores_malformed_control_messages():
    """Without --users anyone may put on the control key: garbage there must not raise in the
    fault injector's callback (it did, msgpack ExtraData), and real step announcements still work."""
    from launch.run import Faults, _FaultWatcher

    victim = subprocess.Popen(["sleep", "120"], start_new_session=True)
    try:
        w = object.__new__(_FaultWatcher)  # the callback alone: no session needed
        logged: list[str] = []
        w.robots, w.faults, w.log, w.done, w._warned = [victim], Faults(kill={0: 3}), logged.append, set(), False
        w.fired = {}
        w.progress, w.timers = None, []
        step1 = msgpack.packb(["step", 1])
        for data in (step1 + b"\x00", step1 + step1, b"\xc1", b"", b"\x92", msgpack.packb(5), msgpack.packb(["step"]),
                     msgpack.packb(["step", "x"]), msgpack.packb(["step", True]), msgpack.packb({"step": 3}),
                     msgpack.packb(["other", 3]), msgpack.packb(["step", 3.0]), b"not msgpack at all"):
            w._on_control(_Sample(data))
        assert victim.poll() is None and w.done == set()
        assert len(logged) == 1 and "malformed" in logged[0]
        w._on_control(_Sample(msgpack.packb(["step", 3])))
        assert victim.wait(timeout=10) == -signal.SIGKILL and ("kill", 0) in w.done
    finally:
        if victim.poll() is None:
            victim.kill()
            victim.wait()


SNIFF = """
import socket, sys, time
from pathlib import Path
s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(3))
s.bind((sys.argv[1], 0))
s.settimeout(0.2)
out, stop = open(sys.argv[2], "wb"), Path(sys.argv[3])
Path(sys.argv[2] + ".ready").write_text("ready")
while not stop.exists():
    try:
        out.write(s.recv(65535))
    except socket.timeout:
        pass
out.close()
"""


@pytest.mark.parametrize("scheme", ["tcp", "tls"])
def test_tls_across_hosts_hides_the_traffic(two_hosts, tmp_path, scheme):
    """Every frame on the veth, captured in the world's namespace (a raw socket): over plain TCP the
    run's key expressions and user names cross in the clear (the capture works, so the check can
    fail); with `bwexplore certs` and --tls none of them does, and the run completes. A robot
    holding another authority's ca.pem is refused."""
    from comms.tls import make_certs

    world_ns, robot_ns = two_hosts
    users, creds = make_credentials(1, tmp_path)
    endpoint = f"{scheme}/{WORLD_IP}:{PORT}"
    tls = ["--tls", str(make_certs(tmp_path / "certs", [WORLD_IP], robots=1).folder)] if scheme == "tls" else []
    cap, stop = tmp_path / "veth.bin", tmp_path / "stop"
    sniffer = subprocess.Popen(["ip", "netns", "exec", world_ns, sys.executable, "-c", SNIFF, "bwx-w", str(cap), str(stop)])
    procs = Procs(tmp_path)
    try:
        wait_for(lambda: Path(str(cap) + ".ready").exists() or sniffer.poll() is not None, 30, "the capture")
        assert sniffer.poll() is None, "the raw-socket capture did not start"
        summary = tmp_path / "summary.json"
        world = procs.start("world", world_ns, ["world", "--listen", endpoint, "--users", str(users), "--robots", "1",
                                                "--generate", "3", "--max-steps", "6", "--summary-json", str(summary), *tls])
        wait_for(lambda: world.poll() is not None or (_hex(WORLD_IP, PORT), "00000000:0000", LISTEN) in _tcp(world.pid),
                 90, "the world to listen", poll_s=0.1)
        robot = ["robot", "--robots", "1", "--planner", "greedy", "--connect", endpoint, "--id", "0"]
        if scheme == "tls":
            # another authority's files: the world's certificate is not trusted, nor is the robot's
            other = make_certs(tmp_path / "other", [WORLD_IP], robots=1).folder
            # the right authority but no certificate of its own: mutual TLS refuses it
            no_cert = tmp_path / "no-cert"
            no_cert.mkdir()
            shutil.copy(tmp_path / "certs" / "ca.pem", no_cert / "ca.pem")
            shutil.copy(other / "robot0.pem", no_cert / "robot0.pem")  # signed by the other authority
            shutil.copy(other / "robot0.key", no_cert / "robot0.key")
            # both at once (each is refused a few seconds after the router said no: no need to wait in turn)
            bad = {name: procs.start(name, robot_ns, [*robot, "--tls", str(folder)], ("robot0", creds["robot0"]))
                   for name, folder in (("wrong-ca", other), ("foreign-robot-cert", no_cert))}
            for name, p in bad.items():
                assert p.wait(timeout=90) != 0, procs.logs()
                assert "refused the session" in procs.log(name, 1000), procs.log(name)
        r0 = procs.start("robot0", robot_ns, [*robot, *tls], ("robot0", creds["robot0"]))
        assert world.wait(timeout=180) == 0, procs.logs()
        assert r0.wait(timeout=30) == 0, procs.logs()
        assert json.loads(summary.read_text())["steps"] > 0
    finally:
        stop.write_text("stop")
        sniffer.wait(timeout=10)
        procs.stop()
    data = cap.read_bytes()
    assert len(data) > 10_000, len(data)  # the run's traffic was captured
    secrets = (b"bw/robot/0/scan", b"bw/alive/robot", b"robot0", creds["robot0"].encode())
    clear = [s for s in secrets if s in data]
    if scheme == "tcp":
        assert clear, "nothing readable on a plain TCP link: the capture would not show a leak either"
        print("readable over tcp/:", clear)
    else:
        assert not clear, f"readable on the TLS link: {clear}"
