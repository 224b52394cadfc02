"""Recording an in-process episode to Rerun, reading recordings back, and rendering videos.

Rerun's command-line tool is always the binary bundled with the installed rerun-sdk
(:data:`RERUN_BIN`), never a ``rerun`` found on PATH (another version, or a Python wrapper that
does not forward signals to the real binary)."""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import queue
import signal
import subprocess
import sys
import threading
from copy import copy
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from agent.view_frame import robot_frame
from launch import signals
from launch.settings import UsageError
from world.images import robot_colour
from world.recorder_config import RecorderConfig


def _bundled_rerun() -> Path:
    import rerun_cli

    return Path(rerun_cli.__file__).resolve().parent / ("rerun.exe" if os.name == "nt" else "rerun")


RERUN_BIN = _bundled_rerun()


# frames queued for the recorder before the simulation waits for it: a frame holds the explored
# mask and a belief and a frontier mask per robot (a byte a cell each), so the bound is in bytes;
# a short run's frames all fit, and the recorder (which starts beside the simulation and needs
# ~0.8 s before its first frame) never holds it back
FRAME_BACKLOG_BYTES = 256 * 2**20
MIN_FRAME_BACKLOG = 8


class RecorderError(UsageError):
    """The recorder process failed (its error is in the message)."""


class EpisodeRecorder:
    """Hooks an Episode: logs step 0 now and every step after (world, channel, every robot).

    The simulation only extracts plain arrays per step (``agent.view_frame``) and queues them; a
    sender thread pickles them into a pipe to a recorder process (``launch.recorder_process``, a
    fresh interpreter started here), which encodes them as Rerun columns and writes them. So
    recording costs the step path a copy, and the Rerun import and encoding run beside the
    simulation instead of inside it. ``close`` waits for the recorder and raises its error if it failed: a broken recording never passes
    silently, and a recorder that dies mid-run stops the run at the next step."""

    def __init__(self, cfg: RecorderConfig, n_robots: int):
        """Start the recorder now (it imports Rerun and sends the blueprint while the caller builds
        its episode); ``attach`` then hooks the episode."""
        # a fresh interpreter that imports only what recording needs (launch.recorder_process): not
        # a fork (forking a process whose threads -- BLAS, Rerun, a caller's own -- may hold a lock
        # can leave the child deadlocked on it, a hang seen under load), and not multiprocessing's
        # spawn (which imports the caller's main module again: the whole CLI, before Rerun)
        frames_in, self._frames = mp.Pipe(duplex=False)
        self._results, results_out = mp.Pipe(duplex=False)
        root = str(Path(__file__).resolve().parents[1])
        env = os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
        fds = (frames_in.fileno(), results_out.fileno())
        try:  # -P: the project as installed (or on PYTHONPATH), never a same-named folder in the cwd
            self._proc = subprocess.Popen(
                [sys.executable, "-P", "-m", "launch.recorder_process", *map(str, fds), json.dumps(asdict(cfg)),
                 str(n_robots)], pass_fds=fds, stdin=subprocess.DEVNULL, env=env)
        except BaseException:
            for end in (frames_in, self._frames, self._results, results_out):
                end.close()
            raise
        self._path = cfg.path
        frames_in.close()  # only the recorder holds its ends: its death is our broken pipe, ours its end of file
        results_out.close()
        self._queue: queue.Queue | None = None  # sized by the map in ``attach``
        self._sender: threading.Thread | None = None
        self.closed = False
        # SIGTERM ends the simulation through its finally blocks (which close the recording), as
        # Ctrl-C does; its default action would skip them
        signals.raise_on(signals.exit_status, signal.SIGTERM)

    def _alive(self) -> bool:
        return self._proc.poll() is None

    def attach(self, episode, settings: dict) -> "EpisodeRecorder":
        """Log the episode's map and settings, its step 0 now, and every step after."""
        w = episode.world
        # bounded: a recorder that falls behind holds the simulation back (at most this many frames
        # in memory, and close() never waits for an unbounded backlog)
        frame_bytes = w.gmap.occupied.size * (1 + 2 * len(episode.robots))  # explored; belief, frontier a robot
        self._queue = queue.Queue(maxsize=max(MIN_FRAME_BACKLOG, FRAME_BACKLOG_BYTES // frame_bytes))
        self._sender = threading.Thread(target=self._send_all, name="recording-sender", daemon=True)
        self._sender.start()
        self._put(("static", w.gmap.cell_size, w.gmap.occupied, settings))
        hook = lambda ep, rec: self.log(ep, rec.channel_events)  # noqa: E731
        if isinstance(episode.on_step, list):
            episode.on_step.append(hook)
        else:
            episode.on_step = hook
        self.log(episode, [])
        return self

    def _send_all(self) -> None:
        """Pickle and write queued frames (off the step path; a full pipe blocks only this thread)."""
        while True:
            item = self._queue.get()
            try:
                self._frames.send(item)
            except OSError:  # the recorder is gone; close() reports why
                return
            if item is None:
                return

    def log(self, ep, events: list[dict]) -> None:
        if not self._alive():  # it failed or was stopped: stop the run now, with its error, not at the end
            self.close()
            raise RecorderError("recording failed: the recorder process ended before the run did")
        w = ep.world
        world = (w.step_count, w.clock_s, w.node_xy[w.nodes].copy(), w.alive.copy(), w.explored.copy(),
                 float(w.explored_rate), list(events), [copy(c) for c in ep.channel.counters])
        self._put((world, [robot_frame(r, w.step_count, w.clock_s) for r in ep.robots if w.alive[r.robot]]))

    def _put(self, item) -> None:
        """Queue a frame; wait while the backlog is full, but never for a recorder that is gone."""
        while True:
            try:
                self._queue.put(item, timeout=1.0)
                return
            except queue.Full:
                if not (self._alive() and self._sender.is_alive()):
                    self.close()  # raises the recorder's error
                    return

    def abort(self) -> None:
        """Stop the recorder before anything was attached (the command failed on its input) and
        remove the file it started, so a failed command leaves nothing behind."""
        if self.closed:
            return
        self.closed = True
        self._proc.kill()
        self._proc.wait(timeout=10)
        self._frames.close()
        self._results.close()
        if self._path and os.path.exists(self._path):
            os.remove(self._path)

    def close(self, timeout_s: float = 300.0) -> None:
        """Flush every queued frame to the recording, wait for the recorder, raise its error."""
        if self.closed:
            return
        self.closed = True
        if self._sender is None:  # never attached: nothing was queued
            with contextlib.suppress(OSError):
                self._frames.send(None)
        elif self._sender.is_alive():  # else the recorder is gone: nothing will read the queue
            with contextlib.suppress(queue.Full):
                self._queue.put(None, timeout=max(1.0, timeout_s))  # behind the backlog (the sender drains it)
        status, detail = "error", "the recorder process exited without a word"
        if self._results.poll(timeout_s):
            with contextlib.suppress(EOFError, OSError):
                status, detail = self._results.recv()
        elif self._alive():
            detail = f"the recorder process did not finish within {timeout_s:.0f} s"
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(timeout=10)
        if self._alive():
            self._proc.kill()
            self._proc.wait()
        self._frames.close()
        self._results.close()
        if status != "ok":
            last = detail.strip().splitlines()[-1] if detail.strip() else detail
            raise RecorderError(f"recording failed: {last}")


def rerun_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN_BIN), *args], capture_output=True, text=True, timeout=timeout,
                          env=os.environ | {"CI": os.environ.get("CI", "1")})


def verify(path: str | Path) -> tuple[bool, str]:
    r = rerun_cli("rrd", "verify", str(path))
    return r.returncode == 0, (r.stdout + r.stderr).strip()


def merge(parts: list[Path], out: Path) -> None:
    r = rerun_cli("rrd", "merge", "--continue-on-error", *map(str, parts), "-o", str(out))
    if r.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed: {r.stderr.strip()[-300:]}")


def read_columns(path: str | Path, entities: list[str], index: str = "step"):
    """Rows (pyarrow Table) of the given entity paths, one row per ``index`` value."""
    import rerun as rr

    with rr.server.Server(datasets={"run": [str(path)]}) as srv:
        ds = rr.catalog.CatalogClient(srv.url()).get_dataset("run")
        return ds.filter_contents(entities).reader(index=index).to_arrow_table()


def _image(cell, fmt) -> np.ndarray:
    return np.frombuffer(bytes(cell[0]), np.uint8).reshape(fmt["height"], fmt["width"], -1)


def _legend(img: np.ndarray, n: int, dim_colour: tuple) -> None:
    """A legend in the bottom-left corner: each robot's colour, and what the dimmed area means."""
    h = img.shape[0]
    rows = [(tuple(int(t) for t in robot_colour(i)), f"robot {i}") for i in range(n)] + [(None, "dimmed: unexplored")]
    y0 = h - 10 - 18 * len(rows)
    cv2.rectangle(img, (4, y0 - 6), (190, h - 4), (255, 255, 255), -1)
    for k, (col, text) in enumerate(rows):
        y = y0 + 18 * k + 8
        if col is not None:
            cv2.circle(img, (16, y - 4), 6, col, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(img, (10, y - 10), (22, y + 2), (110, 110, 110), -1)
        cv2.putText(img, text, (30, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA)


def render(path: str | Path, out: str | Path, fps: int = 8, scale: int = 3) -> int:
    """Draw a recording's world view (map with the unexplored part dimmed, trajectories, robots)
    to MP4 or GIF, in the viewer's colours. Returns the number of frames (one per step)."""
    table = read_columns(path, ["/world/**"])
    cols = table.column_names
    steps = table.column("step").to_pylist()
    map_col = next(c for c in cols if c.startswith("/world/map:") and "buffer" in c)
    fmt_col = next(c for c in cols if c.startswith("/world/map:") and "format" in c)
    pos_col = next(c for c in cols if c.startswith("/world/robots:") and c.endswith(":positions"))
    first = next(v for v in table.column(map_col).to_pylist() if v)
    fmt = next(v for v in table.column(fmt_col).to_pylist() if v)[0]
    base = _image(first, fmt)
    base = np.repeat(base, 3, axis=2) if base.shape[2] == 1 else base[:, :, :3].copy()
    mask_col = next((c for c in cols if c.startswith("/world/explored:SegmentationImage:buffer")), None)
    mask_fmt = next((c for c in cols if c.startswith("/world/explored:SegmentationImage:format")), None)
    masks = table.column(mask_col).to_pylist() if mask_col and mask_fmt else [None] * len(steps)
    mfmts = table.column(mask_fmt).to_pylist() if mask_col and mask_fmt else [None] * len(steps)
    from world.viz import UNEXPLORED

    a = UNEXPLORED[3] / 255
    dim = (base * (1 - a) + np.array(UNEXPLORED[:3]) * a).astype(np.uint8)
    positions = table.column(pos_col).to_pylist()
    n = max(len(p) for p in positions if p)
    trails: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    frames = []
    unexplored = np.ones(base.shape[:2], bool)  # nothing explored before the first mask
    for k, step in enumerate(steps):
        if masks[k] and mfmts[k]:
            unexplored = _image(masks[k], mfmts[k][0])[:, :, 0] > 0
        img = np.where(unexplored[:, :, None], dim, base)
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        for i in range(n):
            if positions[k]:
                x, y = positions[k][i]
                trails[i].append((int(x * scale), int(y * scale)))
            col = tuple(int(t) for t in robot_colour(i))
            if len(trails[i]) > 1:
                cv2.polylines(img, [np.array(trails[i], np.int32).reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
            if trails[i]:
                cv2.circle(img, trails[i][-1], 3 * scale, col, -1, cv2.LINE_AA)
        cv2.putText(img, f"step {step}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (200, 30, 30), 2, cv2.LINE_AA)
        _legend(img, n, tuple(int(c) for c in dim[0, 0]) if dim.size else (90, 90, 90))
        frames.append(img)
    out = Path(out)
    if out.suffix.lower() == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in frames]
        ims[0].save(out, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
    else:
        vw = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frames[0].shape[1], frames[0].shape[0]))
        if not vw.isOpened():
            raise RuntimeError(f"{out}: opencv cannot write this video format; use .mp4 or .gif")
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        vw.release()
    return len(frames)
