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
    from typer.testing import CliRunner

    from launch.cli import app

    with _cwd(cwd or os.getcwd()):
        r = CliRunner().invoke(app, [str(a) for a in args])
    return Result(r.exit_code, r.output, r.stderr)
