"""MCAP export of a recorded run with standard ROS 2 messages: replay it with ``ros2 bag play``,
open it in Foxglove, read it with any ROS 2 tool, without a ROS install here.

The export reads a bwexplore Rerun recording (``--record run.rrd``: one file for ``sim``, the
merged parts for ``run``) and writes CDR-encoded messages with their ``ros2msg`` definitions
embedded (the dependent types after ``=====...`` / ``MSG: pkg/Type`` lines, as ``ros2 bag record``
writes them; Humble and later layouts: Foxy's Marker lacks the texture/mesh fields),
zstd-compressed in chunks. Topics, all in frame ``map``:

- ``/world/map`` (nav_msgs/msg/OccupancyGrid): the true map, once at t = 0
- ``/robot_I/belief`` (nav_msgs/msg/OccupancyGrid): robot I's belief, when it changes
- ``/robot_I/pose`` (geometry_msgs/msg/PoseStamped): every step (yaw = last direction of travel)
- ``/robot_I/path`` (nav_msgs/msg/Path): the trajectory so far, when the robot moved
- ``/robot_I/graph`` (visualization_msgs/msg/MarkerArray): its informative graph; node spheres
  coloured by utility (namespaces ``nodes``, ``guideposts``, ``current``: fixed ids, so each
  replaces the last), edges as one LINE_LIST (``edges``, when they change)
- ``/channel/links`` (visualization_msgs/msg/MarkerArray): the step's radio links, a DELETEALL then
  LINE_LISTs ``delivered`` (green) and ``dropped`` (red) and a text label per link (size, cause)
- ``/channel/stats`` (bwexplore_msgs/msg/ChannelStats, our own type, embedded): cumulative bytes
  up/down per robot and dropped copies per cause, every step

ROS conventions: a grid's data are row-major int8 from the bottom-left cell (row 0 = the map's
last image row), -1 unknown, 0 free, 100 occupied; ``info.resolution`` is the map's metres per
cell and ``info.origin`` the bottom-left corner at (0, 0): a recorded point (x, y) in cells (x =
column, y = row, y down) is at (x * resolution, (height - y) * resolution) m. Stamps and log
times are simulated time (the ``sim_time`` timeline; a robot process logs on ``step`` only, so its
steps take the world's time).

The run's settings go into an MCAP metadata record ``bwexplore``.
"""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path

import numpy as np

from launch.settings import UsageError

FRAME = "map"
COMPRESSIONS = ("zstd", "lz4", "none")  # chunk compression; zstd: the smallest files
CHUNK_SIZE = 4 * 1024 * 1024  # bigger chunks: successive grids compress against each other
STEP_WINDOW = 128  # steps of robot data (beliefs) read from the recording at a time (bounded memory)


class RecordingError(UsageError):
    """The input is not a bwexplore recording (or lacks what the export needs): a user error."""


# --- message definitions (ros2msg text; field layouts of ROS 2 Humble / Jazzy) ---------------------

_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    "nav_msgs/MapMetaData": ("builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\n"
                             "uint32 height\ngeometry_msgs/Pose origin\n"),
    "nav_msgs/OccupancyGrid": "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v\n",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data\n",
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\n"
        "int32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\n"
        "int32 TRIANGLE_LIST=11\n\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n"
        "geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\n"
        "bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\n"
        "sensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\n"
        "string mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials\n"),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers\n",
    "bwexplore_msgs/ChannelStats": (
        "# Radio channel traffic of a bwexplore run, cumulative since its start.\n"
        "std_msgs/Header header\n"
        "uint32 step\n"
        "uint64[] upload_bytes    # per robot (index = robot id): bytes this robot sent\n"
        "uint64[] download_bytes  # per robot: bytes delivered to this robot\n"
        "string[] drop_causes     # names, in the order of drops\n"
        "uint64[] drops           # copies dropped per cause, all robots together\n"),
}
SEPARATOR = "=" * 80


def _deps(name: str) -> list[str]:
    """Complex field types of ``name``, transitively, first use first (as ros2 bag lists them)."""
    out: list[str] = []

    def visit(n: str) -> None:
        for line in _DEFS[n].splitlines():
            t = line.split("#")[0].split()
            if len(t) >= 2 and "/" in t[0] and "=" not in line:
                dep = t[0].split("[")[0]
                if dep not in out:
                    out.append(dep)
                    visit(dep)

    visit(name)
    return out


def msgdef(name: str) -> str:
    """The full ros2msg text of ``pkg/msg/Type``: its own fields, then each dependency's."""
    short = name.replace("/msg/", "/")
    parts = [_DEFS[short]] + [f"{SEPARATOR}\nMSG: {d}\n{_DEFS[d]}" for d in _deps(short)]
    return "".join(parts)


TOPIC_TYPES = {  # topic pattern -> schema name
    "/world/map": "nav_msgs/msg/OccupancyGrid",
    "/robot_{i}/belief": "nav_msgs/msg/OccupancyGrid",
    "/robot_{i}/pose": "geometry_msgs/msg/PoseStamped",
    "/robot_{i}/path": "nav_msgs/msg/Path",
    "/robot_{i}/graph": "visualization_msgs/msg/MarkerArray",
    "/channel/links": "visualization_msgs/msg/MarkerArray",
    "/channel/stats": "bwexplore_msgs/msg/ChannelStats",
}


# --- CDR encoding ------------------------------------------------------------------------------

class _Cdr:
    """Little-endian plain CDR (what rmw writes and mcap_ros2 decodes), numpy for the big arrays.

    mcap_ros2's generic encoder costs a Python call per number; a graph of a few hundred nodes a
    step made it most of an export's time. These fast encoders write the same bytes (tested)."""

    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")  # encapsulation: CDR_LE

    def align(self, n: int) -> None:
        self.b += b"\0" * (-(len(self.b) - 4) % n)  # the 4-byte header does not count

    def pack(self, fmt: str, *v, size: int) -> None:
        self.align(size)
        self.b += struct.pack("<" + fmt, *v)

    def u8(self, v: int) -> None:
        self.b.append(v)

    def string(self, s: str) -> None:
        d = s.encode()
        self.pack("I", len(d) + 1, size=4)
        self.b += d + b"\0"

    def time(self, t_ns: int) -> None:
        self.pack("iI", int(t_ns // 1_000_000_000), int(t_ns % 1_000_000_000), size=4)

    def header(self, t_ns: int) -> None:
        self.time(t_ns)
        self.string(FRAME)

    def array(self, a: np.ndarray, dtype: str, align: int) -> None:
        """A sequence of fixed-size structs of one primitive type (Point: 3 float64, ColorRGBA: 4 float32)."""
        a = np.ascontiguousarray(a, dtype)
        self.pack("I", len(a), size=4)
        if len(a):
            self.align(align)
            self.b += a.tobytes()

    def pose(self, x: float, y: float, qz: float, qw: float) -> None:
        self.pack("7d", x, y, 0.0, 0.0, 0.0, qz, qw, size=8)


def encode_pose_stamped(c: _Cdr, t_ns: int, pose: tuple) -> None:
    c.header(t_ns)
    c.pose(*pose)


def encode_path(t_ns: int, poses: list[tuple[int, tuple]]) -> bytes:
    """nav_msgs/Path: ``poses`` as (stamp ns, (x, y, qz, qw))."""
    c = _Cdr()
    c.header(t_ns)
    c.pack("I", len(poses), size=4)
    for t, p in poses:
        encode_pose_stamped(c, t, p)
    return bytes(c.b)


def encode_pose(t_ns: int, pose: tuple) -> bytes:
    c = _Cdr()
    encode_pose_stamped(c, t_ns, pose)
    return bytes(c.b)


def encode_grid(t_ns: int, grid: np.ndarray, resolution: float) -> bytes:
    """nav_msgs/OccupancyGrid of int8 ROS values in image rows (row 0 at the top): written bottom
    row first, origin (0, 0) at the bottom-left corner."""
    h, w = grid.shape
    c = _Cdr()
    c.header(t_ns)
    c.time(0)  # map_load_time
    c.pack("fII", resolution, w, h, size=4)
    c.pose(0.0, 0.0, 0.0, 1.0)
    payload = np.ascontiguousarray(grid[::-1], np.int8).tobytes()
    c.pack("I", len(payload), size=4)
    c.b += payload
    return bytes(c.b)


def encode_markers(markers: list[dict]) -> bytes:
    """visualization_msgs/MarkerArray of markers made by :func:`marker` (Humble+ Marker layout)."""
    c = _Cdr()
    c.pack("I", len(markers), size=4)
    for m in markers:
        c.header(m["t"])
        c.string(m["ns"])
        c.pack("iii", m["id"], m["type"], m["action"], size=4)
        c.pose(*m["pose"])
        c.pack("3d", m["scale"], m["scale"], m["scale"], size=8)
        c.pack("4f", *m["color"], size=4)
        c.pack("iI", 0, 0, size=4)  # lifetime: forever
        c.u8(0)  # frame_locked
        c.array(m["points"], "<f8", 8)
        c.array(m["colors"], "<f4", 4)
        c.string("")  # texture_resource
        c.time(0)  # texture: an empty CompressedImage (header, format, data)
        c.string("")
        c.string("")
        c.pack("I", 0, size=4)
        c.pack("I", 0, size=4)  # uv_coordinates
        c.string(m["text"])
        c.string("")  # mesh_resource
        c.string("")  # mesh_file: filename, data
        c.pack("I", 0, size=4)
        c.u8(0)  # mesh_use_embedded_materials
    return bytes(c.b)


def marker(t_ns: int, ns: str, mtype: int, scale: float, points: np.ndarray | None = None,
           colors: np.ndarray | None = None, color=(1.0, 1.0, 1.0, 1.0), action: int = 0, text: str = "",
           at=(0.0, 0.0), mid: int = 0) -> dict:
    """A Marker in frame ``map``: ``points`` (n, 2) metres (z = 0), ``colors`` (n, 4) RGBA in [0, 1]."""
    pts = np.zeros((0, 3)) if points is None else np.column_stack([points, np.zeros(len(points))])
    return {"t": t_ns, "ns": ns, "id": mid, "type": mtype, "action": action, "pose": (at[0], at[1], 0.0, 1.0),
            "scale": float(scale), "color": tuple(color), "points": pts,
            "colors": np.zeros((0, 4)) if colors is None else np.asarray(colors), "text": text}


def marker_as_ros(m: dict) -> dict:
    """The same marker as a plain ROS message dict (for mcap_ros2's encoder: tests compare bytes)."""
    t = {"sec": m["t"] // 1_000_000_000, "nanosec": m["t"] % 1_000_000_000}
    x, y, qz, qw = m["pose"]
    return {"header": {"stamp": t, "frame_id": FRAME}, "ns": m["ns"], "id": m["id"], "type": m["type"],
            "action": m["action"],
            "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": qz, "w": qw}},
            "scale": {"x": m["scale"], "y": m["scale"], "z": m["scale"]},
            "color": dict(zip("rgba", m["color"])), "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
            "points": [dict(zip("xyz", map(float, p))) for p in m["points"]],
            "colors": [dict(zip("rgba", map(float, q))) for q in m["colors"]], "text": m["text"]}


# --- the writer ---------------------------------------------------------------------------------

class _Ros2Mcap:
    """Schemas and channels registered on first use."""

    def __init__(self, path: Path, compression: str = "zstd"):
        from mcap.writer import CompressionType, Writer
        from mcap.well_known import MessageEncoding, SchemaEncoding

        self._f = open(path, "wb")
        self.w = Writer(self._f, chunk_size=CHUNK_SIZE, compression=CompressionType[compression.upper()])
        self.w.start(profile="ros2", library="bwexplore ros2_export (mcap-python)")
        self._schema_enc, self._msg_enc = SchemaEncoding.ROS2, MessageEncoding.CDR
        self.schemas: dict[str, int] = {}
        self.encoders: dict[str, object] = {}
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def _channel(self, topic: str, schema: str) -> None:
        if topic not in self.channels:
            if schema not in self.schemas:
                text = msgdef(schema)
                self.schemas[schema] = self.w.register_schema(schema, self._schema_enc, text.encode())
            self.channels[topic] = self.w.register_channel(topic, self._msg_enc, self.schemas[schema])
            self.counts[topic] = 0

    def raw(self, topic: str, schema: str, t_ns: int, data: bytes) -> None:
        """Write a CDR message already encoded."""
        self._channel(topic, schema)
        self.w.add_message(self.channels[topic], log_time=t_ns, data=data, publish_time=t_ns,
                           sequence=self.counts[topic])
        self.counts[topic] += 1

    def write(self, topic: str, schema: str, t_ns: int, msg: dict) -> None:
        """Write a message dict with mcap_ros2's generic encoder (small messages)."""
        if schema not in self.encoders:
            from mcap_ros2._dynamic import serialize_dynamic  # the encoder of mcap_ros2's own Writer

            self.encoders[schema] = serialize_dynamic(schema, msgdef(schema))[schema]
        self.raw(topic, schema, t_ns, bytes(self.encoders[schema](msg)))

    def finish(self, metadata: dict[str, str]) -> None:
        self.w.add_metadata("bwexplore", metadata)
        self.w.finish()
        self._f.close()

    def abort(self) -> None:
        self._f.close()
        Path(self._f.name).unlink(missing_ok=True)


def _rgba(packed: int) -> tuple:
    return tuple(((packed >> s) & 0xFF) / 255 for s in (24, 16, 8, 0))


# one byte a cell in the recording (world.viz.grid_image) -> ROS occupancy value
_LUT = np.full(256, -1, np.int8)
_LUT[[235, 245]] = 0  # free (true map, belief)
_LUT[40] = 100  # wall
# 140: unknown (belief) -> -1


def grid_values(img: np.ndarray) -> np.ndarray:
    """A recorded grid image (world/map or robots/I/belief) as ROS int8 values, image row order."""
    return _LUT[img]


# --- reading the recording ----------------------------------------------------------------------

def _check_file(rrd: Path) -> None:
    if not rrd.is_file():
        raise RecordingError(f"{rrd}: no such recording")
    with open(rrd, "rb") as f:
        magic = f.read(4)
    if magic[:3] != b"RRF":
        raise RecordingError(f"{rrd}: not a Rerun recording (.rrd); record a run with --record FILE.rrd")


def _col(table, name: str):
    return table.column(name).combine_chunks() if name in table.column_names else None


def _points(cell) -> np.ndarray:
    """A list<fixed_size_list<float>[2]> cell -> (n, 2) array."""
    return np.asarray(cell.values.flatten().to_numpy(zero_copy_only=False), np.float64).reshape(-1, 2)


def _image(buf_cell, fmt_cell) -> np.ndarray:
    fmt = fmt_cell.values[0].as_py()
    data = buf_cell.values[0].values.to_numpy(zero_copy_only=False)
    return np.asarray(data, np.uint8).reshape(fmt["height"], fmt["width"], -1)[:, :, 0]


def _settings(text: str) -> dict[str, str]:
    return dict(re.findall(r"^- \*\*(.+?)\*\*: `(.*)`$", text, flags=re.MULTILINE))


class _Frame:
    """Recorded map cells (x = column, y = row, y down) -> ROS map metres (y up)."""

    def __init__(self, height: int, cs: float):
        self.h, self.cs = height, cs

    def xy(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, np.float64).reshape(-1, 2)
        return np.stack([p[:, 0] * self.cs, (self.h - p[:, 1]) * self.cs], 1)


def _colours(packed) -> np.ndarray:
    """Rerun colours (0xRRGGBBAA) -> (n, 4) RGBA in [0, 1]."""
    u = np.asarray(packed, np.uint32)
    return np.stack([(u >> s) & 0xFF for s in (24, 16, 8, 0)], 1).astype(np.float32) / 255


LINE_LIST, SPHERE_LIST, TEXT = 5, 7, 9
DELETEALL = 3
_LINK = re.compile(r"^(\d+)->(\d+) (\d+) B (\S+)$")
_NODE_NS = (("nodes", 0.0), ("guideposts", 1.25), ("current", 2.0))  # by the recorded radius (cells)
T_GRID, T_POSE, T_PATH, T_MARKERS, T_STATS = (
    "nav_msgs/msg/OccupancyGrid", "geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Path",
    "visualization_msgs/msg/MarkerArray", "bwexplore_msgs/msg/ChannelStats")


def export_mcap(rrd: Path, out: Path, *, compression: str = "zstd", cell_size_m: float | None = None) -> dict:
    """Convert a bwexplore recording into an MCAP file of ROS 2 messages (topics: module docstring).

    ``compression``: of the MCAP chunks, one of :data:`COMPRESSIONS`. ``cell_size_m`` is only
    needed for a recording made before the map's resolution was logged.
    Returns stats: ``topics`` (messages per topic), ``messages``, ``bytes`` and ``rrd_bytes``
    (file sizes), ``steps`` (decision steps), ``robots``, ``bytes_per_step``, ``rrd_bytes_per_step``.
    Raises :class:`RecordingError` (a ValueError) with a one-line message for a file that is not a
    bwexplore recording."""
    rrd, out = Path(rrd), Path(out)
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    _check_file(rrd)
    import rerun as rr
    from datafusion import col, lit

    with rr.server.Server(datasets={"run": [str(rrd)]}) as srv:
        ds = rr.catalog.CatalogClient(srv.url()).get_dataset("run")
        static = ds.filter_contents(["/**"]).reader(index=None).to_arrow_table()
        need = ["/world/map:Image:buffer", "/world/map:Image:format"]
        if static.num_rows == 0 or any(c not in static.column_names for c in need):
            raise RecordingError(f"{rrd}: not a bwexplore recording (no world/map); record a run with --record")
        map_img = _image(_col(static, need[0])[0], _col(static, need[1])[0])
        cs_col = _col(static, "/world/map:cell_size_m")
        cs = float(cs_col[0].values[0].as_py()) if cs_col is not None else cell_size_m
        if cs is None:
            raise RecordingError(f"{rrd}: the recording does not hold the map's resolution (recorded by an older "
                                 "bwexplore); record it again or give the cell size in metres")
        raw = _col(static, "/settings:settings_json")
        if raw is not None and raw[0].is_valid:  # the run's settings as logged (JSON), else the older bullet list
            settings = {k: str(v) for k, v in json.loads(raw[0].values[0].as_py()).items()}
        else:
            text = _col(static, "/settings:TextDocument:text")
            settings = _settings(text[0].values[0].as_py() if text is not None and text[0].is_valid else "")
        names = _col(static, "/channel/drops:SeriesLines:names")
        if names is not None and names[0].is_valid:
            causes = [str(c) for c in names[0].values.to_pylist()]
        else:  # the plot's names missing: the counters' own order
            from comms.link import DROP_CAUSES

            causes = list(DROP_CAUSES)

        world = ds.filter_contents(["/world/robots", "/channel/links", "/channel/bytes", "/channel/drops"]) \
            .reader(index="step").to_arrow_table()
        if world.num_rows == 0 or "/world/robots:Points2D:positions" not in world.column_names:
            raise RecordingError(f"{rrd}: not a bwexplore recording (no world/robots poses)")
        wc = {name: _col(world, name) for name in world.column_names}
        steps = np.asarray(world.column("step").to_numpy(zero_copy_only=False), np.int64)
        pos = wc["/world/robots:Points2D:positions"]
        if "sim_time" not in world.column_names:
            raise RecordingError(f"{rrd}: not a bwexplore recording (no sim_time timeline)")
        sim = world.column("sim_time").cast("int64").to_pylist()
        known = sorted((int(s), int(t)) for s, t, p in zip(steps, sim, pos) if p.is_valid and t is not None)
        if not known:
            raise RecordingError(f"{rrd}: not a bwexplore recording (no sim_time timeline)")
        ks, kt = np.array([s for s, _ in known]), [t for _, t in known]

        def t_of(step: int) -> int:  # a step the world did not stamp takes the last stamped time before it
            return kt[max(int(np.searchsorted(ks, step, side="right")) - 1, 0)]

        n = max(len(p.values) for p in pos if p.is_valid)
        frame = _Frame(map_img.shape[0], cs)
        mc = _Ros2Mcap(out, compression)
        try:
            mc.raw("/world/map", T_GRID, 0, encode_grid(0, grid_values(map_img), cs))
            robots = [_RobotState() for _ in range(n)]
            row_of = {int(s): k for k, s in enumerate(steps)}
            first, last = int(steps.min()), int(steps.max())
            for lo in range(first, last + 1, STEP_WINDOW):  # robots' rows (beliefs) a window at a time
                hi = lo + STEP_WINDOW
                entities = [f"/robots/{i}/belief" for i in range(n)] + [f"/robots/{i}/graph/**" for i in range(n)]
                rt = ds.filter_contents(entities) \
                    .reader(index="step").filter((col("step") >= lit(lo)) & (col("step") < lit(hi))).to_arrow_table()
                r_row = {int(s): k for k, s in enumerate(rt.column("step").to_pylist())} if rt.num_rows else {}
                rc = {name: _col(rt, name) for name in rt.column_names}
                for step in range(lo, min(hi, last + 1)):
                    t = t_of(step)
                    k = row_of.get(step)
                    if k is not None and pos[k].is_valid:
                        _world_step(mc, frame, step, t, k, wc, robots, causes)
                    j = r_row.get(step)
                    if j is not None:
                        for i in range(n):
                            _robot_step(mc, frame, i, t, j, rc, robots[i])
            topics = dict(sorted(mc.counts.items()))
            mc.finish({"source": rrd.name, "cell_size_m": repr(cs), "robots": str(n), "steps": str(last),
                       **{f"setting.{k}": v for k, v in settings.items()}})
        except BaseException:
            mc.abort()  # no half-written file left behind
            raise
    size, rsize = out.stat().st_size, rrd.stat().st_size
    return {"path": str(out), "topics": topics, "messages": sum(topics.values()), "bytes": size,
            "rrd_bytes": rsize, "steps": last, "robots": n, "bytes_per_step": round(size / max(last, 1), 1),
            "rrd_bytes_per_step": round(rsize / max(last, 1), 1)}


class _RobotState:
    def __init__(self):
        self.xy: np.ndarray | None = None
        self.yaw = 0.0
        self.path: list[tuple[int, tuple]] = []
        self.grid: bytes | None = None
        self.nodes: bytes | None = None


def _cell(cols: dict, name: str, k: int):
    c = cols.get(name)
    return c[k] if c is not None and c[k].is_valid else None


def _world_step(mc: _Ros2Mcap, frame: _Frame, step: int, t: int, k: int, wc: dict, robots: list[_RobotState],
                causes: list[str]) -> None:
    cs = frame.cs
    for i, q in enumerate(frame.xy(_points(wc["/world/robots:Points2D:positions"][k]))):
        r = robots[i]
        moved = r.xy is None or not np.allclose(q, r.xy)
        if r.xy is not None and moved:
            r.yaw = math.atan2(q[1] - r.xy[1], q[0] - r.xy[0])
        pose = (float(q[0]), float(q[1]), math.sin(r.yaw / 2), math.cos(r.yaw / 2))
        mc.raw(f"/robot_{i}/pose", T_POSE, t, encode_pose(t, pose))
        if moved:  # the path grows by the places the robot reached
            r.xy = q
            r.path.append((t, pose))
            mc.raw(f"/robot_{i}/path", T_PATH, t, encode_path(t, r.path))
    # the step's radio links (the recording holds each pair's latest event, or nothing)
    markers = [marker(t, "", 0, 1.0, action=DELETEALL)]
    segs: dict[str, list] = {"delivered": [], "dropped": []}
    strips = _cell(wc, "/channel/links:LineStrips2D:strips", k)
    if strips is not None:
        labels = _cell(wc, "/channel/links:LineStrips2D:labels", k)
        texts = labels.values.to_pylist() if labels is not None else []
        for m, strip in enumerate(strips.values.to_pylist()):
            a, b = frame.xy(np.asarray(strip[:2]))
            hit = _LINK.match(texts[m]) if m < len(texts) else None
            segs["delivered" if hit is None or hit.group(4) == "delivered" else "dropped"] += [a, b]
            if hit:
                markers.append(marker(t, "labels", TEXT, 3 * cs, text=texts[m], mid=m, at=(a + b) / 2,
                                      color=(0.87, 0.87, 0.87, 1.0)))
    for ns, colour in (("delivered", (0.24, 0.78, 0.24, 1.0)), ("dropped", (0.9, 0.16, 0.16, 1.0))):
        if segs[ns]:
            markers.append(marker(t, ns, LINE_LIST, 0.8 * cs, np.array(segs[ns]), color=colour))
    mc.raw("/channel/links", T_MARKERS, t, encode_markers(markers))
    up_down = _cell(wc, "/channel/bytes:Scalars:scalars", k)
    if up_down is not None:
        v = [int(round(x)) for x in up_down.values.to_pylist()]
        drops = _cell(wc, "/channel/drops:Scalars:scalars", k)
        d = [int(round(x)) for x in drops.values.to_pylist()] if drops is not None else []
        mc.write("/channel/stats", T_STATS, t,
                 {"header": {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}, "frame_id": FRAME},
                  "step": step, "upload_bytes": v[0::2], "download_bytes": v[1::2],
                  "drop_causes": causes[:len(d)], "drops": d})


def _robot_step(mc: _Ros2Mcap, frame: _Frame, i: int, t: int, j: int, rc: dict, r: _RobotState) -> None:
    base, cs = f"/robots/{i}", frame.cs
    buf = _cell(rc, f"{base}/belief:Image:buffer", j)
    if buf is not None:
        grid = grid_values(_image(buf, rc[f"{base}/belief:Image:format"][j]))
        key = grid.tobytes()
        if key != r.grid:  # a grid is written only when it changes
            r.grid = key
            mc.raw(f"/robot_{i}/belief", T_GRID, t, encode_grid(t, grid, cs))
    markers = []
    nodes = _cell(rc, f"{base}/graph/nodes:Points2D:positions", j)
    if nodes is not None:  # logged every step; written when positions, utilities or sizes changed
        xy = frame.xy(_points(nodes))
        col = _cell(rc, f"{base}/graph/nodes:Points2D:colors", j)
        rgba = _colours(col.values.to_numpy(zero_copy_only=False) if col is not None else [0xFFFFFFFF])
        rgba = np.resize(rgba, (len(xy), 4))
        rad = _cell(rc, f"{base}/graph/nodes:Points2D:radii", j)
        radii = np.asarray(rad.values.to_numpy(zero_copy_only=False) if rad is not None else [0.9], float)
        radii = np.resize(radii, len(xy))
        key = xy.tobytes() + rgba.tobytes() + radii.tobytes()
        unchanged, r.nodes = key == r.nodes, key
        for m, (ns, lim) in enumerate(_NODE_NS):  # fixed namespaces and ids: each replaces the last
            upper = _NODE_NS[m + 1][1] if m + 1 < len(_NODE_NS) else math.inf
            sel = (radii >= lim) & (radii < upper)
            size = 2 * float(radii[sel].max() if sel.any() else max(lim, 0.9)) * cs
            if not unchanged:
                markers.append(marker(t, ns, SPHERE_LIST, size, xy[sel], rgba[sel]))
    strips = _cell(rc, f"{base}/graph/edges:LineStrips2D:strips", j)
    if strips is not None:  # logged when the graph changed
        flat = strips.values.flatten().flatten().to_numpy(zero_copy_only=False)
        ecol = _cell(rc, f"{base}/graph/edges:LineStrips2D:colors", j)
        colour = _colours(ecol.values.to_numpy(zero_copy_only=False))[0] if ecol is not None and len(ecol.values) \
            else (0.47, 0.63, 1.0, 1.0)
        markers.append(marker(t, "edges", LINE_LIST, 0.3 * cs, frame.xy(flat), color=tuple(map(float, colour))))
    if markers:
        mc.raw(f"/robot_{i}/graph", T_MARKERS, t, encode_markers(markers))
