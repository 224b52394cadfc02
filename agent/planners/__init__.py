"""Planner registry: names usable on the command line map to factories."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from agent.planners.base import Planner

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "learned.pt"  # the shipped policy


def _greedy(**_: object) -> Planner:
    from agent.planners.greedy import GreedyPlanner

    return GreedyPlanner()


def _frontier(**kw: object) -> Planner:
    from agent.planners.frontier import FrontierPlanner

    return FrontierPlanner(**kw)


def _mtsp(**kw: object) -> Planner:
    from agent.planners.mtsp import MTSPPlanner

    return MTSPPlanner(**kw)


def _learned(**kw: object) -> Planner:
    from agent.planners.learned import LearnedPlanner

    return LearnedPlanner(**kw)


def _learned_global(**kw: object) -> Planner:
    from agent.planners.learned import LearnedPlanner

    return LearnedPlanner(share_map=True, **kw)


REGISTRY: dict[str, Callable[..., Planner]] = {"greedy": _greedy, "frontier": _frontier, "mtsp": _mtsp,
                                               "learned": _learned, "learned-global": _learned_global}


def planner_names() -> list[str]:
    return sorted(REGISTRY)


class UnknownPlannerError(ValueError):
    """A planner name that is not registered."""


class CheckpointError(ValueError):
    """A checkpoint file that is missing or not a policy checkpoint."""


LEARNED = ("learned", "learned-global")


def make_planner(name: str, checkpoint: str | None = None, message_ablation: str | None = None,
                 message_format: str = "f32", **options: object) -> Planner:
    """A planner by name; ``checkpoint`` selects the policy of the learned planners (default: shipped),
    ``message_ablation`` ('zero' or 'shuffle') what they hear of their team mates' vectors."""
    if name not in REGISTRY:
        raise UnknownPlannerError(f"unknown planner {name!r}; choose one of: {', '.join(planner_names())}")
    if name in LEARNED and checkpoint is not None:
        options["checkpoint"] = checkpoint
    if message_ablation is not None:
        if name not in LEARNED:
            raise UnknownPlannerError(f"--message-ablation applies to the learned planners, not {name!r}")
        options["message_ablation"] = message_ablation
    if message_format != "f32":
        if name != "learned":
            raise UnknownPlannerError(f"--message-format applies to the learned planner, not {name!r}")
        options["message_format"] = message_format
    return REGISTRY[name](**options)


def check_planner(name: str, checkpoint: str | None = None, load: bool = False) -> None:
    """Fail early, with a clear message, on an unknown name or a missing policy checkpoint; with
    ``load``, also load the policy (a corrupt file fails here, not inside N robot processes)."""
    if name not in REGISTRY:
        raise UnknownPlannerError(f"unknown planner {name!r}; choose one of: {', '.join(planner_names())}")
    if name in LEARNED:
        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not path.exists():
            raise CheckpointError(f"{path}: no policy checkpoint for planner {name!r} "
                                  "(train one with `bwexplore train --ship agent/checkpoints/learned.pt` or pass --checkpoint)")
        if load:
            from agent.planners.learned import load_policy

            load_policy(path)
