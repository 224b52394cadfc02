"""The CLI in this process (typer's runner over the app the settings build): for checks that a bad
value is refused in one line, where starting a Python process per value only costs seconds."""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass


@dataclass
class Result:
    returncode: int
    stderr: str  # everything the command printed (the runner mixes stdout and stderr)
    stderr_only: str = ""  # what it printed on stderr alone


@contextmanager
def _cwd(path):
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def cli(*args: str, cwd=None) -> Result:
    """``bwexplore ARGS`` as the console script takes them (``bench --robots 2 3``: the values after
    a list flag joined, as ``launch.cli.main`` does), run by typer's runner in this process."""
    from typer.testing import CliRunner

    from launch.cli import _join_list_flags, app

    with _cwd(cwd or os.getcwd()):
        r = CliRunner().invoke(app, _join_list_flags([str(a) for a in args]))
    return Result(r.exit_code, r.output, r.stderr)
