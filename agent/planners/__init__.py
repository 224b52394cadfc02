"""Planner registry: names usable on the command line map to factories."""

from __future__ import annotations

from typing import Callable

from agent.planners.base import Planner


def _greedy(**_: object) -> Planner:
    from agent.planners.greedy import GreedyPlanner

    return GreedyPlanner()


REGISTRY: dict[str, Callable[..., Planner]] = {"greedy": _greedy}


def planner_names() -> list[str]:
    return sorted(REGISTRY)


class UnknownPlannerError(ValueError):
    pass


def make_planner(name: str, **options: object) -> Planner:
    if name not in REGISTRY:
        raise UnknownPlannerError(f"unknown planner {name!r}; choose one of: {', '.join(planner_names())}")
    return REGISTRY[name](**options)
