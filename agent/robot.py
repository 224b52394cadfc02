"""One robot's whole decision state: belief, informative graph, what it knows of the others.

The in-process episode and the distributed robot process both drive this class, in one order:
``sense`` (pose + scan) -> ``compose`` (from what it knows before this step's messages) ->
``receive`` (what the channel delivered) -> ``decide``. The step's one observation is built at
the decision, after receiving (fresh team positions, shared maps), and kept for the step. A robot
that does not share maps counts, in its utilities, only frontiers no team mate has presumably seen
from where it was heard (``InformativeGraph.presume_seen``). The
learned planner's message is the state vector of its last decision, so one encoder pass per step
serves the decision and the next message, and training recomputes a message from exactly the
stored observation it came from. A robot sees only its own scans and its inbox.
"""

from __future__ import annotations

import time

import numpy as np

from agent.belief import Belief
from agent.graph import InformativeGraph, Observation
from agent.planners.base import Planner, RobotView
from agent.send_policy import Sender, SendPolicy
from comms.schema import KIND_BEACON, KIND_NONE, MAP_KINDS, VECTOR_KINDS, Payload, RobotMessage
from world.lattice import Lattice, LatticeSpec
from world.sensing import Scan


class RobotAgent:
    def __init__(self, robot: int, n_robots: int, lattice: Lattice, planner: Planner, spec: LatticeSpec,
                 seed: int = 0, send_policy: SendPolicy | str | None = None):
        self.robot = robot
        self.n_robots = n_robots
        self.lattice = lattice
        self.planner = planner
        self.node = -1
        self.step = 0
        self.others: dict[int, int] = {}  # last heard lattice node of each team mate
        self.planning_time_s = 0.0
        self.decisions = 0
        self.stops = 0  # decisions turned into staying: no utility left in its graph
        self.observation_builds = 0  # exactly one per step (tested)
        self.belief = Belief.empty(lattice.shape)
        self.graph = InformativeGraph(lattice, spec.utility_radius_m)
        self.node_xy = lattice.node_xy()
        self.visited = np.zeros(lattice.n_nodes, bool)  # nodes this robot or a team mate stood on
        self.stood_on = np.zeros(lattice.n_nodes, bool)  # nodes this robot itself sensed from
        # a robot that never receives maps presumes team mates saw what lies around where they were
        # heard (``InformativeGraph.presume_seen``); one that merges their maps knows it instead
        self.presumes_team_sight = not planner.shares_map
        self.presumed_from = np.zeros(lattice.n_nodes, bool)  # nodes it sensed from or presumed from
        self.belief_changed = True  # did the last scan add anything (visualisation logs only changes)
        self.obs: Observation | None = None  # this step's observation (None until compose)
        self.decided_obs: Observation | None = None  # the observation of the last decision (what a recording shows)
        self.sent: RobotMessage | None = None  # this step's message
        self.view = RobotView(robot, n_robots, self.node_xy, self.belief.grid, self.graph, self.others)
        self.timings: dict[str, list[float]] | None = None  # set to {} to time each phase (tools/bench_sim.py)
        self.sender = Sender(SendPolicy.parse(send_policy))
        self.heard_vector: dict[int, RobotMessage] = {}  # under an event send policy: each team mate's last vector
        planner.reset(robot, n_robots, seed)

    # ------------------------------------------------------------ world -> robot
    def sense(self, scan: Scan, node: int, step: int, stood: bool = True) -> None:
        """Take in a scan at ``node``. ``stood``: the robot sensed from the node itself, so it counts
        as visited (its leftover frontiers read 0). A robot between nodes (`ros2 explore` taking in
        its SLAM map on the way) is placed at ``node`` without that claim: claimed, the nearest node
        of every point on the way read as seen from, and a team stopped with rooms left unseen."""
        self.node = int(node)
        self.step = int(step)
        if stood:
            self.visited[self.node] = True
            self.stood_on[self.node] = True
            self.presumed_from[self.node] = True  # what it saw from here it knows: nothing to presume
        t0 = time.perf_counter()
        bbox = self.belief.apply(scan)
        self.belief_changed = bbox is not None
        parts: dict | None = {} if self.timings is not None else None
        t1 = time.perf_counter()
        self.graph.update(self.belief.grid, bbox, parts)
        if self.timings is not None:
            self._time("belief", t1 - t0)
            if parts:  # frontier and graph work only happens when the belief grew
                self._time("frontier", parts["frontier"])
                self._time("graph", parts["graph"])
        self.obs = None

    def relattice(self, lattice: Lattice) -> None:
        """Plan on ``lattice`` from now on: the same node ids, with nodes added or moved (a graph placed
        on the robot's own map as it grows, ``world.placement.GrowingPlacement``). What the robot knew
        of a node that moved (stood on, visited, presumed seen from, a team mate last heard there) is
        forgotten; the graph is recomputed on the belief."""
        if lattice.n_nodes != self.lattice.n_nodes or lattice.slots != self.lattice.slots or lattice.shape != self.lattice.shape:
            raise ValueError(f"a lattice of {lattice.n_nodes} nodes x {lattice.slots} slots on {lattice.shape} cannot "
                             f"replace one of {self.lattice.n_nodes} x {self.lattice.slots} on {self.lattice.shape}")
        moved = (lattice.node_cells() != self.lattice.node_cells()).any(axis=1)
        for known in (self.visited, self.stood_on, self.presumed_from):
            known[moved] = False
        for mate in [r for r, n in self.others.items() if moved[n]]:
            del self.others[mate]  # heard at a node that now stands elsewhere: where it is, is unknown
        self.lattice = lattice
        self.node_xy = lattice.node_xy()
        g = self.graph
        g.lattice, g.node_cells, g.node_xy = lattice, lattice.node_cells(), lattice.node_xy()
        g.rebuild(self.belief.grid)
        self.view = RobotView(self.robot, self.n_robots, self.node_xy, self.belief.grid, self.graph, self.others)
        self.obs = None

    def _time(self, phase: str, seconds: float) -> None:
        self.timings.setdefault(phase, []).append(seconds)

    # ------------------------------------------------------------ robot -> radio
    def observe(self) -> Observation:
        """This step's observation, built on first use and then kept for the whole step. Only the
        step's own path (decide / follow, after receive) may build it: an observation built before
        receiving would miss the merged maps and fresh positions (recordings use ``decided_obs``)."""
        if self.obs is None:
            t0 = time.perf_counter()
            self.obs = self.graph.observe(self.robot, self.step, self.node, self.others, visited=self.visited,
                                         stood_on=self.stood_on if self.presumes_team_sight else None)
            self.observation_builds += 1
            if self.timings is not None:
                self._time("observation", time.perf_counter() - t0)
        return self.obs

    def compose(self) -> RobotMessage:
        t0 = time.perf_counter()
        payload = self.planner.compose(self.view)
        x, y = self.node_xy[self.node]
        self.sent = RobotMessage.of(self.robot, self.step, float(x), float(y), self.node, payload)
        if self.sender.policy.kind != "always" and (
                payload.kind == KIND_NONE or  # position only (before a learned robot's first decision): as a beacon
                payload.kind in VECTOR_KINDS and not self.sender.send_vector(self.step, self.sent.vector())):
            self.sent = RobotMessage.of(self.robot, self.step, float(x), float(y), self.node, Payload.beacon())
        self.planning_time_s += time.perf_counter() - t0
        return self.sent

    # ------------------------------------------------------------ radio -> robot -> world
    def receive(self, inbox: list[RobotMessage]) -> list[RobotMessage]:
        """Take in delivered messages: team mates' positions and shared maps merged into the belief
        (this step's observation, built after this, sees them). Returns the newest message per
        team mate, by sender."""
        inbox = [m for m in inbox if m.sender != self.robot and 0 <= m.sender < self.n_robots]  # team mates'
        latest: dict[int, RobotMessage] = {}
        for m in inbox:
            if m.sender not in latest or m.step >= latest[m.sender].step:
                latest[m.sender] = m
            if m.kind in VECTOR_KINDS and (m.sender not in self.heard_vector or m.step >= self.heard_vector[m.sender].step):
                self.heard_vector[m.sender] = m
        exists = self.lattice.node_exists()
        for s, m in latest.items():
            if 0 <= m.node < self.lattice.n_nodes and exists[m.node]:
                self.others[s] = m.node
                self.visited[m.node] = True
        if self.presumes_team_sight:
            self._presume(inbox)
        # every shared map in the inbox, not only each sender's newest: under queueing an older map
        # (or map delta) can arrive with a newer one, and merging only adds knowledge (order-free)
        for m in inbox:
            if m.kind in MAP_KINDS:
                try:
                    bbox = self.belief.merge(m.belief())
                except ValueError:  # a map of another shape than this robot's: its position still counts
                    continue
                self.graph.update(self.belief.grid, bbox)
        return [self._with_last_vector(latest[s]) for s in sorted(latest)]

    def _with_last_vector(self, m: RobotMessage) -> RobotMessage:
        """A beacon stands for its sender's last vector heard when that is at most the policy's
        ``max_age`` steps older (placed where the beacon says the sender stands now); else it is a
        position only, as a dropped vector is."""
        v = self.heard_vector.get(m.sender)
        if m.kind != KIND_BEACON or v is None or m.step - v.step > self.sender.policy.max_age:
            return m  # a beacon alone: positions only, as if the vector had been dropped
        x, y = self.node_xy[m.node] if 0 <= m.node < len(self.node_xy) else (v.x, v.y)
        return RobotMessage(m.sender, m.step, float(x), float(y), m.node, v.kind, v.payload, v.shape)

    def _presume(self, inbox: list[RobotMessage]) -> None:
        """Team mates presumably saw what lies around every node they were heard on: every position
        in ``inbox`` (team mates' messages only), not only each sender's newest (a delayed message
        still tells where its sender stood). Nodes this robot sensed from itself or presumed from
        before are skipped."""
        fresh = []
        exists = self.lattice.node_exists()
        for m in inbox:
            if 0 <= m.node < self.lattice.n_nodes and exists[m.node] and not self.presumed_from[m.node]:
                self.presumed_from[m.node] = True
                fresh.append(m.node)
        if fresh:
            t0 = time.perf_counter()
            self.graph.presume_seen(self.belief.grid, fresh)
            if self.timings is not None:
                self._time("presumed seen", time.perf_counter() - t0)

    def decide(self, latest: list[RobotMessage]) -> int:
        """The next waypoint, from this step's observation and the (already received) messages."""
        t0 = time.perf_counter()
        self.decided_obs = obs = self.observe()
        target = int(self.planner.decide(obs, latest, self.view))
        if not obs.utility[: obs.n_real].any() and target != self.node:
            # nothing left to see anywhere it can reach: stay rather than wander (a learned policy
            # with no utility in its graph walks back and forth; the world ends a team that stays)
            target = self.node
            self.stops += 1
        self.planning_time_s += time.perf_counter() - t0
        self.decisions += 1
        return target

    def follow(self, target: int) -> int:
        """Someone else chose this step's waypoint (an expert, a PettingZoo user): the planner still
        sees the step's observation, so what it sends next (the learned planner's last state vector)
        is what it would send had it decided."""
        self.decided_obs = self.observe()
        self.planner.note_observation(self.decided_obs)
        return int(target)

    def mean_planning_time_s(self) -> float:
        return self.planning_time_s / max(self.decisions, 1)

    def planner_events(self) -> dict[str, int]:
        """The planner's event counts so far (``Planner.events``; none for planners without)."""
        out = dict(self.planner.events())
        if self.stops:
            out["stopped_nothing_left"] = self.stops
        return out
