"""The planner interface: what every planner (greedy, frontier, mTSP, learned) implements.

A decision step has two phases, because messages are published before decisions are taken:
``compose`` turns the robot's observation into the payload of the message its robot broadcasts
(the robot writes the header: sender, step, pose), and ``decide`` picks the next waypoint from
the same observation and the messages the channel delivered. A planner sees its robot only
through a read-only :class:`RobotView`.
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
    # True when the message is computed from the observation (the learned planner's state vector):
    # the step's observation is then built before receiving, and the decision uses that same one.
    # Otherwise it is built at the decision, after receiving (fresh team positions, merged maps),
    # and ``compose`` gets None. Either way: one observation per robot per step.
    composes_from_observation: bool

    def reset(self, robot: int, n_robots: int, seed: int) -> None: ...

    def compose(self, obs: "Observation | None", view: RobotView) -> Payload: ...

    def decide(self, obs: "Observation", inbox: list[RobotMessage], view: RobotView) -> int:
        """Return the lattice node id of the next waypoint (one of ``obs.action_nodes()``)."""
        ...
