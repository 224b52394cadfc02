"""The `bwexplore` console script: Ctrl-C at any moment, the first second's imports included, is one
line and exit code 130, never a traceback (the command modules import numpy, numba, Zenoh, Rerun)."""

from __future__ import annotations

import sys


def main() -> None:
    try:
        from launch.cli import main as cli_main

        cli_main()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
