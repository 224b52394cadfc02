"""The planner interface: what every planner (greedy, frontier, mTSP, learned) implements.

A decision step has two phases, because messages are published before decisions are taken:
``compose`` turns the robot's observation into the message it broadcasts, and ``decide`` picks
the next waypoint from the observation and the messages the channel delivered.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from comms.schema import RobotMessage

if TYPE_CHECKING:
    from agent.graph import Observation
    from agent.robot import RobotAgent


class Planner(Protocol):
    name: str
    shares_map: bool  # True when the message payload is the belief map (map-sharing planners)

    def reset(self, robot: int, n_robots: int, seed: int) -> None: ...

    def compose(self, obs: "Observation", agent: "RobotAgent") -> RobotMessage: ...

    def decide(self, obs: "Observation", inbox: list[RobotMessage], agent: "RobotAgent") -> int:
        """Return the lattice node id of the next waypoint (one of ``obs.action_nodes()``)."""
        ...
