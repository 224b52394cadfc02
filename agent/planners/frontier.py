"""Frontier baseline for tight bandwidth: no map sharing, only positions and current goals.

What a user under a 256-byte budget would pick instead of learning: nearest-frontier goal
selection (a frontier goal = a graph node with utility), with a penalty for goals near other
robots' positions or announced goals so the team spreads out. The message carries the robot's
node (in the header) and its goal node (4 bytes): well under the learned message's size.
"""

from __future__ import annotations

import numpy as np

from comms.schema import KIND_GOAL, Payload
from agent.planners.base import PlannerBase


class FrontierPlanner(PlannerBase):
    name = "frontier"
    shares_map = False

    def __init__(self, penalty_radius_m: float = 16.0, penalty_m: float = 30.0):
        self.penalty_radius_m = penalty_radius_m
        self.penalty_m = penalty_m

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        self.robot = robot
        self.goal = -1  # lattice node id of the current goal
        self.others_goals: dict[int, int] = {}

    def compose(self, view) -> Payload:
        return Payload.goal(self.goal)

    def decide(self, obs, inbox, view) -> int:
        for m in inbox:
            if m.kind == KIND_GOAL:
                self.others_goals[m.sender] = m.goal()
        here = int(obs.node_ids[obs.current])
        reachable = (obs.utility > 0) & np.isfinite(obs.dist_m) & (obs.dist_m > 0) & (obs.node_ids >= 0)
        # never target a node another robot stands on (it may be a dead robot that never leaves)
        reachable &= ~np.isin(obs.node_ids, view.other_nodes())
        cand = np.flatnonzero(reachable)
        if len(cand) == 0:
            self.goal = -1
            return here
        xy = view.node_xy
        avoid = [xy[n] for n in view.other_nodes()]
        avoid += [xy[g] for r, g in self.others_goals.items() if r != self.robot and 0 <= g < len(xy)]
        cost = obs.dist_m[cand].copy()
        if avoid:
            d = np.linalg.norm(obs.xy[cand][:, None, :] - np.array(avoid)[None], axis=2)
            cost += self.penalty_m * np.clip(1 - d / self.penalty_radius_m, 0, None).sum(1)
        # keep the current goal while it is still a candidate and not clearly worse (less dithering)
        order = np.lexsort((obs.node_ids[cand], cost))
        best = cand[order[0]]
        if self.goal in obs.node_ids[cand]:
            cur = cand[list(obs.node_ids[cand]).index(self.goal)]
            if cost[list(cand).index(cur)] <= cost[order[0]] + 4.0:
                best = cur
        self.goal = int(obs.node_ids[best])
        return obs.first_step_towards(int(best))
