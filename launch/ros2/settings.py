"""Settings of the ROS 2 commands, each field declared once with its flag (``comms.spec.opt``);
no rclpy here, so ``--help`` and bad values work without the extra installed."""

from __future__ import annotations

from dataclasses import dataclass

from comms.spec import SpecError, check_fields, opt

POSE_TYPES = ("pose", "pose_cov", "odom")  # geometry_msgs/PoseStamped, PoseWithCovarianceStamped (AMCL), nav_msgs/Odometry

GRAPH_SOURCES = ("auto", "sim", "map", "lattice")  # `ros2 explore --graph`: where its waypoint nodes stand
CLOCKS = ("lockstep", "steps", "realtime")  # `ros2 sim --clock`: syncs (at arrivals, or at step ends), or the wall clock


def _extent(text):
    if text is None:
        return None
    parts = list(text) if isinstance(text, (tuple, list)) else str(text).split(",")
    try:
        x0, y0, x1, y1 = (float(v) for v in parts)
    except ValueError:
        raise SpecError(f"--extent must be X0,Y0,X1,Y1 in metres, e.g. -10,-10,50,40; got {text!r}") from None
    if not (x1 > x0 and y1 > y0):
        raise SpecError(f"--extent needs X1 > X0 and Y1 > Y0, got {text!r}")
    return x0, y0, x1, y1


@dataclass(frozen=True)
class TopicSettings:
    """Where one robot's ROS 2 topics are: ``{namespace}/{topic}`` (ROS-style defaults)."""

    namespace: str = opt("", flag="--namespace",
                         help="Topic namespace of this robot (default /robotI for robot I; '/' for none).")
    map_topic: str = opt("map", flag="--map-topic", help="The robot's SLAM map (nav_msgs/OccupancyGrid, unknown = -1).")
    pose_topic: str = opt("pose", flag="--pose-topic", help="The robot's pose in the map frame.")
    pose_type: str = opt("pose", flag="--pose-type", choices=POSE_TYPES,
                         help="Message type of --pose-topic: pose (geometry_msgs/PoseStamped), pose_cov "
                              "(PoseWithCovarianceStamped, as AMCL publishes) or odom (nav_msgs/Odometry).")
    goal_topic: str = opt("goal_pose", flag="--goal-topic",
                          help="Where goals go (geometry_msgs/PoseStamped; Nav2's navigator listens on goal_pose).")
    frame: str = opt("map", flag="--frame", help="The map frame goals and markers are stamped in.")

    def __post_init__(self) -> None:
        check_fields(self)

    def resolved(self, robot: int) -> "TopicSettings":
        from dataclasses import replace

        return self if self.namespace else replace(self, namespace=f"/robot{robot}")

    def topic(self, name: str) -> str:
        ns = self.namespace.rstrip("/")
        return f"{ns}/{name}" if ns else f"/{name}"


@dataclass(frozen=True)
class ExploreSettings:
    """When the exploration node decides and talks (decisions are asynchronous, as on a real robot).
    Its seconds are its clock's: the wall clock on a real robot, the simulated time under a lockstep
    `ros2 sim` (whose syncs drive the node)."""

    extent: tuple[float, float, float, float] | None = opt(
        None, flag="--extent", unit="m", cli_type=str, parse=_extent, show=lambda e: ",".join(f"{v:g}" for v in e),
        help="X0,Y0,X1,Y1 in metres in the map frame: the area the team explores (every robot of a team gives the same "
             "one, so their graphs share node ids). Default: the first map's bounds (right when the map covers the "
             "site, as a prior map or the simulator's does; a growing SLAM map needs it given).")
    cell_size: float = opt(0.4, flag="--cell-size", unit="m", lo=0.05, hi=2.0,
                           help="Planning cells the SLAM map is resampled to (any resolution in; a cell with a wall "
                                "pixel is a wall).")
    arrive_m: float = opt(0.6, flag="--arrive", unit="m", lo=0, lo_open=True,
                          help="A goal counts as reached within this distance: the node decides its next one.")
    map_wait_s: float = opt(2.0, flag="--map-wait", unit="s", lo=0, hi=60,
                            help="On reaching a goal, wait up to this long for a map stamped at or after the pose that "
                                 "reached it (the map with the view from the goal, as `run`'s robots sense at a node "
                                 "before deciding), then decide on the map there is; 0: decide at once.")
    goal_timeout_s: float = opt(60.0, flag="--goal-timeout", unit="s", lo=0, lo_open=True,
                                help="Decide again after this long on one goal (a goal Nav2 cannot reach).")
    send_period_s: float = opt(1.0, flag="--send-period", unit="s", lo=0, lo_open=True,
                               help="Team messages go out on this period, and whenever the planner's message changes.")
    decide_period_s: float = opt(0.1, flag="--tick", unit="s", lo=0.01, hi=5,
                                 help="How often the node checks its triggers (map, pose, messages).")
    graph: str = opt("auto", flag="--graph", choices=GRAPH_SOURCES, help=(
        "Where the waypoint nodes stand: sim (the graph `ros2 sim` announces; without it, as map), map (placed on "
        "this robot's own map as it grows: behind doors, along corridors), lattice (the paper's plain 4 m lattice, "
        "which misses corridors off it), auto (sim against `ros2 sim`, else map)."))

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class SimSettings:
    """The bwexplore world as a ROS 2 simulator: continuous time, robots moving at a set speed."""

    speed_mps: float = opt(1.0, flag="--speed", unit="m/s", lo=0, lo_open=True, help="Robot speed (simulated time).")
    time_scale: float = opt(1.0, flag="--time-scale", lo=0, lo_open=True, hi=100,
                            help="Simulated seconds per wall-clock second (8: eight times faster than real time); "
                                 "with --clock lockstep the most: slower while the nodes decide.")
    max_time_s: float = opt(1800.0, flag="--max-time", unit="s", lo=0, lo_open=True,
                            help="Simulated seconds before the episode is cut off.")
    scan_every_m: float = opt(0.8, flag="--scan-every", unit="m", lo=0, lo_open=True,
                              help="A scan each time a robot has moved this far (and on arrival).")
    clock: str = opt("lockstep", flag="--clock", choices=CLOCKS,
                     help="lockstep: the clock runs in syncs (every --publish-period of simulated time, and at each "
                          "arrival); each ends when every live node has acted on it, so the nodes decide on the same "
                          "inputs at the same simulated times however loaded the machine is, and the same seed gives "
                          "the same episode; steps: syncs only when every moving robot has arrived, so all decide "
                          "at once, as `run`'s steps (to compare the nodes with `run`); realtime: the clock runs on "
                          "the wall clock times --time-scale whatever the nodes do, as a real robot's would.")
    decision_wait_s: float = opt(30.0, flag="--decision-wait", unit="s", lo=0, lo_open=True, hi=3600,
                                 help="With --clock lockstep: wall seconds a sync waits at most for a live node to act "
                                      "on it (a node that is killed is let go when its liveliness lapses, --lease); "
                                      "past it the clock runs on and the summary counts it in clock_hold_timeouts.")
    publish_period_s: float = opt(0.5, flag="--publish-period", unit="s", lo=0.05,
                                  help="Simulated seconds between map publications (maps go out only when they "
                                       "changed); with --clock lockstep, between syncs.")

    def __post_init__(self) -> None:
        check_fields(self)
