"""`bwexplore ros2 ...`: the exploration node of one real robot, and the world as a ROS 2 simulator.
The flags come from the settings they fill (``launch.settings``, ``launch.ros2.settings``); rclpy
is imported only when a command runs (``launch.ros2.require_rclpy``: one line when it is missing)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from launch import options as O
from launch.options import check_router_access
from launch.command import console, err_console, user_errors
from launch.ros2.settings import ExploreSettings, SimSettings, TopicSettings
from launch.settings import RunSettings, UsageError
from launch.spec import takes

ros2_app = typer.Typer(no_args_is_help=True, help="ROS 2: an exploration node for real robots, and a ROS 2 simulator.")


@ros2_app.command("explore")
@user_errors
@takes(RunSettings, include=("team", "seed", "link"), into="s")
@takes(ExploreSettings, into="ex")
@takes(TopicSettings, into="topics")
def explore(
    s: RunSettings,
    ex: ExploreSettings,
    topics: TopicSettings,
    robot: int = typer.Option(..., "--robot", help="This robot's index I in the team, 0..N-1 (topics default to /robotI)."),
    connect: Optional[str] = typer.Option(None, "--connect", help="Zenoh endpoint(s), comma separated: the `ros2 sim` "
                                          "router (default tcp/127.0.0.1:7447), or (with --peer) team mates' endpoints "
                                          "or a zenohd router (default: none)."),
    peer: bool = typer.Option(False, "--peer", help="A real team with no world process: deliver to team mates' inboxes "
                              "directly, through this robot's own copy of the link model (the --bandwidth, --loss, ... "
                              "flags emulate a radio; ideal by default)."),
    listen: Optional[str] = typer.Option(None, "--listen", help="With --peer: Zenoh endpoint this robot listens on for "
                                         "its team mates (e.g. tcp/0.0.0.0:7450)."),
) -> None:
    """The exploration node of one robot: SLAM map and pose in, goal_pose out, team messages over Zenoh.

    Credentials for a secure `ros2 sim` (or router) come from BWEXPLORE_ZENOH_USER / BWEXPLORE_ZENOH_PASSWORD."""
    from agent.inference import limit_blas_threads
    from agent.planners import check_planner
    from launch.ros2 import require_rclpy
    from launch.ros2.explore import TeamMember, run_explore
    from launch.ros2.radio import RadioConfig

    limit_blas_threads()  # the robot's exploration process (agent.inference)

    t = s.team
    if not 0 <= robot < t.robots:
        raise UsageError(f"--robot must be in 0..{t.robots - 1} (--robots {t.robots}), got {robot}")
    if listen is not None and not peer:
        raise UsageError("--listen goes with --peer (against `ros2 sim` the node is a client of its router)")
    if not peer and s.link != type(s.link)():
        raise UsageError("link flags shape a --peer team's own radio; against `ros2 sim` the simulator's link applies")
    if peer and ex.graph == "sim":
        raise UsageError("--graph sim is the graph `ros2 sim` announces; a --peer team places its nodes on its maps (--graph map)")
    require_rclpy()
    check_planner(t.planner, t.checkpoint, load=True, message_format=t.message_format)
    endpoints = tuple(connect.split(",")) if connect else (() if peer else ("tcp/127.0.0.1:7447",))
    radio = RadioConfig("peer" if peer else "world", endpoints, tuple(listen.split(",")) if listen else (),
                        s.link, s.seed, s.lease_s or 3.0)
    member = TeamMember(robot, t.robots, t.planner, t.checkpoint, t.message_format, s.seed)
    final = run_explore(member, topics, ex, radio, log=lambda m: err_console.print(m, highlight=False))
    console.print(f"robot {robot}: {final.get('decisions', 0)} decisions, state {final['state']}, ended by "
                  f"{final['ended_by']}; messages {final['messages']}", highlight=False)


@ros2_app.command("sim")
@user_errors
@takes(RunSettings, include=("map", "team.robots", "world.threshold", "link", "seed", "lease_s"), into="s")
@takes(SimSettings, into="sim")
def sim(
    s: RunSettings,
    sim: SimSettings,
    listen: str = typer.Option("tcp/127.0.0.1:7447", "--listen", help="Zenoh endpoint of the team's router (the explore "
                               "nodes --connect here)."),
    users: Optional[Path] = typer.Option(None, "--users", help="Required unless --insecure: the users file (robotI:PASSWORD "
                                         "per robot; see `bwexplore world --help`)."),
    insecure: bool = typer.Option(False, "--insecure", help="No authentication or access control (debugging only)."),
    summary_json: Optional[Path] = O.SummaryOpt,
) -> None:
    """The bwexplore world as a ROS 2 simulator: per robot its SLAM-like map, pose and odometry; robots follow goal_pose."""
    from agent.inference import limit_blas_threads
    from launch.ros2 import require_rclpy
    from launch.ros2.sim import RosSim

    limit_blas_threads()  # the simulator process, as `bwexplore world`
    check_router_access("ros2 sim", listen, users, insecure, s.team.robots)
    if summary_json is not None:
        O.check_output(summary_json, "--summary-json")
    require_rclpy()
    gmap = s.map.load()
    rs = RosSim(gmap, s.team.robots, s.world, s.link, s.seed, sim, [listen], users, s.lease_s or 3.0,
                log=lambda m: err_console.print(m, highlight=False))
    try:
        summary = rs.serve(summary_json)
    except TimeoutError as exc:
        raise UsageError(str(exc)) from None
    status = "[green]success[/]" if summary["success"] else "[red]not reached[/]"
    console.print(f"{status}: explored {summary['explored_rate'] * 100:.1f}% of {summary['explorable_area_m2']:.0f} m2 in "
                  f"{summary['sim_time_s']:.0f} simulated s (ended: {summary['done_reason']}); D = "
                  f"{summary['distance_max_m']:.1f} m; lost {summary['lost_robots'] or 'none'}; messages sent "
                  f"{summary['messages']['sent']}, delivered {summary['messages']['delivered']}", highlight=False)
