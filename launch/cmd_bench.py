"""The many-episode commands: `bench` (the paper's results table over maps, planners and team
sizes) and `sweep` (exploration quality against link quality and bytes)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer

from launch import options as O  # noqa: F401
from launch.command import console, err_console, user_errors, with_scenario
from launch.report import message_fit_warning
from launch.settings import RunSettings, UsageError
from launch.spec import takes
from comms.spec import check_fields, opt


def _robot_counts(text) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in (text if isinstance(text, (tuple, list)) else str(text).replace(",", " ").split()))
    except ValueError:
        raise UsageError(f"--robots takes whole numbers, e.g. --robots 4 8; got {text!r}") from None
    if not vals or min(vals) < 1:
        raise UsageError(f"--robots needs robot counts >= 1, got {text!r}")
    return vals


@dataclass(frozen=True)
class MapSet:
    """The maps and team sizes of a bench or sweep: the first ``count`` of a folder, or ``generate``
    seeded ones; map k's episodes use seed + k."""

    maps: Path | None = opt(None, flag="--maps", parse=lambda v: None if v is None else Path(v),
                            help="Folder of map files: the paper's PNGs, plain NPYs or map_server YAMLs (0.4 m cells).")
    count: int | None = opt(None, flag="--count", lo=1,
                            help="Take the first K maps of --maps, in natural name order (1, 2, ..., 10, ...).")
    generate: int | None = opt(None, flag="--generate", lo=1,
                               help="Instead of --maps: this many generated maps, seeds --seed, --seed+1, ...")
    seed: int = opt(0, flag="--seed", help="Base seed: map k's episodes use seed + k.")
    robots: tuple[int, ...] = opt((4,), flag="--robots", cli_type=str, parse=_robot_counts,
                                  show=lambda v: ",".join(map(str, v)),
                                  help="Robot counts, space or comma separated: --robots 4 8.")

    def __post_init__(self) -> None:
        check_fields(self, UsageError)
        if (self.maps is None) == (self.generate is None):
            raise UsageError("give exactly one of --maps DIR or --generate K")

    def names(self) -> list[str]:
        from launch.bench import BenchError, list_maps
        from world.mapref import MapRef

        try:
            return list_maps(self.maps, self.count) if self.maps is not None else \
                [MapRef.generated(self.seed + k).text for k in range(self.generate)]
        except BenchError as exc:
            raise UsageError(str(exc)) from None


@user_errors
@with_scenario
@takes(RunSettings, include=("world", "link", "team.checkpoint", "team.message_ablation", "team.message_format",
                             "team.send_policy"))
@takes(MapSet, into="ms")
def bench(
    ctx: typer.Context,
    s: RunSettings,
    ms: MapSet,
    planners: str = typer.Option("mtsp frontier greedy", "--planners", help="Planners to compare, space or comma separated."),
    workers: int = typer.Option(max(1, (os.cpu_count() or 1)), "--workers", help="Parallel worker processes."),
    out: Path = typer.Option(Path("runs/bench"), "--out", help="Output folder (episodes/*.json, episodes.csv, table.md, plots)."),
    scenario: Optional[str] = O.ScenarioOpt,
    oracle: bool = typer.Option(True, "--oracle/--no-oracle", help="Also compute each map's oracle reference (a plan on the known true map; cached per map, N and seed) and report D / D_oracle."),
) -> None:
    """Run every (map, planner, N) episode and write the paper's results table; reruns resume
    (an episode is reused only when every setting that made it matches)."""
    from agent.planners import LEARNED, check_options, check_planner, planner_names
    from launch.bench import BenchSpec, run_bench

    names, ns, seed = ms.names(), list(ms.robots), ms.seed
    link, threshold, max_steps = s.link, s.world.threshold, s.world.max_steps
    checkpoint, message_ablation, message_format = s.team.checkpoint, s.team.message_ablation, s.team.message_format
    ps = planners.replace(",", " ").split()
    bad = [p for p in ps if p not in planner_names()]
    if bad or not ps:
        raise UsageError(f"unknown planner(s) {bad}; choose from: {', '.join(planner_names())}")
    for p in ps:  # load: the policy's NumPy weights are prepared once here, not by every worker at once
        check_planner(p, checkpoint, load=True)
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    if message_ablation is not None or message_format != "f32":  # they apply to the learned planners of the list
        check_options(next((p for p in LEARNED if p in ps), ps[0]), message_ablation,
                      message_format)
    if link.max_message_bytes is not None:
        from world.mapref import MapRef

        first = MapRef(names[0]).load()
        for p in ps:
            warn = message_fit_warning(p, link, first, message_format)
            if warn:
                err_console.print(f"[yellow]warning:[/] {warn}", highlight=False)
    spec = BenchSpec(names, ps, ns, threshold, max_steps, seed, link, paper_maps=ms.maps is not None,
                     checkpoint=checkpoint, message_ablation=message_ablation, send_policy=s.team.send_policy,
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


# sweep takes these link settings as lists (link_grid); every other link setting is one value for all cells
SWEPT_LINK_FIELDS = ("bandwidth_bps", "loss", "latency_s", "gilbert", "range_m")


def swept_link_flags() -> set[str]:
    """The flags of SWEPT_LINK_FIELDS (they take several values on sweep's command line)."""
    import dataclasses

    from comms.link import LinkConfig

    return {f.metadata["flag"] for f in dataclasses.fields(LinkConfig) if f.name in SWEPT_LINK_FIELDS}


@user_errors
@takes(RunSettings, include=("world", "link", "team.checkpoint"), exclude=tuple(f"link.{f}" for f in SWEPT_LINK_FIELDS))
@takes(MapSet, into="ms")
def sweep(
    s: RunSettings,
    ms: MapSet,
    planners: str = typer.Option("learned mtsp frontier", "--planners",
                                 help="Planners, space or comma separated; learned:f16|q8|q4 adds a quantised message format as its own variant, "
                                 "and @POLICY a send policy (learned:q4@event:100:16: the vector every 16 steps, a 6-byte beacon between)."),
    bandwidth: str = typer.Option("unlimited,100kbps,9.6kbps,1.2kbps", "--bandwidth",
                                  help="Bandwidths to sweep (bits per second): unlimited, 1Mbps, 100kbps, 9.6kbps, ..."),
    loss: str = typer.Option("0,0.1,0.3,0.5", "--loss", help="Loss probabilities per message copy to sweep, 0 to 1."),
    latency: str = typer.Option("0", "--latency", help="One-way latencies to sweep (ms)."),
    gilbert: str = typer.Option("none", "--gilbert", help="Gilbert-Elliott burst settings to sweep: 'none' or P_GB,P_BG per value, values separated by spaces or ';'."),
    range_m: str = typer.Option("none", "--range", help="Radio ranges to sweep (m), or none (unlimited)."),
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
    from comms.link import parse_gilbert
    from launch.sweep import SweepError, SweepSpec, Variant, link_grid, run_sweep

    names, ns, seed = ms.names(), list(ms.robots), ms.seed
    threshold, max_steps, checkpoint, base = s.world.threshold, s.world.max_steps, s.team.checkpoint, s.link
    max_message_bytes = base.max_message_bytes
    variants = [Variant.parse(v) for v in planners.replace(",", " ").split()]
    if not variants:
        raise UsageError("--planners needs at least one planner")
    for v in variants:
        check_options(v.planner, None, v.message_format)
        check_planner(v.planner, checkpoint, load=True)
        if v.send_policy != "always":
            from agent.planners import LEARNED
            from agent.send_policy import SendPolicy

            if v.planner not in LEARNED:
                raise UsageError(f"--planners {v.label}: a send policy applies to the learned planners only")
            SendPolicy.parse(v.send_policy)  # a one-line SpecError (user_errors) for a bad policy
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    none_or = lambda f: (lambda v: None if v.lower() in ("none", "unlimited", "inf", "off") else f(v))  # noqa: E731
    bands = _sweep_values(bandwidth, "--bandwidth", lambda v: parse_rate(v))
    losses = _sweep_values(loss, "--loss", float)
    lats = [v / 1e3 for v in _sweep_values(latency, "--latency", float)]
    gils = _sweep_values(gilbert, "--gilbert", parse_gilbert)
    ranges = _sweep_values(range_m, "--range", none_or(float))
    try:
        links = link_grid(base, bands, losses, lats, gils, ranges)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise UsageError(f"--out {out}: not writable")
    if max_message_bytes is not None:
        from world.mapref import MapRef

        first = MapRef(names[0]).load()
        for v in variants:
            warn = message_fit_warning(v.planner, base, first, v.message_format)
            if warn:
                err_console.print(f"[yellow]warning:[/] {warn}", highlight=False)
    spec = SweepSpec(names, variants, ns, links, threshold, max_steps, seed,
                     checkpoint=checkpoint, paper_maps=ms.maps is not None, oracle=oracle)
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
