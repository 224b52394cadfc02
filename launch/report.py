"""What a command prints and writes about a run: its header, its summary table, its output files,
the live progress line, and the warnings checked before a run starts (message fit, memory)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

from rich.table import Table

from launch import options as O
from launch.command import console, err_console
from launch.settings import UsageError


def write_summary(summary: dict, path: Optional[Path]) -> None:
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=2))
    except OSError as exc:
        raise UsageError(f"{path}: cannot write summary ({exc.strerror})") from None


def message_fit_warning(planner: str, link, gmap, message_format: str = "f32") -> str | None:
    """A warning when the planner's messages cannot fit the link's per-message cap (every one of them
    would be dropped), from a real encoded message of that planner on this map."""
    if link.max_message_bytes is None:
        return None
    from agent.planners import message_bytes

    size = message_bytes(planner, gmap.shape, message_format, truth=gmap.occupied)
    if size <= link.max_message_bytes:
        return None
    if planner == "mtsp-delta":
        return (f"mtsp-delta's key frames are about {size} B (the whole map known) but the link carries at most "
                f"{link.max_message_bytes} B per message: key frames will be dropped for size, so a lost delta never heals")
    fmt = f" ({message_format})" if message_format != "f32" else ""
    return (f"{planner}'s messages{fmt} are about {size} B but the link carries at most {link.max_message_bytes} B per "
            "message: every message will be dropped for size (the robots explore without hearing each other)")


WORLD_PROCESS_MB = 150  # PSS, measured (each planner's robot process: agent.planners.PLANNERS)


def check_memory(planner: str, robots: int) -> None:
    """A distributed run holds one process per robot: refuse one that cannot fit in the free memory,
    say so up front (measured per-process sizes; forked processes share the rest)."""
    from agent.planners import PLANNERS

    per_robot = PLANNERS[planner].process_mb
    need = WORLD_PROCESS_MB + robots * per_robot
    avail = None
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) // 1024
    except OSError:
        return
    if avail is None:
        return
    if need > avail:
        raise UsageError(f"{robots} robot processes ({planner}, ~{per_robot} MB each) plus the "
                         f"world need ~{need:,} MB but {avail:,} MB are available; use fewer robots, or `bwexplore sim` "
                         "(one process)")
    if need > 0.6 * avail:
        err_console.print(f"[yellow]warning:[/] {robots} robot processes need ~{need:,} MB of the {avail:,} MB available")


def progress_line(max_steps: int, quiet: bool):
    """A live one-line progress report on a terminal, ``show(step, world.core.progress(...))``;
    None when quiet or when stderr is not a terminal (logs, pipes, CI)."""
    if quiet or not sys.stderr.isatty():
        return None

    def show(step: int, p: dict) -> None:
        sys.stderr.write(f"\rstep {step:4d}/{max_steps}  explored {p.get('explored', 0) * 100:5.1f}%  "
                         f"delivered {p.get('delivered', 0):6d}  dropped {p.get('dropped', 0):6d}  "
                         f"missed deadlines {p.get('missed', 0)}")
        sys.stderr.flush()

    return show


def print_header(command: str, s, gmap=None) -> None:
    """What the run is about to do: map, team, link (so a preset that drops everything shows up front)."""
    link = ", ".join(f"{k}={v}" for k, v in s.link.describe().items() if v not in (None, 0, 0.0)) or "ideal"
    abl = f", message ablation {s.team.message_ablation}" if s.team.message_ablation else ""
    abl += f", messages {s.team.message_format}" if s.team.message_format != "f32" else ""
    console.print(f"[bold]{command}[/]: map {s.map.name} | {s.team.robots} x {s.team.planner}{abl} | seed {s.seed} | "
                  f"theta {s.world.threshold}, max {s.world.max_steps} steps | link: {link}", highlight=False)
    warn = message_fit_warning(s.team.planner, s.link, gmap, s.team.message_format) if gmap is not None else None
    if warn:
        err_console.print(f"[yellow]warning:[/] {warn}", highlight=False)


def check_mcap_output(mcap: Path) -> None:
    if mcap.suffix != ".mcap":
        raise UsageError(f"--mcap {mcap}: the file must end in .mcap")
    O.check_output(mcap, "--mcap")


def mcap_recording(record: Optional[Path], mcap: Optional[Path]) -> tuple[Optional[Path], Optional[Path]]:
    """--mcap is "record, then convert" (one mechanism: a killed robot's part still gives a readable
    file): without --record the run records to a temporary .rrd. Returns (record path, temp folder)."""
    if mcap is None:
        return record, None
    check_mcap_output(mcap)
    if record is not None:
        return record, None
    import atexit
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="bwexplore-mcap-"))
    atexit.register(shutil.rmtree, tmp, True)  # also when the run fails: nothing left behind
    return tmp / "run.rrd", tmp


def export_mcap_file(rrd: Path, mcap: Path, tmp: Optional[Path] = None, compression: str = "zstd") -> Path:
    from launch.ros2_export import export_mcap

    try:
        st = export_mcap(rrd, mcap, compression=compression)
    finally:
        if tmp is not None:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    console.print(f"wrote {mcap}: {st['messages']} ROS 2 messages on {len(st['topics'])} topics, {st['steps']} steps, "
                  f"{st['bytes']:,} B ({st['bytes_per_step']:,.0f} B/step; the Rerun recording: "
                  f"{st['rrd_bytes_per_step']:,.0f} B/step)", highlight=False)
    return mcap


def print_outputs(summary: dict, summary_json: Optional[Path]) -> None:
    for label, path in (("summary", summary_json), ("recording", summary.get("recording")), ("mcap", summary.get("mcap")),
                        ("logs", summary.get("logs"))):
        if path:
            console.print(f"{label}: {path}", highlight=False)


def print_summary(summary: dict) -> None:
    t = Table(title=f"{summary['planner']} | {summary['robots']} robots | map {summary['map']} | seed {summary['seed']}")
    for col in ("robot", "distance (m)", "upload (B)", "download (B)", "dropped (copies)", "plan time (ms/step)",
                "missed deadlines"):
        t.add_column(col, justify="right")
    drops = summary.get("drops_per_robot") or [None] * summary["robots"]
    missed = summary.get("missed_deadlines") or [0] * summary["robots"]
    for i in range(summary["robots"]):
        lost = " (lost)" if i in summary.get("lost_robots", []) else ""
        t.add_row(f"{i}{lost}", f"{summary['distance_per_robot_m'][i]:.1f}", f"{summary['upload_bytes'][i]:,}",
                  f"{summary['download_bytes'][i]:,}", "-" if drops[i] is None else str(drops[i]),
                  f"{summary['planning_time_s_per_robot'][i] * 1e3:.2f}", str(missed[i]))
    console.print(t)
    if summary["steps"] == 0 and summary["success"]:
        console.print(f"[yellow]warning:[/] the {summary['robots']} robots' first scans already cover theta: start "
                      "positions spread over most of this map (too many robots for its start area); use fewer robots")
    if any(summary.get("outages") or []):
        console.print(f"outages (lost, then rejoined) per robot: {summary['outages']}")
    events = summary.get("planner_events_per_robot") or []
    if any(any(e.values()) for e in events):
        console.print("planner rule overrides per robot: " + "; ".join(
            f"{i}: " + ", ".join(f"{k} {v}" for k, v in e.items()) for i, e in enumerate(events)))
    for f in summary.get("faults") or []:
        extra = f" for {f['seconds']:g} s" if f["fault"] == "stall" else ""
        fired = "never fired" if f["fired_step"] is None else f"fired at step {f['fired_step']}"
        console.print(f"fault: {f['fault']} robot {f['robot']} at step {f['at_step']}{extra}: {fired}; {f['effect']}")
    from_load = summary.get("missed_deadlines_from_load", missed)
    if any(from_load):
        console.print(f"[yellow]warning:[/] {sum(from_load)} missed deadlines (robots held position) not caused by an "
                      "injected fault: D depends on this machine's load; a longer --deadline or fewer robots per core avoids it")
    status = "[green]success[/]" if summary["success"] else "[red]not reached[/]"
    why = {"theta": "", "nothing_left": ", ended: nothing the team can reach is left",
           "max_steps": ", ended: --max-steps", "all_lost": ", ended: every robot lost"}.get(summary.get("done_reason"), "")
    console.print(
        f"{status}: explored {summary['explored_rate'] * 100:.1f}% of the explorable "
        f"{summary.get('explorable_area_m2', 0):.0f} m2 (free {summary.get('free_area_m2', 0):.0f} m2; theta "
        f"{summary['threshold']}) in {summary['steps']} steps{why}; D = max distance {summary['distance_max_m']:.1f} m; "
        f"messages sent {summary['messages']['sent']}, delivered {summary['messages']['delivered']}, "
        f"dropped {sum(summary['messages']['dropped'].values())}"
    )
