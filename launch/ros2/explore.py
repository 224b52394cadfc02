"""`bwexplore ros2 explore`: the exploration node of one real robot.

It reads the robot's SLAM map (nav_msgs/OccupancyGrid) and pose, keeps bwexplore's belief and
graph on a planning grid in the map frame, plans with any bwexplore planner, talks to its team
mates only over Zenoh in the bwexplore message format (:mod:`launch.ros2.radio`), and publishes
its goal as geometry_msgs/PoseStamped (Nav2's ``goal_pose``), its graph, frontiers and team as
markers, and its status. Decisions are asynchronous, as on a real robot: a new goal when the
robot reaches the current one, when the goal's utility is gone, or after a timeout.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np

from agent.planners import make_planner
from agent.robot import RobotAgent
from comms.schema import RobotMessage
from launch.ros2.settings import ExploreSettings, TopicSettings
from world.core import seeds_for
from world.geometry import FREE, UNKNOWN
from world.lattice import Lattice
from world.placement import GrowingPlacement
from world.sensing import Scan
from world.world import WorldConfig


GRAPH_WAIT_S = 10.0  # world mode: how long a node waits for the simulator's graph after its first map


@dataclass(frozen=True)
class TeamMember:
    robot: int
    robots: int
    planner: str = "learned"
    checkpoint: str | None = None
    message_format: str = "f32"
    seed: int = 0


@dataclass
class Decision:
    goal_xy: tuple[float, float]  # map frame, metres
    node: int
    nothing_left: bool


@dataclass
class Explorer:
    """The node's decision logic, apart from ROS and Zenoh: maps, poses and team messages in, goals
    and messages out. ``frame`` is the planning grid in the map frame."""

    team: TeamMember
    settings: ExploreSettings
    frame: object  # launch.ros2.msgs.PlanningFrame
    lattice: Lattice | None = None  # its nodes on ``frame`` (a simulator's graph); None: ``settings.graph`` says
    agent: RobotAgent = field(init=False)
    belief_in: np.ndarray | None = field(default=None, init=False)  # the latest resampled SLAM map
    pose: tuple[float, float] | None = field(default=None, init=False)  # map frame
    pending: list[RobotMessage] = field(default_factory=list, init=False)
    goal: Decision | None = field(default=None, init=False)
    goal_since: float = field(default=0.0, init=False)
    goal_had_utility: bool = field(default=False, init=False)
    step: int = field(default=0, init=False)
    map_fresh: bool = field(default=False, init=False)  # a map came since the last decision
    map_applied: bool = field(default=True, init=False)  # the latest map is in the belief and graph
    why: dict[str, int] = field(default_factory=dict, init=False)  # decisions per trigger (``due``'s reasons)
    map_stamp: float = field(default=-math.inf, init=False)  # header stamp of the latest map (s)
    pose_stamp: float = field(default=math.inf, init=False)  # header stamp of the latest pose (s)
    near: tuple[float, float] | None = field(default=None, init=False)  # (now, pose stamp) on first reaching the goal
    growing: GrowingPlacement | None = field(default=None, init=False)  # its graph placed on its own map (``--graph map``)
    counts_at_growth: tuple[int, int] = field(default=(-1, -1), init=False)  # known, free cells when its graph last grew

    def __post_init__(self) -> None:
        world = WorldConfig()
        spec = world.lattice_spec
        # no simulator's graph: placed on the robot's own map as it grows (``--graph map``), else the plain lattice
        self.growing = (GrowingPlacement(self.frame.shape, self.frame.cell_size, spec.spacing_m, world.sensor_range_m)
                        if self.lattice is None and self.settings.graph != "lattice" else None)
        lattice = self.lattice or (self.growing.lattice() if self.growing is not None
                                   else Lattice(self.frame.shape, self.frame.cell_size, spec.spacing_m))
        planner = make_planner(self.team.planner, self.team.checkpoint, None, self.team.message_format)
        self.agent = RobotAgent(self.team.robot, self.team.robots, lattice, planner, spec,
                                seed=seeds_for(self.team.seed, self.team.robots).robot(self.team.robot))
        self.node_cells = lattice.node_cells()

    # ---------------------------------------------------------------- inputs
    def on_map(self, belief: np.ndarray, stamp: float = math.inf) -> None:
        self.belief_in = belief
        self.map_stamp = stamp
        self.map_fresh = True
        self.map_applied = False

    def apply_map(self) -> None:
        """Take the latest SLAM map into the belief and graph now, between decisions too, so the
        goal's utility is today's (``due``: a goal whose utility is gone is replaced at once, not
        when the robot arrives). Decisions still take the map in themselves."""
        if self.ready and not self.map_applied:
            node = self.agent.node if self.agent.node >= 0 else self.current_node()  # where it last decided
            self.agent.sense(Scan(self.belief_in, (0, 0), self.frame.xy_to_cell(*self.pose)), node, self.step,
                             stood=self.at_node(node))
            self.grow_graph()
            self.map_applied = True

    def grow_graph(self) -> bool:
        """With a graph placed on the robot's own map: join and place what the map now shows (nodes
        that joined stay put), and plan on it from now on. Returns whether the graph changed."""
        if self.growing is None:
            return False
        grid = self.agent.belief.grid
        # known and free cells: a SLAM map can also turn a known cell from free to wall and back
        counts = (int(np.count_nonzero(grid != UNKNOWN)), int(np.count_nonzero(grid == FREE)))
        if counts == self.counts_at_growth:  # its scans and team mates' maps changed nothing since
            return False
        self.counts_at_growth = counts
        if not self.growing.grow(grid != FREE, self.frame.xy_to_cell(*self.pose), grid == UNKNOWN):
            return False
        self.agent.relattice(self.growing.lattice())
        self.node_cells = self.agent.lattice.node_cells()
        return True

    def on_pose(self, x: float, y: float, stamp: float = math.inf) -> None:
        self.pose = (x, y)
        self.pose_stamp = stamp

    def on_messages(self, msgs: list[RobotMessage]) -> None:
        self.pending.extend(m for m in msgs if m.sender != self.team.robot)

    @property
    def ready(self) -> bool:
        return self.belief_in is not None and self.pose is not None

    # ---------------------------------------------------------------- decisions
    def current_node(self) -> int:
        """The lattice node the robot stands at: the nearest one known free (else the nearest)."""
        grid = self.agent.belief.grid
        h, w = grid.shape
        rr, cc = self.node_cells[:, 0].clip(0, h - 1), self.node_cells[:, 1].clip(0, w - 1)
        return self.nearest_node(self.frame.xy_to_cell(*self.pose), grid[rr, cc] == FREE, 1e6)

    def nearest_node(self, cell: tuple[int, int], preferred: np.ndarray, penalty: float) -> int:
        """The node nearest ``cell``, ``preferred`` ones first (the others ``penalty`` cells farther)."""
        d = np.hypot(self.node_cells[:, 0] - cell[0], self.node_cells[:, 1] - cell[1])
        return int(np.argmin(np.where(preferred, d, d + penalty)))

    def at_node(self, node: int) -> bool:
        """Whether the robot stands at ``node`` (within --arrive), so its map shows the view from it."""
        gx, gy = self.frame.to_map(self.agent.node_xy[node])
        return math.hypot(self.pose[0] - gx, self.pose[1] - gy) <= self.settings.arrive_m

    def due(self, now: float) -> str | None:
        """Why the node should decide now, or None."""
        if not self.ready:
            return None
        if self.goal is None:
            return "first"
        if self.goal.nothing_left:
            return "recheck" if (self.map_fresh or self.pending) and now - self.goal_since > 1.0 else None
        gx, gy = self.goal.goal_xy
        if math.hypot(self.pose[0] - gx, self.pose[1] - gy) <= self.settings.arrive_m:
            return "arrived" if self.map_shows_goal(now) else None
        if self.goal_had_utility and self.agent.graph.utility[self.goal.node] == 0:
            return "utility_gone"
        if now - self.goal_since > self.settings.goal_timeout_s:
            return "timeout"
        return None

    def map_shows_goal(self, now: float) -> bool:
        """Whether the map holds the view from the goal just reached: stamped at or after the first
        pose there, or ``map_wait_s`` has passed (a SLAM map that comes late or not at all). Deciding
        on the map from before the goal, as a node that decides as soon as the pose arrives often
        did, gives other decisions than `run`'s robots, which sense at a node before deciding."""
        if self.near is None:
            self.near = (now, self.pose_stamp)
        return self.map_stamp >= self.near[1] or now - self.near[0] >= self.settings.map_wait_s

    def decide(self, now: float, why: str | None = None) -> Decision:
        """The next goal; ``why`` (``due``'s reason) is counted in the status."""
        if why is not None:
            self.why[why] = self.why.get(why, 0) + 1
        self.step += 1
        self.near = None
        node = self.current_node()
        window = self.belief_in
        self.agent.sense(Scan(window, (0, 0), self.frame.xy_to_cell(*self.pose)), node, self.step,
                         stood=self.at_node(node))
        self.map_fresh = False
        self.map_applied = True
        latest = self.agent.receive([self.on_own_graph(m) for m in self.pending])
        if self.grow_graph():  # on its scans and the maps just merged: maybe a node where it stands
            node = self.current_node()
            self.agent.sense(Scan(window, (0, 0), self.frame.xy_to_cell(*self.pose)), node, self.step,
                             stood=self.at_node(node))
        self.pending = []
        stops = self.agent.stops
        target = self.agent.decide(latest)
        nothing_left = self.agent.stops > stops or (target == node and not self.agent.graph.utility.any())
        self.goal = Decision(self.frame.to_map(self.agent.node_xy[target]), target, nothing_left)
        self.goal_since = now
        self.goal_had_utility = bool(self.agent.graph.utility[target] > 0)
        return self.goal

    def on_own_graph(self, m: RobotMessage) -> RobotMessage:
        """A team mate's message with its node read as this robot's node nearest its position: graphs
        placed on each robot's own map number the same squares but may stand their nodes elsewhere."""
        if self.growing is None:
            return m
        cell = self.frame.xy_to_cell(*self.frame.to_map((m.x, m.y)))
        return dataclasses.replace(m, node=self.nearest_node(cell, self.agent.lattice.node_exists(), np.inf))

    def message(self) -> bytes:
        """This robot's message now (the planner's last decision's; the header its current node)."""
        return self.agent.compose().encode()

    def status(self) -> dict:
        g = self.goal
        return {"robot": self.team.robot, "state": "waiting" if not self.ready else
                ("nothing_left" if g is not None and g.nothing_left else "exploring"),
                "step": self.step, "goal": list(g.goal_xy) if g else None, "decisions": self.agent.decisions,
                "known_free_cells": int((self.agent.belief.grid == FREE).sum()),
                "team_heard": sorted(int(k) for k in self.agent.others), "why": dict(self.why)}


def run_explore(team: TeamMember, topics: TopicSettings, settings: ExploreSettings, radio_cfg,
                log=print) -> dict:
    """Spin the node until SIGINT or the simulator's end; returns its last status."""
    from launch.ros2 import require_rclpy

    rclpy = require_rclpy()
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import OccupancyGrid, Odometry
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from visualization_msgs.msg import Marker, MarkerArray

    from launch.ros2 import msgs as M
    from launch.ros2.radio import Radio

    topics = topics.resolved(team.robot)
    rclpy.init()
    node = rclpy.create_node(f"bwexplore_explore_{team.robot}")
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    goal_pub = node.create_publisher(PoseStamped, topics.topic(topics.goal_topic), 10)
    marker_pub = node.create_publisher(MarkerArray, topics.topic("exploration/markers"), 1)
    status_pub = node.create_publisher(String, topics.topic("exploration/status"), latched)
    state: dict = {"explorer": None, "frame": None, "last_send": -math.inf, "last_info": 0.0, "goals": 0, "acted": 0,
                   "pose": None, "map_msg": None}
    inbox: list = []  # team messages not yet handed to the explorer
    wants_sim_graph = radio_cfg.mode == "world" and settings.graph in ("auto", "sim")

    def lattice_for(frame) -> Lattice | None:
        """Against a simulator: the lattice of its graph when the planning grid is its grid (the
        nodes `run`'s robots plan on: behind doors, along corridors); else None (placed on its own map)."""
        g = radio.graph
        if g is None:
            return None
        spacing = WorldConfig().lattice_spec.spacing_m
        same = (g.shape == tuple(frame.shape) and abs(g.cell_size - frame.cell_size) < 1e-6 and abs(g.spacing_m - spacing) < 1e-6
                and all(abs(a - b) < 1e-3 for a, b in zip(g.origin_xy, frame.origin_xy)))
        lattice = None
        if same:
            with contextlib.suppress(ValueError):  # cells that do not fit its squares or the grid: warned below
                lattice = Lattice.placed(frame.shape, frame.cell_size, spacing, g.cells)
        if lattice is not None:
            return lattice
        log(f"robot {team.robot}: warning: the simulator's graph ({g.shape[1]} x {g.shape[0]} cells of {g.cell_size:g} m "
            f"from ({g.origin_xy[0]:g}, {g.origin_xy[1]:g}), {g.spacing_m:g} m spacing) does not fit this node's planning grid "
            f"({frame.shape[1]} x {frame.shape[0]} of {frame.cell_size:g} m from ({frame.origin_xy[0]:g}, "
            f"{frame.origin_xy[1]:g})): nodes are placed on this robot's map as it grows")
        return None

    def on_map(msg: OccupancyGrid) -> None:
        if state["explorer"] is None:
            state["map_msg"] = msg  # the latest, until the explorer starts
            start_explorer()
        else:
            state["explorer"].on_map(M.resample(msg, state["frame"]), M.stamp_seconds(msg))

    def start_explorer() -> None:
        """At the first map; against a simulator (world mode), once its graph has come too (it is
        announced every second; after GRAPH_WAIT_S without it, nodes placed on its own map, with a warning)."""
        msg = state["map_msg"]
        if state["explorer"] is not None or msg is None:
            return
        if wants_sim_graph and radio.graph is None:
            waited = time.monotonic() - state.setdefault("map_since", time.monotonic())
            if waited < GRAPH_WAIT_S:
                return
            log(f"robot {team.robot}: warning: no waypoint graph from the simulator in {GRAPH_WAIT_S:g} s: "
                f"nodes are placed on this robot's map as it grows")
        e = settings.extent
        state["frame"] = (M.PlanningFrame.covering(*e, settings.cell_size) if e is not None
                          else M.PlanningFrame.of_grid(msg, settings.cell_size))
        lattice = lattice_for(state["frame"]) if wants_sim_graph else None
        ex = state["explorer"] = Explorer(team, settings, state["frame"], lattice)
        log(f"robot {team.robot}: planning grid {state['frame'].shape[1]} x {state['frame'].shape[0]} cells of "
            f"{settings.cell_size} m from ({state['frame'].origin_xy[0]:g}, {state['frame'].origin_xy[1]:g}); "
            + ("the simulator's graph" if lattice is not None else
               "nodes placed on its map as it grows" if ex.growing is not None else "the plain 4 m lattice"))
        state["explorer"].on_map(M.resample(msg, state["frame"]), M.stamp_seconds(msg))
        state["map_msg"] = None

    pose_type = {"pose": PoseStamped, "pose_cov": PoseWithCovarianceStamped, "odom": Odometry}[topics.pose_type]
    node.create_subscription(OccupancyGrid, topics.topic(topics.map_topic), on_map, latched)
    node.create_subscription(pose_type, topics.topic(topics.pose_topic),
                             lambda m: state.update(pose=(*M.pose_xy(m), M.stamp_seconds(m))), 10)

    def status(ex: Explorer) -> String:
        """The explorer's status, with what a lockstep simulator waits for: the latest sync this node
        acted on, and the goals and team messages it had sent by then."""
        return String(data=json.dumps({**ex.status(), "sync": state["acted"], "goals": state["goals"], "sent": radio.sent}))

    def publish_info(ex: Explorer, now: float) -> None:
        status_pub.publish(status(ex))
        fr = state["frame"]
        xy = [fr.to_map(p) for p in ex.agent.node_xy[ex.agent.graph.node_free]]
        front = np.argwhere(ex.agent.graph.frontier)
        fxy = [fr.to_map(((c + 0.5) * fr.cell_size, (r + 0.5) * fr.cell_size)) for r, c in front[:: max(1, len(front) // 2000)]]
        team_xy = [fr.to_map(ex.agent.node_xy[n]) for n in ex.agent.others.values()]
        items = [M.marker("graph", 0, Marker.SPHERE_LIST, xy, topics.frame, now, 0.3, (0.3, 0.5, 1.0)),
                 M.marker("frontier", 1, Marker.POINTS, fxy, topics.frame, now, 0.2, (1.0, 0.6, 0.0)),
                 M.marker("team", 2, Marker.SPHERE_LIST, team_xy, topics.frame, now, 0.8, (0.1, 0.8, 0.2))]
        if ex.goal is not None:
            items.append(M.marker("goal", 3, Marker.SPHERE_LIST, [ex.goal.goal_xy], topics.frame, now, 0.6, (1.0, 0.1, 0.1)))
        marker_pub.publish(M.markers(items))

    def act(ex: Explorer, now: float, sync: int | None = None) -> None:
        """Take in what came, decide if due (``now``: the node's clock, a lockstep simulator's time in
        its syncs), publish the goal, send the team message when it changed or is due."""
        ex.on_messages(inbox)
        inbox.clear()
        if state["pose"] is not None:
            ex.on_pose(*state["pose"])
            state["pose"] = None
        if ex.step > 0:
            ex.apply_map()  # the goal's utility follows the map as it comes
        why = ex.due(now)
        changed = False
        if why is not None:
            d = ex.decide(now, why)
            goal_pub.publish(M.pose_stamped(*d.goal_xy, topics.frame, time.time()))
            state["goals"] += 1
            changed = True
        if ex.ready and ex.step > 0 and (changed or now - state["last_send"] >= settings.send_period_s):
            radio.send(ex.message())
            state["last_send"] = now
        if sync is not None:
            state["acted"] = sync
        if changed or sync is not None:
            # the status at once: a simulator waiting on this robot learns its answer (and "nothing
            # left") now, not at the next 1 s report
            status_pub.publish(status(ex))

    def sync_inputs_came(ex: Explorer | None, sy) -> bool:
        """Whether everything a lockstep sync announced for this robot has come (maps, poses and
        inboxes travel on their own topics and keys, so they can come in any order), and the
        simulator's goal subscription is matched (a goal published before it is would be lost)."""
        if ex is None or radio.inboxes < sy.inboxes or ex.map_stamp < sy.map_stamp or goal_pub.get_subscription_count() < 1:
            return False
        pose_stamp = state["pose"][2] if state["pose"] is not None else ex.pose_stamp
        return pose_stamp != math.inf and pose_stamp >= sy.pose_stamp

    with Radio(team.robot, team.robots, radio_cfg) as radio:
        def tick() -> None:
            """The node's own clock: decisions on the wall clock (a real robot, or a simulator whose
            clock runs free); under a lockstep simulator, only the radio's upkeep and the markers."""
            inbox.extend(radio.poll())
            radio.tick()
            start_explorer()  # a map that came before the simulator's graph
            ex: Explorer | None = state["explorer"]
            if ex is None:
                return
            now = time.monotonic()
            if radio.sync is None:
                act(ex, now)
            if now - state["last_info"] >= 1.0:
                publish_info(ex, time.time())
                state["last_info"] = now

        node.create_timer(settings.decide_period_s, tick)
        try:
            while rclpy.ok() and not radio.done:
                rclpy.spin_once(node, timeout_sec=0.005 if radio.sync is not None else 0.2)
                inbox.extend(radio.poll())
                start_explorer()
                sy = radio.sync
                if sy is not None and sy.k > state["acted"] and sync_inputs_came(state["explorer"], sy):
                    act(state["explorer"], sy.t_s, sy.k)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        final = state["explorer"].status() if state["explorer"] is not None else {"robot": team.robot, "state": "waiting"}
        final["ended_by"] = ("simulator gone" if radio.gone else "simulator") if radio.done else "signal"
        final["messages"] = radio.counts()
        with _suppress():
            status_pub.publish(String(data=json.dumps(final)))
    with _suppress():
        node.destroy_node()
        rclpy.try_shutdown()
    return final


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] is not None and issubclass(exc[0], Exception)
