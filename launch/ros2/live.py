"""`--ros2` on `sim`: the run published live as ROS 2 topics, so RViz2 or Foxglove on the same network
shows it as it happens. The MCAP export's topics and message types (docs/ros2.md), stamped with the
simulated clock, in the map's own frame (a map_server map's origin applies: these are map-frame
metres, where the MCAP export, made from a recording, uses the grid's lower-left corner).

Every topic is transient local with depth 1 (a viewer that joins late gets the latest map, pose,
path and graph at once; volatile subscribers are compatible). ``/channel/stats`` of the MCAP export
uses its own message type (``bwexplore_msgs``), which is no ROS package, so it is not published live.
"""

from __future__ import annotations

import numpy as np

from launch.ros2 import require_rclpy

DELIVERED, DROPPED = (0.2, 0.8, 0.2), (0.9, 0.2, 0.2)


class LiveTopics:
    def __init__(self, gmap, n: int, node_name: str = "bwexplore_live"):
        rclpy = require_rclpy()
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import OccupancyGrid, Path
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from visualization_msgs.msg import MarkerArray

        from launch.ros2 import msgs as M

        self.M, self.rclpy = M, rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(node_name, context=self.ctx)
        qos = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        pub = lambda t, name: self.node.create_publisher(t, name, qos)  # noqa: E731
        self.frame = M.PlanningFrame(gmap.origin_xy, gmap.shape, gmap.cell_size)
        self.gmap, self.n = gmap, n
        self.world_map = pub(OccupancyGrid, "/world/map")
        self.belief = [pub(OccupancyGrid, f"/robot_{i}/belief") for i in range(n)]
        self.pose = [pub(PoseStamped, f"/robot_{i}/pose") for i in range(n)]
        self.path = [pub(Path, f"/robot_{i}/path") for i in range(n)]
        self.graph = [pub(MarkerArray, f"/robot_{i}/graph") for i in range(n)]
        self.links = pub(MarkerArray, "/channel/links")
        self._Path = Path
        self.published = 0

    def wait_for_viewer(self, timeout_s: float) -> bool:
        """Up to ``timeout_s`` for a subscriber (a viewer already running) to be discovered, so a short
        run is not over before DDS discovery has matched it; True when one was."""
        import time

        t_end = time.monotonic() + timeout_s
        while self.world_map.get_subscription_count() == 0 and time.monotonic() < t_end:
            time.sleep(0.05)
        return self.world_map.get_subscription_count() > 0

    def attach(self, episode) -> "LiveTopics":
        from world.geometry import FREE, OCCUPIED

        grid = np.where(self.gmap.occupied, OCCUPIED, FREE).astype(np.int8)
        self.world_map.publish(self.M.occupancy_grid(grid, self.frame, "map", 0.0))
        episode.on_step.append(lambda ep, rec: self.publish(ep, rec.channel_events))
        self.publish(episode, [], first=True)
        return self

    def publish(self, ep, events: list[dict], first: bool = False) -> None:
        from visualization_msgs.msg import Marker

        M, fr = self.M, self.frame
        w = ep.world
        t = float(w.clock_s)
        for i, r in enumerate(ep.robots):
            if first or r.belief_changed:
                self.belief[i].publish(M.occupancy_grid(r.belief.grid, fr, "map", t))
            x, y = fr.to_map(w.node_xy[w.nodes[i]])
            self.pose[i].publish(M.pose_stamped(x, y, "map", t))
            path = self._Path()
            path.header.frame_id = "map"
            path.header.stamp = M.stamp_of(t)
            path.poses = [M.pose_stamped(*fr.to_map(w.node_xy[k]), "map", t) for k in w.trajectories[i]]
            self.path[i].publish(path)
            free = r.graph.node_free if hasattr(r.graph, "node_free") else np.ones(len(r.node_xy), bool)
            nodes = [fr.to_map(p) for p in r.node_xy[free]]
            self.graph[i].publish(M.markers([M.marker("nodes", 0, Marker.SPHERE_LIST, nodes, "map", t, 0.4, (0.3, 0.5, 1.0))]))
        lines, colours = [], []
        for e in events:
            if e.get("to") is None:
                continue
            a, b = fr.to_map(w.node_xy[w.nodes[e["from"]]]), fr.to_map(w.node_xy[w.nodes[e["to"]]])
            lines += [a, b]
            rgb = DELIVERED if e["outcome"] == "delivered" else DROPPED
            colours += [rgb, rgb]
        m = M.marker("links", 0, Marker.LINE_LIST, lines, "map", t, 0.15, DELIVERED)
        m.colors = [M._colour(c) for c in colours]
        self.links.publish(M.markers([m]))
        self.published += 1

    def close(self, linger_s: float = 2.0) -> None:
        """Stop publishing; first let matched subscribers acknowledge what they have not yet got
        (the last steps of a short run), for at most ``linger_s``."""
        from rclpy.duration import Duration

        pubs = [self.world_map, self.links, *self.belief, *self.pose, *self.path, *self.graph]
        for p in pubs:
            if p.get_subscription_count() > 0:
                p.wait_for_all_acked(Duration(seconds=linger_s / len(pubs)))
        self.node.destroy_node()
        self.ctx.try_shutdown()
