"""A team of `ros2 explore` deciders on `ros2 sim`'s world, with no ROS processes or Zenoh (the ROS 2
extra's message packages are imported, as ``launch.ros2.msgs`` needs them): the nodes' decision
logic (``launch.ros2.explore.Explorer``) on the simulator's motion and scans (``RosSim``: paths at
its speed, scans every ``--scan-every`` and on arrival), an ideal link, each robot deciding when it
arrives, in continuous time. For tests and probes of what the nodes decide (``--graph`` above all):
one episode takes seconds, where the ROS 2 processes take a minute and depend on the machine's load.
"""

from __future__ import annotations

from dataclasses import replace

from comms.link import LinkConfig
from comms.schema import decode_message
from launch.ros2.explore import Explorer, TeamMember
from launch.ros2.msgs import PlanningFrame
from launch.ros2.settings import ExploreSettings, SimSettings
from launch.ros2.sim import RosSim
from world.lattice import Lattice
from world.maps import GridMap
from world.world import WorldConfig

RECHECK_S = 1.0  # a robot whose goal is where it stands decides again after this long (a node re-checks on news)


def dry_run(gmap: GridMap, robots: int, planner: str, graph: str, seed: int = 0, message_format: str = "f32",
            max_time_s: float = 1800.0, sim: SimSettings = SimSettings()) -> dict:
    """One episode; ``graph``: ``sim`` (the simulator's graph, placed on the true map), ``map`` (each
    robot's own, placed on its map as it grows) or ``lattice`` (the paper's plain lattice).
    Returns success, explored rate, D (the longest robot's path, m), the done reason and decisions."""
    if graph not in ("sim", "map", "lattice"):
        raise ValueError(f"graph must be one of sim, map, lattice; got {graph!r}")
    world = RosSim(gmap, robots, WorldConfig(), LinkConfig(), seed, replace(sim, max_time_s=max_time_s), [], None,
                   log=lambda m: None)
    frame = PlanningFrame(tuple(gmap.origin_xy), gmap.shape, gmap.cell_size)
    lattice = (Lattice.placed(gmap.shape, gmap.cell_size, world.world.lattice.spacing_m, world.world.lattice.node_cells())
               if graph == "sim" else None)
    settings = ExploreSettings(graph="lattice" if graph == "lattice" else "map", map_wait_s=0.0)
    team = [Explorer(TeamMember(i, robots, planner, None, message_format, seed), settings, frame, lattice)
            for i in range(robots)]
    wake = [0.0] * robots  # when each robot without a path decides next
    for i in range(robots):
        world.scan(i)
    decisions, reason = 0, None
    while reason is None:
        t = world.t_sim
        for i, ex in enumerate(team):
            r = world.robots[i]
            if r.path or t < wake[i]:
                continue
            ex.on_pose(*frame.to_map(r.xy))
            ex.on_map(r.belief.grid.copy())
            d = ex.decide(t, "arrived")
            decisions += 1
            r.status = {"state": "nothing_left" if d.nothing_left else "exploring"}
            world.set_goal(i, frame.to_internal(*d.goal_xy))
            wake[i] = t + RECHECK_S  # a goal where it stands: nothing to arrive at; it looks again then
            msg = decode_message(ex.message())
            for j, other in enumerate(team):
                if j != i:
                    other.on_messages([msg])
        reason = world.done_reason(0.0)
        if reason is None:
            idle = [w - t for i, w in enumerate(wake) if not world.robots[i].path and w > t]
            dt = min([world.until_next_arrival_s(), *idle, 5.0])
            world.move(max(dt, 1e-3))  # to the next arrival or wake-up (past a float's leftover of a leg)
            world.t_sim = t + max(dt, 1e-3)
            reason = world.done_reason(0.0)
    return {"success": bool(world.world.success), "explored": float(world.world.explored_rate),
            "D": max(r.distance_m for r in world.robots), "reason": reason, "decisions": decisions,
            "time_s": world.t_sim}
