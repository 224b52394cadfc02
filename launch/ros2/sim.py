"""`bwexplore ros2 sim`: the bwexplore world as a ROS 2 simulator for N robots.

Per robot it publishes what a SLAM node and a localiser would: the map its own scans built
(nav_msgs/OccupancyGrid, transient local), its pose (PoseStamped) and odometry; it moves the robot
towards its latest ``goal_pose`` along a collision-free path at a set speed in continuous time
(robots arrive at different times), scanning as it goes. It hosts the team's Zenoh router and
radio channel (the link model of ``run``, on the simulated clock; authenticated unless
``--insecure``). On ``/world/...``: the true map, the explored union, the robots, the status. The
episode ends as ``sim`` does (theta of the explorable area) or when the simulated time is up,
every node is lost, or every live node has nothing left; the summary names why.
"""

from __future__ import annotations

import json
import math
import queue
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from agent.belief import Belief
from comms import zenoh_io as Z
from comms.link import Channel, LinkConfig
from comms.schema import MessageError, decode_message, encode_inbox
from comms.security import secure_router
from launch.ros2.settings import SimSettings
from world.core import seeds_for
from world.geometry import segment_free
from world.maps import GridMap
from world.world import World, WorldConfig

STARTUP_TIMEOUT_S = 120.0
NOTHING_LEFT_HOLD_S = 3.0  # wall seconds every live node must report nothing left before the episode ends


@dataclass
class SimRobot:
    xy: np.ndarray  # internal metres (x = column, y = row from the top-left)
    belief: Belief
    path: list = field(default_factory=list)  # waypoints (internal metres) still ahead
    distance_m: float = 0.0
    since_scan_m: float = 0.0
    goals: int = 0
    alive: bool = True
    joined: bool = False
    dirty: bool = True  # its map changed since it was last published
    arrived: bool = False  # it reached the end of its path in the last tick or sync (its map goes out, changed or not)
    goals_in: int = 0  # goal_pose messages its node sent
    msgs_in: int = 0  # team messages its node sent (on its outbox key)
    inboxes: int = 0  # inboxes the channel put to it
    map_stamp: float = 0.0  # header stamp (s) of the latest map published for it
    pose_stamp: float = 0.0  # header stamp (s) of the latest pose published for it
    status: dict = field(default_factory=dict)


def bfs_path(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Shortest 8-connected path over free cells (no corner cutting), start and goal included."""
    h, w = free.shape
    if not (0 <= goal[0] < h and 0 <= goal[1] < w and free[goal]):
        return None
    prev = np.full(h * w, -1, np.int64)
    s, g = start[0] * w + start[1], goal[0] * w + goal[1]
    prev[s] = s
    dq = deque([s])
    steps = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]
    while dq:
        k = dq.popleft()
        if k == g:
            break
        r, c = divmod(k, w)
        for dr, dc in steps:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and free[rr, cc] and prev[rr * w + cc] < 0:
                if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                    continue
                prev[rr * w + cc] = k
                dq.append(rr * w + cc)
    if prev[g] < 0:
        return None
    out = [g]
    while out[-1] != s:
        out.append(int(prev[out[-1]]))
    return [divmod(k, w) for k in reversed(out)]


class RosSim:
    def __init__(self, gmap: GridMap, n: int, world_cfg: WorldConfig, link: LinkConfig, seed: int, sim: SimSettings,
                 listen: list[str], users: Path | None, lease_s: float = 3.0, log=print):
        self.gmap, self.n, self.sim, self.log = gmap, n, sim, log
        self.lease_s = lease_s
        self.world = World(gmap, n, world_cfg, seed)
        self.channel = Channel(n, link, seed=seeds_for(seed, n).channel)
        self.listen, self.users = listen, users
        self.free = ~gmap.occupied
        self.cs = gmap.cell_size
        self.robots = [SimRobot(self.world.node_xy[self.world.nodes[i]].astype(float).copy(), Belief.empty(gmap.shape))
                       for i in range(n)]
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.t_sim = 0.0
        self.nothing_left_since: float | None = None
        self.hold_timeouts = 0  # lockstep syncs let go after decision_wait_s with a node still alive and silent
        self.syncs = 0
        self.pending: list = []  # (robot, message bytes) come since the last sync, in the order they came
        self.graph_bytes = self.graph_message()  # announced every second to nodes coming up or back
        self.settings_doc = {"map": gmap.name, "robots": n, "seed": seed, "threshold": world_cfg.threshold,
                             **link.describe(), "speed_mps": sim.speed_mps, "time_scale": sim.time_scale,
                             "clock": sim.clock}

    # ---------------------------------------------------------------- world
    def cell_of(self, xy) -> tuple[int, int]:
        h, w = self.gmap.shape
        return (int(np.clip(xy[1] // self.cs, 0, h - 1)), int(np.clip(xy[0] // self.cs, 0, w - 1)))

    def scan(self, i: int) -> None:
        r = self.robots[i]
        if r.belief.apply(self.world.sense_cell(self.cell_of(r.xy))) is not None:
            r.dirty = True
        r.since_scan_m = 0.0

    def set_goal(self, i: int, internal_xy: tuple[float, float]) -> None:
        """A path from where robot i is to the free cell at (or nearest to) the goal."""
        r = self.robots[i]
        start, goal = self.cell_of(r.xy), self.cell_of(internal_xy)
        if not self.free[goal]:
            h, w = self.free.shape
            r0, c0 = goal
            win = 5  # 2 m at 0.4 m cells
            best = None
            for rr in range(max(0, r0 - win), min(h, r0 + win + 1)):
                for cc in range(max(0, c0 - win), min(w, c0 + win + 1)):
                    if self.free[rr, cc]:
                        d = (rr - r0) ** 2 + (cc - c0) ** 2
                        if best is None or d < best[0]:
                            best = (d, (rr, cc))
            if best is None:
                self.log(f"ros2 sim: robot {i}'s goal {internal_xy} is not free space; ignored")
                return
            goal = best[1]
        target = np.array([(goal[1] + 0.5) * self.cs, (goal[0] + 0.5) * self.cs])
        if self.free[goal] and abs(target[0] - internal_xy[0]) < self.cs and abs(target[1] - internal_xy[1]) < self.cs:
            target = np.array(internal_xy, float)  # the goal itself, when it lies in that free cell
        grid = self.world.grid
        if segment_free(grid, start[0], start[1], goal[0], goal[1]):
            r.path = [target]
        else:
            cells = bfs_path(self.free, start, goal)
            if cells is None:
                self.log(f"ros2 sim: robot {i} has no path to its goal; holding")
                r.path = []
                return
            r.path = [np.array([(c + 0.5) * self.cs, (rr + 0.5) * self.cs]) for rr, c in cells[1:-1]] + [target]
        r.goals += 1

    def move(self, dt: float) -> None:
        for i, r in enumerate(self.robots):
            if not r.alive or not r.path:
                continue
            budget = self.sim.speed_mps * dt
            moved_from = r.distance_m
            # a leg of no length is done at once, even in a tick of no time (a lockstep sync ends at arrivals)
            while r.path and (budget > 1e-9 or float(np.hypot(*(r.path[0] - r.xy))) <= 1e-9):
                d = r.path[0] - r.xy
                L = float(np.hypot(*d))
                # never past the next scan point: scans fall every scan_every_m along the path, however
                # coarse this tick was (a loaded machine gives longer ticks, not other scans)
                step = min(L, budget, max(self.sim.scan_every_m - r.since_scan_m, 1e-6))
                if L > 1e-9:
                    r.xy = r.xy + d * (step / L)
                r.distance_m += step
                r.since_scan_m += step
                budget -= step
                if step >= L - 1e-9:
                    r.xy = r.path.pop(0).astype(float)
                if r.since_scan_m >= self.sim.scan_every_m:
                    self.scan(i)
            if not r.path:
                self.scan(i)  # on arrival
                r.arrived = r.arrived or r.distance_m > moved_from  # a goal where it stood is no arrival

    def path_times_s(self) -> list[float]:
        """Simulated seconds each moving robot has left to the end of its path."""
        return [sum(float(np.hypot(*(b - a))) for a, b in zip([r.xy, *r.path[:-1]], r.path)) / self.sim.speed_mps
                for r in self.robots if r.alive and r.path]

    def until_next_arrival_s(self) -> float:
        """Simulated seconds until the first moving robot reaches the end of its path (inf if none)."""
        return min(self.path_times_s(), default=float("inf"))

    def sync_dt(self) -> float:
        """Simulated seconds to the next sync. ``lockstep``: a publish period, or less, so a robot's
        arrival is a sync of its own (it decides there, at its own time, as on a real robot).
        ``steps``: until the last moving robot has arrived (a publish period when none moves), so
        every robot decides at once, on its map from its goal, as `run`'s steps do."""
        if self.sim.clock == "steps":
            return max(self.path_times_s(), default=self.sim.publish_period_s)
        return min(self.sim.publish_period_s, self.until_next_arrival_s())

    def graph_message(self) -> bytes:
        """The world's waypoint graph, as `run`'s world gives it in a robot's first scan: where the
        nodes stand on this map (``world.placement``: behind doors, along corridors), on the planning
        grid the maps are published on. ``["graph", [H, W], cell_size, spacing_m, cells int32 (n, 2),
        [x0, y0]]`` (the grid's lower-left corner in the map frame); a node plans on it when its
        planning grid is that grid."""
        lat = self.world.lattice
        return msgpack.packb(["graph", list(lat.shape), float(lat.cell_size), float(lat.spacing_m),
                              np.ascontiguousarray(lat.node_cells(), "<i4").tobytes(),
                              [float(v) for v in self.gmap.origin_xy]])

    def tick_message(self, k: int) -> bytes:
        """Sync ``k`` for every node: the simulated time, and per robot what it must have before it
        acts: the stamps of its latest map and pose, and how many inboxes the channel put to it."""
        return msgpack.packb(["tick", k, self.t_sim, [[r.map_stamp, r.pose_stamp, r.inboxes] for r in self.robots]])

    def unanswered(self, k: int) -> list[int]:
        """Live robots whose node has not yet acted on sync ``k``: its status names an earlier sync,
        or the goals and team messages it says it sent by then have not all come (they travel on
        other topics and keys than the status, so they can come after it)."""
        out = []
        for i, r in enumerate(self.robots):
            st = r.status
            if r.alive and not (st.get("sync", 0) >= k and r.goals_in >= st.get("goals", 0) and r.msgs_in >= st.get("sent", 0)):
                out.append(i)
        return out

    def answered(self, k: int, since: float, wall_now: float) -> bool:
        """Whether sync ``k`` may end: every live node has acted on it. A node that is killed is let
        go when its liveliness lapses (``_drain_liveliness``); a live one silent past
        ``decision_wait_s`` wall seconds is let go too, and counted, so the clock never hangs."""
        late = self.unanswered(k)
        if not late:
            return True
        if wall_now - since < self.sim.decision_wait_s:
            return False
        self.hold_timeouts += 1
        self.log(f"ros2 sim: robots {late} did not act on sync {k} within {self.sim.decision_wait_s:g} wall s "
                 f"(t = {self.t_sim:.1f} s); the clock runs on")
        return True

    def done_reason(self, wall_now: float) -> str | None:
        if self.world.success:
            return "theta"
        if not any(r.alive for r in self.robots):
            return "all_lost"
        if self.t_sim >= self.sim.max_time_s:
            return "max_time"
        live = [r for r in self.robots if r.alive]
        if live and all(r.status.get("state") == "nothing_left" and not r.path for r in live):
            if self.sim.clock != "realtime":
                return "nothing_left"  # the statuses are the nodes' answers to this sync: no wall wait
            if self.nothing_left_since is None:
                self.nothing_left_since = wall_now
            elif wall_now - self.nothing_left_since >= NOTHING_LEFT_HOLD_S:
                return "nothing_left"
        else:
            self.nothing_left_since = None
        return None

    # ---------------------------------------------------------------- serving
    def serve(self, summary_path: Path | None = None) -> dict:
        from launch.ros2 import require_rclpy

        rclpy = require_rclpy()
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import OccupancyGrid, Odometry
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String
        from visualization_msgs.msg import Marker

        from launch.ros2 import msgs as M

        frame = M.PlanningFrame(self.gmap.origin_xy, self.gmap.shape, self.cs)
        rclpy.init()
        node = rclpy.create_node("bwexplore_sim")
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        map_pubs = [node.create_publisher(OccupancyGrid, f"/robot{i}/map", latched) for i in range(self.n)]
        pose_pubs = [node.create_publisher(PoseStamped, f"/robot{i}/pose", 10) for i in range(self.n)]
        odom_pubs = [node.create_publisher(Odometry, f"/robot{i}/odom", 10) for i in range(self.n)]
        world_map = node.create_publisher(OccupancyGrid, "/world/map", latched)
        explored_pub = node.create_publisher(OccupancyGrid, "/world/explored", latched)
        robots_pub = node.create_publisher(__import__("visualization_msgs.msg", fromlist=["MarkerArray"]).MarkerArray,
                                           "/world/robots", 1)
        status_pub = node.create_publisher(String, "/world/status", latched)

        def on_goal(i: int, msg) -> None:
            r = self.robots[i]
            if r.alive:
                self.set_goal(i, frame.to_internal(*M.pose_xy(msg)))
                r.goals_in += 1

        def on_status(i: int, msg) -> None:
            try:
                self.robots[i].status = json.loads(msg.data)
            except ValueError:
                pass

        goal_subs = []
        for i in range(self.n):
            goal_subs.append(node.create_subscription(PoseStamped, f"/robot{i}/goal_pose", lambda m, i=i: on_goal(i, m), 10))
            node.create_subscription(String, f"/robot{i}/exploration/status", lambda m, i=i: on_status(i, m), latched)

        def publish_pose(i: int, now: float) -> None:
            x, y = frame.to_map(self.robots[i].xy)
            ps = M.pose_stamped(x, y, "map", now)
            od = Odometry()
            od.header = ps.header
            od.child_frame_id = f"robot{i}/base_link"
            od.pose.pose = ps.pose
            last_pose[i] = (ps, od)
            pose_pubs[i].publish(ps)
            odom_pubs[i].publish(od)
            self.robots[i].pose_stamp = M.stamp_seconds(ps)

        last_pose: dict = {}

        def publish_again() -> None:
            """The last poses once more (a sync re-announced for a node that came back: it missed them)."""
            for i, (ps, od) in last_pose.items():
                pose_pubs[i].publish(ps)
                odom_pubs[i].publish(od)

        def matched(i: int) -> bool:
            """Robot i's node is up on ROS too: it hears its pose (or odometry) and its goals reach us."""
            return (pose_pubs[i].get_subscription_count() + odom_pubs[i].get_subscription_count() > 0
                    and goal_subs[i].get_publisher_count() > 0)

        def publish_map(i: int, now: float) -> None:
            r = self.robots[i]
            grid = M.occupancy_grid(r.belief.grid, frame, "map", now)
            map_pubs[i].publish(grid)
            r.map_stamp = M.stamp_seconds(grid)
            r.dirty = r.arrived = False

        def publish_world(now: float) -> None:
            union = np.where(self.world.explored, 0, -1).astype(np.int8)
            explored_pub.publish(M.occupancy_grid(union, frame, "map", now))
            pts = [frame.to_map(r.xy) for r in self.robots if r.alive]
            robots_pub.publish(M.markers([M.marker("robots", 0, Marker.SPHERE_LIST, pts, "map", now, 1.0, (0.1, 0.8, 0.2))]))

        world_due = [0.0]

        def publish(maps: bool) -> None:
            """Robots that just arrived: their maps (changed or not), before their poses and stamped
            as them, so a node decides on the view from its goal; with ``maps``, every changed map.
            The world's topics (no node reads them) at most every --publish-period of wall time."""
            stamp = time.time()
            for i, r in enumerate(self.robots):
                if r.arrived or (maps and r.dirty):
                    publish_map(i, stamp)
            for i in range(self.n):
                publish_pose(i, stamp)
            now = time.perf_counter()
            if maps and now >= world_due[0]:
                publish_world(stamp)
                world_due[0] = now + self.sim.publish_period_s

        conf = Z.make_config("router", listen=self.listen, lease_ms=int(self.lease_s * 1000))
        if self.users is not None:
            secure_router(conf, self.n, self.users)
        wall0 = time.perf_counter()
        reason = None
        with Z.open_session(conf) as s:
            out_sub = s.declare_subscriber(f"{Z.PREFIX}/robot/*/outbox",
                                           lambda smp: self.events.put(("msg", str(smp.key_expr), smp.payload.to_bytes())))
            live_sub = s.liveliness().declare_subscriber(
                f"{Z.PREFIX}/alive/robot/*", lambda smp: self.events.put(("alive", str(smp.key_expr),
                                                                          smp.kind == zenoh.SampleKind.PUT)), history=True)
            world_map.publish(M.occupancy_grid(self.gmap.grid.astype(np.int8), frame, "map", time.time()))
            for i in range(self.n):
                self.scan(i)
            publish(maps=True)
            status_pub.publish(String(data=json.dumps({"state": "waiting", "robots": self.n})))
            self.log(f"ros2 sim: {self.gmap.name}, {self.n} robots; waiting for their explore nodes "
                     f"(Zenoh {', '.join(self.listen)})")
            try:
                self._wait_for_nodes(node, rclpy, STARTUP_TIMEOUT_S, matched,
                                     every_second=lambda: s.put(Z.KEY_CONTROL, self.graph_bytes))
                self.log(f"ros2 sim: {self.n} robots up; exploring ({self.sim.clock} clock)")
                if self.sim.clock != "realtime":
                    reason = self._lockstep(node, rclpy, s, publish, publish_again)
                else:
                    reason = self._realtime(node, rclpy, s, publish)
            except KeyboardInterrupt:
                reason = "interrupted"
            finally:
                s.put(Z.KEY_CONTROL, msgpack.packb(["done", 0]))
                self._wait_for_nodes_to_leave(5.0)  # the nodes leave on it; closing at once could lose it
                summary = self.summary(reason, time.perf_counter() - wall0)
                status_pub.publish(String(data=json.dumps({"state": "done", **summary})))
                out_sub.undeclare()
                live_sub.undeclare()
                if summary_path is not None:
                    summary_path.write_text(json.dumps(summary, indent=2))
        node.destroy_node()
        rclpy.try_shutdown()
        return summary

    def _lockstep(self, node, rclpy, s, publish, publish_again) -> str:
        """``--clock lockstep`` (and ``steps``): the clock runs in syncs. Each sync advances simulated
        time (``sync_dt``), moves and scans, delivers what the link let through by
        then, publishes the maps and poses, and announces itself with what each node must have; it
        ends when every live node has acted on it (its status names the sync, and its goals and team
        messages have come), and the messages sent in it enter the link then, in robot order. So
        the nodes decide on the same inputs at the same simulated times however loaded the machine
        is, and an episode is the same for the same seed. Never faster than --time-scale."""
        start = time.perf_counter()
        k = 0
        while True:
            k += 1
            dt = 0.0 if k == 1 else self.sync_dt()
            self.t_sim += dt
            self.move(dt)
            self.channel.set_positions({i: tuple(r.xy) for i, r in enumerate(self.robots)})
            self._deliver(s)
            if self.sim.clock == "steps":  # every robot is at its step's end: each map goes out, stamped as its pose
                for r in self.robots:
                    r.arrived = r.alive
            publish(maps=True)
            s.put(Z.KEY_CONTROL, self.tick_message(k))
            since = last_put = time.perf_counter()
            while True:
                rclpy.spin_once(node, timeout_sec=0.002)
                self._drain_events()
                now = time.perf_counter()
                if self.answered(k, since, now):
                    break
                if now - last_put >= 1.0:  # a node that came back since: it has not heard this sync
                    publish_again()
                    s.put(Z.KEY_CONTROL, self.graph_bytes)
                    s.put(Z.KEY_CONTROL, self.tick_message(k))  # anew: its inbox count starts from 0
                    last_put = now
            self.syncs = k
            self._send_pending()
            reason = self.done_reason(time.perf_counter())
            if reason is not None:
                return reason
            due = start + (self.t_sim + self.sync_dt()) / self.sim.time_scale
            while time.perf_counter() < due:  # no faster than --time-scale (the nodes are idle: spin meanwhile)
                rclpy.spin_once(node, timeout_sec=max(0.0, min(0.05, due - time.perf_counter())))
                self._drain_events()

    def _realtime(self, node, rclpy, s, publish) -> str:
        """``--clock realtime``: simulated time is the wall clock times --time-scale, whatever the
        nodes do, as a real robot's would be; messages enter the link when they come."""
        last_pub = last = last_graph = time.perf_counter()
        while True:
            rclpy.spin_once(node, timeout_sec=0.02)
            now = time.perf_counter()
            if now - last_graph >= 1.0:  # for a node that comes back
                s.put(Z.KEY_CONTROL, self.graph_bytes)
                last_graph = now
            self._drain_events()
            self._send_pending()
            dt = (now - last) * self.sim.time_scale
            last = now
            self.t_sim += dt
            self._deliver(s)
            self.move(dt)
            self.channel.set_positions({i: tuple(r.xy) for i, r in enumerate(self.robots)})
            maps = now - last_pub >= self.sim.publish_period_s / self.sim.time_scale
            publish(maps=maps)
            if maps:
                last_pub = now
            reason = self.done_reason(now)
            if reason is not None:
                return reason

    def _wait_for_nodes(self, node, rclpy, timeout_s: float, matched=lambda i: True, every_second=lambda: None) -> None:
        """Until every robot's node is up: on Zenoh (its liveliness) and on ROS (``matched``: a pose
        published before its subscription matched would be lost, and the clock wait for it).
        ``every_second`` meanwhile (the graph's announcement, for nodes as they come up)."""
        t_end = time.monotonic() + timeout_s
        last = -math.inf
        while not all(r.joined and matched(i) for i, r in enumerate(self.robots)):
            if time.monotonic() - last >= 1.0:
                every_second()
                last = time.monotonic()
            if time.monotonic() > t_end:
                up = [i for i, r in enumerate(self.robots) if r.joined and matched(i)]
                raise TimeoutError(f"only robots {up} of {self.n} came up within {timeout_s:g} s")
            rclpy.spin_once(node, timeout_sec=0.05)
            self._drain_liveliness()

    def _wait_for_nodes_to_leave(self, timeout_s: float) -> None:
        live = {i for i, r in enumerate(self.robots) if r.alive}
        t_end = time.monotonic() + timeout_s
        while live and time.monotonic() < t_end:
            try:
                ev = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if ev[0] == "alive" and not ev[2]:
                live.discard(self._robot_of(ev[1]))

    def _robot_of(self, key: str) -> int | None:
        parts = key.split("/")
        try:
            i = int(parts[parts.index("robot") + 1])
        except (ValueError, IndexError):
            return None
        return i if 0 <= i < self.n else None

    def _drain_liveliness(self) -> None:
        """Liveliness events only (while waiting for the nodes to come up)."""
        self._drain_events()

    def _drain_events(self) -> None:
        """Liveliness changes, and the nodes' team messages (counted, and held for ``_send_pending``)."""
        while True:
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return
            i = self._robot_of(ev[1])
            if i is None:
                continue
            r = self.robots[i]
            if ev[0] == "msg":
                if r.alive:
                    r.msgs_in += 1
                    self.pending.append((i, ev[2]))
            elif ev[2]:
                r.joined = True
                if not r.alive:
                    self.log(f"ros2 sim: robot {i} is back")
                    r.goals_in = r.msgs_in = r.inboxes = 0  # a new node counts from 0
                    r.status = {}
                r.alive = True
                self.channel.set_alive(i, True)
            elif r.joined:
                r.alive = False
                r.path = []
                self.channel.set_alive(i, False)
                self.world.alive[i] = False
                self.log(f"ros2 sim: robot {i} lost (its node's liveliness lapsed) at t = {self.t_sim:.1f} s")

    def _send_pending(self) -> None:
        """The team messages that came since the last sync enter the channel at the current
        simulated time, in robot order (the order they came in over Zenoh is the wall clock's, and
        which ones the link's loss draws take depends on it), each robot's in its own order."""
        for i, data in sorted(self.pending, key=lambda m: m[0]):  # stable
            if self.robots[i].alive:
                try:
                    msg = decode_message(data)  # decoded once, here and for the channel
                except MessageError:
                    msg = None  # malformed: the channel counts it dropped
                self.channel.send(i, data, self.t_sim, msg)
        self.pending = []

    def _deliver(self, s) -> None:
        """What the link has delivered by now goes to the robots' inboxes."""
        for r, deliveries in self.channel.advance(self.t_sim).items():
            s.put(Z.key_inbox(r), encode_inbox(0, [d.data for d in deliveries]))
            self.robots[r].inboxes += 1
        self.channel.drain_events()

    def summary(self, reason: str | None, wall_s: float) -> dict:
        w = self.world
        c = self.channel
        d = [round(r.distance_m, 3) for r in self.robots]
        return {"command": "ros2 sim", **self.settings_doc, "success": bool(w.success), "done_reason": reason,
                "explored_rate": round(w.explored_rate, 4), "explorable_area_m2": round(w.explorable_count * self.cs ** 2, 1),
                "sim_time_s": round(self.t_sim, 2), "wall_time_s": round(wall_s, 2),
                "distance_per_robot_m": d, "distance_max_m": max(d), "goals_per_robot": [r.goals for r in self.robots],
                "lost_robots": [i for i, r in enumerate(self.robots) if not r.alive], "clock_hold_timeouts": self.hold_timeouts,
                "syncs": self.syncs,
                "decisions_by_trigger": [r.status.get("why", {}) for r in self.robots],
                "messages": c.summary(), "upload_bytes": [k.upload_bytes for k in c.counters],
                "download_bytes": [k.download_bytes for k in c.counters]}
