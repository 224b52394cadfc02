"""The `bwexplore` command line."""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import replace
from functools import wraps
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from launch import options as O
from launch.options import USER_ERRORS
from launch.settings import UsageError, apply_scenario, check_episode, link_from, settings_from
from launch.webview import hosts_web_viewer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Distributed multi-robot exploration under tight communication bandwidth.")
maps_app = typer.Typer(no_args_is_help=True, help="Generate and inspect maps.")
app.add_typer(maps_app, name="maps")
console = Console()
err_console = Console(stderr=True)


def user_errors(fn):
    """Turn user mistakes into one line on stderr and exit code 2, never a traceback."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except USER_ERRORS as exc:
            err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper


def with_scenario(fn):
    """Fill parameters from the --scenario file where no flag was given on the command line (flags
    win); the values are converted by the flags' own types (see launch.settings.apply_scenario)."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        return fn(*args, **apply_scenario(kwargs, kwargs["ctx"]))

    return wrapper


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
    fmt = f" ({message_format})" if planner == "learned" else ""
    return (f"{planner}'s messages{fmt} are about {size} B but the link carries at most {link.max_message_bytes} B per "
            "message: every message will be dropped for size (the robots explore without hearing each other)")


ROBOT_PROCESS_MB = {"greedy": 35, "frontier": 35, "mtsp": 80, "mtsp-delta": 80, "learned": 50, "learned-global": 55}  # PSS, measured
WORLD_PROCESS_MB = 150


def check_memory(planner: str, robots: int) -> None:
    """A distributed run holds one process per robot: refuse one that cannot fit in the free memory,
    say so up front (measured per-process sizes; forked processes share the rest)."""
    need = WORLD_PROCESS_MB + robots * ROBOT_PROCESS_MB.get(planner, 110)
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
        raise UsageError(f"{robots} robot processes ({planner}, ~{ROBOT_PROCESS_MB.get(planner, 110)} MB each) plus the "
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


@app.command()
@user_errors
@with_scenario
@hosts_web_viewer
def sim(
    ctx: typer.Context,
    robots: int = O.RobotsOpt,
    planner: str = O.PlannerOpt,
    map_file: Optional[Path] = O.MapOpt,
    generate: Optional[int] = O.GenerateOpt,
    cell_size: Optional[float] = O.CellSizeOpt,
    start: Optional[str] = O.StartOpt,
    seed: int = O.SeedOpt,
    threshold: float = O.ThresholdOpt,
    max_steps: int = O.MaxStepsOpt,
    bandwidth: Optional[str] = O.BandwidthOpt,
    burst: int = O.BurstOpt,
    latency: float = O.LatencyOpt,
    jitter: float = O.JitterOpt,
    loss: float = O.LossOpt,
    gilbert: Optional[str] = O.GilbertOpt,
    range_m: Optional[float] = O.RangeOpt,
    max_message_bytes: Optional[int] = O.MaxMsgOpt,
    queue: Optional[int] = O.QueueOpt,
    summary_json: Optional[Path] = O.SummaryOpt,
    scenario: Optional[str] = O.ScenarioOpt,
    image: Optional[Path] = O.ImageOpt,
    record: Optional[Path] = O.RecordOpt,
    mcap: Optional[Path] = O.McapOpt,
    viewer: Optional[str] = O.ViewerOpt,
    viewer_host: str = O.ViewerHostOpt,
    viewer_linger: Optional[float] = O.ViewerLingerOpt,
    checkpoint: Optional[Path] = O.CheckpointOpt,
    message_ablation: Optional[str] = O.MessageAblationOpt,
    message_format: str = O.MessageFormatOpt,
    quiet: bool = O.QuietOpt,
) -> None:
    """Run one episode in this process (no Zenoh): the simulation core with the channel's link model."""
    s = settings_from(locals())
    record, tmp_rrd = mcap_recording(record, mcap)
    rcfg = O.recorder_config(record, viewer)
    if image is not None:
        O.check_output(image, "--image")
    recorder = None
    if rcfg is not None:  # started first: it imports Rerun while this process loads and builds the episode
        from launch.recording import EpisodeRecorder

        recorder = EpisodeRecorder(rcfg, s.team.robots)
    try:
        from agent.episode import Episode, EpisodeConfig
        from agent.planners import check_planner, make_planner
        from world.core import progress

        check_planner(s.team.planner, s.team.checkpoint, message_ablation=s.team.message_ablation,
                      message_format=s.team.message_format)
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
                     EpisodeConfig(n_robots=s.team.robots, seed=s.seed, world=s.world, link=s.link))
        if recorder is not None:
            recorder.attach(ep, {"command": "sim", **s.describe()})
            attached = True
        line = progress_line(s.world.max_steps, quiet)
        summary = ep.run(progress=(lambda step: line(step, progress(ep.core))) if line else None)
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


def _episode_maps(maps: Optional[Path], count: Optional[int], generate: Optional[int], seed: int) -> list[str]:
    """The maps of a bench or sweep: the first ``count`` of a folder, or ``generate`` seeded ones."""
    from launch.bench import BenchError, list_maps

    if (maps is None) == (generate is None):
        raise UsageError("give exactly one of --maps DIR or --generate K")
    if count is not None and count < 1:
        raise UsageError(f"--count must be >= 1, got {count}")
    if generate is not None and generate < 1:
        raise UsageError(f"--generate must be >= 1, got {generate}")
    try:
        return list_maps(maps, count) if maps is not None else [f"generated:{seed + k}" for k in range(generate)]
    except BenchError as exc:
        raise UsageError(str(exc)) from None


def _int_list(text: str, flag: str) -> list[int]:
    try:
        vals = [int(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise UsageError(f"{flag} takes whole numbers, e.g. {flag} 4 8; got {text!r}") from None
    if not vals or min(vals) < 1:
        raise UsageError(f"{flag} needs robot counts >= 1, got {text!r}")
    return vals


@app.command()
@user_errors
@with_scenario
def bench(
    ctx: typer.Context,
    maps: Optional[Path] = typer.Option(None, "--maps", help="Folder of map files: the paper's PNGs, plain NPYs or map_server YAMLs (0.4 m cells)."),
    count: Optional[int] = typer.Option(None, "--count", help="Take the first K maps of --maps, in natural name order (1, 2, ..., 10, ...)."),
    generate: Optional[int] = typer.Option(None, "--generate", help="Instead of --maps: this many generated maps, seeds --seed, --seed+1, ..."),
    seed: int = typer.Option(0, "--seed", help="Base seed: map k's episodes use seed + k."),
    robots: str = typer.Option("4", "--robots", help="Robot counts, space or comma separated: --robots 4 8."),
    planners: str = typer.Option("mtsp frontier greedy", "--planners", help="Planners to compare, space or comma separated."),
    threshold: float = O.ThresholdOpt,
    max_steps: int = O.MaxStepsOpt,
    workers: int = typer.Option(max(1, (os.cpu_count() or 1)), "--workers", help="Parallel worker processes."),
    out: Path = typer.Option(Path("runs/bench"), "--out", help="Output folder (episodes/*.json, episodes.csv, table.md, plots)."),
    bandwidth: Optional[str] = O.BandwidthOpt,
    burst: int = O.BurstOpt,
    latency: float = O.LatencyOpt,
    jitter: float = O.JitterOpt,
    loss: float = O.LossOpt,
    gilbert: Optional[str] = O.GilbertOpt,
    range_m: Optional[float] = O.RangeOpt,
    max_message_bytes: Optional[int] = O.MaxMsgOpt,
    queue: Optional[int] = O.QueueOpt,
    scenario: Optional[str] = O.ScenarioOpt,
    checkpoint: Optional[Path] = O.CheckpointOpt,
    message_ablation: Optional[str] = O.MessageAblationOpt,
    message_format: str = O.MessageFormatOpt,
    oracle: bool = typer.Option(True, "--oracle/--no-oracle", help="Also compute each map's oracle reference (a plan on the known true map; cached per map, N and seed) and report D / D_oracle."),
) -> None:
    """Run every (map, planner, N) episode and write the paper's results table; reruns resume
    (an episode is reused only when every setting that made it matches)."""
    from agent.planners import check_options, check_planner, planner_names
    from launch.bench import BenchSpec, run_bench

    names = _episode_maps(maps, count, generate, seed)
    ns = _int_list(robots, "--robots")
    ps = planners.replace(",", " ").split()
    bad = [p for p in ps if p not in planner_names()]
    if bad or not ps:
        raise UsageError(f"unknown planner(s) {bad}; choose from: {', '.join(planner_names())}")
    for p in ps:  # load: the policy's NumPy weights are prepared once here, not by every worker at once
        check_planner(p, str(checkpoint) if checkpoint else None, load=True)
    for n in ns:
        check_episode(n, threshold, max_steps)
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    link = link_from(locals())
    if message_ablation is not None or message_format != "f32":  # they apply to the learned planners of the list
        check_options(next((p for p in ("learned", "learned-global") if p in ps), ps[0]), message_ablation,
                      message_format)
    if link.max_message_bytes is not None:
        from world.maps import generate_dungeon, load_map

        first = generate_dungeon(int(names[0].split(":")[1])) if names[0].startswith("generated:") else load_map(names[0])
        for p in ps:
            warn = message_fit_warning(p, link, first, message_format)
            if warn:
                err_console.print(f"[yellow]warning:[/] {warn}", highlight=False)
    spec = BenchSpec(names, ps, ns, threshold, max_steps, seed, link, paper_maps=maps is not None,
                     checkpoint=str(checkpoint) if checkpoint else None, message_ablation=message_ablation,
                     message_format=message_format, oracle=oracle)
    t0 = time.perf_counter()
    run_bench(spec, out, workers)
    print((out / "table.md").read_text())
    console.print(f"wall time {time.perf_counter() - t0:.1f} s; results in {out}/")


def _sweep_values(text: str, flag: str, parse) -> list:
    vals = [v for v in text.replace(";", ",").split(",") if v.strip()] if flag != "--gilbert" else \
        [v for v in text.split(";") if v.strip()]
    if not vals:
        raise UsageError(f"{flag} needs at least one value")
    out = []
    for v in vals:
        try:
            out.append(parse(v.strip()))
        except ValueError:
            raise UsageError(f"{flag}: cannot use {v.strip()!r}") from None
    return out


@app.command()
@user_errors
def sweep(
    maps: Optional[Path] = typer.Option(None, "--maps", help="Folder of map files: the paper's PNGs, plain NPYs or map_server YAMLs (0.4 m cells)."),
    count: Optional[int] = typer.Option(None, "--count", help="Take the first K maps of --maps, in natural name order."),
    generate: Optional[int] = typer.Option(None, "--generate", help="Instead of --maps: this many generated maps, seeds --seed, --seed+1, ..."),
    seed: int = typer.Option(0, "--seed", help="Base seed: map k's episodes use seed + k."),
    robots: str = typer.Option("4", "--robots", help="Robot counts, space or comma separated."),
    planners: str = typer.Option("learned mtsp frontier", "--planners",
                                 help="Planners, space or comma separated; learned:f16|q8|q4 adds a quantised message format as its own variant."),
    bandwidth: str = typer.Option("unlimited,100kbps,9.6kbps,1.2kbps", "--bandwidth",
                                  help="Bandwidths to sweep (bits per second): unlimited, 1Mbps, 100kbps, 9.6kbps, ..."),
    loss: str = typer.Option("0,0.1,0.3,0.5", "--loss", help="Loss probabilities per message copy to sweep, 0 to 1."),
    latency: str = typer.Option("0", "--latency", help="One-way latencies to sweep (ms)."),
    gilbert: str = typer.Option("none", "--gilbert", help="Gilbert-Elliott burst settings to sweep: 'none' or P_GB,P_BG per value, values separated by spaces or ';'."),
    range_m: str = typer.Option("none", "--range", help="Radio ranges to sweep (m), or none (unlimited)."),
    jitter: float = O.JitterOpt,
    burst: int = O.BurstOpt,
    max_message_bytes: Optional[int] = O.MaxMsgOpt,
    queue: Optional[int] = O.QueueOpt,
    threshold: float = O.ThresholdOpt,
    max_steps: int = O.MaxStepsOpt,
    checkpoint: Optional[Path] = O.CheckpointOpt,
    workers: int = typer.Option(max(1, (os.cpu_count() or 1)), "--workers", help="Parallel local worker processes."),
    address: Optional[str] = typer.Option(None, "--address", help="Run the episodes as tasks on this Ray cluster (e.g. ray://head:10001 or auto) instead of local workers."),
    out: Path = typer.Option(Path("runs/sweep"), "--out", help="Output folder (episodes/*.json, sweep.csv, summary.csv, table.md, plots)."),
    oracle: bool = typer.Option(True, "--oracle/--no-oracle", help="Also compute each map's oracle reference (a plan on the known true map; cached per map, N and seed) and report D / D_oracle."),
) -> None:
    """Exploration quality against link quality and bytes: every (link cell, planner, N, map)
    episode, resumable (an episode is reused only when every setting that made it matches); one
    CSV, a table and plots (the D-vs-bytes Pareto front, D and success vs loss and vs bandwidth)."""
    from agent.planners import check_options, check_planner
    from comms.link import parse_rate
    from launch.settings import parse_gilbert
    from launch.sweep import SweepError, SweepSpec, Variant, link_grid, run_sweep

    names = _episode_maps(maps, count, generate, seed)
    ns = _int_list(robots, "--robots")
    variants = [Variant.parse(v) for v in planners.replace(",", " ").split()]
    if not variants:
        raise UsageError("--planners needs at least one planner")
    for v in variants:
        check_options(v.planner, None, v.message_format)
        check_planner(v.planner, str(checkpoint) if checkpoint else None, load=True)
    for n in ns:
        check_episode(n, threshold, max_steps)
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    none_or = lambda f: (lambda v: None if v.lower() in ("none", "unlimited", "inf", "off") else f(v))  # noqa: E731
    bands = _sweep_values(bandwidth, "--bandwidth", lambda v: parse_rate(v))
    losses = _sweep_values(loss, "--loss", float)
    lats = [v / 1e3 for v in _sweep_values(latency, "--latency", float)]
    gils = _sweep_values(gilbert, "--gilbert", parse_gilbert)
    ranges = _sweep_values(range_m, "--range", none_or(float))
    base = link_from({"burst": burst, "jitter": jitter, "max_message_bytes": max_message_bytes, "queue": queue})
    try:
        links = link_grid(base, bands, losses, lats, gils, ranges)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise UsageError(f"--out {out}: not writable")
    if max_message_bytes is not None:
        from world.maps import generate_dungeon, load_map

        first = generate_dungeon(int(names[0].split(":")[1])) if names[0].startswith("generated:") else load_map(names[0])
        for v in variants:
            warn = message_fit_warning(v.planner, base, first, v.message_format)
            if warn:
                err_console.print(f"[yellow]warning:[/] {warn}", highlight=False)
    spec = SweepSpec(names, variants, ns, links, threshold, max_steps, seed,
                     checkpoint=str(checkpoint) if checkpoint else None, paper_maps=maps is not None, oracle=oracle)
    n_eps = len(spec.tasks())
    err_console.print(f"sweep: {len(links)} link cells x {len(variants)} planners x {len(ns)} team sizes x "
                      f"{len(names)} maps = {n_eps} episodes -> {out}/", highlight=False)
    t0 = time.perf_counter()
    try:
        run_sweep(spec, out, workers, address)
    except SweepError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None
    print((out / "table.md").read_text())
    console.print(f"wall time {time.perf_counter() - t0:.1f} s; results in {out}/ (sweep.csv, summary.csv, table.md, "
                  "pareto.png, loss.png, bandwidth.png)")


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


@app.command()
@user_errors
@with_scenario
def world(
    ctx: typer.Context,
    listen: str = typer.Option("tcp/127.0.0.1:7447", "--listen", help="Zenoh endpoint the world's router listens on."),
    connect: Optional[str] = typer.Option(None, "--connect", help="Zenoh endpoint(s) of another router (e.g. a zenohd), comma separated."),
    robots: int = O.RobotsOpt,
    map_file: Optional[Path] = O.MapOpt,
    generate: Optional[int] = O.GenerateOpt,
    cell_size: Optional[float] = O.CellSizeOpt,
    start: Optional[str] = O.StartOpt,
    seed: int = O.SeedOpt,
    threshold: float = O.ThresholdOpt,
    max_steps: int = O.MaxStepsOpt,
    deadline: float = O.DeadlineOpt,
    lease: Optional[float] = O.LeaseOpt,
    bandwidth: Optional[str] = O.BandwidthOpt,
    burst: int = O.BurstOpt,
    latency: float = O.LatencyOpt,
    jitter: float = O.JitterOpt,
    loss: float = O.LossOpt,
    gilbert: Optional[str] = O.GilbertOpt,
    range_m: Optional[float] = O.RangeOpt,
    max_message_bytes: Optional[int] = O.MaxMsgOpt,
    queue: Optional[int] = O.QueueOpt,
    summary_json: Optional[Path] = O.SummaryOpt,
    scenario: Optional[str] = O.ScenarioOpt,
    users: Optional[Path] = typer.Option(None, "--users", help="Required unless --insecure: the users file, one line per user, robotI:PASSWORD for each robot I and operator:PASSWORD (chmod 600). Every session must authenticate, and robot I may use only its own keys. Each robot reads its user and password from BWEXPLORE_ZENOH_USER / BWEXPLORE_ZENOH_PASSWORD in its environment."),
    insecure: bool = typer.Option(False, "--insecure", help="No authentication or access control: any session on the port reads and writes every key (debugging only)."),
    record: Optional[Path] = O.RecordOpt,
    viewer: Optional[str] = O.ViewerOpt,
    recording_id: str = typer.Option("bwexplore", "--recording-id", help="Rerun recording id shared by all processes of a run."),
) -> None:
    """The world server: true map, motion, sensing, clock, and the radio channel (Zenoh router).

    Secure by default: give --users FILE (lines robotI:PASSWORD, operator:PASSWORD) and start each
    robot with BWEXPLORE_ZENOH_USER=robotI and BWEXPLORE_ZENOH_PASSWORD=... in its environment."""
    from launch.run import serve_world

    from comms.security import USERS_FORMAT, check_users_file

    s = settings_from(locals())
    if users is not None and insecure:
        raise UsageError("give either --users FILE or --insecure, not both")
    if users is None and not insecure:
        raise UsageError(f"bwexplore world is secure by default: give --users FILE ({USERS_FORMAT}, "
                         f"I = 0..{s.team.robots - 1}; chmod 600), or --insecure for no authentication (debugging only)")
    from comms.zenoh_io import endpoint_clash

    clash = endpoint_clash(listen)
    if clash:
        raise UsageError(f"--listen {clash}")
    if users is not None:
        try:
            check_users_file(users, s.team.robots)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if users.stat().st_mode & 0o077:
            err_console.print(f"[bold yellow]warning:[/] {users} is readable by other users (chmod 600 it)",
                              highlight=False, soft_wrap=True)
    serve_world(s, [listen], connect.split(",") if connect else None, users,
                O.recorder_config(record, viewer, recording_id), summary_json)


@app.command()
@user_errors
def robot(
    id: int = typer.Option(..., "--id", help="This robot's index, 0..N-1."),
    robots: int = O.RobotsOpt,
    planner: str = O.PlannerOpt,
    seed: int = O.SeedOpt,
    connect: str = typer.Option("tcp/127.0.0.1:7447", "--connect", help="Zenoh endpoint of the world's router (or a zenohd)."),
    record: Optional[Path] = O.RecordOpt,
    viewer: Optional[str] = O.ViewerOpt,
    recording_id: str = typer.Option("bwexplore", "--recording-id", help="Rerun recording id shared by all processes of a run."),
    checkpoint: Optional[Path] = O.CheckpointOpt,
    message_ablation: Optional[str] = O.MessageAblationOpt,
    message_format: str = O.MessageFormatOpt,
) -> None:
    """One robot process: belief, graph, planner; talks only through its own Zenoh keys. The map
    shape and the lattice spec come from the world with the first scan."""
    from agent.node import RobotProcessConfig, run_robot
    from agent.planners import check_planner

    check_planner(planner, str(checkpoint) if checkpoint else None)
    if not 0 <= id < robots:
        raise UsageError(f"--id must be in 0..{robots - 1}, got {id}")
    run_robot(RobotProcessConfig(id, robots, planner, seed, tuple(connect.split(",")),
                                 str(checkpoint) if checkpoint else None,
                                 recorder=O.recorder_config(record, viewer, recording_id),
                                 message_ablation=message_ablation, message_format=message_format))


@app.command()
@user_errors
@with_scenario
@hosts_web_viewer
def run(
    ctx: typer.Context,
    robots: int = O.RobotsOpt,
    planner: str = O.PlannerOpt,
    map_file: Optional[Path] = O.MapOpt,
    generate: Optional[int] = O.GenerateOpt,
    cell_size: Optional[float] = O.CellSizeOpt,
    start: Optional[str] = O.StartOpt,
    seed: int = O.SeedOpt,
    threshold: float = O.ThresholdOpt,
    max_steps: int = O.MaxStepsOpt,
    port: Optional[int] = typer.Option(None, "--port", help="Loopback TCP port of the world's Zenoh router (default: a free one)."),
    deadline: float = O.DeadlineOpt,
    lease: Optional[float] = O.LeaseOpt,
    bandwidth: Optional[str] = O.BandwidthOpt,
    burst: int = O.BurstOpt,
    latency: float = O.LatencyOpt,
    jitter: float = O.JitterOpt,
    loss: float = O.LossOpt,
    gilbert: Optional[str] = O.GilbertOpt,
    range_m: Optional[float] = O.RangeOpt,
    max_message_bytes: Optional[int] = O.MaxMsgOpt,
    queue: Optional[int] = O.QueueOpt,
    kill: list[str] = typer.Option([], "--kill", help="Fault: SIGKILL robot I when step STEP starts, as I@STEP (repeatable)."),
    stall: list[str] = typer.Option([], "--stall", help="Fault: freeze robot I for SECONDS from step STEP, as I@STEP:SECONDS (repeatable)."),
    timeout: float = typer.Option(1800.0, "--timeout", help="Give up after this many wall-clock seconds."),
    scenario: Optional[str] = O.ScenarioOpt,
    insecure: bool = typer.Option(False, "--insecure", help="No authentication or access control (debugging only)."),
    record: Optional[Path] = O.RecordOpt,
    mcap: Optional[Path] = O.McapOpt,
    viewer: Optional[str] = O.ViewerOpt,
    viewer_host: str = O.ViewerHostOpt,
    viewer_linger: Optional[float] = O.ViewerLingerOpt,
    checkpoint: Optional[Path] = O.CheckpointOpt,
    message_ablation: Optional[str] = O.MessageAblationOpt,
    message_format: str = O.MessageFormatOpt,
    quiet: bool = O.QuietOpt,
    summary_json: Optional[Path] = O.SummaryOpt,
) -> None:
    """Launch the world server and N robot processes over Zenoh on this machine; print the summary.

    By default every process gets its own credentials and the world's router lets robot i publish
    only on its own outbox/action keys and subscribe only to its own scan/inbox keys."""
    s = settings_from(locals())
    if not 0 < timeout < float("inf"):  # nan and inf too
        raise UsageError(f"--timeout must be a positive, finite number of seconds, got {timeout}")
    from agent.planners import check_planner
    from comms.zenoh_io import free_port, port_in_use
    from launch.run import launch

    check_planner(s.team.planner, s.team.checkpoint, load=True, message_ablation=s.team.message_ablation,
                  message_format=s.team.message_format)
    gmap = s.map.load()  # fail here, with a clear error, not inside a child (which inherits it)
    faults = _faults(kill, stall, s.team.robots, s.world.max_steps)
    check_memory(s.team.planner, s.team.robots)
    if port is None:
        port = free_port()
    elif not 1 <= port <= 65535:
        raise UsageError(f"--port must be in 1..65535, got {port}")
    elif port_in_use(port):
        raise UsageError(f"port {port} is in use on 127.0.0.1; pick another --port or leave it out")
    record, tmp_rrd = mcap_recording(record, mcap)
    if record != s.recording.record:
        s = replace(s, recording=replace(s.recording, record=record))
    O.recorder_config(record, viewer)  # validate before anything starts
    print_header("run", s, gmap)
    t0 = time.perf_counter()
    try:
        line = progress_line(s.world.max_steps, quiet)
        summary = launch(s, port, faults, timeout, secure=not insecure, gmap=gmap, progress=line)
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


@app.command()
@user_errors
def train(
    maps: Optional[Path] = typer.Option(None, "--maps", help="Folder of training maps: the paper's PNGs and/or map_server YAMLs (e.g. from `maps generate --style office`); default: generated dungeons."),
    out: Path = typer.Option(Path("runs/train"), "--out", help="Run folder: ckpt.pt (resume), best.pt, data/, metrics.csv, curve.png."),
    robots: int = typer.Option(4, "--robots", help="Robots per training episode (the smallest, with --robots-max)."),
    robots_max: Optional[int] = typer.Option(None, "--robots-max", help="Draw each episode's team size from --robots..this (e.g. 3..8: one policy for N = 4 and 8)."),
    device: str = typer.Option("cpu", "--device", help="The learner's torch device: cpu or cuda (rollouts always run on CPU cores)."),
    message_format: str = typer.Option("f32", "--message-format", help="Quantisation-aware training (imitation): receivers hear the team's vectors as f16, q8 or q4 decodes them (straight-through gradients), as deployed with the same --message-format."),
    intent_weight: float = typer.Option(0.0, "--intent-weight", help="Auxiliary loss weight (> 0 adds a head): each message must predict its sender's target direction."),
    intent_ahead: int = typer.Option(0, "--intent-ahead", help="imitation: with --intent-weight, the target of the intent loss is where the sender stands this many steps later (hindsight, from the rollout; in units of steps), not the expert's target (mTSP viewpoint, or the teacher's next node: what the sender's position one step on already shows). 0: the expert's."),
    coverage_weight: float = typer.Option(0.0, "--coverage-weight", help="Auxiliary loss weight (> 0 adds a head): from the messages a robot received, predict at which of the nodes where it still sees utility some remains for the team (privileged: the union map)."),
    iterations: int = typer.Option(6, "--iterations", help="DAgger iterations (iteration 0 = behaviour cloning on expert rollouts)."),
    episodes: str = typer.Option("120,60", "--episodes", help="Episodes collected per iteration, comma separated (the last repeats)."),
    betas: str = typer.Option("1,0.5,0.3,0.2,0.1,0", "--betas", help="Probability the expert drives, per iteration (the last repeats)."),
    epochs: int = typer.Option(3, "--epochs", help="Passes over the aggregated data after each collection."),
    batch_teams: int = typer.Option(16, "--batch-teams", help="Team steps per batch (x robots graphs)."),
    batches_per_iter: Optional[int] = typer.Option(None, "--batches-per-iter", help="Cap on gradient updates per DAgger iteration."),
    lr: float = typer.Option(3e-4, "--lr", help="Adam learning rate."),
    detach_messages: bool = typer.Option(False, "--detach-messages", help="Stop gradients at the messages (the original code's choice)."),
    link_drop: float = typer.Option(0.2, "--link-drop", help="Training-time probability of dropping a team mate's message, in [0, 1)."),
    workers: int = typer.Option(2, "--workers", help="Ray rollout actors (0 = rollouts in this process, no Ray)."),
    address: Optional[str] = typer.Option(None, "--address", help="Join an existing Ray cluster at this address instead of starting one."),
    seed: int = O.SeedOpt,
    ship: Optional[Path] = typer.Option(None, "--ship", help="Copy the best policy to this file (e.g. agent/checkpoints/learned.pt)."),
    layers: int = typer.Option(6, "--layers", help="Encoder layers (paper: 6)."),
    mode: str = typer.Option("imitation", "--mode", help="imitation (BC + DAgger from the mTSP expert, or from --teacher) or sac (fine-tune with the privileged critic)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Policy checkpoint to start from (e.g. agent/checkpoints/learned.pt); imitation then starts with DAgger."),
    updates: int = typer.Option(200, "--updates", help="sac: gradient updates in all."),
    teacher: Optional[Path] = typer.Option(None, "--teacher", help="imitation: label with this policy checkpoint run as learned-global on the team's union map instead of the mTSP expert (copied into --out: a resumed run keeps its teacher)."),
    critic_warmup: int = typer.Option(0, "--critic-warmup", help="sac: the first this many updates train the critics only (the actor and temperature wait)."),
    critic_lr: Optional[float] = typer.Option(None, "--critic-lr", help="sac: the critics' Adam learning rate (default: --lr)."),
    critic_from_actor: bool = typer.Option(True, "--critic-from-actor/--fresh-critics", help="sac with --init: the critics' graph encoders and state decoders start as the actor's (same features, same lattice), or from random weights."),
    prior_data: str = typer.Option("", "--prior-data", help="imitation: earlier run folders (comma separated) whose data/ shards join the aggregate, read only."),
    ema: float = typer.Option(0.0, "--ema", help="imitation: roll out, evaluate and save an exponential average of the weights with this decay per update (e.g. 0.995; 0 = the trained weights)."),
    soft_weight: float = typer.Option(0.0, "--soft-weight", help="imitation with --teacher: weight of a cross-entropy on the teacher's whole distribution over the robot's slots, beside its most likely choice (0 = hard labels only)."),
    message_positions: bool = typer.Option(False, "--message-positions", help="imitation: a received message's key also holds its sender's position relative to the receiver (from the header; added to a policy given with --init at zero, so it starts deciding as that one)."),
    slot_reader: bool = typer.Option(False, "--slot-reader", help="imitation (with --message-positions): each action slot also reads the received messages, keyed by where their senders stand from the slot, into a bonus on its logit (added to a policy given with --init at zero)."),
) -> None:
    """Train the learned planner: imitation of the map-sharing mTSP expert or a --teacher policy (BC, then DAgger), then
    optionally SAC with a privileged critic. Resumable: rerun the same command to continue."""
    from agent.networks import NetConfig
    from agent.training.imitation import ImitationConfig, ImitationTrainer

    try:
        eps = tuple(int(v) for v in episodes.split(","))
        bs = tuple(float(v) for v in betas.split(","))
    except ValueError:
        raise UsageError("--episodes takes whole numbers and --betas probabilities, comma separated") from None
    if not all(0 <= b <= 1 for b in bs) or min(eps) < 1:
        raise UsageError("--betas must lie in [0, 1] and --episodes be >= 1")
    if not 0 <= link_drop < 1:
        raise UsageError(f"--link-drop must be in [0, 1), got {link_drop}")
    if robots < 1 or iterations < 1 or epochs < 1 or batch_teams < 1:
        raise UsageError("--robots, --iterations, --epochs and --batch-teams must be >= 1")
    if robots_max is not None and robots_max < robots:
        raise UsageError(f"--robots-max must be >= --robots ({robots}), got {robots_max}")
    if intent_weight < 0 or coverage_weight < 0:
        raise UsageError(f"--intent-weight and --coverage-weight must be >= 0, got {intent_weight}, {coverage_weight}")
    if intent_ahead < 0 or (intent_ahead > 0 and intent_weight <= 0):
        raise UsageError(f"--intent-ahead must be >= 0 and needs --intent-weight > 0, got {intent_ahead}")
    if message_format not in ("f32", "f16", "q8", "q4"):
        raise UsageError(f"--message-format must be f32, f16, q8 or q4, got {message_format!r}")
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise UsageError(f"--device must be cpu or cuda, got {device!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device here (this torch build or machine has none)")
    if maps is not None:
        from world.maps import map_files

        map_files(maps)  # a folder with no maps is a one-line error now, not after Ray starts
    if init is not None and not init.exists():
        raise UsageError(f"--init {init}: checkpoint not found")
    priors = tuple(v for v in prior_data.replace(",", " ").split())
    for run in priors:
        if not any((Path(run) / "data").glob("iter_*.pt")):
            raise UsageError(f"--prior-data {run}: no data/iter_*.pt shards in it")
        if Path(run).resolve() == out.resolve():
            raise UsageError(f"--prior-data {run}: that is --out itself (its own shards load anyway)")
    if not 0 <= ema < 1:
        raise UsageError(f"--ema must be in [0, 1), got {ema}")
    if teacher is not None:
        from agent.planners import CheckpointError
        from agent.planners.learned import load_policy

        try:
            load_policy(teacher)
        except CheckpointError as exc:
            raise UsageError(f"--teacher {exc}") from None
    if soft_weight < 0 or (soft_weight > 0 and teacher is None):
        raise UsageError(f"--soft-weight must be >= 0 and needs --teacher (the mTSP expert has no distribution), got {soft_weight}")
    if critic_warmup < 0 or (critic_lr is not None and critic_lr <= 0):
        raise UsageError(f"--critic-warmup must be >= 0 and --critic-lr > 0, got {critic_warmup}, {critic_lr}")
    if mode == "sac":
        from agent.training.sac import SACConfig, train_sac

        if init is not None and (layers != 6 or message_positions or slot_reader):
            console.print("note: sac takes the network's architecture from --init (from its own checkpoint when it resumes); "
                          "--layers, --message-positions and --slot-reader are ignored")
        elif message_positions or slot_reader:
            console.print("note: sac from random weights builds the paper's network; --message-positions and --slot-reader "
                          "are ignored (fine-tune a policy that has them with --init)")
        if teacher is not None or intent_weight or intent_ahead or coverage_weight or soft_weight:
            console.print("note: --teacher and the imitation losses (--intent-weight, --intent-ahead, --coverage-weight, "
                          "--soft-weight) are for imitation; sac ignores them")
        train_sac(SACConfig(out=str(out), init=str(init) if init else None, maps=str(maps) if maps else None,
                            robots=robots, seed=seed, updates=updates, batch_teams=batch_teams, lr=lr,
                            detach_messages=detach_messages, workers=workers, ray_address=address,
                            critic_warmup=critic_warmup, critic_lr=critic_lr, critic_from_actor=critic_from_actor,
                            net=NetConfig(layers=layers).to_dict()))
        return
    if mode != "imitation":
        raise UsageError(f"--mode must be imitation or sac, got {mode!r}")
    if critic_warmup or critic_lr is not None or not critic_from_actor:
        console.print("note: --critic-warmup, --critic-lr and --fresh-critics are for --mode sac; imitation ignores them")
    if init is not None:  # the network to fine-tune must hold the policy (checked now, not after loading data)
        import torch

        try:
            from agent.checkpoint import read_checkpoint

            given = read_checkpoint(init).get("net_config") or {}
        except Exception as exc:  # noqa: BLE001 -- any unreadable file
            raise UsageError(f"--init {init}: not a policy checkpoint ({exc})") from None
        if given.get("layers", 6) != layers:
            raise UsageError(f"--init {init} has {given.get('layers')} encoder layers: pass --layers {given.get('layers')}")
        if given.get("message_positions") and not message_positions:
            raise UsageError(f"--init {init} reads message positions: pass --message-positions too")
        if given.get("slot_reader") and not slot_reader:
            raise UsageError(f"--init {init} reads messages per action slot: pass --slot-reader too")
    if slot_reader and not message_positions:
        raise UsageError("--slot-reader places messages where their senders stand: pass --message-positions too")
    cfg = ImitationConfig(out=str(out), maps=str(maps) if maps else None, robots=robots, seed=seed, iterations=iterations,
                          episodes_per_iter=eps, betas=bs, epochs_per_iter=epochs, batch_teams=batch_teams, lr=lr,
                          batches_per_iter=batches_per_iter,
                          detach_messages=detach_messages, link_drop=link_drop, workers=workers, ray_address=address,
                          ship_to=str(ship) if ship else None, robots_max=robots_max, intent_weight=intent_weight,
                          intent_ahead=intent_ahead, init=str(init) if init else None, device=device, message_format=message_format,
                          prior_data=priors, ema=ema, coverage_weight=coverage_weight,
                          teacher=str(teacher) if teacher else None, soft_weight=soft_weight,
                          net=NetConfig(layers=layers, intent_head=intent_weight > 0, coverage_head=coverage_weight > 0,
                                        message_positions=message_positions, slot_reader=slot_reader).to_dict())
    ImitationTrainer(cfg).run()


@app.command()
def scenarios() -> None:
    """List the shipped link presets (use with --scenario NAME on sim, run, world)."""
    from launch.options import list_scenarios

    t = Table(title="link scenarios")
    for col in ("name", "settings", "source"):
        t.add_column(col)
    for name, note, settings in list_scenarios():
        t.add_row(name, ", ".join(f"{k}={v}" for k, v in settings.items()), note)
    console.print(t)


@app.command()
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


@app.command()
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


@maps_app.command("generate")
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


@maps_app.command("show")
@user_errors
def maps_show(
    file: Path = typer.Argument(..., help="Map file to draw: the paper's PNG, a plain PNG/NPY with --cell-size, or a map_server YAML."),
    out: Path = typer.Option(Path("preview.png"), "--out", help="PNG to write."),
    cell_size: Optional[float] = O.CellSizeOpt,
    start: Optional[str] = O.StartOpt,
    graph: bool = typer.Option(True, "--graph/--no-graph", help="Draw the waypoint graph the team can reach (nodes, edges) and what it can see."),
) -> None:
    """Draw a map (walls, free space, unknown, start region, and its graph) to a PNG and print its statistics."""
    from world.images import write_rgb
    from world.maps import draw_map, load_map

    m = load_map(file, cell_size, O.parse_start(start))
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


@app.command()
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


LIST_FLAGS = {"--robots", "--planners"}
SWEEP_LIST_FLAGS = LIST_FLAGS | {"--bandwidth", "--loss", "--latency", "--gilbert", "--range"}


def _join_list_flags(argv: list[str]) -> list[str]:
    """Let `bench --robots 4 8 --planners a b` work: typer options take one value, so the values
    following a list flag are joined into one comma-separated value."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        out.append(a)
        i += 1
        sweeping = "sweep" in argv
        if (a in LIST_FLAGS and "bench" in argv) or (a in SWEEP_LIST_FLAGS and sweeping):
            vals = []
            while i < len(argv) and not argv[i].startswith("-"):
                vals.append(argv[i])
                i += 1
            out.append((";" if a == "--gilbert" else ",").join(vals))
    return out


def main() -> None:  # console-script entry point
    try:
        app(args=_join_list_flags(sys.argv[1:]), prog_name="bwexplore", standalone_mode=True)
    except KeyboardInterrupt:  # Ctrl-C before a command's own handler is in place (imports, map loading)
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
