"""Rerun logging of the world side: true map, explored area, robot poses and trajectories, radio
links, byte counters, the run's settings; and the blueprint (panel layout) a viewer opens with.
Entity paths: ``world/...``, ``channel/...``, ``settings``; timelines ``step`` (sequence) and
``sim_time`` (simulated seconds).

Coordinates are map cells (x = column, y = row) so points sit on the map images' pixels.
A run without --record/--viewer never creates a :class:`Recorder`, so it does no Rerun work.

What the layout shows (:func:`blueprint`), for a person to read at a glance:
- world: the true map with the unexplored part dimmed (``world/explored`` is a mask over it),
  robots as large discs in their palette colours (``world.images``; panel titles name them),
  each robot's goal as a hollow square of its colour (``robots/I/goal``, logged by the robot),
  radio links as thin lines (green delivered, red dropped); a link's size and cause are its
  label, hidden by default: hover a link, or switch "show labels" on in the selection panel;
- one belief panel per robot, titled with the robot and its colour ("robot 0 (blue)");
- upload bytes and download bytes (one panel each, one line per robot in its colour),
  explored rate, and drops stacked by cause (the top line is the total; "no drops yet" while none);
- the settings as a short table.

Entities read by other tools keep their layout: ``world/map`` (one byte a cell, wall 40, free
235), ``channel/bytes`` (upload, download per robot, interleaved), ``channel/drops`` (one count
per cause), ``channel/links`` labels ``"S->T BYTES B OUTCOME"``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from world.images import COLOURS, robot_colour, robot_colour_name
from world.recorder_config import RecorderConfig  # noqa: F401  (where callers look for it)

if TYPE_CHECKING:
    import pyarrow as pa

APP_ID = "bwexplore"
DEAD = (90, 90, 90)
DELIVERED, DROPPED = (40, 170, 60), (225, 30, 30)
UNEXPLORED = (10, 12, 24, 165)  # RGBA laid over the true map where no robot has looked yet
CAUSE_COLOURS = {"loss": (225, 30, 30), "range": (245, 130, 48), "queue": (145, 30, 180), "burst": (0, 130, 200),
                 "size": (170, 110, 40), "malformed": (128, 128, 128), "receiver_lost": (40, 40, 40)}
# draw order in the world view, bottom to top
Z_MAP, Z_MASK, Z_TRAIL, Z_LINK, Z_GOAL, Z_ROBOT = 0.0, 1.0, 20.0, 30.0, 35.0, 40.0
ROBOT_RADIUS = rr.Radius.ui_points(10.0)  # screen size: robots stay large however far one zooms out


def belief_title(i: int) -> str:
    return f"robot {i} ({robot_colour_name(i)})"  # its belief map; short enough for a small panel


WORLD_TITLE = "world (dimmed: unexplored)"
PLOT_TITLES = ("upload bytes", "download bytes", "explored rate", "drops by cause")  # drops: stacked
SETTINGS_TITLE = "settings"


def panel_titles(n: int) -> list[str]:
    """Every panel's title in :func:`blueprint` (tests look for them in the viewer)."""
    return [WORLD_TITLE, *(belief_title(i) for i in range(n)), *PLOT_TITLES, SETTINGS_TITLE]


def blueprint(n: int) -> rrb.Blueprint:
    legend = rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=True)
    # a line per robot, in its colour; past four robots a legend would cover the plot (the belief
    # panels' titles name the colours, and hovering a line names it)
    robots_legend = rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=n <= 4)
    world = rrb.Spatial2DView(origin="/", name=WORLD_TITLE,
                              contents=["world/**", "channel/links/**", *(f"robots/{i}/goal" for i in range(n))])
    beliefs = rrb.Grid(*(rrb.Spatial2DView(origin=f"robots/{i}", name=belief_title(i)) for i in range(n)),
                       grid_columns=2 if n <= 4 else (3 if n <= 9 else 4))
    upload, download, explored, drops = PLOT_TITLES
    plots = rrb.Grid(
        rrb.TimeSeriesView(origin="channel/bytes/upload", name=upload, plot_legend=robots_legend),
        rrb.TimeSeriesView(origin="channel/bytes/download", name=download, plot_legend=robots_legend),
        rrb.TimeSeriesView(origin="world/explored_rate", name=explored, plot_legend=rrb.PlotLegend(visible=False),
                           axis_y=rrb.ScalarAxis(range=(0.0, 1.0))),
        # the per-cause stack lives under channel/drops/; channel/drops itself holds the raw counts
        rrb.TimeSeriesView(origin="channel/drops", contents=["$origin/**", "- $origin"], name=drops, plot_legend=legend),
        grid_columns=2,
    )
    settings = rrb.TextDocumentView(origin="settings", name=SETTINGS_TITLE)
    return rrb.Blueprint(
        rrb.Horizontal(
            world,
            settings,  # a narrow column: the square map leaves that width free on a wide screen
            rrb.Vertical(beliefs, plots, row_shares=[5, 6]),
            column_shares=[9, 4, 8],
        ),
        collapse_panels=True,
    )




RERUN_ENV = "RERUN"  # Rerun's documented switch: RERUN=off disables every recording stream of the process


def explicit_over_environment() -> None:
    """An explicit --record / --viewer beats RERUN=off in the environment (which would otherwise make
    the stream a silent no-op and the blueprint fail): the variable is dropped for this process, and
    one line says so."""
    import os
    import sys

    if os.environ.get(RERUN_ENV, "").strip().lower() in ("0", "off", "false", "no"):
        del os.environ[RERUN_ENV]
        print(f"note: {RERUN_ENV}={'off'} in the environment ignored: a recording or viewer was asked for explicitly",
              file=sys.stderr)


class _Rows:
    """The rows of one entity since the last send, kept as arrays: sent as one column per field
    (``send_columns``), so an entity costs one SDK call per send instead of one per step. Rerun's
    Python converters and ``log`` cost ~0.3 ms a call, most of a step's recording."""

    def __init__(self, archetype, fields: tuple[str, ...]):
        self.archetype = archetype
        self.steps: list[int] = []
        self.times: list[float | None] = []
        self.lengths: list[int] = []
        self.values: dict[str, list] = {f: [] for f in fields}  # per field, each row's values

    def add(self, step: int, sim_time_s: float | None, fields: dict) -> None:
        if fields.keys() != self.values.keys():
            raise ValueError(f"a row of {self.archetype.__name__} with fields {sorted(fields)}, "
                             f"the entity's first row had {sorted(self.values)}")
        if self.times and (sim_time_s is None) != (self.times[0] is None):
            raise ValueError(f"{self.archetype.__name__}: rows with and without sim_time in one batch")
        row = {f: [v] if isinstance(v, (float, int, str, bytes, np.generic)) else v for f, v in fields.items()}
        n = len(next(iter(row.values()))) if row else 0  # a plain value is one instance
        for f, v in row.items():  # all checked before any is kept: a rejected row leaves no trace
            if len(v) != n:
                raise ValueError(f"{self.archetype.__name__}.{f}: {len(v)} values in a row of {n}")
        for f, v in row.items():
            self.values[f].append(v)
        self.steps.append(step)
        self.times.append(sim_time_s)
        self.lengths.append(n)

    def send(self, rec: rr.RecordingStream, path: str) -> None:
        import pyarrow as pa

        cols = {}
        for f, vs in self.values.items():
            if isinstance(vs[0], Strips):
                cols[f] = Strips.join(vs)
            elif isinstance(vs[0], pa.Array):
                cols[f] = pa.concat_arrays(vs)
            elif isinstance(vs[0], np.ndarray):
                cols[f] = np.concatenate(vs)
            else:
                cols[f] = [x for v in vs for x in v]
        indexes = [rr.TimeColumn("step", sequence=self.steps)]
        if self.times[0] is not None:  # all or none (add)
            indexes.append(rr.TimeColumn("sim_time", duration=self.times))
        rec.send_columns(path, indexes=indexes, columns=self.archetype.columns(**cols).partition(self.lengths))


class Recorder:
    """One process's Rerun stream; several processes share one recording id.

    Per-step data go in as rows (:meth:`row`), buffered per entity and sent as columns by
    :meth:`send` (which a caller calls once a step when it streams, or when it has caught up when
    it records behind a simulation); the rare and static parts go straight to :meth:`log`."""

    def __init__(self, cfg: RecorderConfig, n_robots: int, send_blueprint: bool = True, blueprint_now: bool = False):
        """``send_blueprint``: this process sends the layout (one process of a distributed run
        does); ``blueprint_now``: send it at once even to a file (a recorder process that is idle
        while the simulation starts), else a file gets it when it closes."""
        explicit_over_environment()
        self.rec = rr.RecordingStream(APP_ID, recording_id=cfg.recording_id)
        sinks = []
        url = cfg.viewer_url
        if cfg.spawn:
            rr.spawn(port=9876, connect=False)  # a local viewer process; we stream to it below
            url = url or "rerun+http://127.0.0.1:9876/proxy"
        if url:
            sinks.append(rr.GrpcSink(url))
        if cfg.path:
            sinks.append(rr.FileSink(cfg.path))
        self.rec.set_sinks(*sinks)
        # A viewer needs the layout first; a file only needs it somewhere, so a file-only recording
        # may send it when it closes (building it costs a fresh process ~0.4 s: off a critical start)
        now = send_blueprint and (url or blueprint_now)
        self._deferred_blueprint = n_robots if (send_blueprint and not now) else None
        if now:
            self._send_blueprint(n_robots)
        self._time: tuple[int, float | None] = (0, None)
        self._rows: dict[str, _Rows] = {}
        self._constant: set[str] = set()
        self.closed = False

    def _send_blueprint(self, n_robots: int) -> None:
        # active, not only default: in a distributed run the robots' rows can reach a viewer
        # before the world's blueprint, and a viewer keeps the layout it made up for them
        self.rec.send_blueprint(blueprint(n_robots), make_active=True, make_default=True)

    def at(self, step: int, sim_time_s: float | None = None) -> None:
        self._time = (int(step), None if sim_time_s is None else float(sim_time_s))
        self.rec.set_time("step", sequence=int(step))
        if sim_time_s is not None:
            self.rec.set_time("sim_time", duration=float(sim_time_s))

    def log(self, path: str, *args, **kwargs) -> None:
        self.rec.log(path, *args, **kwargs)

    def row(self, path: str, archetype, constant=None, **fields) -> None:
        """One row of ``path`` at the current step (:meth:`at`): ``fields`` of ``archetype`` as
        arrays, all of one length (the row's instances; a plain value is one). ``constant``, the
        entity's unchanging components (a function returning an archetype instance: built only
        once), is logged static with its first row."""
        rows = self._rows.get(path)
        if rows is None:
            rows = self._rows[path] = _Rows(archetype, tuple(fields))
        if constant is not None and path not in self._constant:
            self._constant.add(path)
            self.rec.log(path, constant(), static=True)
        rows.add(*self._time, fields)

    def send(self) -> None:
        """Send the buffered rows, one column per entity and field."""
        rows, self._rows = self._rows, {}
        for path, r in rows.items():
            r.send(self.rec, path)

    def flush(self) -> None:
        """Send the rows and push everything to the sinks now, so a process killed later loses
        nothing logged so far."""
        self.send()
        self.rec.flush()

    def close(self) -> None:
        """Send the rows, flush and write the footer: a recording closed here always verifies."""
        if not self.closed:
            self.closed = True
            try:
                self.send()
            finally:  # whatever a send raised, the file gets what the SDK holds and its footer
                if self._deferred_blueprint is not None:
                    self._send_blueprint(self._deferred_blueprint)
                self.rec.flush()
                self.rec.disconnect()


@dataclass(frozen=True)
class Strips:
    """Line strips as NumPy: ``points`` (P, 2), all strips' points in order, and ``lengths``, the
    points per strip. A row value (its length: the number of strips); the rows of a send are joined
    and turned into one Arrow array (:func:`strips_arrow`)."""

    points: np.ndarray
    lengths: np.ndarray

    def __len__(self) -> int:
        return len(self.lengths)

    @staticmethod
    def join(parts: list["Strips"]) -> "pa.ListArray":
        return strips_arrow(np.concatenate([p.points for p in parts]), np.concatenate([p.lengths for p in parts]))


def strips_arrow(points: np.ndarray, lengths: np.ndarray) -> "pa.ListArray":
    """Line strips as one Arrow list array of Rerun's component type, built with NumPy (Rerun's own
    converter walks the strips in Python: a graph's few hundred edges cost more than the rest of a
    robot's frame); an array of the component's type is taken as is."""
    import pyarrow as pa

    dtype = rr.components.LineStrip2DBatch._ARROW_DATATYPE
    pts = np.ascontiguousarray(points, np.float32).reshape(-1)
    offsets = np.zeros(len(lengths) + 1, np.int32)
    np.cumsum(np.asarray(lengths, np.int32), out=offsets[1:])
    inner = pa.FixedSizeListArray.from_arrays(pa.array(pts, pa.float32()), type=dtype.value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=dtype)


def strips(points: np.ndarray, lengths: np.ndarray | list[int]) -> Strips:
    return Strips(np.asarray(points).reshape(-1, 2), np.asarray(lengths, np.int32))  # float32 once, when joined


def segments(a: np.ndarray, b: np.ndarray) -> Strips:
    """Two-point strips a[k] -> b[k] (graph edges)."""
    return strips(np.stack([a, b], 1).reshape(-1, 2), np.full(len(a), 2, np.int32))


def grid_image(grid: np.ndarray) -> np.ndarray:
    """int8 belief (-1/0/1) or bool occupancy -> one-channel image: wall 40, unknown 140, free 245
    (true map: free 235).

    One byte a cell (not three) keeps logging a belief per robot per step cheap."""
    if grid.dtype == bool:
        return np.where(grid, np.uint8(40), np.uint8(235))
    lut = np.array([140, 245, 40], np.uint8)  # indexed by belief value -1, 0, 1
    return lut[grid.astype(np.int64) + 1]


def image_format(img: np.ndarray, color_model: str | None = None) -> rr.components.ImageFormat:
    """The format of a one-byte-a-pixel image (logged once, static: rows then carry only pixels)."""
    return rr.components.ImageFormat(width=img.shape[1], height=img.shape[0], color_model=color_model,
                                     channel_datatype="U8")


def gray(img: np.ndarray, draw_order: float | None = None) -> rr.Image:
    return rr.Image(img, color_model="L", draw_order=draw_order)


# settings keys -> (short column name, value formatter); other keys are shown as they are
def _ms(v) -> str:
    return f"{v * 1e3:g} ms"


def _rate(v) -> str:
    for div, unit in ((1e6, "Mbps"), (1e3, "kbps")):
        if v >= div:
            return f"{v / div:g} {unit}"
    return f"{v:g} bps"


_SETTING_FORMATS = {"max_steps": ("max steps", None), "bandwidth_bps": ("bandwidth", _rate), "burst_bytes": ("burst", "{:g} B"),
                    "latency_s": ("latency", _ms), "jitter_s": ("jitter", _ms), "range_m": ("range", "{:g} m"),
                    "max_message_bytes": ("max message", "{:g} B"), "gilbert": ("gilbert", None)}
_UNSET = {"bandwidth_bps": "unlimited", "range_m": "unlimited", "max_message_bytes": "none", "queue": "unbounded",
          "gilbert": "off"}


def settings_table(settings: dict) -> str:
    """The run's settings as a short two-column markdown table (setting | value), units in the values."""
    rows = ["| setting | value |", "|---|---|"]
    for k, v in settings.items():
        name, f = _SETTING_FORMATS.get(k, (k.replace("_", " "), None))
        if v is None:
            text = _UNSET.get(k, "-")
        elif isinstance(v, (list, tuple)):
            text = ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)
        elif callable(f):
            text = f(v)
        elif isinstance(f, str):
            text = f.format(v)
        else:
            text = f"{v:g}" if isinstance(v, float) else str(v)
        rows.append(f"| {name} | `{text.replace('|', '/')}` |")
    return "\n".join(rows)


class WorldViz:
    def __init__(self, rec: Recorder, cell_size: float, n: int):
        self.rec, self.cs, self.n = rec, cell_size, n
        self.trails: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._named = False
        self._explored_cells = -1
        self._causes_seen: set[str] = set()
        self._any_drop = False

    def static(self, occupied: np.ndarray, settings: dict) -> None:
        self.rec.log("world/map", gray(grid_image(occupied), Z_MAP), static=True)
        # the map's resolution (m/cell): lets exports (MCAP, launch/ros2_export.py) place cells in metres
        self.rec.log("world/map", rr.AnyValues(cell_size_m=float(self.cs)), static=True)
        self.rec.log("world/explored", rr.AnnotationContext([rr.AnnotationInfo(0, "explored", (0, 0, 0, 0)),
                                                             rr.AnnotationInfo(1, "unexplored", UNEXPLORED)]), static=True)
        self.rec.log("settings", rr.TextDocument(settings_table(settings), media_type="text/markdown"), static=True)
        # the same settings, machine-readable (exports read this, not the table's formatted text)
        self.rec.log("settings", rr.AnyValues(settings_json=json.dumps(settings, default=str)), static=True)
        cols = [robot_colour(i) for i in range(self.n)]
        for d in ("upload", "download"):
            self.rec.log(f"channel/bytes/{d}", rr.SeriesLines(names=[f"r{i}" for i in range(self.n)], colors=cols,
                                                               widths=2.0), static=True)
        self.rec.log("world/explored_rate", rr.SeriesLines(names="explored", colors=(60, 60, 60), widths=2.0), static=True)
        self.rec.log("channel/drops/none", rr.SeriesLines(names="no drops yet", colors=(150, 150, 150), widths=2.0), static=True)

    def step(self, step: int, sim_time_s: float, xy: np.ndarray, alive: np.ndarray, explored: np.ndarray,
             explored_rate: float, events: list[dict], counters: list) -> None:
        """One step: a row per entity (sent as columns by the recorder's ``send``); what never
        changes (sizes, labels, draw order) is logged static with the first row."""
        r = self.rec
        r.at(step, sim_time_s)
        pts = np.asarray(xy, np.float64) / self.cs
        cols = np.array([COLOURS[i % len(COLOURS)] if alive[i] else DEAD for i in range(self.n)], np.uint8)
        for i in range(self.n):
            self.trails[i].append(pts[i])
        r.row("world/robots", rr.Points2D, positions=pts, colors=cols,  # colours name them; hover for the label
              constant=lambda: rr.Points2D.from_fields(radii=ROBOT_RADIUS, labels=[f"robot {i}" for i in range(self.n)],
                                               show_labels=False, draw_order=Z_ROBOT))
        r.row("world/trajectories", rr.LineStrips2D, colors=cols,
              strips=strips(np.concatenate([np.asarray(t) for t in self.trails]), [len(t) for t in self.trails]),
              constant=lambda: rr.LineStrips2D.from_fields(radii=rr.Radius.ui_points(1.5), draw_order=Z_TRAIL))
        n_explored = int(explored.sum())
        if n_explored != self._explored_cells:  # the viewer shows the latest image; skip repeats
            self._explored_cells = n_explored
            mask = (~explored).astype(np.uint8)
            r.row("world/explored", rr.SegmentationImage, buffer=mask.tobytes(),
                  constant=lambda: rr.SegmentationImage.from_fields(format=image_format(mask), opacity=1.0, draw_order=Z_MASK))
        r.row("world/explored_rate", rr.Scalars, scalars=float(explored_rate))
        latest: dict[tuple[int, int], dict] = {}
        for e in events:
            if e.get("to") is not None:
                latest[(e["from"], e["to"])] = e
        keys = sorted(latest)  # none: an empty row (no links drawn at this step)
        src, dst = [s for s, _ in keys], [t for _, t in keys]
        r.row("channel/links", rr.LineStrips2D, strips=segments(pts[src].reshape(-1, 2), pts[dst].reshape(-1, 2)),
              colors=np.array([DELIVERED if latest[k]["outcome"] == "delivered" else DROPPED for k in keys], np.uint8)
              .reshape(-1, 3),
              labels=[f"{s}->{t} {latest[(s, t)]['bytes']} B {latest[(s, t)]['outcome']}" for s, t in keys],
              constant=lambda: rr.LineStrips2D.from_fields(radii=rr.Radius.ui_points(1.2), draw_order=Z_LINK, show_labels=False))
        up = np.array([c.upload_bytes for c in counters], np.float64)
        down = np.array([c.download_bytes for c in counters], np.float64)
        r.row("channel/bytes", rr.Scalars, scalars=np.stack([up, down], 1).reshape(-1))
        r.row("channel/bytes/upload", rr.Scalars, scalars=up)
        r.row("channel/bytes/download", rr.Scalars, scalars=down)
        causes = list(counters[0].dropped) if counters else []
        totals = [sum(c.dropped[k] for c in counters) for k in causes]
        r.row("channel/drops", rr.Scalars, scalars=np.array(totals, np.float64))
        self._log_drop_stack(causes, totals)
        if not self._named:
            self._named = True
            r.log("channel/bytes", rr.SeriesLines(names=[f"robot {i} {d}" for i in range(self.n)
                                                          for d in ("upload", "download")]), static=True)
            r.log("channel/drops", rr.SeriesLines(names=causes), static=True)

    def _log_drop_stack(self, causes: list[str], totals: list[int]) -> None:
        """Drops stacked by cause (a line per cause that has occurred, at the running sum of the
        causes before it and its own: the top line is the total); a "no drops yet" line at 0 while none."""
        r = self.rec
        if not any(totals) and not self._any_drop:
            r.row("channel/drops/none", rr.Scalars, scalars=0.0)
            return
        if not self._any_drop:
            self._any_drop = True
            r.log("channel/drops/none", rr.Clear(recursive=False))
        stacked = 0
        for cause, v in zip(causes, totals):
            stacked += v
            if v == 0 and cause not in self._causes_seen:
                continue
            if cause not in self._causes_seen:
                self._causes_seen.add(cause)
                r.log(f"channel/drops/{cause}", rr.SeriesLines(names=cause, colors=CAUSE_COLOURS.get(cause, (0, 0, 0)),
                                                               widths=2.0, interpolation_mode="StepAfter"), static=True)
            r.row(f"channel/drops/{cause}", rr.Scalars, scalars=float(stacked))
