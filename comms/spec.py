"""Settings fields that declare their own flag, help, units and bounds: the single source of truth
for every entry point.

A settings dataclass (``comms.link.LinkConfig``, ``world.world.WorldConfig``, the run and training
settings) declares each field once with :func:`opt`; the command line is derived from those
declarations (``launch.spec``), scenario files take the same names, and :func:`check_fields`
enforces the declared bounds in ``__post_init__``, so a Python caller gets the same one-line
error as ``bwexplore ... --flag``. This module lives in the bottom layer (it imports nothing of
ours) so that comms, world and agent can all declare their settings with it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

MISSING = dataclasses.MISSING


class SpecError(ValueError):
    """A setting outside what its field allows; the message names the flag and the bound."""


def opt(default: Any = MISSING, *, flag: str, help: str, unit: str | None = None, short: str | None = None,
        factory: Callable[[], Any] | None = None, lo: float | None = None, hi: float | None = None,
        lo_open: bool = False, hi_open: bool = False, choices: tuple | None = None,
        cli_type: Any = None, parse: Callable[[Any], Any] | None = None, show: Callable[[Any], Any] | None = None,
        secondary: str | None = None, scenario: bool = True) -> Any:
    """A dataclass field with its command-line face.

    ``flag`` ("--max-steps") names the option and the scenario key ("max-steps"); ``unit`` is shown
    in ``--help`` and errors; ``lo``/``hi`` (closed unless ``*_open``) and ``choices`` are checked by
    :func:`check_fields`; a float is always checked finite. When the flag's value is not the
    field's (milliseconds on the flag, seconds in the field; "9.6kbps" on the flag, bits/s in
    the field), ``cli_type`` is the flag's Python type, ``parse`` turns a flag value into the
    field's and ``show`` the field's default into the flag's. ``secondary`` ("--no-oracle")
    makes a boolean an on/off pair.
    """
    meta = {"flag": flag, "help": help, "unit": unit, "short": short, "lo": lo, "hi": hi, "lo_open": lo_open,
            "hi_open": hi_open, "choices": choices, "cli_type": cli_type, "parse": parse, "show": show,
            "secondary": secondary, "scenario": scenario}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def flagged_fields(cls_or_obj) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls_or_obj) if "flag" in f.metadata]


def _bound_text(m: dict) -> str:
    lo, hi = m["lo"], m["hi"]
    if lo is not None and hi is not None:
        return f"in {'(' if m['lo_open'] else '['}{lo:g}, {hi:g}{')' if m['hi_open'] else ']'}"
    if lo is not None:
        return f"{'>' if m['lo_open'] else '>='} {lo:g}"
    return f"{'<' if m['hi_open'] else '<='} {hi:g}"


def _numbers(v) -> list:
    if isinstance(v, bool) or v is None:
        return []
    if isinstance(v, (int, float)):
        return [v]
    if isinstance(v, (tuple, list)):
        return [x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)]
    return []


def check_fields(obj, error: type[Exception] = SpecError) -> None:
    """Check every declared field of ``obj`` against its declaration: numbers finite and within
    ``lo``/``hi``, values among ``choices``. Raises ``error`` with one line naming the flag."""
    for f in flagged_fields(obj):
        m, v = f.metadata, getattr(obj, f.name)
        shown = m["show"](v) if m["show"] is not None and v is not None else v
        unit = f" {m['unit']}" if m["unit"] else ""
        for x in _numbers(v):
            if isinstance(x, float) and not math.isfinite(x):
                raise error(f"{m['flag']} must be a finite number, got {shown}")
            if m["lo"] is not None or m["hi"] is not None:
                low = m["lo"] is not None and (x <= m["lo"] if m["lo_open"] else x < m["lo"])
                high = m["hi"] is not None and (x >= m["hi"] if m["hi_open"] else x > m["hi"])
                if low or high:
                    raise error(f"{m['flag']} must be {_bound_text(m)}{unit}, got {shown}")
        if m["choices"] is not None and v is not None and v not in m["choices"]:
            raise error(f"{m['flag']} must be one of {', '.join(map(str, m['choices']))}; got {v!r}")
