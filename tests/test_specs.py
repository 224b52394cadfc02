"""The settings declarations are the single source of truth: every numeric setting refuses nan and
inf and its declared bounds (for a Python caller and on the command line alike), scenario keys
and CLI options come from the same fields, and the commands are built from them."""

from __future__ import annotations

import dataclasses
import math

import pytest
from typer.testing import CliRunner

from comms.link import LinkConfig
from comms.spec import SpecError
from launch.settings import RunSettings, SCENARIO_KEYS, settings_from
from launch.spec import build, flags_of, leaves

NUMERIC = [lf for lf in leaves(RunSettings) if lf.numeric]


def test_every_numeric_setting_is_declared_with_its_flag():
    flags = {lf.flag for lf in NUMERIC}
    assert {"--robots", "--seed", "--threshold", "--max-steps", "--burst", "--latency", "--jitter", "--loss", "--range",
            "--max-message-bytes", "--queue", "--deadline", "--lease", "--cell-size", "--generate"} <= flags


@pytest.mark.parametrize("leaf", NUMERIC, ids=lambda lf: lf.flag)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_numeric_settings_refuse_nan_and_inf(leaf, bad):
    """nan passes every comparison and inf wrote Infinity into summary JSON: both are refused by the
    settings themselves, in one line that names the flag."""
    with pytest.raises(SpecError) as err:
        settings_from({leaf.param: bad})
    msg = str(err.value)
    assert leaf.flag in msg and "\n" not in msg


@pytest.mark.parametrize("param,value,needle", [("loss", 1.5, "--loss must be in [0, 1]"), ("robots", 0, "--robots must be >= 1"),
                                                ("threshold", 0.0, "--threshold must be in (0, 1]"),
                                                ("latency", -5.0, "--latency must be >= 0 ms, got -5"),
                                                ("planner", "nope", "--planner must be one of"),
                                                ("message_format", "q3", "--message-format must be one of")])
def test_bounds_are_the_declared_ones(param, value, needle):
    with pytest.raises(SpecError, match=None) as err:
        settings_from({param: value})
    assert needle in str(err.value)


def test_a_python_caller_gets_the_same_errors_as_the_cli():
    with pytest.raises(SpecError, match="--loss"):
        LinkConfig(loss=1.5)
    from world.world import WorldConfig

    with pytest.raises(SpecError, match="--max-steps"):
        WorldConfig(max_steps=0)


def test_cross_field_rules_live_in_the_settings():
    with pytest.raises(SpecError, match="--map or --generate"):
        settings_from({"map": "a.png", "generate": 3})
    with pytest.raises(SpecError, match="message-format q4 applies"):
        settings_from({"planner": "mtsp", "message_format": "q4"})


def test_flags_round_trip_through_the_settings():
    s = settings_from({"robots": 3, "latency": 50.0, "bandwidth": "9.6kbps", "gilbert": "0.1,0.5", "start": "3,4"})
    assert s.link.latency_s == 0.05 and s.link.bandwidth_bps == 9600.0 and s.link.gilbert == (0.1, 0.5)
    assert s.map.start == (3.0, 4.0)
    assert build(RunSettings, flags_of(s)) == s


def test_scenario_keys_are_the_flags():
    assert {lf.flag[2:] for lf in leaves(LinkConfig)} <= set(SCENARIO_KEYS)
    assert SCENARIO_KEYS["max-steps"] == "max_steps" and "record" not in SCENARIO_KEYS


def _float_options():
    """(command path, flag) of every float option of every command, read from the built CLI."""
    import typer.main

    from launch.cli import app

    root = typer.main.get_command(app)
    out = []

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                walk(sub, path + [name])
            return
        for p in cmd.params:
            if p.param_type_name == "option" and p.bare_type() == "float":
                out.append((tuple(path), p.opts[0]))

    walk(root, [])
    return out


REQUIRED = {("robot",): ["--id", "0"], ("export",): ["x.rrd", "--mcap", "x.mcap"], ("render",): ["x.rrd"],
            ("view",): ["x.rrd"], ("maps", "show"): ["x.png"], ("ros2", "explore"): ["--robot", "0"]}


@pytest.mark.parametrize("command,flag", _float_options(), ids=lambda v: " ".join(v) if isinstance(v, tuple) else v)
def test_every_float_flag_of_every_command_refuses_nan_and_inf(command, flag):
    """Generated from the CLI the specs build: each command, each float flag, nan and inf: exit 2,
    one line naming the flag, nothing run."""
    from launch.cli import app

    for bad in ("nan", "inf"):
        r = CliRunner().invoke(app, [*command, *REQUIRED.get(command, []), flag, bad])
        out = r.output.strip()
        assert r.exit_code == 2, (command, flag, bad, out)
        assert flag in out and len(out.splitlines()) == 1, out


def test_the_options_of_a_command_come_from_the_settings():
    """A field added to LinkConfig appears on sim, run, world, bench and sweep without touching them
    (sweep: as one value for every cell, or as a list for the fields it sweeps)."""
    import typer.main

    from launch.cli import app

    root = typer.main.get_command(app)
    for name in ("sim", "run", "world", "bench", "sweep"):
        opts = {o for p in root.commands[name].params for o in getattr(p, "opts", [])}
        assert {lf.flag for lf in leaves(LinkConfig)} <= opts, name
    assert [f.name for f in dataclasses.fields(LinkConfig)] == [lf.field.name for lf in leaves(LinkConfig)]
