"""The `bwexplore` command line: the app and its command groups; each command lives in the module
of its kind (``cmd_episode``, ``cmd_bench``, ``cmd_train``, ``cmd_tools``), its settings' flags on
the settings dataclasses (``launch.settings``, derived by ``launch.spec``)."""

from __future__ import annotations

import sys

import typer

from launch import cmd_bench, cmd_episode, cmd_ros2, cmd_tools, cmd_train

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Distributed multi-robot exploration under tight communication bandwidth.")
maps_app = typer.Typer(no_args_is_help=True, help="Generate and inspect maps.")
app.add_typer(maps_app, name="maps")
app.add_typer(cmd_ros2.ros2_app, name="ros2")
for command in (cmd_episode.sim, cmd_bench.bench, cmd_bench.sweep, cmd_episode.world, cmd_episode.robot,
                cmd_episode.run, cmd_train.train, cmd_tools.scenarios, cmd_tools.render, cmd_tools.export,
                cmd_tools.view, cmd_tools.certs):
    app.command()(command)
maps_app.command("generate")(cmd_tools.maps_generate)
maps_app.command("show")(cmd_tools.maps_show)


LIST_FLAGS = {"--robots", "--planners"}
SWEEP_LIST_FLAGS = LIST_FLAGS | cmd_bench.swept_link_flags()


def _join_list_flags(argv: list[str]) -> list[str]:
    """Let `bench --robots 4 8 --planners a b` work: typer options take one value, so the values
    following a list flag are joined into one comma-separated value."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        out.append(a)
        i += 1
        sweeping = "sweep" in argv
        if (a in LIST_FLAGS and "bench" in argv) or (a in SWEEP_LIST_FLAGS and sweeping):
            vals = []
            while i < len(argv) and not argv[i].startswith("-"):
                vals.append(argv[i])
                i += 1
            out.append((";" if a == "--gilbert" else ",").join(vals))
    return out


def main() -> None:  # console-script entry point
    try:
        app(args=_join_list_flags(sys.argv[1:]), prog_name="bwexplore", standalone_mode=True)
    except KeyboardInterrupt:  # Ctrl-C before a command's own handler is in place (imports, map loading)
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
