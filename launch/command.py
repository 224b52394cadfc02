"""What every command shares: its consoles, and the decorators that turn user mistakes into one
line and fill parameters from a scenario file."""

from __future__ import annotations

import math
from functools import wraps

import typer
from rich.console import Console
from rich.markup import escape

from launch.options import USER_ERRORS
from launch.settings import UsageError, apply_scenario

console = Console()
err_console = Console(stderr=True)


def check_finite(kwargs: dict) -> None:
    """No flag takes nan or inf (unlimited is spelt 'none' where a flag allows it): one rule for
    every number on the command line, before any command runs (nan passes every range check)."""
    for name, value in kwargs.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number, got {value}")


def user_errors(fn):
    """Turn user mistakes into one line on stderr and exit code 2, never a traceback."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            check_finite(kwargs)
            return fn(*args, **kwargs)
        except USER_ERRORS as exc:
            err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper


def with_scenario(fn):
    """Fill parameters from the --scenario file where no flag was given on the command line (flags
    win); the values are converted by the flags' own types (see launch.settings.apply_scenario)."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        return fn(*args, **apply_scenario(kwargs, kwargs["ctx"]))

    return wrapper
