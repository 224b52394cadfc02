"""Watching a run from a browser: ``--viewer web[:PORT]`` on ``sim`` and ``run``, and ``bwexplore view``.

The launcher starts Rerun's own binary, the one bundled with the installed rerun-sdk
(``launch.recording.RERUN_BIN``, never a ``rerun`` on PATH), as
``rerun --serve-web --bind HOST --port PORT+1 --web-viewer-port PORT``: an HTTP server
for the web viewer on PORT and a gRPC proxy on PORT+1 that buffers the whole recording, so a
browser opened at any time sees the run from step 0. The processes of a run stream to the proxy
(``rerun+http://HOST:PORT+1/proxy``, the same url ``--viewer URL`` takes); the launcher prints
the address to open, keeps serving after the episode until Ctrl-C (or ``--viewer-linger``
seconds), then stops the binary. ``bwexplore view FILE.rrd`` streams a finished recording into
the same kind of proxy.

The binary runs in its own process group (session), and stopping it signals that whole group:
SIGTERM, then SIGKILL if it lingers. (Stopping a ``rerun`` *Python wrapper* would leave the real
binary running with its ports open: the wrapper does not forward signals.) On Linux the binary
is also killed when the launcher itself dies (``PR_SET_PDEATHSIG``, SIGKILL: a binary that has
served data leaves a SIGTERM pending there), so even a SIGKILLed launcher leaves no viewer behind.

Loopback only by default. ``--viewer-host 0.0.0.0`` (or an interface address) exposes the viewer
and the recording to the network with no authentication; the launcher warns about it.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from functools import wraps
from pathlib import Path
from urllib.parse import quote

from launch import signals
from launch.options import UsageError

DEFAULT_WEB_PORT = 9090
LOOPBACK = ("127.0.0.1", "localhost", "::1")
WILDCARD = ("0.0.0.0", "::", "")


def parse_web_viewer(viewer: str | None) -> int | None:
    """``web`` -> the default port, ``web:PORT`` -> PORT, anything else -> None (not the web viewer)."""
    if viewer is None:
        return None
    v = viewer.strip()
    if v == "web":
        return DEFAULT_WEB_PORT
    if not v.startswith("web:"):
        return None
    try:
        port = int(v[4:])
    except ValueError:
        raise UsageError(f"--viewer {viewer}: the web viewer's port must be a number, e.g. --viewer web:9090") from None
    if not 1 <= port <= 65534:
        raise UsageError(f"--viewer {viewer}: the port must be in 1..65534 (the gRPC proxy takes PORT+1)")
    return port


def _port_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _accepts(host: str, port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.5):
        return True
    return False


def _pdeathsig():
    """A function for Popen's ``preexec_fn`` that has the child killed when this process dies
    (Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``); None elsewhere. libc is looked up here, in the
    parent: a forked child of a threaded process must not load libraries."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, 9)  # PR_SET_PDEATHSIG, SIGKILL


class WebViewer:
    """Rerun's web viewer + gRPC proxy, hosted by the bundled binary in its own process group.

    Use as a context manager (``with WebViewer(...) as v:``): it is stopped on every way out."""

    def __init__(self, web_port: int = DEFAULT_WEB_PORT, host: str = "127.0.0.1", log=None):
        self.web_port, self.grpc_port = web_port, web_port + 1
        self.host = host
        self.log = log or (lambda msg: print(msg, flush=True))
        self.proc: subprocess.Popen | None = None
        self._log_file = None

    # -------------------------------------------------------------- addresses
    @property
    def public_host(self) -> str:
        """The host name a browser uses: the bound address, or this machine's name for a wildcard."""
        if self.host in WILDCARD:
            return socket.gethostname()
        return "127.0.0.1" if self.host == "localhost" else self.host

    @property
    def _local_host(self) -> str:
        """Where processes on this machine reach the servers."""
        return "127.0.0.1" if self.host in WILDCARD or self.host == "localhost" else self.host

    @staticmethod
    def _fmt(host: str) -> str:
        return f"[{host}]" if ":" in host else host

    @property
    def grpc_url(self) -> str:
        """The proxy url for logging processes on this machine (``--viewer`` of world and robot)."""
        return f"rerun+http://{self._fmt(self._local_host)}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The address to open in a browser: the viewer page, told where the proxy is."""
        h = self._fmt(self.public_host)
        return f"http://{h}:{self.web_port}/?url={quote(f'rerun+http://{h}:{self.grpc_port}/proxy', safe='')}"

    # -------------------------------------------------------------- lifecycle
    def start(self, timeout_s: float = 20.0) -> "WebViewer":
        from launch.recording import RERUN_BIN

        if not RERUN_BIN.exists():
            raise UsageError(f"{RERUN_BIN}: Rerun's bundled viewer binary is missing (reinstall rerun-sdk)")
        bind = "0.0.0.0" if self.host == "" else ("127.0.0.1" if self.host == "localhost" else self.host)
        for port in (self.web_port, self.grpc_port):
            if not _port_free(bind, port):
                raise UsageError(f"port {port} is in use on {bind}; pick another --viewer web:PORT "
                                 f"(the viewer takes PORT and PORT+1)")
        if self.host not in LOOPBACK:
            print(f"warning: the web viewer on {bind} (ports {self.web_port}, {self.grpc_port}) has no "
                  "authentication: anyone who can reach them sees the run", file=sys.stderr, flush=True)
        cmd = [str(RERUN_BIN), "--serve-web", "--bind", bind, "--port", str(self.grpc_port),
               "--web-viewer-port", str(self.web_port)]
        if self.host not in LOOPBACK:  # the proxy only answers pages from localhost by default (CORS)
            cmd += ["--cors-allow-origin", f"http://*:{self.web_port}"]
        self._log_file = tempfile.NamedTemporaryFile(prefix="bwexplore-viewer-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log_file, stderr=subprocess.STDOUT,
                                     start_new_session=True, env=os.environ | {"CI": os.environ.get("CI", "1")},
                                     preexec_fn=_pdeathsig())
        t_end = time.monotonic() + timeout_s
        while not (_accepts(self._local_host, self.web_port) and _accepts(self._local_host, self.grpc_port)):
            if self.proc.poll() is not None or time.monotonic() > t_end:
                tail = self._tail()
                self.stop()
                raise UsageError(f"the Rerun web viewer did not start ({tail or 'no output'})")
            time.sleep(0.05)
        return self

    def _tail(self) -> str:
        if self._log_file is None:
            return ""
        with contextlib.suppress(OSError):
            lines = [ln for ln in Path(self._log_file.name).read_text(errors="replace").splitlines() if ln.strip()]
            return " | ".join(lines[-2:])[-300:]
        return ""

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace_s: float = 3.0) -> None:
        """Stop the binary's whole process group (TERM, then KILL); idempotent."""
        if self.proc is not None:
            pgid = self.proc.pid  # its own session: group id == pid
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pgid, signal.SIGKILL)
                self.proc.wait()
            with contextlib.suppress(ProcessLookupError):  # anything else left in the group
                os.killpg(pgid, signal.SIGKILL)
            self.proc = None
        if self._log_file is not None:
            self._log_file.close()
            with contextlib.suppress(OSError):
                os.unlink(self._log_file.name)
            self._log_file = None

    def __enter__(self) -> "WebViewer":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def announce(self) -> None:
        self.log(f"viewer: open {self.url}")

    def linger(self, seconds: float | None) -> None:
        """Keep serving until Ctrl-C / SIGTERM, ``seconds`` (None: no limit), or the binary exits."""
        if seconds is not None and seconds <= 0:
            return
        what = "until Ctrl-C" if seconds is None else f"for {seconds:g} s (Ctrl-C stops it sooner)"
        self.log(f"viewer: serving {self.url} {what}")

        t_end = None if seconds is None else time.monotonic() + seconds
        # Ctrl-C (or SIGTERM) ends the lingering, not the program
        with signals.raising_on(signals.interrupt, signal.SIGINT, signal.SIGTERM), contextlib.suppress(KeyboardInterrupt):
            while self.running and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.1)
        if not self.running and self.proc is not None:
            self.log(f"viewer: the Rerun web viewer exited ({self._tail() or 'no output'})")


def check_linger(linger: float | None) -> None:
    if linger is not None and linger < 0:
        raise UsageError(f"--viewer-linger must be >= 0 seconds, got {linger}")


def hosts_web_viewer(fn):
    """Decorator for ``sim`` and ``run``: with ``--viewer web[:PORT]`` host the web viewer around
    the command (the command streams to its proxy), print the address, keep serving after it for
    ``--viewer-linger`` seconds or until Ctrl-C, then stop the viewer, whatever happened."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        port = parse_web_viewer(kwargs.get("viewer"))
        host = kwargs.get("viewer_host") or "127.0.0.1"
        linger = kwargs.get("viewer_linger")
        if port is None:
            if host != "127.0.0.1" or linger is not None:
                raise UsageError("--viewer-host and --viewer-linger go with --viewer web[:PORT]")
            return fn(*args, **kwargs)
        check_linger(linger)
        with WebViewer(port, host) as viewer:
            viewer.announce()
            result = fn(*args, **(kwargs | {"viewer": viewer.grpc_url}))
            viewer.linger(linger)
        return result

    return wrapper


def _robots_in(entity_paths: list[str]) -> int:
    ids = [int(m.group(1)) for m in (re.match(r"^/?robots/(\d+)/", e) for e in entity_paths) if m]
    return max(ids) + 1 if ids else 0


def send_recording(file: Path, grpc_url: str) -> None:
    """Stream a finished recording into the viewer's proxy, under its own application and
    recording id, with this version's layout for its number of robots. (The binary could load
    the file itself, ``rerun --serve-web FILE.rrd``, but rerun 0.41 then keeps one core busy as
    long as it serves.)"""
    import rerun as rr

    from world.viz import blueprint

    try:
        reader = rr.chunk.RrdReader(file)
        entries = reader.recordings()
    except Exception as exc:  # the SDK's own one-line reason (truncated file, other format)
        raise UsageError(f"{file}: cannot read the recording ({str(exc).splitlines()[0][:200]})") from None
    if not entries:
        raise UsageError(f"{file}: holds no recording")
    for k, entry in enumerate(entries):
        try:
            paths = [str(e) for e in reader.store(store=entry).schema().entity_paths()]
        except Exception:  # an old file without a manifest: the viewer's own layout
            paths = []
        n = _robots_in(paths)
        rec = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id)
        rec.set_sinks(rr.GrpcSink(grpc_url), default_blueprint=blueprint(n) if n and k == 0 else None)
        rr.send_chunks(reader.stream(store=entry), recording=rec)
        rec.flush()
        rec.disconnect()


def view_recording(file: Path, port: int, host: str, linger: float | None) -> None:
    """``bwexplore view FILE.rrd``: serve a finished recording in the web viewer."""
    if not file.is_file():
        raise UsageError(f"{file}: recording not found")
    with open(file, "rb") as f:
        if f.read(3) != b"RRF":
            raise UsageError(f"{file}: not a Rerun recording (.rrd); record a run with --record FILE.rrd")
    if not 1 <= port <= 65534:
        raise UsageError(f"--port must be in 1..65534 (the gRPC proxy takes PORT+1), got {port}")
    check_linger(linger)
    with WebViewer(port, host) as viewer:
        send_recording(file, viewer.grpc_url)
        viewer.linger(linger)
