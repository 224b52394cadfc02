"""Greedy nearest-utility planner: the reference planner for tests and demos (positions only)."""

from __future__ import annotations

import numpy as np

from comms.schema import Payload
from agent.planners.base import PlannerBase


class GreedyPlanner(PlannerBase):
    """Head for the nearest node with utility > 0 along the graph; stay when nothing is left.
    (Visited nodes read utility 0 in the observation, so the robot never oscillates back.)"""

    name = "greedy"
    shares_map = False

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        self.robot = robot

    def compose(self, view) -> Payload:
        return Payload()  # position only (the header)

    def decide(self, obs, inbox, view) -> int:
        reachable = (obs.utility > 0) & np.isfinite(obs.dist_m) & (obs.dist_m > 0)
        # never target a node another robot stands on (it may be a dead robot that never leaves)
        reachable &= ~np.isin(obs.node_ids, view.other_nodes())
        cand = np.flatnonzero(reachable)
        if len(cand) == 0:
            return int(obs.node_ids[obs.current])
        # ties broken by node id so the choice is deterministic
        j = min(cand, key=lambda k: (obs.dist_m[k], int(obs.node_ids[k])))
        return obs.first_step_towards(int(j))
