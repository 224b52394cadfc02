"""`--ros2` on `sim` and `run`: the run published live as ROS 2 topics, so RViz2 or Foxglove on the
same network shows it as it happens. The MCAP export's topics and message types (docs/ros2.md),
stamped with the wall clock (live topics; the MCAP export stamps the simulated clock), in the map's own frame (a map_server map's origin applies: these
are map-frame metres, where the MCAP export, made from a recording, uses the grid's lower-left corner).

One publisher class, three uses: ``sim`` publishes everything from its one process; under ``run``
the world process publishes the world's topics (map, poses, paths, radio links) and each robot
process its own belief and graph (what only it knows), so the topics are the same either way.
Every topic is transient local with depth 1 (a viewer that joins late gets the latest of each;
volatile subscribers are compatible). ``/channel/stats`` of the MCAP export uses its own message
type (``bwexplore_msgs``), which is no ROS package, so it is not published live.
"""

from __future__ import annotations

import time

import numpy as np

from launch.ros2 import require_rclpy

DELIVERED, DROPPED = (0.2, 0.8, 0.2), (0.9, 0.2, 0.2)
VIEWER_WAIT_S = 3.0  # how long a run waits for a viewer already running to be discovered


class LiveTopics:
    """Publishers for the world's topics (``world``) and for robots ``robots``' own topics."""

    def __init__(self, shape: tuple[int, int], cell_size: float, origin_xy: tuple[float, float], n: int,
                 world: bool = True, robots: list[int] | None = None, node_name: str = "bwexplore_live"):
        rclpy = require_rclpy()
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import OccupancyGrid, Path
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from visualization_msgs.msg import MarkerArray

        from launch.ros2 import msgs as M

        self.M = M
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(node_name, context=self.ctx)
        qos = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        pub = lambda t, name: self.node.create_publisher(t, name, qos)  # noqa: E731
        self.frame = M.PlanningFrame(tuple(origin_xy), tuple(shape), cell_size)
        self.robots = list(range(n)) if robots is None else list(robots)
        self.world_pubs = None
        if world:
            self.world_pubs = {"map": pub(OccupancyGrid, "/world/map"), "links": pub(MarkerArray, "/channel/links"),
                               "pose": [pub(PoseStamped, f"/robot_{i}/pose") for i in range(n)],
                               "path": [pub(Path, f"/robot_{i}/path") for i in range(n)]}
        self.belief = {i: pub(OccupancyGrid, f"/robot_{i}/belief") for i in self.robots}
        self.graph = {i: pub(MarkerArray, f"/robot_{i}/graph") for i in self.robots}
        self._Path = Path
        self.published = 0
        self.map_sent = False

    def publishers(self) -> list:
        out = list(self.belief.values()) + list(self.graph.values())
        if self.world_pubs:
            w = self.world_pubs
            out += [w["map"], w["links"], *w["pose"], *w["path"]]
        return out

    def wait_for_viewer(self, timeout_s: float = VIEWER_WAIT_S) -> bool:
        """Up to ``timeout_s`` for a subscriber (a viewer already running) to be discovered, so a short
        run is not over before DDS discovery has matched it; True when one was."""
        first = self.publishers()[0]
        t_end = time.monotonic() + timeout_s
        while first.get_subscription_count() == 0 and time.monotonic() < t_end:
            time.sleep(0.05)
        return first.get_subscription_count() > 0

    # ---------------------------------------------------------------- what each process knows
    def publish_world(self, w, events: list[dict]) -> None:
        """The world's part: the true map (once), every robot's pose and path, this step's radio links."""
        from visualization_msgs.msg import Marker

        from world.geometry import FREE, OCCUPIED

        M, fr, pubs = self.M, self.frame, self.world_pubs
        t = time.time()
        if not self.map_sent:
            grid = np.where(w.gmap.occupied, OCCUPIED, FREE).astype(np.int8)
            pubs["map"].publish(M.occupancy_grid(grid, fr, "map", t))
            self.map_sent = True
        for i in range(len(pubs["pose"])):
            x, y = fr.to_map(w.node_xy[w.nodes[i]])
            pubs["pose"][i].publish(M.pose_stamped(x, y, "map", t))
            path = self._Path()
            path.header.frame_id = "map"
            path.header.stamp = M.stamp_of(t)
            path.poses = [M.pose_stamped(*fr.to_map(w.node_xy[k]), "map", t) for k in w.trajectories[i]]
            pubs["path"][i].publish(path)
        lines, colours = [], []
        for e in events:
            if e.get("to") is None:
                continue
            lines += [fr.to_map(w.node_xy[w.nodes[e["from"]]]), fr.to_map(w.node_xy[w.nodes[e["to"]]])]
            rgb = DELIVERED if e["outcome"] == "delivered" else DROPPED
            colours += [rgb, rgb]
        m = M.marker("links", 0, Marker.LINE_LIST, lines, "map", t, 0.15, DELIVERED)
        m.colors = [M._colour(c) for c in colours]
        pubs["links"].publish(M.markers([m]))
        self.published += 1

    def publish_robot(self, i: int, agent, first: bool = False) -> None:
        """Robot i's own part: its belief (when it changed) and the graph nodes it knows free."""
        from visualization_msgs.msg import Marker

        M, fr = self.M, self.frame
        t = time.time()
        if first or agent.belief_changed:
            self.belief[i].publish(M.occupancy_grid(agent.belief.grid, fr, "map", t))
        free = agent.graph.node_free
        nodes = [fr.to_map(p) for p in agent.node_xy[free]]
        self.graph[i].publish(M.markers([M.marker("nodes", 0, Marker.SPHERE_LIST, nodes, "map", t, 0.4, (0.3, 0.5, 1.0))]))

    # ---------------------------------------------------------------- sim: everything in one process
    def attach(self, episode) -> "LiveTopics":
        def step(ep, events, first=False):
            self.publish_world(ep.world, events)
            for i, r in enumerate(ep.robots):
                self.publish_robot(i, r, first)

        episode.on_step.append(lambda ep, rec: step(ep, rec.channel_events))
        step(episode, [], first=True)
        return self

    def close(self, linger_s: float = 2.0) -> None:
        """Stop publishing; first let matched subscribers acknowledge what they have not yet got
        (the last steps of a short run), for at most ``linger_s``."""
        from rclpy.duration import Duration

        pubs = self.publishers()
        for p in pubs:
            if p.get_subscription_count() > 0:
                p.wait_for_all_acked(Duration(seconds=linger_s / len(pubs)))
        self.node.destroy_node()
        self.ctx.try_shutdown()


class WorldHook:
    """Made in the world process under ``run --ros2`` (``world.server.ServerConfig.live``)."""

    def __init__(self, shape, cell_size, origin_xy, n):
        self.args = (shape, cell_size, origin_xy, n)

    def __call__(self):
        live = LiveTopics(*self.args, world=True, robots=[], node_name="bwexplore_live_world")
        live.wait_for_viewer()
        return live


class RobotHook:
    """Made in robot i's process under ``run --ros2`` (``agent.node.RobotProcessConfig.live``)."""

    def __init__(self, origin_xy, n):
        self.origin_xy, self.n = origin_xy, n

    def __call__(self, robot: int, shape, cell_size):
        live = LiveTopics(shape, cell_size, self.origin_xy, self.n, world=False, robots=[robot],
                          node_name=f"bwexplore_live_robot{robot}")
        live.wait_for_viewer()
        return live
