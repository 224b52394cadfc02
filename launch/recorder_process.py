"""The recorder process of an in-process run: ``python -m launch.recorder_process FRAMES RESULTS CONFIG N``.

It runs in a fresh interpreter started by ``launch.recording.EpisodeRecorder`` (not a fork of a
threaded simulation, and not multiprocessing's spawn, which would import the simulation's main
module again): it imports only Rerun and the logging modules, sends the blueprint while the
simulation builds its world, then turns the plain-array frames it reads from the FRAMES pipe into
Rerun rows. Rows go out as columns when :data:`FRAMES_PER_SEND` frames wait, or, when
a viewer watches, whenever it has caught up with the simulation (so the viewer sees each step as it
comes). A send costs the SDK ~0.7 ms an entity whatever it holds: sent a step at a time, a 4-robot
recording costs ~17 ms a step, more than the simulation; in batches, ~2.5 ms. It closes
the file when told, when the simulation is gone (end of its pipe: a killed simulation loses nothing
logged), or on SIGTERM, and reports "ok" or its traceback on the RESULTS pipe.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import json
import os
import signal
import sys
import traceback
from multiprocessing.connection import Connection

from launch import signals
from world.recorder_config import RecorderConfig

FRAMES_PER_SEND = 256  # world and robot frames buffered at most before a send (51 steps of 4 robots; memory bounded)


@contextlib.contextmanager
def _sigterm_allowed():
    """SIGTERM is blocked except while the recorder waits for the next frame: a stop then lands in
    our own code (the handler raises SystemExit in the wait) and never inside Rerun's SDK, where a
    Python exception raised from a callback can be swallowed (the recorder then went on waiting for
    frames that never came), nor in the middle of a send (which takes the whole batch off the buffer:
    a stop there would close the file without the entities not yet sent). A SIGTERM that came while
    it was blocked is delivered as soon as the wait begins."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGTERM])
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGTERM])


def record(frames: Connection, results: Connection, cfg: RecorderConfig, n: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the simulation, which closes us in order
    signals.raise_on(lambda signum: SystemExit(0), signal.SIGTERM)  # terminate: close the file, then go
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGTERM])  # see _sigterm_allowed
    rec = None
    try:
        from agent.viz import log_robot_frame
        from world.viz import Recorder, WorldViz

        # a viewer this process spawns must not inherit a blocked SIGTERM (a signal mask survives exec)
        with _sigterm_allowed() if cfg.spawn else contextlib.nullcontext():
            rec = Recorder(cfg, n, blueprint_now=True)  # (while the simulation builds its world)
        wviz = None
        waiting = 0
        watched = bool(cfg.viewer_url or cfg.spawn)
        while True:
            try:
                with _sigterm_allowed():
                    item = frames.recv()
            except (EOFError, OSError, SystemExit):  # the simulation died (a frame cut short counts as none)
                break
            if item is None:
                break
            if item[0] == "static":  # the episode's map and settings, once, before its first frame
                _, cell_size, occupied, settings = item
                wviz = WorldViz(rec, cell_size, n)
                wviz.static(occupied, settings)
                continue
            world, robots = item
            wviz.step(*world)
            for f in robots:
                log_robot_frame(rec, f)
            waiting += 1 + len(robots)
            if waiting >= FRAMES_PER_SEND or (watched and not frames.poll()):
                rec.send()
                waiting = 0
        rec.close()
        results.send(("ok", ""))
    except BaseException as exc:  # noqa: BLE001 -- reported to the simulation, which fails the run with it
        if rec is not None:
            with contextlib.suppress(BaseException):
                rec.close()
        stopped = isinstance(exc, SystemExit)  # SIGTERM: a clean stop, whatever it interrupted
        with contextlib.suppress(OSError):
            results.send(("ok", "") if stopped else ("error", traceback.format_exc()))


class _WithoutPandas(importlib.abc.MetaPathFinder):
    """pyarrow imports pandas (0.3 s, a third of this process's start-up, which a short recorded run
    waits for) the first time it converts a Python list, only to ask whether it is a DataFrame; the
    recorder never holds one. Without pandas to import, pyarrow takes it as not installed."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError("the recorder process runs without pandas", name=name)
        return None


def main(argv: list[str]) -> None:
    sys.meta_path.insert(0, _WithoutPandas())
    os.nice(10)  # the simulation first: on two shared vCPUs, any busy neighbour slows it
    frames_fd, results_fd, cfg_json, n = argv
    for fd in (int(frames_fd), int(results_fd)):  # ours alone: not a viewer's this process may spawn,
        os.set_inheritable(fd, False)             # which would keep the pipes open after we die
    record(Connection(int(frames_fd), writable=False), Connection(int(results_fd), readable=False),
           RecorderConfig(**json.loads(cfg_json)), int(n))
    # the file is closed and the result sent: skip the interpreter's teardown (Rerun's and pyarrow's
    # threads take ~0.2 s to wind down, which the simulation would wait for)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
