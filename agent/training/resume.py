"""One rule for resuming a training run: it must be the run it resumes.

A run folder holds one training. Resumed with another loss weight, team size, map folder or network,
it would mix two trainings under one name, and its checkpoint, curve and model card would say
nothing of it. So each trainer names the settings that define its data and its loss, and a resume
whose settings differ from the checkpoint's stops with one line naming each that differs. The
schedule (how many iterations or updates, learning rates, workers, device) may change between
pieces of a long run.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path


def with_resolved_maps(cfg):
    """The settings with their map folder (``maps``) resolved, as a run stores it: one folder
    however it is spelled and wherever the run is resumed from."""
    return replace(cfg, maps=str(Path(cfg.maps).resolve())) if cfg.maps else cfg


def _comparable(key: str, value, default):
    """A setting as compared: a dict setting (the network) with the keys an older checkpoint lacks
    filled from the default (a field added to NetConfig since is at its default in that network);
    a folder as its resolved path (the trainers store it resolved; a relative one in an older
    checkpoint is read from where the run is resumed)."""
    if isinstance(default, dict) and isinstance(value, dict):
        return {**default, **value}
    if key == "maps" and value is not None:
        return str(Path(value).resolve())
    return value


def _difference(key: str, saved, given) -> str:
    """What differs, naming the sub-keys of a dict setting rather than printing both whole."""
    if isinstance(saved, dict) and isinstance(given, dict):
        return "; ".join(f"{key}.{k} {saved.get(k)!r} (given {given.get(k)!r})" for k in sorted(set(saved) | set(given))
                         if saved.get(k) != given.get(k))
    return f"{key} {saved!r} (given {given!r})"


def check_same_run(out: Path, saved: dict, given, fields: tuple[str, ...]) -> None:
    """Raise ``CheckpointError`` (a one-line user error) when a setting in ``fields`` of the settings
    dataclass ``given`` differs from ``saved``, the config its checkpoint holds. A setting an older
    checkpoint lacks counts as the dataclass's default."""
    from agent.planners import CheckpointError

    defaults = asdict(type(given)())
    now = asdict(given)
    differ = []
    for k in fields:
        was = _comparable(k, saved.get(k, defaults[k]), defaults[k])
        is_ = _comparable(k, now[k], defaults[k])
        if was != is_:
            differ.append(_difference(k, was, is_))
    if differ:
        raise CheckpointError(f"{out} was trained with {'; '.join(differ)}: resume with the same settings "
                              f"or start another --out")
