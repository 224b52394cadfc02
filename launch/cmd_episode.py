"""The episode commands: `sim` (one process), `run` (world + N robot processes on this machine),
and the two halves of a distributed run, `world` and `robot`. Their settings options come from
``launch.settings.RunSettings`` (declared once there); what they print, from ``launch.report``."""

from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer

from launch import options as O
from launch.options import check_router_access
from launch.command import err_console, user_errors, with_scenario
from launch.report import (check_memory, export_mcap_file, mcap_recording, print_header, print_outputs, print_summary,
                           progress_line, write_summary)
from launch.settings import RunSettings, UsageError
from launch.spec import takes
from launch.webview import hosts_web_viewer


@user_errors
@with_scenario
@hosts_web_viewer
@takes(RunSettings, exclude=("deadline_s", "lease_s"))
def sim(
    ctx: typer.Context,
    s: RunSettings,
    summary_json: Optional[Path] = O.SummaryOpt,
    scenario: Optional[str] = O.ScenarioOpt,
    image: Optional[Path] = O.ImageOpt,
    mcap: Optional[Path] = O.McapOpt,
    viewer_host: str = O.ViewerHostOpt,
    viewer_linger: Optional[float] = O.ViewerLingerOpt,
    quiet: bool = O.QuietOpt,
    ros2: bool = typer.Option(False, "--ros2", help="Publish the run live as ROS 2 topics (the MCAP export's, frame "
                              "map; see docs/ros2.md): RViz2 or Foxglove on this network shows it as it happens (the run "
                              "waits up to 3 s for one to be discovered). Needs the [ros2] extra."),
) -> None:
    """Run one episode in this process (no Zenoh): the simulation core with the channel's link model."""
    record, tmp_rrd = mcap_recording(s.recording.record, mcap)
    rcfg = O.recorder_config(record, s.recording.viewer)
    if image is not None:
        O.check_output(image, "--image")
    recorder = None
    if rcfg is not None:  # started first: it imports Rerun while this process loads and builds the episode
        from launch.recording import EpisodeRecorder

        recorder = EpisodeRecorder(rcfg, s.team.robots)
    try:
        from agent.episode import Episode, EpisodeConfig
        from agent.inference import limit_blas_threads
        from agent.planners import check_planner, make_planner
        from world.core import progress

        limit_blas_threads()  # the whole team plans in this process

        check_planner(s.team.planner, s.team.checkpoint, message_ablation=s.team.message_ablation,
                      message_format=s.team.message_format)
        if ros2:
            from launch.ros2 import require_rclpy

            require_rclpy()  # before the episode: one line when the extra is missing
        gmap = s.map.load()
        print_header("sim", s, gmap)
    except BaseException:
        if recorder is not None:
            recorder.abort()  # a bad input leaves no recording behind
        raise
    t0 = time.perf_counter()
    attached = False
    try:
        ep = Episode(gmap, lambda i: make_planner(s.team.planner, s.team.checkpoint, s.team.message_ablation,
                                                  s.team.message_format),
                     EpisodeConfig(n_robots=s.team.robots, seed=s.seed, world=s.world, link=s.link,
                                   send_policy=s.team.send_policy))
        if recorder is not None:
            recorder.attach(ep, {"command": "sim", **s.describe()})
            attached = True
        live = None
        if ros2:
            from launch.ros2.live import LiveTopics

            live = LiveTopics(gmap.shape, gmap.cell_size, gmap.origin_xy, s.team.robots)
            live.wait_for_viewer()  # a viewer already running gets the run from its first step
            live.attach(ep)
        line = progress_line(s.world.max_steps, quiet)
        try:
            summary = ep.run(progress=(lambda step: line(step, progress(ep.core))) if line else None)
        finally:
            if live is not None:
                live.close()
        if live is not None:
            summary["ros2_steps_published"] = live.published
        if line:
            sys.stderr.write("\n")
    except BaseException:
        if recorder is not None:
            if not attached:
                recorder.abort()  # nothing of the episode was recorded: leave no file
            else:
                with contextlib.suppress(Exception):  # keep what was recorded; the run's own error wins
                    recorder.close()
        raise
    if recorder is not None:
        recorder.close()
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    summary["map"] = s.map.name
    if mcap is not None:
        summary["mcap"] = str(export_mcap_file(record, mcap, tmp_rrd))
    elif record is not None:
        summary["recording"] = str(record)
    print_summary(summary)
    write_summary(summary, summary_json)
    print_outputs(summary, summary_json)
    if image is not None:
        from world.images import draw_episode, write_rgb

        xy = [ep.world.node_xy[t] for t in ep.world.trajectories]
        try:
            write_rgb(str(image), draw_episode(gmap.occupied, [r.belief.grid for r in ep.robots], xy, gmap.cell_size))
        except OSError as exc:
            raise UsageError(str(exc)) from None


def _faults(kill: list[str], stall: list[str], n: int, max_steps: int | None = None):
    from launch.run import Faults

    f = Faults()
    try:
        for k in kill:
            i, at = k.split("@")
            f.kill[int(i)] = int(at)
        for k in stall:
            i, rest = k.split("@")
            at, secs = rest.split(":")
            f.stall[int(i)] = (int(at), float(secs))
    except ValueError:
        raise UsageError("faults are --kill I@STEP and --stall I@STEP:SECONDS, e.g. --kill 2@10 --stall 1@5:3") from None
    bad = [i for i in list(f.kill) + list(f.stall) if not 0 <= i < n]
    if bad:
        raise UsageError(f"fault names robot(s) {bad}, but robots are 0..{n - 1}")
    neg = [k for k in kill + stall if int(k.split("@")[1].split(":")[0]) < 0]
    if neg or any(secs <= 0 for _, secs in f.stall.values()):
        raise UsageError(f"fault steps must be >= 0 and stall seconds > 0, got {' '.join(neg) or stall}")
    late = [k for k in kill + stall if max_steps is not None and int(k.split("@")[1].split(":")[0]) >= max_steps]
    if late:
        raise UsageError(f"fault(s) {' '.join(late)} can never fire: the episode has at most --max-steps {max_steps} "
                         f"steps (0..{max_steps - 1})")
    return f


@user_errors
@with_scenario
@takes(RunSettings, exclude=("team.planner", "team.checkpoint", "team.message_ablation", "team.message_format"))
def world(
    ctx: typer.Context,
    s: RunSettings,
    listen: str = typer.Option("tcp/127.0.0.1:7447", "--listen", help="Zenoh endpoint the world's router listens on."),
    connect: Optional[str] = typer.Option(None, "--connect", help="Zenoh endpoint(s) of another router (e.g. a zenohd), comma separated."),
    summary_json: Optional[Path] = O.SummaryOpt,
    scenario: Optional[str] = O.ScenarioOpt,
    users: Optional[Path] = typer.Option(None, "--users", help="Required unless --insecure: the users file, one line per user, robotI:PASSWORD for each robot I and operator:PASSWORD (chmod 600). Every session must authenticate, and robot I may use only its own keys. Each robot reads its user and password from BWEXPLORE_ZENOH_USER / BWEXPLORE_ZENOH_PASSWORD in its environment."),
    insecure: bool = typer.Option(False, "--insecure", help="No authentication or access control: any session on the port reads and writes every key (debugging only)."),
    recording_id: str = O.RecordingIdOpt,
    tls: Optional[Path] = O.TlsOpt,
) -> None:
    """The world server: true map, motion, sensing, clock, and the radio channel (Zenoh router).

    Secure by default: give --users FILE (lines robotI:PASSWORD, operator:PASSWORD) and start each
    robot with BWEXPLORE_ZENOH_USER=robotI and BWEXPLORE_ZENOH_PASSWORD=... in its environment."""
    from agent.inference import limit_blas_threads
    from launch.run import serve_world

    limit_blas_threads()  # the world process: one BLAS thread, as each robot's
    check_router_access("world", listen, users, insecure, s.team.robots)
    O.check_tls(tls, [listen], "--listen", router=True)
    serve_world(s, [listen], connect.split(",") if connect else None, users,
                O.recorder_config(s.recording.record, s.recording.viewer, recording_id), summary_json, tls=tls)


@user_errors
@takes(RunSettings, include=("team", "seed", "recording"))
def robot(
    s: RunSettings,
    id: int = typer.Option(..., "--id", help="This robot's index, 0..N-1."),
    connect: str = typer.Option("tcp/127.0.0.1:7447", "--connect", help="Zenoh endpoint of the world's router (or a zenohd)."),
    recording_id: str = O.RecordingIdOpt,
    tls: Optional[Path] = O.TlsOpt,
) -> None:
    """One robot process: belief, graph, planner; talks only through its own Zenoh keys. The map
    shape and the lattice spec come from the world with the first scan."""
    from agent.inference import limit_blas_threads
    from agent.node import RobotProcessConfig
    from agent.planners import check_planner
    from launch.run import robot_main

    limit_blas_threads()  # the robot process: its planner's products are tiny (agent.inference)
    t = s.team
    check_planner(t.planner, t.checkpoint)
    if not 0 <= id < t.robots:
        raise UsageError(f"--id must be in 0..{t.robots - 1}, got {id}")
    O.check_tls(tls, connect.split(","), "--connect", router=False, robot=id)
    robot_main(RobotProcessConfig(id, t.robots, t.planner, s.seed, tuple(connect.split(",")), t.checkpoint,
                                  recorder=O.recorder_config(s.recording.record, s.recording.viewer, recording_id),
                                  message_ablation=t.message_ablation, message_format=t.message_format,
                                  tls=str(tls) if tls else None))


@user_errors
@with_scenario
@hosts_web_viewer
@takes(RunSettings)
def run(
    ctx: typer.Context,
    s: RunSettings,
    port: Optional[int] = typer.Option(None, "--port", min=1, max=65535, help="Loopback TCP port of the world's Zenoh router (default: a free one)."),
    kill: list[str] = typer.Option([], "--kill", help="Fault: SIGKILL robot I when step STEP starts, as I@STEP (repeatable)."),
    stall: list[str] = typer.Option([], "--stall", help="Fault: freeze robot I for SECONDS from step STEP, as I@STEP:SECONDS (repeatable)."),
    timeout: float = typer.Option(1800.0, "--timeout", help="Give up after this many wall-clock seconds (> 0, finite)."),
    scenario: Optional[str] = O.ScenarioOpt,
    insecure: bool = typer.Option(False, "--insecure", help="No authentication or access control (debugging only)."),
    tls: bool = typer.Option(False, "--tls", help="Zenoh over mutual TLS on loopback, with fresh certificates made in "
                             "the run's temp folder (what `world/robot --tls` do across hosts)."),
    ros2: bool = typer.Option(False, "--ros2", help="Publish the run live as ROS 2 topics (as sim --ros2: the world "
                              "process the world's, each robot process its own belief and graph). Needs the [ros2] extra."),
    mcap: Optional[Path] = O.McapOpt,
    viewer_host: str = O.ViewerHostOpt,
    viewer_linger: Optional[float] = O.ViewerLingerOpt,
    quiet: bool = O.QuietOpt,
    summary_json: Optional[Path] = O.SummaryOpt,
) -> None:
    """Launch the world server and N robot processes over Zenoh on this machine; print the summary.

    By default every process gets its own credentials and the world's router lets robot i publish
    only on its own outbox/action keys and subscribe only to its own scan/inbox keys."""
    if not 0 < timeout < float("inf"):  # nan and inf too
        raise UsageError(f"--timeout must be a positive, finite number of seconds, got {timeout}")
    from agent.planners import check_planner
    from comms.zenoh_io import free_port, port_in_use
    from launch.run import launch

    check_planner(s.team.planner, s.team.checkpoint, load=True, message_ablation=s.team.message_ablation,
                  message_format=s.team.message_format)
    gmap = s.map.load()  # fail here, with a clear error, not inside a child (which inherits it)
    if ros2:
        from launch.ros2 import require_rclpy

        require_rclpy()
    faults = _faults(kill, stall, s.team.robots, s.world.max_steps)
    check_memory(s.team.planner, s.team.robots)
    if port is None:
        port = free_port()
    elif port_in_use(port):
        raise UsageError(f"port {port} is in use on 127.0.0.1; pick another --port or leave it out")
    record, tmp_rrd = mcap_recording(s.recording.record, mcap)
    if record != s.recording.record:
        s = replace(s, recording=replace(s.recording, record=record))
    O.recorder_config(record, s.recording.viewer)  # validate before anything starts
    print_header("run", s, gmap)
    t0 = time.perf_counter()
    try:
        line = progress_line(s.world.max_steps, quiet)
        summary = launch(s, port, faults, timeout, secure=not insecure, gmap=gmap, progress=line, tls=tls, ros2=ros2)
        if line:
            sys.stderr.write("\n")
    except KeyboardInterrupt:
        err_console.print("interrupted: all processes stopped")
        raise typer.Exit(130) from None
    except (TimeoutError, RuntimeError) as exc:
        raise UsageError(str(exc)) from None
    summary["planner"] = s.team.planner
    summary["map"] = s.map.name
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    if mcap is not None:
        summary["mcap"] = str(export_mcap_file(record, mcap, tmp_rrd))
        if tmp_rrd:
            summary.pop("recording", None)
    print_summary(summary)
    write_summary(summary, summary_json)
    print_outputs(summary, summary_json)
