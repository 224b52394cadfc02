"""The planner interface: what every planner (greedy, frontier, mTSP, learned) implements.

A decision step has two phases, because messages are published before decisions are taken:
``compose`` returns the payload of the message its robot broadcasts (the robot writes the header:
sender, step, pose) from what the robot knows before this step's messages arrive, and ``decide``
picks the next waypoint from the step's one observation (built after receiving: fresh team
positions, merged maps) and the delivered messages. A planner whose message depends on its
observation (learned: the state vector) sends what its last decision computed. A planner sees
its robot only through a read-only :class:`RobotView`.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import TYPE_CHECKING, Mapping, Protocol

import numpy as np

from comms.schema import Payload, RobotMessage

if TYPE_CHECKING:
    from agent.graph import InformativeGraph, Observation


class RobotView:
    """What a planner may read of its robot: identity, pose, team mates' last known nodes, belief
    and graph. Arrays are read-only views; the robot's state changes only through the robot."""

    def __init__(self, robot: int, n_robots: int, node_xy: np.ndarray, belief_grid: np.ndarray,
                 graph: "InformativeGraph", others: dict[int, int]):
        self.robot = robot
        self.n_robots = n_robots
        self.node_xy = node_xy.view()
        self.node_xy.flags.writeable = False
        self._belief = belief_grid
        self.graph = graph
        self.others: Mapping[int, int] = MappingProxyType(others)  # robot -> lattice node, last heard

    @property
    def belief(self) -> np.ndarray:
        v = self._belief.view()
        v.flags.writeable = False
        return v

    def other_nodes(self) -> list[int]:
        """Lattice nodes team mates were last heard at."""
        return [n for r, n in self.others.items() if r != self.robot]


class Planner(Protocol):
    name: str
    shares_map: bool  # True when the message payload is the belief map (map-sharing planners)
    goal: int | None  # the lattice node it is heading for, when it keeps one (drawn by the viewer)
    batches_team: bool  # True: ``prepare_team`` encodes a whole in-process team in one pass

    def reset(self, robot: int, n_robots: int, seed: int) -> None: ...

    def compose(self, view: RobotView) -> Payload: ...

    def decide(self, obs: "Observation", inbox: list[RobotMessage], view: RobotView) -> int:
        """Return the lattice node id of the next waypoint (one of ``obs.action_nodes()``)."""
        ...

    def note_observation(self, obs: "Observation") -> None: ...

    def events(self) -> dict[str, int]: ...


class PlannerBase:
    """The hooks every planner has, as no-ops: a planner overrides what it uses, and callers call
    them without asking whether they exist."""

    name = "?"
    shares_map = False
    goal: int | None = None
    batches_team = False

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        self.robot = robot

    def compose(self, view: RobotView) -> Payload:
        return Payload()  # position only (the header)

    def note_observation(self, obs: "Observation") -> None:
        """Someone else chose this step's waypoint (an expert, a PettingZoo user); the planner saw it."""

    def events(self) -> dict[str, int]:
        """Counts of what the planner did beyond its policy (the learned planner's loop rules)."""
        return {}

    @classmethod
    def prepare_team(cls, planners: list, observations: list) -> None:
        """With ``batches_team``: one pass over a whole in-process team's observations of a step."""
