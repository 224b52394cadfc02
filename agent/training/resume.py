"""One rule for resuming a training run: it must be the run it resumes.

A run folder holds one training. Resumed with another loss weight, team size or network, it would
mix two trainings under one name, and its checkpoint, curve and model card would say nothing of it.
So each trainer names the settings that define its data and its loss, and a resume whose settings
differ from the checkpoint's stops with one line naming each that differs. The schedule (how many
iterations or updates, learning rates, workers, device) may change between pieces of a long run.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path


def _normalised(value):
    """A setting as compared: tuples and lists alike (a checkpoint may hold either)."""
    return list(value) if isinstance(value, tuple) else value


def check_same_run(out: Path, saved: dict, given, fields: tuple[str, ...]) -> None:
    """Raise ``CheckpointError`` (a one-line user error) when a setting in ``fields`` of the settings
    dataclass ``given`` differs from ``saved``, the config its checkpoint holds. A setting an older
    checkpoint lacks counts as the dataclass's default."""
    from agent.planners import CheckpointError

    defaults = asdict(type(given)())
    now = asdict(given)
    differ = [f"{k} {saved.get(k, defaults[k])!r} (given {now[k]!r})" for k in fields
              if _normalised(saved.get(k, defaults[k])) != _normalised(now[k])]
    if differ:
        raise CheckpointError(f"{out} was trained with {'; '.join(differ)}: resume with the same settings "
                              f"or start another --out")
