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
    awaiting_since: float | None = None  # wall time it arrived and has had no new goal since
    goals_in: int = 0  # goal_pose messages its node sent
    message_step: int = 0  # the latest decision step among its node's team messages (a --send-period re-send repeats it)
    decided_at: float = 0.0  # wall time of its node's latest goal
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
        self.hold_timeouts = 0  # lockstep holds let go after decision_wait_s with the node still alive
        self.hold_timed_out: dict[int, float] = {}  # robot -> the arrival whose hold timed out (logged once)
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
            # a leg of no length is done at once, even in a tick of no time (a lockstep tick ends at arrivals)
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
                if r.distance_m > moved_from:  # a goal where it stood is no wait
                    r.awaiting_since = time.perf_counter()

    def awaiting(self) -> list[int]:
        """Live robots whose node's decision the lockstep clock waits for: one that has arrived and
        has no next goal yet, or one whose node's latest goal came without the team message that
        goes with it (a decision's message is sent at its decision's time, as in `run`'s steps, not
        whenever the link carries it; matched by the message's decision step, so a --send-period
        re-send of the last one does not stand in for the next). A node with nothing left sends no
        goal."""
        return [i for i, r in enumerate(self.robots) if r.alive and r.status.get("state") != "nothing_left"
                and (r.awaiting_since is not None or r.message_step < r.goals_in)]

    def holding(self, wall_now: float) -> bool:
        """``--clock lockstep``: simulated time holds while a robot awaits its node's decision, so
        the wall time the node takes to decide (however loaded the machine) is no simulated time in
        which its team mates move on, as in `run`'s steps. A node that is killed is let go when its
        liveliness lapses (``_drain_liveliness``); a live one that stays silent past
        ``decision_wait_s`` of wall time is let go too, and counted, so the clock never hangs.
        ``--clock realtime`` never holds: a real robot's clock does not stop."""
        if self.sim.clock != "lockstep":
            return False
        hold = False
        for i in self.awaiting():
            r = self.robots[i]
            since = r.awaiting_since if r.awaiting_since is not None else r.decided_at
            if wall_now - since < self.sim.decision_wait_s:
                hold = True
            elif self.hold_timed_out.get(i) != since:
                self.hold_timed_out[i] = since
                self.hold_timeouts += 1
                self.log(f"ros2 sim: robot {i}'s node sent no goal or message within {self.sim.decision_wait_s:g} "
                         f"wall s (t = {self.t_sim:.1f} s); the clock runs on")
        return hold

    def until_next_arrival_s(self) -> float:
        """Simulated seconds until the first moving robot reaches the end of its path (inf if none)."""
        left = [sum(float(np.hypot(*(b - a))) for a, b in zip([r.xy, *r.path[:-1]], r.path))
                for r in self.robots if r.alive and r.path]
        return min(left) / self.sim.speed_mps if left else float("inf")

    def tick_s(self, wall_dt: float, wall_now: float) -> float:
        """Simulated seconds this tick advances. Lockstep: none while holding, and never past the
        next arrival, so a robot arrives (and the clock holds for it) at its own time, not at the
        end of however long a tick a loaded machine gave; team mates do not move on meanwhile."""
        if self.holding(wall_now):
            return 0.0
        dt = wall_dt * self.sim.time_scale
        if self.sim.clock == "lockstep":
            dt = min(dt, self.until_next_arrival_s())
        return dt

    def done_reason(self, wall_now: float) -> str | None:
        if self.world.success:
            return "theta"
        if not any(r.alive for r in self.robots):
            return "all_lost"
        if self.t_sim >= self.sim.max_time_s:
            return "max_time"
        live = [r for r in self.robots if r.alive]
        if live and all(r.status.get("state") == "nothing_left" and not r.path for r in live):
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
                r.awaiting_since = None
                r.goals_in += 1
                r.decided_at = time.perf_counter()

        def on_status(i: int, msg) -> None:
            try:
                self.robots[i].status = json.loads(msg.data)
            except ValueError:
                pass

        for i in range(self.n):
            node.create_subscription(PoseStamped, f"/robot{i}/goal_pose", lambda m, i=i: on_goal(i, m), 10)
            node.create_subscription(String, f"/robot{i}/exploration/status", lambda m, i=i: on_status(i, m), latched)

        def publish_pose(i: int, now: float) -> None:
            x, y = frame.to_map(self.robots[i].xy)
            ps = M.pose_stamped(x, y, "map", now)
            pose_pubs[i].publish(ps)
            od = Odometry()
            od.header = ps.header
            od.child_frame_id = f"robot{i}/base_link"
            od.pose.pose = ps.pose
            odom_pubs[i].publish(od)

        def publish_maps(now: float, force: bool = False) -> None:
            for i, r in enumerate(self.robots):
                if r.dirty or force:
                    map_pubs[i].publish(M.occupancy_grid(r.belief.grid, frame, "map", now))
                    r.dirty = False
            union = np.where(self.world.explored, 0, -1).astype(np.int8)
            explored_pub.publish(M.occupancy_grid(union, frame, "map", now))
            pts = [frame.to_map(r.xy) for r in self.robots if r.alive]
            robots_pub.publish(M.markers([M.marker("robots", 0, Marker.SPHERE_LIST, pts, "map", now, 1.0, (0.1, 0.8, 0.2))]))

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
                publish_pose(i, time.time())
            publish_maps(time.time(), force=True)
            status_pub.publish(String(data=json.dumps({"state": "waiting", "robots": self.n})))
            self.log(f"ros2 sim: {self.gmap.name}, {self.n} robots; waiting for their explore nodes "
                     f"(Zenoh {', '.join(self.listen)})")
            try:
                self._wait_for_nodes(node, rclpy, STARTUP_TIMEOUT_S)
                self.log(f"ros2 sim: {self.n} robots up; exploring")
                start = time.perf_counter()
                for r in self.robots:
                    r.awaiting_since = start  # the clock starts with the first goals
                last_pub = last = start
                while reason is None:
                    rclpy.spin_once(node, timeout_sec=0.02)
                    now = time.perf_counter()
                    self._take_messages()  # sent at the time they came (the hold's, if it holds)
                    dt = self.tick_s(now - last, now)
                    last = now
                    self.t_sim += dt
                    self._deliver(s)
                    waiting = [r.awaiting_since for r in self.robots]
                    self.move(dt)
                    self.channel.set_positions({i: tuple(r.xy) for i, r in enumerate(self.robots)})
                    stamp = time.time()
                    for i, r in enumerate(self.robots):  # a robot that just arrived: its map (changed or not)
                        if r.awaiting_since is not None and waiting[i] is None:  # before its pose, stamped as
                            map_pubs[i].publish(M.occupancy_grid(r.belief.grid, frame, "map", stamp))  # the pose,
                            r.dirty = False  # so its node decides on the view from the goal (its --map-wait)
                    for i in range(self.n):
                        publish_pose(i, stamp)
                    if now - last_pub >= self.sim.publish_period_s:
                        publish_maps(time.time())
                        last_pub = now
                    reason = self.done_reason(now)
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

    def _wait_for_nodes(self, node, rclpy, timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while not all(r.joined for r in self.robots):
            if time.monotonic() > t_end:
                up = [i for i, r in enumerate(self.robots) if r.joined]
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

    def _drain_liveliness(self, keep: list | None = None) -> None:
        while True:
            try:
                ev = self.events.get_nowait()
            except queue.Empty:
                return
            if ev[0] == "alive":
                i = self._robot_of(ev[1])
                if i is None:
                    continue
                if ev[2]:
                    self.robots[i].joined = True
                    if not self.robots[i].alive:
                        self.log(f"ros2 sim: robot {i} is back")
                        self.robots[i].goals_in = self.robots[i].message_step = 0  # a new node counts from 1
                    self.robots[i].alive = True
                    self.channel.set_alive(i, True)
                elif self.robots[i].joined:
                    self.robots[i].alive = False
                    self.robots[i].path = []
                    self.channel.set_alive(i, False)
                    self.world.alive[i] = False
                    self.log(f"ros2 sim: robot {i} lost (its node's liveliness lapsed) at t = {self.t_sim:.1f} s")
            elif keep is not None:
                keep.append(ev)

    def _take_messages(self) -> None:
        """The nodes' messages that came since the last tick go into the channel at the current
        simulated time, in robot order (the order they came in over Zenoh is the wall clock's, and
        which ones the link's loss draws take depends on it)."""
        msgs: list = []
        self._drain_liveliness(msgs)
        for _, key, data in sorted(msgs, key=lambda m: (self._robot_of(m[1]) or 0)):  # stable: each robot's in order
            i = self._robot_of(key)
            if i is not None and self.robots[i].alive:
                try:  # decoded once, here and for the channel: the decision it goes with (its node's k-th
                    msg = decode_message(data)  # decision sends step k, re-sends repeat it), even if the
                except MessageError:  # link then drops it for its size
                    msg = None  # malformed: the channel counts it dropped; it answers no hold
                if msg is not None:
                    self.robots[i].message_step = max(self.robots[i].message_step, msg.step)
                self.channel.send(i, data, self.t_sim, msg)

    def _deliver(self, s) -> None:
        """What the link has delivered by now goes to the robots' inboxes."""
        for r, deliveries in self.channel.advance(self.t_sim).items():
            s.put(Z.key_inbox(r), encode_inbox(0, [d.data for d in deliveries]))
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
                "decisions_by_trigger": [r.status.get("why", {}) for r in self.robots],
                "messages": c.summary(), "upload_bytes": [k.upload_bytes for k in c.counters],
                "download_bytes": [k.download_bytes for k in c.counters]}
