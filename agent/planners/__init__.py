"""Planner registry: each planner declared once (``PLANNERS``), with everything the CLI, the
benchmarks and the launcher need to know about it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from agent.planners.base import Planner
from comms.schema import DELTA_VECTOR_FORMATS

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


def _learned_global_delta(**kw: object) -> Planner:
    from agent.planners.learned_delta import LearnedGlobalDeltaPlanner

    return LearnedGlobalDeltaPlanner(**kw)


def _no_payload(shape, fmt, belief, known):
    from comms.schema import Payload

    return Payload()


def _vector(shape, fmt, belief, known):
    import numpy as np

    from comms.schema import Payload

    return Payload.vector(np.zeros(64), fmt)


def _map_and_vector(shape, fmt, belief, known):
    import numpy as np

    from comms.schema import Payload

    return Payload.map_and_vector(belief, np.zeros(64))


def _map(shape, fmt, belief, known):
    from comms.schema import Payload

    return Payload.map(belief)


def _goal(shape, fmt, belief, known):
    from comms.schema import Payload

    return Payload.goal(0)


def _key_frame(shape, fmt, belief, known):
    from comms.schema import Payload

    # its largest messages are key frames of a well-explored belief: with the true map given,
    # the key frame of that map fully known (not of an empty map)
    return Payload.map_delta(known)


def _key_frame_and_vector(shape, fmt, belief, known):
    import numpy as np

    from comms.schema import Payload

    return Payload.map_delta_and_vector(known, None, 0, np.zeros(64), fmt)


@dataclass(frozen=True)
class PlannerSpec:
    """Everything the rest of the system needs to know about a planner, declared once: adding a
    planner is one entry in ``PLANNERS`` (and its module)."""

    name: str
    factory: Callable[..., Planner]
    summary: str  # one phrase for --help
    version: int = 1  # of its decision logic: bumped when decisions change (bench records keyed by it)
    learned: bool = False  # runs a policy checkpoint (takes --checkpoint and --message-ablation)
    message_formats: tuple[str, ...] = ("f32",)  # the --message-format values it takes
    process_mb: int = 110  # resident size (PSS) of one robot process running it, measured
    typical_message: Callable = _no_payload  # (map shape, format, empty belief, known map) -> a typical Payload


# Versions (1 is implicit: not written into a record's settings). learned 2: a two-node cycle is
# broken towards the nearest utility (LearnedPlanner._break_cycle); 3: a longer loop without a new
# cell is left for the nearest utility (LearnedPlanner._unstall). learned 4, greedy and frontier 2
# (the planners that do not share maps): their utilities leave out frontiers presumably seen by
# team mates (agent.robot, InformativeGraph.presume_seen); learned 5, greedy and frontier 3: from
# every position in the inbox, not only each sender's newest.
# learned 6, greedy and frontier 4: when nothing is left with team mates' nodes read as 0, a robot
# goes back to the utilities of its own belief there (InformativeGraph.observe, ``stood_on``).
# Every planner, next version (learned 7, frontier and greedy 5, mtsp 2, learned-global 4): when
# nothing is left at all, a node showing a single frontier cell counts (the paper's rule reads it as 0).
# Next (learned 8, frontier and greedy 6, mtsp 3, learned-global 5): that node counts before the nodes
# team mates stood on (a team stuck at 94.9 % of an office walked its own belief's frontiers there).
PLANNERS: dict[str, PlannerSpec] = {spec.name: spec for spec in (
    PlannerSpec("learned", _learned, "the shipped checkpoint", version=8, learned=True,
                message_formats=("f32", "f16", "q8", "q4"), process_mb=50, typical_message=_vector),
    PlannerSpec("learned-global", _learned_global, "the policy on the union of the team's maps, sent whole (the paper's global_map)", version=5,
                learned=True, process_mb=55, typical_message=_map_and_vector),
    PlannerSpec("learned-global-delta", _learned_global_delta, "learned-global sending map changes and key frames",
                version=5, learned=True, message_formats=tuple(DELTA_VECTOR_FORMATS), process_mb=55,
                typical_message=_key_frame_and_vector),
    PlannerSpec("mtsp", _mtsp, "map-sharing min-max mTSP (OR-tools)", version=3, process_mb=80, typical_message=_map),
    PlannerSpec("mtsp-delta", _mtsp_delta, "mtsp sending map changes and key frames", version=3, process_mb=80,
                typical_message=_key_frame),
    PlannerSpec("frontier", _frontier, "nearest frontier, spread by goals", version=6, process_mb=35,
                typical_message=_goal),
    PlannerSpec("greedy", _greedy, "nearest utility, position only", version=6, process_mb=35),
)}



def planner_version(name: str) -> int:
    return PLANNERS[name].version if name in PLANNERS else 1


def planner_names() -> list[str]:
    return sorted(PLANNERS)


def planner_help() -> str:
    return "; ".join(f"{name} ({spec.summary})" for name, spec in PLANNERS.items())


class UnknownPlannerError(ValueError):
    """A planner name that is not registered."""


from agent.checkpoint import CheckpointError  # noqa: E402,F401  (re-exported: the planners' user error)


LEARNED = tuple(name for name, spec in PLANNERS.items() if spec.learned)
MESSAGE_ABLATIONS = ("zero", "shuffle")  # what learned receivers hear of team mates' vectors
MESSAGE_FORMATS = ("f32", "f16", "q8", "q4")  # how the learned planner's vector travels (comms.schema)


def check_options(name: str, message_ablation: str | None = None, message_format: str = "f32") -> None:
    """The one check of a planner's name and of the options only the learned planners take."""
    if name not in PLANNERS:
        raise UnknownPlannerError(f"unknown planner {name!r}; choose one of: {', '.join(planner_names())}")
    if message_ablation is not None:
        if message_ablation not in MESSAGE_ABLATIONS:
            raise UnknownPlannerError(f"--message-ablation must be zero or shuffle, got {message_ablation!r}")
        if name not in LEARNED:
            raise UnknownPlannerError(f"--message-ablation applies to the learned planners, not {name!r}")
    if message_format not in MESSAGE_FORMATS:
        raise UnknownPlannerError(f"--message-format must be f32, f16, q8 or q4, got {message_format!r}")
    if message_format not in PLANNERS[name].message_formats:
        raise UnknownPlannerError(f"--message-format {message_format} applies to "
                                  f"{', '.join(n for n, p in PLANNERS.items() if message_format in p.message_formats)}, "
                                  f"not {name!r}")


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
    planner = PLANNERS[name].factory(**options)
    planner.name = name  # the registry's name is what summaries and records report (a class may serve two entries)
    return planner


def message_bytes(name: str, map_shape: tuple[int, int], message_format: str = "f32", truth=None) -> int:
    """The size of a planner's typical encoded message on a map of ``map_shape`` (header included):
    what a link's per-message cap is checked against before a run. ``truth`` (the true occupancy)
    sizes mtsp-delta's key frames as those of the whole map known (its largest messages)."""
    import numpy as np

    from comms.schema import RobotMessage
    from world.geometry import FREE, OCCUPIED, UNKNOWN

    belief = np.zeros(map_shape, np.int8)
    known = np.full(map_shape, UNKNOWN, np.int8) if truth is None else np.where(truth, OCCUPIED, FREE).astype(np.int8)
    spec = PLANNERS.get(name)
    payload = (spec.typical_message if spec else _no_payload)(map_shape, message_format, belief, known)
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
