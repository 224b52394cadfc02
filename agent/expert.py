"""The imitation experts: the map-sharing mTSP planner, or a teacher policy, run on the team's union belief.

Both see what full map sharing would give (the union of every robot's belief) and label, for each
robot, the action slot of that robot's *own* graph that best follows the expert towards its target:
the slot minimising (edge length + union-graph distance to the target), ties broken towards more
progress. The target is the robot's first mTSP viewpoint (``TeamExpert``) or the node the teacher
moves it to (``PolicyTeacher``). The student, which sees only its own belief and messages, learns that.
"""

from __future__ import annotations

import numpy as np

from agent.belief import Belief
from agent.graph import POS_SCALE_M, InformativeGraph, Observation
from agent.planners.learned import action_slots, slot_offsets
from agent.planners.mtsp import plan_team
from world.lattice import Lattice


class TeamExpert:
    def __init__(self, lattice: Lattice, utility_radius_m: float, max_viewpoints: int = 40):
        self.lattice = lattice
        self.union = Belief.empty(lattice.shape)
        self.graph = InformativeGraph(lattice, utility_radius_m)
        self.visited = np.zeros(lattice.n_nodes, bool)
        self.max_viewpoints = max_viewpoints
        self.node_xy = lattice.node_xy()
        self.last_soft: dict[int, np.ndarray] = {}  # robot -> soft label (only a teacher has a distribution)

    def absorb(self, beliefs: list[np.ndarray]) -> None:
        new = np.maximum.reduce([self.union.grid] + list(beliefs))  # -1 < 0 < 1; truth never conflicts
        self.graph.update(new, self.union.merge(new))

    def team_has_utility(self, node_ids: np.ndarray) -> np.ndarray:
        """(n,) bool: does the team (the union belief, nodes any robot stood on excluded) still see
        utility at these lattice nodes (-1: a node outside the graph, False)? Call after labels().
        The coverage head's target: where a robot's own utility is not the team's."""
        out = np.zeros(len(node_ids), bool)
        ok = node_ids >= 0
        ids = node_ids[ok]
        out[ok] = (self.graph.utility[ids] > 0) & ~self.visited[ids]
        return out

    def labels(self, robot_nodes: dict[int, int], student_obs: dict[int, Observation]) -> dict[int, int]:
        """robot -> label slot (index into the robot's own action list). ``self.last_targets`` then
        holds each robot's target (lattice node; absent when it has none): here its first mTSP
        viewpoint, for a ``PolicyTeacher`` the node the teacher moves it to."""
        self.visited[list(robot_nodes.values())] = True
        anchor = min(robot_nodes)
        obs_u = self.graph.observe(anchor, 0, robot_nodes[anchor], robot_nodes, visited=self.visited)
        index = {int(n): j for j, n in enumerate(obs_u.node_ids) if n >= 0}
        targets = self._targets(obs_u, index, robot_nodes)
        sources = sorted(self._label_sources(targets))
        dist = dict(zip(sources, obs_u.distances_from(sources))) if sources else {}
        return self._slots_towards(obs_u, index, targets, robot_nodes, student_obs, dist)

    def _label_sources(self, targets: dict[int, int]) -> set[int]:
        """The union-graph nodes (compact indices) labels are made towards, each searched from once
        however many robots share it: here the targets."""
        return set(targets.values())

    def _targets(self, obs_u: Observation, index: dict[int, int], robot_nodes: dict[int, int]) -> dict[int, int]:
        """robot -> compact index (in ``obs_u``, the union graph seen from the lowest robot) of the
        node it should head for: the map-sharing mTSP plan's first viewpoint."""
        plan = plan_team(obs_u, self.union.grid, self.graph, robot_nodes, self.max_viewpoints)
        targets = {r: index[t] for r, t in plan.first.items() if t in index}
        # a robot the min-max routes leave idle (more robots than viewpoints) still heads for the
        # nearest viewpoint: "stay" would teach the student to stop while work remains
        vps = [index[v] for v in plan.viewpoints if v in index]
        idle = [r for r in robot_nodes if r not in targets and robot_nodes[r] in index]
        if vps and idle:
            d_all = obs_u.distances_from([index[robot_nodes[r]] for r in idle])
            for k, r in enumerate(idle):
                best = min(vps, key=lambda v: (d_all[k][v], v))
                if np.isfinite(d_all[k][best]):
                    targets[r] = best
        return targets

    def _slots_towards(self, obs_u: Observation, index: dict[int, int], targets: dict[int, int],
                       robot_nodes: dict[int, int], student_obs: dict[int, Observation],
                       dist: dict[int, np.ndarray]) -> dict[int, int]:
        """Each robot's label: the slot of its own graph that best follows the union graph towards
        its target (edge length + union distance ``dist[target]``, ties towards more progress; no
        target: stay)."""
        self.last_targets = {r: int(obs_u.node_ids[j]) for r, j in targets.items()}
        return {r: self._best_slot(obs, index, dist[targets[r]], robot_nodes[r]) if r in targets else 0
                for r, obs in student_obs.items()}

    def _best_slot(self, obs: Observation, index: dict[int, int], dist_row: np.ndarray, here_node: int) -> int:
        """The slot of ``obs`` (a robot's own graph) minimising edge length + union-graph distance
        ``dist_row`` (from the target to every union node), ties towards more progress."""
        xy = self.node_xy
        here = xy[here_node]
        best, key = 0, None
        for slot, j in enumerate(obs.action_nodes()):
            node = int(obs.node_ids[j])
            if node < 0 or node not in index:
                continue
            d = dist_row[index[node]]
            k = (round(float(np.linalg.norm(xy[node] - here) + d), 6), float(d))
            if key is None or k < key:
                best, key = slot, k
        return best


class PolicyTeacher(TeamExpert):
    """A privileged policy as the expert: a policy checkpoint run as ``learned-global`` on the
    team's union belief (every robot's observation built on the union graph, each hearing the
    others' vectors of this step with their offsets). Each robot's label is the slot of its own
    graph that best follows the union graph to the node the teacher moves it to.

    Why: the mTSP expert is a planner of another kind (its choice jumps between near-equal tours),
    and the v5 weights deployed as ``learned-global`` were shorter than mTSP (178.8 / 144.5 m against
    191.9 / 165.3 on the 100 test maps): a teacher the student's own architecture can follow, whose
    choices differ from the student's by what the team mates' maps add.

    It is not exactly the deployed ``learned-global``: it hears this step's vectors of every robot
    (deployed: each sender's last decision's, lost or late ones missing) and applies no loop rules
    (``LearnedPlanner._leave_loops``; those act on the student at deployment anyway).
    """

    def __init__(self, lattice: Lattice, utility_radius_m: float, policy, min_prob: float = 1e-3):
        super().__init__(lattice, utility_radius_m)
        self.policy = policy  # a NumpyPolicy (agent.inference)
        self.min_prob = min_prob  # teacher choices below this probability are left out of the soft labels
        self._choices: dict[int, list[tuple[int, float]]] = {}  # robot -> (union compact node, probability)

    def _targets(self, obs_u: Observation, index: dict[int, int], robot_nodes: dict[int, int]) -> dict[int, int]:
        robots = sorted(robot_nodes)  # the first is the anchor: ``obs_u`` is its observation already
        obs = [obs_u] + [self.graph.observe(r, 0, robot_nodes[r], robot_nodes, visited=self.visited) for r in robots[1:]]
        enc = self.policy.encode([(o.features, o.neighbours, o.current) for o in obs])
        mus = np.stack([mu for _, mu in enc])
        xy = self.node_xy[[robot_nodes[r] for r in robots]].astype(np.float32)
        targets: dict[int, int] = {}
        self._choices = {}
        for k, (r, o) in enumerate(zip(robots, obs)):
            mates = [j for j in range(len(robots)) if j != k]
            rel = (xy[mates] - xy[k]) / np.float32(POS_SCALE_M)
            slots = action_slots(o)
            logp = self.policy.decide(enc[k][0], enc[k][1], slots, mus[mates], rel, slot_offsets(o.features, slots))
            acts = o.action_nodes()
            node = int(o.node_ids[acts[int(np.argmax(logp))]])
            if node in index:
                targets[r] = index[node]
            p = np.exp(logp[:len(acts)])
            keep = p >= self.min_prob
            self._choices[r] = [(index[int(n)], float(q)) for n, q in zip(o.node_ids[acts[keep]], p[keep]) if int(n) in index]
        return targets

    def _label_sources(self, targets: dict[int, int]) -> set[int]:
        """Every node the teacher might move a robot to (its most likely ones, the targets, among
        them): one pass serves the hard and the soft labels."""
        return super()._label_sources(targets) | {u for ch in self._choices.values() for u, _ in ch}

    def _slots_towards(self, obs_u: Observation, index: dict[int, int], targets: dict[int, int],
                       robot_nodes: dict[int, int], student_obs: dict[int, Observation],
                       dist: dict[int, np.ndarray]) -> dict[int, int]:
        """The hard labels (towards the teacher's most likely node), and in ``self.last_soft`` each
        robot's soft label: the teacher's probability of every node it could move to, carried to the
        student's slot that best follows the union graph there (the hard rule, per node), renormalised.
        Why: the teacher's distribution also says how sure it is and what it would do otherwise
        (distillation's dark knowledge), where the hard label is one sample of near-equal choices."""
        out = super()._slots_towards(obs_u, index, targets, robot_nodes, student_obs, dist)
        self.last_soft = {}
        for r, obs in student_obs.items():
            if not self._choices.get(r):
                continue
            soft = np.zeros(len(obs.action_nodes()), np.float32)
            for u, q in self._choices[r]:
                soft[self._best_slot(obs, index, dist[u], robot_nodes[r])] += q
            self.last_soft[r] = soft / soft.sum()
        return out
