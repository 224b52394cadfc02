"""Flags shared by the episode commands (sim, world, run, bench): each is declared once here so
`--help` reads the same everywhere; ``launch.settings`` turns them into the one settings tree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from agent.planners import CheckpointError, UnknownPlannerError
from comms.link import ChannelConfigError
from launch.settings import UsageError, list_scenarios, load_scenario  # noqa: F401  (re-exported for the CLI)
from world.maps import MapError


# ---------------------------------------------------------------- option declarations
MapOpt = typer.Option(None, "--map", help="Map file: a ROS map_server YAML (PGM/PNG image; resampled to 0.4 m cells, "
                      "unknown space neither explored nor seen through), the paper's PNG (127/195/208, 0.4 m cells after "
                      "2x2 min-pool), or a plain occupancy PNG/NPY with --cell-size.")
GenerateOpt = typer.Option(None, "--generate", help="Generate a 100 m x 100 m dungeon map from this seed instead of --map.")
CellSizeOpt = typer.Option(None, "--cell-size", help="Metres per cell: of a plain occupancy map (required there), or the planning cells a map_server YAML is resampled to (default 0.4; not for the paper's PNG).")
StartOpt = typer.Option(None, "--start", help="X,Y in metres in the map's frame (ROS: x right, y up from the YAML's origin; "
                        "the lower-left corner of other maps): the team starts in a 5 m square around it, instead of "
                        "the map's start region (a YAML's bwexplore_start, else its most open point).")
PlannerOpt = typer.Option("learned", "--planner", help="Planner for every robot: learned (the shipped checkpoint), "
                          "learned-global, mtsp, mtsp-delta, frontier, greedy (the same default for sim, run and robot, "
                          "so sim and run give the same run for the same seed).")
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


RecordOpt = typer.Option(None, "--record", help="Write a Rerun recording (.rrd) of the run here.")
ViewerOpt = typer.Option(None, "--viewer", help="Watch the run in Rerun: 'web' or 'web:PORT' (sim, run) hosts the web viewer "
                         "here and prints the address to open (PORT default 9090, its gRPC proxy on PORT+1; loopback unless "
                         "--viewer-host); 'spawn' starts a native viewer; or give a viewer's gRPC url (e.g. rerun+http://HOST:9876/proxy).")
ViewerHostOpt = typer.Option("127.0.0.1", "--viewer-host", help="Address the --viewer web servers listen on; 0.0.0.0 exposes "
                             "them to the network WITHOUT authentication (anyone who reaches the ports sees the run).")
ViewerLingerOpt = typer.Option(None, "--viewer-linger", help="With --viewer web: keep serving this many seconds after the "
                               "episode (default: until Ctrl-C).")
VIEWER_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def parse_start(text: Optional[str]) -> Optional[tuple[float, float]]:
    """--start X,Y (metres, finite) -> (x, y); None when not given."""
    import math

    if text is None:
        return None
    parts = text.split(",")
    try:
        x, y = (float(v) for v in parts)
    except ValueError:
        raise UsageError(f"--start must be X,Y in metres, e.g. 3.5,-2; got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"--start must be finite metres, got {text!r}")
    return x, y


def check_output(path: Path, flag: str) -> None:
    """An output file's folder must exist and be writable before a run starts, not after it."""
    import os

    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise UsageError(f"{flag} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UsageError(f"{flag} {path}: folder {folder} is not writable")


def recorder_config(record: Optional[Path], viewer: Optional[str], recording_id: str = "bwexplore"):
    if record is None and viewer is None:
        return None  # (rerun is imported only when something is recorded)
    from world.recorder_config import RecorderConfig

    if record is not None and record.suffix != ".rrd":
        raise UsageError(f"--record {record}: the file must end in .rrd")
    if record is not None:
        check_output(record, "--record")
    if viewer is not None and viewer != "spawn" and not viewer.startswith(VIEWER_SCHEMES):
        if viewer == "web" or viewer.startswith("web:"):
            raise UsageError(f"--viewer {viewer}: the web viewer is hosted by `bwexplore sim` and `bwexplore run`; "
                             "a world or robot process takes the viewer's gRPC url (rerun+http://HOST:PORT/proxy)")
        raise UsageError(f"--viewer {viewer}: give 'web[:PORT]', 'spawn' or a gRPC url rerun+http://HOST:PORT/proxy")
    from world.viz import explicit_over_environment

    explicit_over_environment()  # once here, before any process is forked: RERUN=off loses to the flag
    spawn = viewer == "spawn"
    return RecorderConfig(path=str(record) if record else None, viewer_url=None if spawn else viewer, spawn=spawn,
                          recording_id=recording_id)


ScenarioOpt = typer.Option(None, "--scenario", help="A TOML file of run settings, or a preset name (see `bwexplore scenarios`); flags given on the command line override it.")
MessageAblationOpt = typer.Option(None, "--message-ablation", help="Learned planners only: 'zero' hears every team mate's "
                                  "64-float vector as zeros, 'shuffle' as another sender's (positions are kept): "
                                  "the test of whether the messages carry what the policy uses.")
LeaseOpt = typer.Option(None, "--lease", help="Seconds of silence after which a robot counts as lost (Zenoh's liveliness "
                        "lease; default 10). A robot heard again rejoins where it stood, and the outage is counted.")
McapOpt = typer.Option(None, "--mcap", help="Also write the run as MCAP with standard ROS 2 messages (maps, poses, paths, "
                       "graphs, radio links; see `bwexplore export --help`), converted from its Rerun recording.")
MessageFormatOpt = typer.Option("f32", "--message-format", help="Learned planner: how its 64-float vector travels: f32 "
                                "(297 B message), f16 (139 B), q8 (77 B: int8 + scale) or q4 (45 B: 4-bit + scale, one "
                                "51-byte LoRa frame); quantised formats use a compact header.")
QuietOpt = typer.Option(False, "--quiet", help="No live progress line (it is also off when stderr is not a terminal).")
DeadlineOpt = typer.Option(10.0, "--deadline", help="Wall-clock seconds a robot has per phase of a step before it holds (> 0).")

from comms.zenoh_io import ConnectError  # noqa: E402

USER_ERRORS = (UsageError, MapError, ChannelConfigError, UnknownPlannerError, CheckpointError, ConnectError)
