"""The run's settings: one frozen tree, each field declared once with its flag (``comms.spec.opt``),
validated on construction (one-line errors, the same for a Python caller as for the CLI), and
handed whole to every process of a run. The episode commands' options are derived from it
(``launch.spec.takes``).

Precedence: a flag given on the command line wins over the scenario file, which wins over the
flag's default. "Given on the command line" comes from the CLI framework's parameter source
(click's ``ParameterSource``, via the command's ``typer.Context``), not from scanning ``sys.argv``, so ``-n 3`` and ``--robots 3``
behave alike. Scenario values are converted by the same parameter types as the flags, so
``robots = "abc"`` in a file is the same one-line error as ``--robots abc``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import typer

from agent.planners import (MESSAGE_ABLATIONS, MESSAGE_FORMATS, UnknownPlannerError, check_options,
                            planner_help, planner_names)
from comms.link import LinkConfig
from comms.spec import SpecError, check_fields, opt
from world.mapref import MapRef
from world.maps import GridMap, generate_dungeon, load_map, start_region
from world.world import WorldConfig


class UsageError(SpecError):
    """A bad command-line value; printed as one line, exit code 2."""


def parse_start(text) -> tuple[float, float] | None:
    """--start X,Y (metres, finite) -> (x, y); None when not given."""
    if text is None:
        return None
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = str(text).split(",")
    try:
        x, y = (float(v) for v in parts)
    except ValueError:
        raise UsageError(f"--start must be X,Y in metres, e.g. 3.5,-2; got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"--start must be finite metres, got {text!r}")
    return x, y


def _path(v) -> Path | None:
    return None if v is None else Path(v)


def _text(v) -> str | None:
    return None if v is None else str(v)


@dataclass(frozen=True)
class MapSettings:
    file: Path | None = opt(None, flag="--map", parse=_path,
                            help="Map file: a ROS map_server YAML (PGM/PNG image; resampled to 0.4 m cells, unknown space "
                                 "neither explored nor seen through), the paper's PNG (127/195/208, 0.4 m cells after 2x2 "
                                 "min-pool), or a plain occupancy PNG/NPY with --cell-size.")
    generate: int | None = opt(None, flag="--generate",
                               help="Generate a 100 m x 100 m dungeon map from this seed instead of --map.")
    cell_size: float | None = opt(None, flag="--cell-size", unit="m", lo=0, lo_open=True,
                                  help="Metres per cell: of a plain occupancy map (required there), or the planning cells "
                                       "a map_server YAML is resampled to (default 0.4; not for the paper's PNG).")
    start: tuple[float, float] | None = opt(None, flag="--start", unit="m", cli_type=str, parse=parse_start,
                                            show=lambda xy: f"{xy[0]:g},{xy[1]:g}",
                                            help="X,Y in metres in the map's frame (ROS: x right, y up from the YAML's "
                                                 "origin; the lower-left corner of other maps): the team starts in a 5 m "
                                                 "square around it, instead of the map's start region (a YAML's "
                                                 "bwexplore_start, else its most open point).")

    def __post_init__(self) -> None:
        if self.file is not None and self.generate is not None:
            raise UsageError("give either --map or --generate, not both")
        if self.start is not None:
            object.__setattr__(self, "start", parse_start(self.start))
        check_fields(self, UsageError)

    @property
    def name(self) -> str:
        return str(self.file) if self.file else MapRef.generated(self.generate or 0).text

    def load(self) -> GridMap:
        if self.file is None:
            m = generate_dungeon(self.generate or 0)
            return m if self.start is None else start_region(m, self.start, 5.0, self.name)
        return load_map(self.file, self.cell_size, self.start)


@dataclass(frozen=True)
class TeamSettings:
    robots: int = opt(4, flag="--robots", short="-n", lo=1, help="Number of robots N (>= 1).")
    planner: str = opt("learned", flag="--planner", choices=tuple(planner_names()),
                       help=f"Planner for every robot: {planner_help()}. The same default for sim, run and robot, "
                            "so sim and run give the same run for the same seed.")
    checkpoint: str | None = opt(None, flag="--checkpoint", cli_type=Path, parse=_text,
                                 help="Policy checkpoint for the learned planners (default: the shipped "
                                      "agent/checkpoints/learned.pt).")
    message_ablation: str | None = opt(None, flag="--message-ablation", choices=MESSAGE_ABLATIONS,
                                       help="Learned planners only: 'zero' hears every team mate's 64-float vector as "
                                            "zeros, 'shuffle' as another sender's (positions are kept): the test of "
                                            "whether the messages carry what the policy uses.")
    message_format: str = opt("f32", flag="--message-format", choices=MESSAGE_FORMATS,
                              help="Learned planner: how its 64-float vector travels: f32 (297 B message), f16 (139 B), "
                                   "q8 (77 B: int8 + scale) or q4 (45 B: 4-bit + scale, one 51-byte LoRa frame); "
                                   "quantised formats use a compact header. learned-global-delta: f32 or q4 "
                                   "(the vector before its map changes: 34 B instead of 256).")

    send_policy: str = opt("always", flag="--send-policy",
                           help="When a learned robot sends its vector: always (every step), or "
                                "event:THRESH[:HEARTBEAT[:MAX_AGE]] (when it moved by more than THRESH relative L2 since "
                                "the last one sent, or every HEARTBEAT steps, default 8; a 6-byte position beacon on the "
                                "other steps; receivers hear a vector up to MAX_AGE steps old with a beacon, default 0).")

    def __post_init__(self) -> None:
        check_fields(self, UsageError)
        from agent.send_policy import SendPolicy

        object.__setattr__(self, "send_policy", str(SendPolicy.parse(self.send_policy)))
        try:  # the planners' one check of the options only some planners take
            check_options(self.planner, self.message_ablation, self.message_format)
        except UnknownPlannerError as exc:
            raise UsageError(str(exc)) from None


@dataclass(frozen=True)
class RecordSettings:
    record: Path | None = opt(None, flag="--record", parse=_path, scenario=False,
                              help="Write a Rerun recording (.rrd) of the run here.")
    viewer: str | None = opt(None, flag="--viewer", scenario=False,
                             help="Watch the run in Rerun: 'web' or 'web:PORT' (sim, run) hosts the web viewer here and "
                                  "prints the address to open (PORT default 9090, its gRPC proxy on PORT+1; loopback "
                                  "unless --viewer-host); 'spawn' starts a native viewer; or give a viewer's gRPC url "
                                  "(e.g. rerun+http://HOST:9876/proxy).")


@dataclass(frozen=True)
class RunSettings:
    map: MapSettings = field(default_factory=MapSettings)
    team: TeamSettings = field(default_factory=TeamSettings)
    world: WorldConfig = field(default_factory=WorldConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    seed: int = opt(0, flag="--seed", help="Episode seed: start nodes, channel randomness, stochastic planners.")
    deadline_s: float = opt(10.0, flag="--deadline", unit="s", lo=0, lo_open=True,
                            help="Wall-clock seconds a robot has per phase of a step before it holds (> 0).")
    lease_s: float | None = opt(None, flag="--lease", unit="s", lo=0, lo_open=True,
                                help="Seconds of silence after which a robot counts as lost (Zenoh's liveliness lease; "
                                     "default 10). A robot heard again rejoins where it stood, and the outage is counted.")
    recording: RecordSettings = field(default_factory=RecordSettings)

    def __post_init__(self) -> None:
        check_fields(self, UsageError)

    def describe(self) -> dict:
        """Flat, JSON-friendly view (recordings' settings document, run headers)."""
        return {"map": self.map.name, "planner": self.team.planner, "robots": self.team.robots, "seed": self.seed,
                "message_ablation": self.team.message_ablation, "message_format": self.team.message_format,
                "threshold": self.world.threshold, "max_steps": self.world.max_steps, **self.link.describe()}


# ---------------------------------------------------------------- scenario files
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

def _scenario_keys() -> dict[str, str]:
    from launch.spec import scenario_keys

    return scenario_keys(RunSettings)


# TOML keys (the flags' names without dashes) -> command parameter names, from the declarations
SCENARIO_KEYS = _scenario_keys()


def scenario_path(name: str) -> Path:
    p = Path(name)
    if p.suffix == ".toml" or p.exists():
        return p
    return SCENARIO_DIR / f"{name}.toml"


def load_scenario(name: str) -> dict:
    """Raw settings of a scenario file, keyed by command parameter name; errors name file and key."""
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
    return {SCENARIO_KEYS[k]: v for k, v in data.items()}


def list_scenarios() -> list[tuple[str, str, dict]]:
    """(name, source note, settings) of the shipped presets."""
    out = []
    for f in sorted(SCENARIO_DIR.glob("*.toml")):
        notes = [ln.lstrip("# ").rstrip() for ln in f.read_text().splitlines() if ln.startswith("#")]
        out.append((f.stem, " ".join(notes), load_scenario(str(f))))
    return out


def apply_scenario(params: dict, ctx: typer.Context) -> dict:
    """``params`` with the scenario's values filled in where no flag was given on the command line;
    each value converted (and so validated) by its flag's own parameter type."""
    name = params.get("scenario")
    if not name:
        return params
    by_name = {p.name: p for p in ctx.command.params}
    keys = {param: key for key, param in SCENARIO_KEYS.items()}
    out = dict(params)
    path = scenario_path(name)
    for pname, value in load_scenario(name).items():
        if pname not in params or pname not in by_name:
            continue  # a setting this command does not take (e.g. deadline on sim)
        source = ctx.get_parameter_source(pname)
        if source is not None and source.name == "COMMANDLINE":
            continue
        p = by_name[pname]
        try:
            out[pname] = p.process_value(ctx, value)
        except typer.BadParameter as exc:
            raise UsageError(f"{path}: {keys[pname]} = {value!r}: {exc.format_message()}") from None
        try:  # the value against its field's own bounds too, so the error names the file and the key
            settings_from({pname: out[pname]})
        except SpecError as exc:
            raise UsageError(f"{path}: {keys[pname]} = {value!r}: {exc}") from None
    return out


# ---------------------------------------------------------------- flags -> settings
def settings_from(p: dict) -> RunSettings:
    """The settings tree from flag values keyed by parameter name (missing ones keep their defaults)."""
    from launch.spec import build

    return build(RunSettings, p)


def link_from(p: dict) -> LinkConfig:
    """The link settings of flag values keyed by parameter name."""
    from launch.spec import build

    return build(LinkConfig, p)
