"""Flags shared by the episode commands (sim, run, bench), and turning them into configs.

Each flag is declared once here so `--help` reads the same everywhere and a value is validated
in one place; user mistakes become :class:`UsageError` with a one-line message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from agent.planners import CheckpointError, UnknownPlannerError
from comms.link import ChannelConfigError, LinkConfig, parse_rate
from world.maps import GridMap, MapError, generate_dungeon, load_map


class UsageError(ValueError):
    """A bad command-line value; printed as one line, exit code 2."""


# ---------------------------------------------------------------- option declarations
MapOpt = typer.Option(None, "--map", help="Map file: the paper's PNG (127/195/208, 0.4 m cells after 2x2 min-pool), "
                      "or a plain occupancy PNG/NPY with --cell-size.")
GenerateOpt = typer.Option(None, "--generate", help="Generate a 100 m x 100 m dungeon map from this seed instead of --map.")
CellSizeOpt = typer.Option(None, "--cell-size", help="Metres per cell of a plain occupancy map (not needed for the paper's PNG).")
RobotsOpt = typer.Option(4, "--robots", "-n", help="Number of robots N (>= 1).")
SeedOpt = typer.Option(0, "--seed", help="Episode seed: start nodes, channel randomness, stochastic planners.")
ThresholdOpt = typer.Option(0.95, "--threshold", help="Explored rate theta in (0, 1] at which the episode succeeds.")
MaxStepsOpt = typer.Option(128, "--max-steps", help="Decision steps before the episode is cut off (>= 1).")
BandwidthOpt = typer.Option(None, "--bandwidth", help="Link rate in bits/s per sender, e.g. 9.6kbps, 100kbps, 2Mbps (default unlimited).")
BurstOpt = typer.Option(0, "--burst", help="Token-bucket allowance in bytes sent at once before the rate applies.")
LatencyOpt = typer.Option(0.0, "--latency", help="One-way link latency in milliseconds (simulated time).")
JitterOpt = typer.Option(0.0, "--jitter", help="Uniform latency jitter +/- in milliseconds.")
LossOpt = typer.Option(0.0, "--loss", help="Independent loss probability per message and link, in [0, 1].")
GilbertOpt = typer.Option(None, "--gilbert", help="Bursty loss: 'P_GB,P_BG', Gilbert-Elliott good->bad and bad->good probabilities per message.")
RangeOpt = typer.Option(None, "--range", help="Communication range in metres (no link beyond it; default unlimited).")
MaxMsgOpt = typer.Option(None, "--max-message-bytes", help="Size cap per message in bytes; larger ones are dropped and counted (default: none).")
QueueOpt = typer.Option(None, "--queue", help="Messages in flight per directed link before tail drop (default unbounded).")
CheckpointOpt = typer.Option(None, "--checkpoint", help="Policy checkpoint for the learned planners (default: the shipped agent/checkpoints/learned.pt).")
SummaryOpt = typer.Option(None, "--summary-json", help="Write the run summary to this JSON file.")
ImageOpt = typer.Option(None, "--image", help="Write a PNG of the final true map, explored union and trajectories.")


def resolve_map(map_file: Optional[Path], generate: Optional[int], cell_size: Optional[float]) -> GridMap:
    if map_file is not None and generate is not None:
        raise UsageError("give either --map or --generate, not both")
    if map_file is None:
        return generate_dungeon(0 if generate is None else generate)
    return load_map(map_file, cell_size)


def check_episode(robots: int, threshold: float, max_steps: int) -> None:
    if robots < 1:
        raise UsageError(f"--robots must be >= 1, got {robots}")
    if not 0.0 < threshold <= 1.0:
        raise UsageError(f"--threshold must be in (0, 1], got {threshold}")
    if max_steps < 1:
        raise UsageError(f"--max-steps must be >= 1, got {max_steps}")


def parse_gilbert(text: Optional[str]) -> tuple[float, float] | None:
    if text is None or text.strip().lower() in ("", "none", "off"):
        return None
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--gilbert takes two probabilities 'P_GB,P_BG', got {text!r}") from None
    return a, b


def link_config(bandwidth: Optional[str], burst: int, latency_ms: float, jitter_ms: float, loss: float,
                gilbert: Optional[str], range_m: Optional[float], max_message_bytes: Optional[int],
                queue: Optional[int]) -> LinkConfig:
    try:
        return LinkConfig(
            bandwidth_bps=parse_rate(bandwidth), burst_bytes=burst, latency_s=latency_ms / 1e3,
            jitter_s=jitter_ms / 1e3, loss=loss, gilbert=parse_gilbert(gilbert), range_m=range_m,
            max_message_bytes=max_message_bytes, queue=queue,
        ).validate()
    except ChannelConfigError as exc:
        raise UsageError(str(exc)) from None


RecordOpt = typer.Option(None, "--record", help="Write a Rerun recording (.rrd) of the run here.")
ViewerOpt = typer.Option(None, "--viewer", help="Stream to a Rerun viewer: 'spawn' starts one locally, or give its gRPC url "
                         "(e.g. rerun+http://HOST:9876/proxy).")


def recorder_config(record: Optional[Path], viewer: Optional[str], recording_id: str = "bwexplore"):
    from world.viz import RecorderConfig

    if record is None and viewer is None:
        return None
    if record is not None and record.suffix != ".rrd":
        raise UsageError(f"--record {record}: the file must end in .rrd")
    spawn = viewer == "spawn"
    return RecorderConfig(path=str(record) if record else None, viewer_url=None if spawn else viewer, spawn=spawn,
                          recording_id=recording_id)


ScenarioOpt = typer.Option(None, "--scenario", help="A TOML file of run settings, or a preset name (see `bwexplore scenarios`); flags given on the command line override it.")

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
# TOML keys (the flags' names without dashes) -> command parameter names
SCENARIO_KEYS = {"bandwidth": "bandwidth", "burst": "burst", "latency": "latency", "jitter": "jitter", "loss": "loss",
                 "gilbert": "gilbert", "range": "range_m", "max-message-bytes": "max_message_bytes", "queue": "queue",
                 "robots": "robots", "planner": "planner", "threshold": "threshold", "max-steps": "max_steps",
                 "seed": "seed", "generate": "generate", "map": "map_file", "deadline": "deadline"}


def scenario_path(name: str) -> Path:
    p = Path(name)
    if p.suffix == ".toml" or p.exists():
        return p
    return SCENARIO_DIR / f"{name}.toml"


def list_scenarios() -> list[tuple[str, str, dict]]:
    """(name, source note, settings) of the shipped presets."""
    out = []
    for f in sorted(SCENARIO_DIR.glob("*.toml")):
        notes = [ln.lstrip("# ").rstrip() for ln in f.read_text().splitlines() if ln.startswith("#")]
        out.append((f.stem, " ".join(notes), load_scenario(str(f))))
    return out


def load_scenario(name: str) -> dict:
    """Settings of a scenario file, keyed by command parameter name; errors name file and key."""
    import tomllib

    path = scenario_path(name)
    if not path.exists():
        presets = ", ".join(sorted(f.stem for f in SCENARIO_DIR.glob("*.toml")))
        raise UsageError(f"{name}: no such scenario file or preset (presets: {presets})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - set(SCENARIO_KEYS))
    if unknown:
        raise UsageError(f"{path}: unknown setting(s) {unknown}; allowed: {', '.join(sorted(SCENARIO_KEYS))}")
    out = {SCENARIO_KEYS[k]: v for k, v in data.items()}
    if "map_file" in out:
        out["map_file"] = Path(out["map_file"])
    return out


USER_ERRORS = (UsageError, MapError, ChannelConfigError, UnknownPlannerError, CheckpointError)
