"""Output and presentation flags several commands share (the settings' own flags are declared on
their dataclasses, ``launch.settings``), the checks of output paths before a run, and the
errors every command reports as one line."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from agent.planners import CheckpointError, UnknownPlannerError
from comms.link import ChannelConfigError
from comms.spec import SpecError
from launch.settings import UsageError, list_scenarios, load_scenario, parse_start  # noqa: F401  (re-exported for the CLI)
from world.maps import MapError


# ---------------------------------------------------------------- option declarations
# (the settings' own flags -- map, team, world, link, seed, deadline, lease, record, viewer -- are
# declared once on their dataclasses, ``launch.settings``; these are the commands' output and
# presentation flags that several commands share)
SummaryOpt = typer.Option(None, "--summary-json", help="Write the run summary to this JSON file.")
ImageOpt = typer.Option(None, "--image", help="Write a PNG of the final true map, explored union and trajectories.")

TlsOpt = typer.Option(None, "--tls", help="Folder of the run's certificates (`bwexplore certs`): Zenoh over TLS, "
                      "endpoints tls/HOST:PORT; the world needs ca.pem, router.pem, router.key; robot I ca.pem, robotI.pem, robotI.key (mutual TLS).")
RecordingIdOpt = typer.Option("bwexplore", "--recording-id", help="Rerun recording id shared by all processes of a run.")
ViewerHostOpt = typer.Option("127.0.0.1", "--viewer-host", help="Address the --viewer web servers listen on; 0.0.0.0 exposes "
                             "them to the network WITHOUT authentication (anyone who reaches the ports sees the run).")
ViewerLingerOpt = typer.Option(None, "--viewer-linger", help="With --viewer web: keep serving this many seconds after the "
                               "episode (default: until Ctrl-C).")
VIEWER_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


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
McapOpt = typer.Option(None, "--mcap", help="Also write the run as MCAP with standard ROS 2 messages (maps, poses, paths, "
                       "graphs, radio links; see `bwexplore export --help`), converted from its Rerun recording.")
QuietOpt = typer.Option(False, "--quiet", help="No live progress line (it is also off when stderr is not a terminal).")
from comms.zenoh_io import ConnectError  # noqa: E402
from launch.ros2 import Ros2Missing  # noqa: E402

USER_ERRORS = (SpecError, MapError, ChannelConfigError, UnknownPlannerError, CheckpointError, ConnectError, Ros2Missing)


def check_router_access(command: str, listen: str, users: Optional[Path], insecure: bool, robots: int) -> None:
    """A process that hosts the team's router (``world``, ``ros2 sim``) is secure by default: a checked
    users file, or --insecure said out loud; and its --listen port must be free. Before it starts."""
    from comms.security import USERS_FORMAT, check_users_file
    from comms.zenoh_io import endpoint_clash

    if users is not None and insecure:
        raise UsageError("give either --users FILE or --insecure, not both")
    if users is None and not insecure:
        raise UsageError(f"bwexplore {command} is secure by default: give --users FILE ({USERS_FORMAT}, "
                         f"I = 0..{robots - 1}; chmod 600), or --insecure for no authentication (debugging only)")
    clash = endpoint_clash(listen)
    if clash:
        raise UsageError(f"--listen {clash}")
    if users is not None:
        try:
            check_users_file(users, robots)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if users.stat().st_mode & 0o077:
            import sys

            print(f"warning: {users} is readable by other users (chmod 600 it)", file=sys.stderr)


def check_tls(folder: Optional[Path], endpoints: list[str], flag: str, router: bool, robot: int | None = None) -> None:
    """--tls and tls/ endpoints go together, and the certificate files are there, before anything starts."""
    from comms.tls import TlsError, TlsFiles, check_endpoints

    try:
        check_endpoints(endpoints, flag, folder is not None)
        if folder is not None:
            TlsFiles(folder).check(router, robot)
    except TlsError as exc:
        raise UsageError(str(exc)) from None
