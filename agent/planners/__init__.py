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


def _mtsp_delta(**kw: object) -> Planner:
    from agent.planners.mtsp_delta import MTSPDeltaPlanner

    return MTSPDeltaPlanner(**kw)


def _learned(**kw: object) -> Planner:
    from agent.planners.learned import LearnedPlanner

    return LearnedPlanner(**kw)


def _learned_global(**kw: object) -> Planner:
    from agent.planners.learned import LearnedPlanner

    return LearnedPlanner(share_map=True, **kw)


REGISTRY: dict[str, Callable[..., Planner]] = {"greedy": _greedy, "frontier": _frontier, "mtsp": _mtsp,
                                               "mtsp-delta": _mtsp_delta, "learned": _learned,
                                               "learned-global": _learned_global}


# The version of each planner's decision logic: a change that alters its decisions on the same
# inputs bumps it, so benchmark records made before are not reused (launch.bench keys episodes by
# it). Version 1 is implicit (not written into a record's settings).
# learned 2: a two-node cycle is broken towards the nearest utility (LearnedPlanner._break_cycle);
# 3: a longer loop without a new cell is left for the nearest utility (LearnedPlanner._unstall).
# learned 4, greedy and frontier 2 (the planners that do not share maps): their utilities leave out
# frontiers presumably seen by team mates (agent.robot, InformativeGraph.presume_seen); learned 5,
# greedy and frontier 3: from every position in the inbox, not only each sender's newest.
PLANNER_VERSIONS: dict[str, int] = {"learned": 5, "learned-global": 3, "greedy": 3, "frontier": 3}


def planner_version(name: str) -> int:
    return PLANNER_VERSIONS.get(name, 1)


def planner_names() -> list[str]:
    return sorted(REGISTRY)


class UnknownPlannerError(ValueError):
    """A planner name that is not registered."""


from agent.checkpoint import CheckpointError  # noqa: E402,F401  (re-exported: the planners' user error)


LEARNED = ("learned", "learned-global")
MESSAGE_ABLATIONS = ("zero", "shuffle")  # what learned receivers hear of team mates' vectors
MESSAGE_FORMATS = ("f32", "f16", "q8", "q4")  # how the learned planner's vector travels (comms.schema)


def check_options(name: str, message_ablation: str | None = None, message_format: str = "f32") -> None:
    """The one check of a planner's name and of the options only the learned planners take."""
    if name not in REGISTRY:
        raise UnknownPlannerError(f"unknown planner {name!r}; choose one of: {', '.join(planner_names())}")
    if message_ablation is not None:
        if message_ablation not in MESSAGE_ABLATIONS:
            raise UnknownPlannerError(f"--message-ablation must be zero or shuffle, got {message_ablation!r}")
        if name not in LEARNED:
            raise UnknownPlannerError(f"--message-ablation applies to the learned planners, not {name!r}")
    if message_format not in MESSAGE_FORMATS:
        raise UnknownPlannerError(f"--message-format must be f32, f16, q8 or q4, got {message_format!r}")
    if message_format != "f32" and name != "learned":
        raise UnknownPlannerError(f"--message-format applies to the learned planner, not {name!r}")


def make_planner(name: str, checkpoint: str | None = None, message_ablation: str | None = None,
                 message_format: str = "f32", **options: object) -> Planner:
    """A planner by name; ``checkpoint`` selects the policy of the learned planners (default: shipped),
    ``message_ablation`` ('zero' or 'shuffle') what they hear of their team mates' vectors."""
    check_options(name, message_ablation, message_format)
    if name in LEARNED and checkpoint is not None:
        options["checkpoint"] = checkpoint
    if message_ablation is not None:
        options["message_ablation"] = message_ablation
    if message_format != "f32":
        options["message_format"] = message_format
    return REGISTRY[name](**options)


def message_bytes(name: str, map_shape: tuple[int, int], message_format: str = "f32", truth=None) -> int:
    """The size of a planner's typical encoded message on a map of ``map_shape`` (header included):
    what a link's per-message cap is checked against before a run. ``truth`` (the true occupancy)
    sizes mtsp-delta's key frames as those of the whole map known (its largest messages)."""
    import numpy as np

    from comms.schema import Payload, RobotMessage

    from world.geometry import FREE, OCCUPIED, UNKNOWN

    belief = np.zeros(map_shape, np.int8)
    known = np.full(map_shape, UNKNOWN, np.int8) if truth is None else np.where(truth, OCCUPIED, FREE).astype(np.int8)
    # mtsp-delta: its first message, a key frame of an empty belief; later key frames grow with the
    # explored map (about 0.5 kB on the 250 x 250 training maps) and deltas stay smaller
    payload = {"learned": lambda: Payload.vector(np.zeros(64), message_format),
               "learned-global": lambda: Payload.map_and_vector(belief, np.zeros(64)),
               "mtsp": lambda: Payload.map(belief), "frontier": lambda: Payload.goal(0),
               # its largest messages are key frames of a well-explored belief: with the true map
               # given, estimate the key frame of that map fully known (not of an empty map)
               "mtsp-delta": lambda: Payload.map_delta(known),
               }.get(name, Payload)()
    return len(RobotMessage.of(0, 127, 99.9, 99.9, 9999, payload).encode())


def check_planner(name: str, checkpoint: str | None = None, load: bool = False, message_ablation: str | None = None,
                  message_format: str = "f32") -> None:
    """Fail early, with a clear message, on an unknown name, a wrong option or a missing policy
    checkpoint; with ``load``, also load the policy (a corrupt file fails here, not inside N robot
    processes)."""
    check_options(name, message_ablation, message_format)
    if name in LEARNED:
        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not path.exists():
            raise CheckpointError(f"{path}: no policy checkpoint for planner {name!r} "
                                  "(train one with `bwexplore train --ship agent/checkpoints/learned.pt` or pass --checkpoint)")
        if load:
            from agent.planners.learned import load_policy

            load_policy(path)
