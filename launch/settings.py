"""The run's settings: one frozen tree, built once from the flags and the ``--scenario`` file,
validated once (one-line errors), and handed whole to every process of a run.

Precedence: a flag given on the command line wins over the scenario file, which wins over the
flag's default. "Given on the command line" comes from the CLI framework's parameter source
(click's ``ParameterSource``, via the command's ``typer.Context``), not from scanning ``sys.argv``, so ``-n 3`` and ``--robots 3``
behave alike. Scenario values are converted by the same parameter types as the flags, so
``robots = "abc"`` in a file is the same one-line error as ``--robots abc``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import typer

from comms.link import ChannelConfigError, LinkConfig, parse_rate
from world.maps import GridMap, generate_dungeon, load_map, start_region
from world.world import WorldConfig


class UsageError(ValueError):
    """A bad command-line value; printed as one line, exit code 2."""


@dataclass(frozen=True)
class MapSettings:
    file: Path | None = None
    generate: int | None = None
    cell_size: float | None = None
    start: tuple[float, float] | None = None  # map frame, metres: where the team starts (None: the map's own start)

    @property
    def name(self) -> str:
        return str(self.file) if self.file else f"generated:{self.generate or 0}"

    def load(self) -> GridMap:
        if self.file is None:
            m = generate_dungeon(self.generate or 0)
            return m if self.start is None else start_region(m, self.start, 5.0, self.name)
        return load_map(self.file, self.cell_size, self.start)


@dataclass(frozen=True)
class TeamSettings:
    robots: int = 4
    planner: str = "learned"
    checkpoint: str | None = None  # policy of the learned planners (None = shipped)
    message_ablation: str | None = None  # learned planners: 'zero' or 'shuffle' the received vectors
    message_format: str = "f32"  # learned planner: f32, or quantised f16 / q8 / q4 (compact wire format)


@dataclass(frozen=True)
class RecordSettings:
    record: Path | None = None  # .rrd file
    viewer: str | None = None  # 'spawn', or a Rerun gRPC url


@dataclass(frozen=True)
class RunSettings:
    map: MapSettings = field(default_factory=MapSettings)
    team: TeamSettings = field(default_factory=TeamSettings)
    world: WorldConfig = field(default_factory=WorldConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    seed: int = 0
    deadline_s: float = 10.0  # distributed runs: wall seconds per phase before a robot holds
    lease_s: float | None = None  # distributed runs: silence after which a robot counts as lost (Zenoh lease)
    recording: RecordSettings = field(default_factory=RecordSettings)

    def describe(self) -> dict:
        """Flat, JSON-friendly view (recordings' settings document, run headers)."""
        return {"map": self.map.name, "planner": self.team.planner, "robots": self.team.robots, "seed": self.seed,
                "message_ablation": self.team.message_ablation, "message_format": self.team.message_format,
                "threshold": self.world.threshold, "max_steps": self.world.max_steps, **self.link.describe()}


# ---------------------------------------------------------------- scenario files
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
# TOML keys (the flags' names without dashes) -> command parameter names
SCENARIO_KEYS = {"bandwidth": "bandwidth", "burst": "burst", "latency": "latency", "jitter": "jitter", "loss": "loss",
                 "gilbert": "gilbert", "range": "range_m", "max-message-bytes": "max_message_bytes", "queue": "queue",
                 "robots": "robots", "planner": "planner", "threshold": "threshold", "max-steps": "max_steps",
                 "seed": "seed", "generate": "generate", "map": "map_file", "deadline": "deadline", "start": "start"}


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
    return out


# ---------------------------------------------------------------- flags -> settings
def parse_gilbert(text: str | None) -> tuple[float, float] | None:
    if text is None or str(text).strip().lower() in ("", "none", "off"):
        return None
    try:
        a, b = (float(v) for v in str(text).split(","))
    except ValueError:
        raise UsageError(f"--gilbert takes two probabilities 'P_GB,P_BG', got {text!r}") from None
    return a, b


def link_from(p: dict) -> LinkConfig:
    """The link settings of a command's parameters (every episode command takes the same link flags)."""
    try:
        return LinkConfig(
            bandwidth_bps=parse_rate(p.get("bandwidth")), burst_bytes=p.get("burst", 0),
            latency_s=p.get("latency", 0.0) / 1e3, jitter_s=p.get("jitter", 0.0) / 1e3, loss=p.get("loss", 0.0),
            gilbert=parse_gilbert(p.get("gilbert")), range_m=p.get("range_m"),
            max_message_bytes=p.get("max_message_bytes"), queue=p.get("queue"),
        ).validate()
    except ChannelConfigError as exc:
        raise UsageError(str(exc)) from None


def check_episode(robots: int, threshold: float, max_steps: int) -> None:
    if robots < 1:
        raise UsageError(f"--robots must be >= 1, got {robots}")
    if not 0.0 < threshold <= 1.0:
        raise UsageError(f"--threshold must be in (0, 1], got {threshold}")
    if max_steps < 1:
        raise UsageError(f"--max-steps must be >= 1, got {max_steps}")


def _start(text) -> tuple[float, float] | None:
    from launch.options import parse_start

    return parse_start(text)


def settings_from(p: dict) -> RunSettings:
    """One validated settings tree from a command's (scenario-applied) parameters."""
    robots = p.get("robots", 4)
    threshold, max_steps = p.get("threshold", 0.95), p.get("max_steps", 128)
    check_episode(robots, threshold, max_steps)
    if p.get("map_file") is not None and p.get("generate") is not None:
        raise UsageError("give either --map or --generate, not both")
    deadline = p.get("deadline", 10.0)
    if not (deadline > 0 and deadline != float("inf")):
        raise UsageError(f"--deadline must be > 0 seconds, got {deadline}")
    lease = p.get("lease")
    if lease is not None and not (lease > 0 and lease != float("inf")):
        raise UsageError(f"--lease must be > 0 seconds, got {lease}")
    ck = p.get("checkpoint")
    ablation = p.get("message_ablation")
    fmt = p.get("message_format") or "f32"  # (values and combinations: agent.planners.check_options)
    return RunSettings(
        map=MapSettings(Path(p["map_file"]) if p.get("map_file") else None, p.get("generate"), p.get("cell_size"),
                        _start(p.get("start"))),
        team=TeamSettings(robots, p.get("planner", "learned"), str(ck) if ck else None, ablation, fmt),
        world=WorldConfig(threshold=threshold, max_steps=max_steps),
        link=link_from(p),
        seed=p.get("seed", 0),
        deadline_s=deadline,
        lease_s=lease,
        recording=RecordSettings(p.get("record"), p.get("viewer")),
    )
