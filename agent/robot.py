"""One robot's whole decision state: belief, informative graph, what it knows of the others.

The in-process runner and the distributed robot process both drive this class, so a robot behaves
the same wherever it runs: it sees only its own scans and the messages delivered to it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from agent.belief import Belief
from agent.graph import InformativeGraph, Observation
from agent.planners.base import Planner
from comms.schema import MAP_KINDS, RobotMessage
from world.lattice import Lattice
from world.sensing import Scan


@dataclass
class RobotAgent:
    robot: int
    n_robots: int
    lattice: Lattice
    planner: Planner
    utility_radius_m: float = 16.0
    seed: int = 0
    node: int = -1
    step: int = 0
    others: dict[int, int] = field(default_factory=dict)  # last known lattice node of other robots
    planning_time_s: float = 0.0
    decisions: int = 0

    def __post_init__(self) -> None:
        self.belief = Belief.empty(self.lattice.shape)
        self.graph = InformativeGraph(self.lattice, self.utility_radius_m)
        self.node_xy = self.lattice.node_xy()
        self.planner.reset(self.robot, self.n_robots, self.seed)
        self._obs: Observation | None = None
        self.last_obs: Observation | None = None  # the graph the last decision was taken on
        self.visited = np.zeros(self.lattice.n_nodes, bool)  # nodes this robot or a team mate stood on
        self.belief_changed = True  # did the last scan add anything (visualisation logs only changes)

    # ------------------------------------------------------------ world -> robot
    def sense(self, scan: Scan, node: int, step: int) -> None:
        self.node = int(node)
        self.step = int(step)
        self.visited[self.node] = True
        bbox = self.belief.apply(scan)
        self.belief_changed = bbox is not None
        self.graph.update(self.belief.grid, bbox)
        self._obs = None

    # ------------------------------------------------------------ robot -> radio
    def observe(self) -> Observation:
        if self._obs is None:
            self._obs = self.graph.observe(self.robot, self.step, self.node, self.others, visited=self.visited)
        return self._obs

    def compose(self) -> RobotMessage:
        t0 = time.perf_counter()
        msg = self.planner.compose(self.observe(), self)
        self.planning_time_s += time.perf_counter() - t0
        return msg

    def base_message(self) -> RobotMessage:
        """Position-only message; planners add their payload to it."""
        x, y = self.node_xy[self.node]
        return RobotMessage(self.robot, self.step, float(x), float(y), self.node)

    # ------------------------------------------------------------ radio -> robot -> world
    def receive(self, inbox: list[RobotMessage]) -> list[RobotMessage]:
        """Take in delivered messages: others' positions, and shared maps merged into the belief.

        Returns the newest message per other robot (stale duplicates are dropped here).
        """
        latest: dict[int, RobotMessage] = {}
        for m in inbox:
            if m.sender == self.robot or not (0 <= m.sender < self.n_robots):
                continue
            if m.sender not in latest or m.step >= latest[m.sender].step:
                latest[m.sender] = m
        for s, m in latest.items():
            if 0 <= m.node < self.lattice.n_nodes and self.others.get(s) != m.node:
                self.others[s] = m.node
                self.visited[m.node] = True
                self._obs = None
            if m.kind in MAP_KINDS:
                bbox = self.belief.merge(m.belief())
                if bbox is not None:
                    self.graph.update(self.belief.grid, bbox)
                    self._obs = None
        return [latest[s] for s in sorted(latest)]

    def decide(self, inbox: list[RobotMessage]) -> int:
        t0 = time.perf_counter()
        latest = self.receive(inbox)
        self.last_obs = self.observe()
        target = int(self.planner.decide(self.last_obs, latest, self))
        self.planning_time_s += time.perf_counter() - t0
        self.decisions += 1
        return target
