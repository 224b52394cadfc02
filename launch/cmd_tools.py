"""The commands around runs: link presets, recordings (render, export, view) and maps (generate, show)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from launch import options as O
from launch.command import console, user_errors
from launch.report import check_mcap_output, export_mcap_file
from launch.settings import UsageError
from launch.settings import MapSettings
from launch.spec import takes


def scenarios() -> None:
    """List the shipped link presets (use with --scenario NAME on sim, run, world)."""
    from launch.options import list_scenarios

    t = Table(title="link scenarios")
    for col in ("name", "settings", "source"):
        t.add_column(col)
    for name, note, settings in list_scenarios():
        t.add_row(name, ", ".join(f"{k}={v}" for k, v in settings.items()), note)
    console.print(t)


@user_errors
def render(
    file: Path = typer.Argument(..., help="A recording written with --record."),
    out: Path = typer.Option(Path("run.mp4"), "--out", help="Video to write: .mp4 or .gif."),
    fps: int = typer.Option(8, "--fps", help="Frames (steps) per second."),
) -> None:
    """Render a recording's world view (map, explored area, trajectories) to a video, one frame per step."""
    from launch.recording import render as render_video

    if not file.exists():
        raise UsageError(f"{file}: recording not found")
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise UsageError(f"--out {out}: use a .mp4 or .gif file name")
    if fps < 1:
        raise UsageError(f"--fps must be >= 1, got {fps}")
    O.check_output(out, "--out")
    try:
        n = render_video(file, out, fps)
    except (StopIteration, KeyError, ValueError) as exc:
        raise UsageError(f"{file}: not a bwexplore recording with a world view ({exc})") from None
    console.print(f"wrote {n} frames to {out}")


@user_errors
def export(
    file: Path = typer.Argument(..., help="A recording written with --record (sim, or the merged file of run)."),
    mcap: Path = typer.Option(..., "--mcap", help="MCAP file to write (ROS 2 messages, CDR; open in Foxglove or `ros2 bag play`)."),
    compression: str = typer.Option("zstd", "--compression", help="Chunk compression: zstd (smallest), lz4 or none."),
) -> None:
    """Export a recording to MCAP with standard ROS 2 messages: /world/map and /robot_I/belief
    (nav_msgs/OccupancyGrid), /robot_I/pose (PoseStamped), /robot_I/path (nav_msgs/Path),
    /robot_I/graph and /channel/links (visualization_msgs/MarkerArray), /channel/stats."""
    from launch.ros2_export import COMPRESSIONS

    if compression not in COMPRESSIONS:
        raise UsageError(f"--compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    check_mcap_output(mcap)
    export_mcap_file(file, mcap, compression=compression)


@user_errors
def maps_generate(
    count: int = typer.Option(10, "--count", help="How many maps to write (>= 1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first map; map k uses seed + k."),
    out: Path = typer.Option(Path("maps"), "--out", help="Folder for the map files (created if missing)."),
    style: str = typer.Option("dungeon", "--style", help="dungeon: the paper's kind (PNG, 100 m, 0.2 m px); office: "
                              "corridors 1-2.5 m, doors 0.8-1 m, rooms 3-10 m, halls, clutter (30-60 m a side); "
                              "warehouse: racks, 1.5-3 m aisles, an office corner, docks. Buildings are written as "
                              "map_server YAML + PGM (0.05 m px) with their start in the YAML (bwexplore_start)."),
    size: Optional[str] = typer.Option(None, "--size", help="Buildings only: WIDTH,HEIGHT in metres (default: drawn from the seed)."),
) -> None:
    """Write seeded maps: dungeons in the paper's PNG format, or buildings as ROS map_server YAML + PGM."""
    import numpy as np

    from world.buildings import STYLES, generate_building
    from world.maps import generate_dungeon

    if count < 1:
        raise UsageError(f"--count must be >= 1, got {count}")
    if style not in ("dungeon", *STYLES):
        raise UsageError(f"--style must be one of dungeon, {', '.join(STYLES)}; got {style!r}")
    size_m = None
    if size is not None:
        if style == "dungeon":
            raise UsageError("--size applies to --style office or warehouse (dungeons are the paper's 100 m)")
        try:
            size_m = tuple(float(v) for v in size.split(","))
        except ValueError:
            size_m = ()
        if len(size_m) != 2 or not all(np.isfinite(v) and v > 0 for v in size_m):
            raise UsageError(f"--size must be WIDTH,HEIGHT in metres, e.g. 40,30; got {size!r}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{out}: cannot create folder ({exc.strerror})") from None
    for k in range(count):
        if style == "dungeon":
            generate_dungeon(seed + k).to_paper_png(out / f"dungeon_{seed + k:05d}.png")
        else:
            generate_building(style, seed + k, size_m).write(out / f"{style}_{seed + k:05d}.yaml")
    console.print(f"wrote {count} {style} maps to {out}/")


@user_errors
@takes(MapSettings, include=("cell_size", "start"), into="where")
def maps_show(
    where: MapSettings,
    file: Path = typer.Argument(..., help="Map file to draw: the paper's PNG, a plain PNG/NPY with --cell-size, or a map_server YAML."),
    out: Path = typer.Option(Path("preview.png"), "--out", help="PNG to write."),
    graph: bool = typer.Option(True, "--graph/--no-graph", help="Draw the waypoint graph the team can reach (nodes, edges) and what it can see."),
) -> None:
    """Draw a map (walls, free space, unknown, start region, and its graph) to a PNG and print its statistics."""
    from world.images import write_rgb
    from world.maps import draw_map, load_map

    m = load_map(file, where.cell_size, where.start)
    img = draw_map(m)
    stats = ""
    if graph:
        from world.viz_graph import draw_graph

        img, info = draw_graph(m)
        stats = (f", graph {info['nodes']} nodes ({info['second']} second nodes in squares), explorable "
                 f"{info['explorable_m2']:.0f} of {info['free_m2']:.0f} m2 free")
    O.check_output(out, "--out")
    try:
        write_rgb(str(out), img)
    except OSError as exc:
        raise UsageError(str(exc)) from None
    w, h = m.size_m
    x0, y0 = m.origin_xy
    console.print(f"{file}: {m.shape[1]}x{m.shape[0]} cells of {m.cell_size} m ({w:.0f} x {h:.0f} m, origin {x0:g}, {y0:g}), "
                  f"free {m.free_count / m.occupied.size * 100:.1f}%, start region {int(m.start_mask.sum())} cells{stats} -> {out}")


@user_errors
def view(
    file: Path = typer.Argument(..., help="A recording written with --record (.rrd)."),
    port: int = typer.Option(9090, "--port", help="HTTP port of the web viewer; its gRPC proxy takes PORT+1."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on; 0.0.0.0 exposes the recording to the "
                             "network WITHOUT authentication."),
    linger: Optional[float] = typer.Option(None, "--linger", help="Stop after this many seconds (default: at Ctrl-C)."),
) -> None:
    """Serve a finished recording in Rerun's web viewer on this machine; open the printed address."""
    from launch.webview import view_recording

    view_recording(file, port, host, linger)


@user_errors
def certs(
    out: Path = typer.Option(..., "--out", help="Folder to write ca.pem, ca.key, router.pem, router.key into (created)."),
    host: list[str] = typer.Option(..., "--host", help="A name or address robots dial the world by (repeatable), e.g. "
                                   "--host world.lan --host 10.0.0.5."),
    robots: int = typer.Option(..., "--robots", "-n", min=1, help="Team size N: a certificate for each robot 0..N-1 "
                               "(mutual TLS: the world refuses a robot without one)."),
    days: int = typer.Option(365, "--days", min=1, help="Days the certificates are valid."),
) -> None:
    """Make a run's TLS certificates: a private authority and the world's certificate (for world/robot --tls)."""
    from comms.tls import TlsError, make_certs

    try:
        files = make_certs(out, host, robots, days)
    except TlsError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"--out {out}: {exc.strerror}") from None
    console.print(f"wrote {files.ca} (every robot needs it), {files.cert} and {files.key} (the world's, for "
                  f"{', '.join(host)}), robot0..{robots - 1}.pem/.key (robot I needs its own pair), {files.ca_key} (keep it "
                  "off the robots); keys are mode 0600", highlight=False)
