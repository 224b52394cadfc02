"""Between ROS 2 messages and bwexplore's grids and poses (imports rclpy's message packages).

Frames: a ROS map frame has x right and y up; an OccupancyGrid's row 0 is at ``info.origin`` (the
bottom). bwexplore's grids have row 0 at the top and robots' positions (``node_xy``) in metres
with x = column and y = row from the top-left corner; :class:`PlanningFrame` converts.
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import OccupancyGrid
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from world.geometry import FREE, OCCUPIED, UNKNOWN

OCCUPIED_AT = 65  # map_server's default occupied_thresh 0.65, as a percentage
FREE_BELOW = 25  # free_thresh 0.25 (values in between are unknown, as map_server's trinary mode reads them)


@dataclass(frozen=True)
class PlanningFrame:
    """A planning grid placed in the map frame: ``shape`` cells of ``cell_size`` m whose lower-left
    corner is ``origin_xy``."""

    origin_xy: tuple[float, float]
    shape: tuple[int, int]
    cell_size: float

    @classmethod
    def covering(cls, x0: float, y0: float, x1: float, y1: float, cell_size: float) -> "PlanningFrame":
        # 1e-4 of a cell: an OccupancyGrid's resolution is float32 (0.4 reads 0.4000000059604645), so
        # 87 of its cells measure 87.0000013 planning cells, which must stay 87
        return cls((x0, y0), (int(math.ceil((y1 - y0) / cell_size - 1e-4)), int(math.ceil((x1 - x0) / cell_size - 1e-4))),
                   cell_size)

    @classmethod
    def of_grid(cls, msg: OccupancyGrid, cell_size: float) -> "PlanningFrame":
        i = msg.info
        x0, y0 = i.origin.position.x, i.origin.position.y
        return cls.covering(x0, y0, x0 + i.width * i.resolution, y0 + i.height * i.resolution, cell_size)

    def xy_to_cell(self, x: float, y: float) -> tuple[int, int]:
        c = int(math.floor((x - self.origin_xy[0]) / self.cell_size))
        r = self.shape[0] - 1 - int(math.floor((y - self.origin_xy[1]) / self.cell_size))
        return r, c

    def to_map(self, internal_xy) -> tuple[float, float]:
        """bwexplore's (x = column, y = row) metres -> map-frame metres."""
        x, y = float(internal_xy[0]), float(internal_xy[1])
        return self.origin_xy[0] + x, self.origin_xy[1] + self.shape[0] * self.cell_size - y

    def to_internal(self, x: float, y: float) -> tuple[float, float]:
        return x - self.origin_xy[0], self.origin_xy[1] + self.shape[0] * self.cell_size - y


def stamp_of(seconds: float) -> Time:
    sec = int(math.floor(seconds))
    return Time(sec=sec, nanosec=int((seconds - sec) * 1e9))


def occupancy_grid(grid: np.ndarray, frame: PlanningFrame, frame_id: str, seconds: float) -> OccupancyGrid:
    """A belief (-1 unknown, 0 free, 1 occupied; row 0 at the top) as a nav_msgs/OccupancyGrid."""
    msg = OccupancyGrid()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp_of(seconds)
    h, w = grid.shape
    msg.info.resolution = float(frame.cell_size)
    msg.info.width, msg.info.height = int(w), int(h)
    msg.info.origin.position.x, msg.info.origin.position.y = float(frame.origin_xy[0]), float(frame.origin_xy[1])
    msg.info.origin.orientation.w = 1.0
    values = np.where(grid == OCCUPIED, 100, np.where(grid == FREE, 0, -1)).astype(np.int8)[::-1]
    msg.data = array.array("b", values.tobytes())
    return msg


def grid_values(msg: OccupancyGrid) -> np.ndarray:
    """The message's cells as an (height, width) int8 array, row 0 at ``info.origin`` (the bottom)."""
    return np.frombuffer(bytes(memoryview(msg.data).cast("B")), np.int8).reshape(msg.info.height, msg.info.width)


def resample(msg: OccupancyGrid, frame: PlanningFrame) -> np.ndarray:
    """An OccupancyGrid of any resolution and origin as a belief on ``frame``: a planning cell with
    an occupied pixel is a wall; else free when at least half its pixels are free; else unknown.
    (A SLAM map coarser than the planning cells is sampled at the cells' centres.) The origin's yaw
    is not applied (a rotated map frame is rare; it would need its own frame)."""
    i = msg.info
    res, ox, oy = float(i.resolution), i.origin.position.x, i.origin.position.y
    data = grid_values(msg)
    H, W = frame.shape
    cs = frame.cell_size
    out = np.full((H, W), UNKNOWN, np.int8)
    if data.size == 0:
        return out
    occ = data >= OCCUPIED_AT
    free = (data >= 0) & (data < FREE_BELOW)
    if res >= cs * 0.999:  # sample: each planning cell reads the pixel under its centre
        r = np.arange(H)
        c = np.arange(W)
        ys = frame.origin_xy[1] + (H - r - 0.5) * cs
        xs = frame.origin_xy[0] + (c + 0.5) * cs
        pr = np.floor((ys - oy) / res).astype(np.int64)
        pc = np.floor((xs - ox) / res).astype(np.int64)
        okr, okc = (pr >= 0) & (pr < i.height), (pc >= 0) & (pc < i.width)
        sub_occ = occ[np.ix_(pr.clip(0, i.height - 1), pc.clip(0, i.width - 1))]
        sub_free = free[np.ix_(pr.clip(0, i.height - 1), pc.clip(0, i.width - 1))]
        inside = okr[:, None] & okc[None, :]
        out[inside & sub_free] = FREE
        out[inside & sub_occ] = OCCUPIED
        return out
    pr, pc = np.divmod(np.arange(data.size), i.width)  # every pixel (its row counted from the bottom)
    ys = oy + (pr + 0.5) * res
    xs = ox + (pc + 0.5) * res
    rows = H - 1 - np.floor((ys - frame.origin_xy[1]) / cs).astype(np.int64)
    cols = np.floor((xs - frame.origin_xy[0]) / cs).astype(np.int64)
    ok = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    flat = rows[ok] * W + cols[ok]
    n_all = np.bincount(flat, minlength=H * W)
    n_occ = np.bincount(flat, weights=occ[pr[ok], pc[ok]], minlength=H * W)
    n_free = np.bincount(flat, weights=free[pr[ok], pc[ok]], minlength=H * W)
    out_flat = out.reshape(-1)
    out_flat[(n_all > 0) & (2 * n_free >= n_all)] = FREE
    out_flat[n_occ > 0] = OCCUPIED
    return out


def pose_stamped(x: float, y: float, frame_id: str, seconds: float, yaw: float = 0.0) -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp_of(seconds)
    msg.pose.position.x, msg.pose.position.y = float(x), float(y)
    msg.pose.orientation.z, msg.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    return msg


def stamp_seconds(msg) -> float:
    """A message's header stamp in seconds; an unstamped one (0) is ``inf``: of unknown time, it
    counts as new (a SLAM node that does not stamp its maps is not waited for)."""
    t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return t if t > 0 else math.inf


def pose_xy(msg) -> tuple[float, float]:
    """(x, y) of a PoseStamped, a PoseWithCovarianceStamped or an Odometry."""
    pose = msg.pose
    if hasattr(pose, "pose"):  # PoseWithCovariance (AMCL, Odometry)
        pose = pose.pose
    return float(pose.position.x), float(pose.position.y)


def _colour(rgb: tuple[float, float, float], a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def marker(ns: str, mid: int, mtype: int, points, frame_id: str, seconds: float, scale: float,
           rgb: tuple[float, float, float], z: float = 0.0) -> Marker:
    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = stamp_of(seconds)
    m.ns, m.id, m.type, m.action = ns, mid, mtype, Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = float(scale)
    m.color = _colour(rgb)
    m.points = [Point(x=float(x), y=float(y), z=z) for x, y in points]
    return m


def markers(items: list[Marker]) -> MarkerArray:
    out = MarkerArray()
    out.markers = items
    return out
