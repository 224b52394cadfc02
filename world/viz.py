"""Rerun logging of the world side: true map, explored area, robot poses and trajectories, radio
links, byte counters, the run's settings. Entity paths: ``world/...``, ``channel/...``,
``settings``; timelines ``step`` (sequence) and ``sim_time`` (simulated seconds).

Coordinates are map cells (x = column, y = row) so points sit on the map images' pixels.
A run without --record/--viewer never creates a :class:`Recorder`, so it does no Rerun work.
"""

from __future__ import annotations

import signal
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

APP_ID = "bwexplore"
COLOURS = np.array([(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240),
                    (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40), (128, 0, 0),
                    (170, 255, 195), (128, 128, 0), (255, 215, 180), (0, 0, 128)], np.uint8)


def robot_colour(i: int) -> np.ndarray:
    return COLOURS[i % len(COLOURS)]


def blueprint(n: int) -> rrb.Blueprint:
    robots = [rrb.Spatial2DView(origin=f"robots/{i}", name=f"robot {i} belief") for i in range(n)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/", contents=["world/**", "channel/links/**"], name="world"),
            rrb.Vertical(
                rrb.Grid(*robots),
                rrb.Horizontal(rrb.TimeSeriesView(origin="channel/bytes", name="bytes"),
                               rrb.TimeSeriesView(origin="world/explored_rate", name="explored rate"),
                               rrb.TimeSeriesView(origin="channel/drops", name="drops")),
                rrb.TextDocumentView(origin="settings", name="settings"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


@dataclass
class RecorderConfig:
    path: str | None = None  # write an .rrd here
    viewer_url: str | None = None  # stream to a viewer at this gRPC url
    spawn: bool = False  # spawn a local viewer
    recording_id: str = "bwexplore"


class Recorder:
    """One process's Rerun stream; several processes share one recording id."""

    def __init__(self, cfg: RecorderConfig, n_robots: int, send_blueprint: bool = True):
        self.rec = rr.RecordingStream(APP_ID, recording_id=cfg.recording_id)
        bp = blueprint(n_robots) if send_blueprint else None
        sinks = []
        url = cfg.viewer_url
        if cfg.spawn:
            rr.spawn(port=9876, connect=False)  # a local viewer process; we stream to it below
            url = url or "rerun+http://127.0.0.1:9876/proxy"
        if url:
            sinks.append(rr.GrpcSink(url))
        if cfg.path:
            sinks.append(rr.FileSink(cfg.path))
        self.rec.set_sinks(*sinks, default_blueprint=bp)
        self.closed = False

    def at(self, step: int, sim_time_s: float | None = None) -> None:
        self.rec.set_time("step", sequence=int(step))
        if sim_time_s is not None:
            self.rec.set_time("sim_time", duration=float(sim_time_s))

    def log(self, path: str, *args, **kwargs) -> None:
        self.rec.log(path, *args, **kwargs)

    def flush(self) -> None:
        """Push buffered rows to the sinks now, so a process killed later loses nothing logged so far."""
        self.rec.flush()

    def close(self) -> None:
        """Flush and write the footer: a recording closed here always verifies."""
        if not self.closed:
            self.closed = True
            self.rec.flush()
            self.rec.disconnect()

    def close_on_signals(self) -> None:
        """SIGTERM / SIGINT close the recording before the process exits."""
        def handler(signum, frame):
            self.close()
            raise SystemExit(128 + signum)

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)


def grid_image(grid: np.ndarray) -> np.ndarray:
    """int8 belief (-1/0/1) or bool occupancy -> one-channel image: wall 40, unknown 140, free 245.

    One byte a cell (not three) keeps logging a belief per robot per step cheap."""
    if grid.dtype == bool:
        return np.where(grid, np.uint8(40), np.uint8(235))
    lut = np.array([140, 245, 40], np.uint8)  # indexed by belief value -1, 0, 1
    return lut[grid.astype(np.int64) + 1]


def gray(img: np.ndarray) -> rr.Image:
    return rr.Image(img, color_model="L")


class WorldViz:
    def __init__(self, rec: Recorder, cell_size: float, n: int):
        self.rec, self.cs, self.n = rec, cell_size, n
        self.trails: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._named = False
        self._explored_cells = -1

    def static(self, occupied: np.ndarray, settings: dict) -> None:
        self.rec.log("world/map", gray(grid_image(occupied)), static=True)
        text = "\n".join(f"- **{k}**: `{v}`" for k, v in settings.items())
        self.rec.log("settings", rr.TextDocument(f"# run settings\n{text}", media_type="text/markdown"), static=True)

    def step(self, step: int, sim_time_s: float, xy: np.ndarray, alive: np.ndarray, explored: np.ndarray,
             explored_rate: float, events: list[dict], counters: list) -> None:
        """One step in a handful of log calls (batched entities keep logging cheap)."""
        r = self.rec
        r.at(step, sim_time_s)
        pts = xy / self.cs
        cols = np.array([robot_colour(i) if alive[i] else (90, 90, 90) for i in range(self.n)], np.uint8)
        for i in range(self.n):
            self.trails[i].append(pts[i])
        r.log("world/robots", rr.Points2D(pts, colors=cols, radii=3.0, labels=[f"robot {i}" for i in range(self.n)],
                                          class_ids=np.arange(self.n)))
        r.log("world/trajectories", rr.LineStrips2D([np.asarray(t) for t in self.trails], colors=cols, radii=0.6))
        n_explored = int(explored.sum())
        if n_explored != self._explored_cells:  # the viewer shows the latest image; skip repeats
            self._explored_cells = n_explored
            r.log("world/explored", rr.Image(np.where(explored, np.uint8(120), np.uint8(0)), color_model="L",
                                             opacity=0.35, draw_order=1.0))
        r.log("world/explored_rate", rr.Scalars(float(explored_rate)))
        latest: dict[tuple[int, int], dict] = {}
        for e in events:
            if e.get("to") is not None:
                latest[(e["from"], e["to"])] = e
        if latest:
            keys = sorted(latest)
            ok = [latest[k]["outcome"] == "delivered" for k in keys]
            r.log("channel/links", rr.LineStrips2D([[pts[s], pts[t]] for s, t in keys],
                                                   colors=[(60, 200, 60) if g else (230, 40, 40) for g in ok], radii=0.4,
                                                   labels=[f"{s}->{t} {latest[(s, t)]['bytes']} B {latest[(s, t)]['outcome']}"
                                                           for s, t in keys]))
        else:
            r.log("channel/links", rr.Clear(recursive=False))
        r.log("channel/bytes", rr.Scalars([float(v) for c in counters for v in (c.upload_bytes, c.download_bytes)]))
        causes = list(counters[0].dropped) if counters else []
        r.log("channel/drops", rr.Scalars([float(sum(c.dropped[k] for c in counters)) for k in causes]))
        if not self._named:
            self._named = True
            r.log("channel/bytes", rr.SeriesLines(names=[f"robot {i} {d}" for i in range(self.n)
                                                          for d in ("upload", "download")]), static=True)
            r.log("channel/drops", rr.SeriesLines(names=causes), static=True)
