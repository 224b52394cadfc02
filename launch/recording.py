"""Recording an in-process episode to Rerun, reading recordings back, and rendering videos.

Rerun's command-line tool is always the binary bundled with the installed rerun-sdk
(:data:`RERUN_BIN`), never a ``rerun`` found on PATH (another version, or a Python wrapper that
does not forward signals to the real binary)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import cv2
import numpy as np

from agent.viz import log_robot
from world.images import robot_colour
from world.viz import Recorder, RecorderConfig, WorldViz


def _bundled_rerun() -> Path:
    import rerun_cli

    return Path(rerun_cli.__file__).resolve().parent / ("rerun.exe" if os.name == "nt" else "rerun")


RERUN_BIN = _bundled_rerun()


class EpisodeRecorder:
    """Hooks an Episode: logs step 0 now and every step after (world, channel, every robot)."""

    def __init__(self, cfg: RecorderConfig, episode, settings: dict):
        self.rec = Recorder(cfg, episode.config.n_robots)
        self.rec.close_on_signals()
        w = episode.world
        self.wviz = WorldViz(self.rec, w.gmap.cell_size, w.n_robots)
        self.wviz.static(w.gmap.occupied, settings)
        hook = lambda ep, rec: self.log(ep, rec.channel_events)  # noqa: E731
        if isinstance(episode.on_step, list):
            episode.on_step.append(hook)
        else:
            episode.on_step = hook
        self.log(episode, [])

    def log(self, ep, events: list[dict]) -> None:
        w = ep.world
        self.wviz.step(w.step_count, w.clock_s, w.node_xy[w.nodes], w.alive, w.explored, w.explored_rate, events,
                       ep.channel.counters)
        for r in ep.robots:
            if w.alive[r.robot]:
                log_robot(self.rec, r, w.step_count, w.clock_s)

    def close(self) -> None:
        self.rec.close()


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
