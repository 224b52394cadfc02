"""The paper's `mtsp_based` baseline: full map sharing, viewpoints, and a min-max multiple TSP.

Each step every robot broadcasts its whole belief map (through the same codec and channel as any
message, so its bytes are counted), merges what it receives, and on the union map:
  1. covers the frontier with viewpoints: candidate graph nodes with utility, chosen greedily
     (most uncovered frontier cells first) until every frontier cell that some candidate observes
     is observed by a chosen one;
  2. solves a multiple TSP with OR-tools routing: open routes starting at each robot's node, costs
     are graph shortest-path lengths, the objective minimises the longest route (global span cost),
     as the makespan objective asks;
  3. heads for the first viewpoint of its own route along the graph.
The solver runs a deterministic search (first solution + greedy descent, no time-driven
metaheuristic), so robots holding the same shared data compute the same assignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from agent.routing import SAFETY_LIMIT_S, RouteSearch, min_max_routes

from comms.schema import Payload
from world.geometry import segment_free
from agent.planners.base import PlannerBase



@nb.njit(cache=True, nogil=True)
def _observed_frontiers(belief, frontier_rc, node_cells, nodes, radius, out_node, out_frontier):
    """Pairs (node, frontier) with the frontier within radius and in line of sight; returns count."""
    n = 0
    r2 = radius * radius
    for t in range(nodes.shape[0]):
        i = nodes[t]
        r0, c0 = node_cells[i, 0], node_cells[i, 1]
        for f in range(frontier_rc.shape[0]):
            dr = frontier_rc[f, 0] - r0
            dc = frontier_rc[f, 1] - c0
            if dr * dr + dc * dc <= r2 and segment_free(belief, r0, c0, frontier_rc[f, 0], frontier_rc[f, 1]):
                if n < out_node.shape[0]:
                    out_node[n] = t
                    out_frontier[n] = f
                n += 1
    return n


def cover_viewpoints(belief: np.ndarray, frontier: np.ndarray, node_cells: np.ndarray, candidates: np.ndarray,
                     radius_cells: float, max_viewpoints: int = 40) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Greedy set cover of frontier cells by candidate nodes.

    Returns (chosen candidate positions, coverage matrix (n_candidates, n_frontier) bool, frontier cells).
    Every frontier cell observed by some candidate is observed by a chosen one, unless
    ``max_viewpoints`` stops the cover first.
    """
    fr = np.argwhere(frontier).astype(np.int64)
    cand = np.asarray(candidates, np.int64)
    if len(fr) == 0 or len(cand) == 0:
        return [], np.zeros((len(cand), len(fr)), bool), fr
    cap = len(cand) * len(fr)
    on = np.empty(min(cap, 4_000_000), np.int64)
    of = np.empty_like(on)
    k = _observed_frontiers(belief, fr, node_cells, cand, float(radius_cells), on, of)
    if k > len(on):  # rare: grow and redo
        on = np.empty(k, np.int64)
        of = np.empty_like(on)
        _observed_frontiers(belief, fr, node_cells, cand, float(radius_cells), on, of)
    cover = np.zeros((len(cand), len(fr)), bool)
    cover[on[:k], of[:k]] = True
    remaining = cover.any(0)
    chosen: list[int] = []
    while remaining.any() and len(chosen) < max_viewpoints:
        gains = (cover & remaining).sum(1)
        best = int(np.argmax(gains))  # ties: lowest index = lowest node id, deterministic
        if gains[best] == 0:
            break
        chosen.append(best)
        remaining &= ~cover[best]
    return chosen, cover, fr


def solve_min_max_routes(cost: np.ndarray, n_vehicles: int, time_limit_s: float = SAFETY_LIMIT_S) -> list[list[int]]:
    """Open min-max routes over ``cost`` (metres; ``agent.routing``): per vehicle the visited place
    indices (starts excluded); empty routes when OR-tools finds none."""
    return min_max_routes(cost, n_vehicles, RouteSearch(time_limit_s=time_limit_s)).routes


@dataclass
class TeamPlan:
    routes: list[list[int]]  # per team member (sorted by robot id): lattice ids of its viewpoints
    viewpoints: list[int]  # lattice ids of the chosen viewpoints
    first: dict[int, int]  # robot -> lattice id of the first viewpoint of its route


def plan_team(obs, belief: np.ndarray, graph, team: dict[int, int], max_viewpoints: int = 40,
              time_limit_s: float = SAFETY_LIMIT_S) -> TeamPlan:
    """Viewpoint cover + min-max mTSP on one graph, for every robot of ``team`` (robot -> lattice
    node) standing in it. Used by each mTSP robot on its shared map, and by the imitation expert."""
    real = obs.node_ids >= 0
    # (visited nodes already read utility 0 in the observation)
    util_nodes = np.flatnonzero((obs.utility > 0) & real & np.isfinite(obs.dist_m))
    if len(util_nodes) == 0:
        return TeamPlan([], [], {})
    chosen, _, _ = cover_viewpoints(belief, graph.frontier, graph.node_cells, obs.node_ids[util_nodes],
                                    graph.radius_cells, max_viewpoints)
    if not chosen:
        chosen = [int(np.argmax(obs.utility[util_nodes]))]
    vps = util_nodes[chosen]  # compact indices
    index = {int(n): j for j, n in enumerate(obs.node_ids) if n >= 0}
    members = sorted((r, index[n]) for r, n in team.items() if n in index)
    places = np.concatenate([np.array([j for _, j in members], np.int64), vps])
    routes = solve_min_max_routes(MTSPPlanner._pairwise(obs, places), len(members), time_limit_s)
    lat_routes = [[int(obs.node_ids[places[p]]) for p in r] for r in routes]
    first = {r: route[0] for (r, _), route in zip(members, lat_routes) if route}
    return TeamPlan(lat_routes, [int(obs.node_ids[v]) for v in vps], first)


class MTSPPlanner(PlannerBase):
    name = "mtsp"
    shares_map = True

    def __init__(self, compress: bool = False, max_viewpoints: int = 40, time_limit_s: float = SAFETY_LIMIT_S):
        self.compress = compress
        self.max_viewpoints = max_viewpoints
        self.time_limit_s = time_limit_s

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        self.robot = robot
        self.last_routes: list[list[int]] = []
        self.last_viewpoints: list[int] = []

    def compose(self, view) -> Payload:
        return Payload.map(view.belief, compress=self.compress)

    def decide(self, obs, inbox, view) -> int:
        team = {self.robot: int(obs.node_ids[obs.current])} | {r: n for r, n in view.others.items() if r != self.robot}
        plan = plan_team(obs, view.belief, view.graph, team, self.max_viewpoints, self.time_limit_s)
        self.last_routes, self.last_viewpoints = plan.routes, plan.viewpoints
        target = plan.first.get(self.robot)
        if target is None:
            return int(obs.node_ids[obs.current])
        return obs.first_step_towards(int(np.flatnonzero(obs.node_ids == target)[0]))

    @staticmethod
    def _pairwise(obs, places: np.ndarray) -> np.ndarray:
        return obs.distances_from(places)[:, places]
