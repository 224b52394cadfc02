"""An oracle reference per map: how far the worst robot would travel if the whole true map were
known from the start.

With the true map in hand, exploration reduces to covering free space with scans and routing the
team through the scan points. Scans are the world's own: what a scan from a lattice node reveals
is taken from the world's ray table at the sensor range (``world.truth.TruthGraph`` at
``sensor_range_m``: the same rays, so the same free cells the world marks explored when a robot
scans there), and the coverage counted is the episode's explored rate (seen free cells / all free
cells of the map).

  1. **Cover.** Every free lattice node connected to the start is a candidate viewpoint. The start
     nodes' scans count as seen (the episode scans at step 0). Viewpoints are added greedily, most
     newly seen free cells first (ties: lowest node id), until the seen cells reach ``threshold``;
     then viewpoints the threshold does not need are dropped, latest first.
  2. **Route.** A min-max multiple TSP over the viewpoints with OR-tools routing: one open route
     per robot from the start node the episode gives it (``World.start_nodes`` with the run's world
     seed from ``world.core.seeds_for``), every viewpoint visited once, costs the shortest-path
     lengths (metres) on the collision-free lattice graph of the true map, and a global span cost
     so the longest route dominates the objective (the makespan the paper minimises).
  3. **Walk.** A second start, a greedy team walk on the known map: the robot with the shortest
     route so far heads for the node that sees most unseen free cells per metre (``_rollout``).
  4. **Shorten** (both starts; the shorter result is kept). A robot walking its route moves one
     graph edge per decision step and scans at every node it stops at, as in an episode, so those
     scans count too: a local search on the longest route skips one of its viewpoints, moves one to
     another node, or hands one over to another robot (as a node at the end of its route), whenever
     the routes' scans still reach the threshold; the remaining viewpoints are then routed again
     (step 2), for a few rounds while the longest route shrinks.

``D_oracle`` is the longest route's length. It is a *reference*, not the optimum: every result is
a plan a robot team could execute on the true map, so it is an upper bound on the best D a
planner knowing the map could achieve, but the greedy cover, the bounded OR-tools search (first
solution + guided local search stopped at a fixed count of solutions, not by the clock) and the
bounded local search leave it above that optimum. It ignores the episode's step limit and node
conflicts between robots. Being a heuristic it can still come out above a real planner's D where
that planner was lucky (once in 72 episodes on small 50 m maps while this was written, by 10 %).
The search is deterministic: the same map, team size, seed and settings
give the same result (with the same OR-tools version).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from agent.graph import shortest_paths
from agent.routing import RouteSearch
from agent.routing import min_max_routes as solve_routes
from world.core import seeds_for
from world.lattice import pack_neighbours
from world.maps import GridMap
from world.truth import TruthGraph
from world.world import World, WorldConfig

ORACLE_VERSION = 1  # bump when the algorithm changes: cached results of another version are recomputed


@dataclass(frozen=True)
class OracleSearch:
    """The oracle's search settings: fixed bounds, so the same inputs give the same routes.

    ``solution_limit`` bounds OR-tools' local search (the solutions it goes through), so the result
    does not depend on the machine's speed; ``time_limit_s`` is only a safety net that a normal map
    never reaches (a result that hit it says so in ``OracleResult.hit_time_limit``, and may then
    differ between machines).
    """

    metaheuristic: str = "GUIDED_LOCAL_SEARCH"  # a LocalSearchMetaheuristic name
    solution_limit: int = 200
    time_limit_s: float = 60.0
    span_coefficient: int = 100  # weight of the longest route against the sum of all routes
    rounds: int = 3  # local search + routing again, while the longest route shrinks
    max_moves: int = 100  # accepted local-search moves per round
    max_trials: int = 300  # candidate moves tried per accepted move

    def describe(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class OracleResult:
    """One oracle reference. Lengths in metres; nodes are lattice ids of the true map's lattice."""

    d_oracle_m: float  # the longest route
    viewpoints: int  # viewpoints the routes visit (start nodes not counted)
    covered_fraction: float  # free cells the routes' scans see (all nodes passed) / all free cells
    reached_threshold: bool  # covered_fraction >= threshold (False when free space is unreachable)
    solve_time_s: float  # wall clock of the whole computation (cover + paths + routing)
    route_lengths_m: tuple[float, ...] = field(default=())  # per robot
    routes: tuple[tuple[int, ...], ...] = field(default=())  # per robot: its viewpoints in visiting order
    start_nodes: tuple[int, ...] = field(default=())
    hit_time_limit: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d["route_lengths_m"] = list(self.route_lengths_m)
        d["routes"] = [list(r) for r in self.routes]
        d["start_nodes"] = list(self.start_nodes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "OracleResult":
        return cls(float(d["d_oracle_m"]), int(d["viewpoints"]), float(d["covered_fraction"]),
                   bool(d["reached_threshold"]), float(d["solve_time_s"]),
                   tuple(float(x) for x in d.get("route_lengths_m", ())),
                   tuple(tuple(int(n) for n in r) for r in d.get("routes", ())),
                   tuple(int(n) for n in d.get("start_nodes", ())), bool(d.get("hit_time_limit", False)))


def greedy_cover(vis_ptr: np.ndarray, vis_idx: np.ndarray, candidates: np.ndarray, seen: np.ndarray,
                 target: int) -> tuple[list[int], np.ndarray]:
    """Greedy partial set cover of free cells by candidate nodes' scans.

    ``vis_ptr``/``vis_idx``: CSR lists of the flat cells each lattice node sees (``TruthGraph``);
    ``seen``: (H*W,) bool of cells already seen (modified in place); ``target``: how many seen cells
    are enough. Returns (chosen node ids in the order chosen, the final ``seen``). Stops early when
    no candidate sees anything new. Redundant choices (the target still met without them) are then
    dropped, the latest chosen first.
    """
    cand = np.asarray(candidates, np.int64)
    base = seen.copy()  # what was seen before any viewpoint (the start scans)
    # the candidates' cells as one flat list, candidate c's at flat[owner_ptr[c]:owner_ptr[c + 1]]
    flat = np.concatenate([vis_idx[vis_ptr[c]:vis_ptr[c + 1]] for c in cand] or [np.zeros(0, np.int64)])
    owner_ptr = np.concatenate([[0], np.cumsum(vis_ptr[cand + 1] - vis_ptr[cand])])
    chosen: list[int] = []
    count = int(seen.sum())
    while count < target:
        csum = np.concatenate([[0], np.cumsum(~seen[flat])])
        gains = csum[owner_ptr[1:]] - csum[owner_ptr[:-1]]
        best = int(np.argmax(gains))  # ties: the lowest candidate index = lowest node id
        if gains[best] <= 0:
            break
        cells = flat[owner_ptr[best]:owner_ptr[best + 1]]
        seen[cells] = True
        count += int(gains[best])
        chosen.append(int(cand[best]))
    # prune: a viewpoint whose uniquely seen cells the target can spare is not needed
    if chosen:
        times = np.zeros(seen.shape, np.int32)  # how many chosen viewpoints see each cell
        for v in chosen:
            np.add.at(times, vis_idx[vis_ptr[v]:vis_ptr[v + 1]], 1)
        for v in list(reversed(chosen)):
            cells = vis_idx[vis_ptr[v]:vis_ptr[v + 1]]
            lost = int(np.count_nonzero((times[cells] == 1) & ~base[cells]))
            if lost and count - lost < target:
                continue
            times[cells] -= 1
            count -= lost
            chosen.remove(v)
        seen[:] = base | (times > 0)
    return chosen, seen


def compact_graph(truth: TruthGraph, component: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The component's neighbour table in compact indices (self first, -1 padded), as the robots'
    observations lay it out: (ids, lattice id -> compact index, neighbours, xy metres)."""
    ids = np.flatnonzero(component)
    index = np.full(len(component), -1, np.int64)
    index[ids] = np.arange(len(ids))
    neigh = pack_neighbours(ids, index, truth.edges, truth.neighbours, truth.lattice.node_cells())
    xy = np.ascontiguousarray(truth.lattice.node_xy()[ids])
    return ids, index, neigh, xy


def min_max_routes(cost_m: np.ndarray, n_vehicles: int, search: OracleSearch) -> tuple[list[list[int]], bool]:
    """The one routing model (``agent.routing``), with the oracle's search bounded by a solution
    count rather than the clock. Returns (per vehicle the visited place indices, whether the safety
    time limit stopped the search)."""
    r = solve_routes(cost_m, n_vehicles, RouteSearch(search.span_coefficient, search.metaheuristic,
                                                      search.solution_limit, search.time_limit_s))
    if not r.solved:
        raise RuntimeError("oracle: OR-tools found no route (this should not happen on open routes)")
    return r.routes, r.hit_time_limit


class _Plan:
    """Walks on the compact true-map graph: shortest paths from any node (computed on demand), the
    nodes a robot passes (one graph edge per step, a scan at each), and route lengths."""

    def __init__(self, neigh: np.ndarray, xy: np.ndarray, vis: list[np.ndarray], starts: list[int], n_cells: int):
        self.neigh, self.xy, self.vis, self.starts, self.n_cells = neigh, xy, vis, starts, n_cells
        self._rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._segments: dict[tuple[int, int], list[int]] = {}

    def row(self, a: int) -> tuple[np.ndarray, np.ndarray]:
        if a not in self._rows:
            dist, pred = shortest_paths(self.neigh, self.xy, [a])
            self._rows[a] = (dist[0], pred[0])
        return self._rows[a]

    def d(self, a: int, b: int) -> float:
        return float(self.row(a)[0][b])

    def segment(self, a: int, b: int) -> list[int]:
        """The nodes after a, up to and including b, of the shortest path a -> b."""
        key = (a, b)
        if key not in self._segments:
            pred, node, out = self.row(a)[1], b, []
            while node != a:
                out.append(int(node))
                node = int(pred[node])
            self._segments[key] = out[::-1]
        return self._segments[key]

    def walk(self, v: int, route: list[int]) -> list[int]:
        """Every node robot v scans at when it walks ``route`` from its start (the start included)."""
        prev, nodes = self.starts[v], [self.starts[v]]
        for p in route:
            nodes += self.segment(prev, p)
            prev = p
        return nodes

    def length(self, v: int, route: list[int]) -> float:
        prev, total = self.starts[v], 0.0
        for p in route:
            total += self.d(prev, p)
            prev = p
        return total

    def makespan(self, routes: list[list[int]]) -> float:
        return max(self.length(v, r) for v, r in enumerate(routes))

    def cells(self, nodes) -> np.ndarray:
        return np.concatenate([self.vis[j] for j in nodes] or [np.zeros(0, np.int64)])


class _Coverage:
    """Which free cells a set of routes sees: per node how often the walks pass it, per cell how many
    passed nodes see it; a trial change of some routes is counted without rebuilding everything."""

    def __init__(self, plan: _Plan, routes: list[list[int]]):
        self.plan = plan
        self.mult = np.zeros(len(plan.vis), np.int64)
        for v, r in enumerate(routes):
            np.add.at(self.mult, plan.walk(v, r), 1)
        self.times = np.bincount(plan.cells(np.flatnonzero(self.mult)), minlength=plan.n_cells)
        self.count = int(np.count_nonzero(self.times))

    def trial(self, changes: dict[int, tuple[list[int], list[int]]]) -> tuple[int, np.ndarray, np.ndarray]:
        """(seen cells, node counts, cell counts) if each robot v of ``changes`` changed its route
        from old to new (``changes[v] = (old, new)``)."""
        p = self.plan
        mult = self.mult.copy()
        touched_nodes: list[int] = []
        for v, (old, new) in changes.items():
            before, after = p.walk(v, old), p.walk(v, new)
            np.subtract.at(mult, before, 1)
            np.add.at(mult, after, 1)
            touched_nodes += before + after
        touched = np.unique(np.array(touched_nodes, np.int64))
        removed = touched[(self.mult[touched] > 0) & (mult[touched] == 0)]
        added = touched[(self.mult[touched] == 0) & (mult[touched] > 0)]
        times = self.times.copy()
        if len(removed):
            times -= np.bincount(p.cells(removed), minlength=p.n_cells)
        if len(added):
            times += np.bincount(p.cells(added), minlength=p.n_cells)
        return int(np.count_nonzero(times)), mult, times

    def accept(self, state: tuple[int, np.ndarray, np.ndarray]) -> None:
        self.count, self.mult, self.times = state


def _shorten(plan: _Plan, routes: list[list[int]], target: int, max_moves: int, max_trials: int) -> list[list[int]]:
    """Local search on the longest route, keeping the plan's scans (along the way included) at
    ``target`` free cells or more. Moves: skip one of its viewpoints; move one to another node; or
    hand one over, as another node at the end of another robot's route. Each step takes, of the
    first ``max_trials`` candidates (the longer of the changed routes shortest first; ties: move
    kind, position, robot, node id), the first that keeps the coverage; it stops when none does."""
    routes = [list(r) for r in routes]
    cov = _Coverage(plan, routes)
    for _ in range(max_moves):
        lengths = [plan.length(v, r) for v, r in enumerate(routes)]
        v = int(np.argmax(lengths))
        top, route = lengths[v], routes[v]
        # (new length of the longer changed route, kind 0 skip / 1 move / 2 hand over, position, robot, node)
        cands: list[tuple[float, int, int, int, int]] = []
        for k, p in enumerate(route):
            prev = route[k - 1] if k else plan.starts[v]
            nxt = route[k + 1] if k + 1 < len(route) else None
            rest = top - plan.d(prev, p) - (plan.d(p, nxt) if nxt is not None else 0.0)
            skipped = rest + (plan.d(prev, nxt) if nxt is not None else 0.0)
            cands.append((skipped, 0, k, v, -1))
            new = rest + plan.row(prev)[0] + (plan.row(nxt)[0] if nxt is not None else 0.0)
            cands += [(float(new[q]), 1, k, v, int(q)) for q in np.flatnonzero(new < top - 1e-6)]
            for u in range(len(routes)):
                if u == v:
                    continue
                end = routes[u][-1] if routes[u] else plan.starts[u]
                other = np.maximum(lengths[u] + plan.row(end)[0], skipped)
                cands += [(float(other[q]), 2, k, u, int(q)) for q in np.flatnonzero(other < top - 1e-6)]
        cands = sorted(c for c in cands if c[0] < top - 1e-6)
        for _, kind, k, u, q in cands[:max_trials]:
            trial = list(route)
            if kind == 1:
                trial[k] = q
            else:
                del trial[k]
            changes = {v: (route, trial)}
            if kind == 2:
                changes[u] = (routes[u], routes[u] + [q])
            state = cov.trial(changes)
            if state[0] >= target:
                cov.accept(state)
                for r, (_, new_route) in changes.items():
                    routes[r] = new_route
                break
        else:
            break
    return routes


def _solve(plan: _Plan, places: list[int], search: OracleSearch) -> tuple[list[list[int]], bool]:
    """Min-max routes from the starts through ``places`` (compact node ids)."""
    nodes = list(plan.starts) + list(places)
    cost = np.array([plan.row(a)[0][nodes] for a in nodes])
    routes, hit = min_max_routes(cost, len(plan.starts), search)
    return [[int(nodes[p]) for p in r] for r in routes], hit


def _rollout(plan: _Plan, target: int) -> list[list[int]]:
    """A second construction, a greedy team walk on the known map: the robot with the shortest
    route so far heads for the node whose scan sees most unseen free cells per metre from its
    route's end (ties: lowest node id), counting the scans along the way, until ``target``."""
    n = len(plan.starts)
    routes: list[list[int]] = [[] for _ in range(n)]
    cov = _Coverage(plan, routes)
    sizes = np.array([len(c) for c in plan.vis])
    flat, ptr = plan.cells(range(len(plan.vis))), np.concatenate([[0], np.cumsum(sizes)])
    stuck: set[int] = set()
    while cov.count < target and len(stuck) < n:
        lengths = [plan.length(v, r) if v not in stuck else np.inf for v, r in enumerate(routes)]
        v = int(np.argmin(lengths))
        end = routes[v][-1] if routes[v] else plan.starts[v]
        csum = np.concatenate([[0], np.cumsum(cov.times[flat] == 0)])
        gain = csum[ptr[1:]] - csum[ptr[:-1]]
        d = plan.row(end)[0]
        score = np.where((gain > 0) & (d > 0), gain / np.maximum(d, 1e-9), -1.0)
        q = int(np.argmax(score))
        if score[q] <= 0:
            stuck.add(v)  # nothing left to see from here that a move would reach
            continue
        cov.accept(cov.trial({v: (routes[v], routes[v] + [q])}))
        routes[v].append(q)
    return routes


def _improve(plan: _Plan, routes: list[list[int]], target: int, search: OracleSearch) -> tuple[list[list[int]], bool]:
    """Rounds of ``_shorten`` then routing the remaining viewpoints again, while the longest route
    shrinks. Returns (routes, whether OR-tools' safety time limit was hit)."""
    hit = False
    for _ in range(search.rounds):
        best = plan.makespan(routes)
        routes = _shorten(plan, routes, target, search.max_moves, search.max_trials)
        places = sorted({p for r in routes for p in r} - set(plan.starts))
        again, h = _solve(plan, places, search)
        hit |= h
        if plan.makespan(again) < plan.makespan(routes) - 1e-9 and _Coverage(plan, again).count >= target:
            routes = again
        if plan.makespan(routes) >= best - 1e-9:
            break
    return routes, hit


def oracle_distance(gmap: GridMap, n_robots: int, seed: int, world: WorldConfig | None = None,
                    search: OracleSearch | None = None) -> OracleResult:
    """The oracle reference D for ``n_robots`` starting where an episode of ``seed`` puts them.

    An upper bound on the best achievable D of a planner that knows the map (see the module
    docstring). Two constructions, each improved the same way, and the shorter kept:
    a greedy viewpoint cover of ``world.threshold`` of the free space at the sensor range routed by
    a bounded min-max OR-tools search from the episode's start nodes; and a greedy team walk
    (``_rollout``). The improvement: rounds of a local search that shortens the longest route while
    the routes' scans (at every node they pass) still reach the threshold, each followed by routing
    the remaining viewpoints again. Where the threshold cannot be reached (free space no robot can
    see from the start's component), the plan covers what can be and ``reached_threshold`` is False.
    """
    t0 = time.perf_counter()
    world = world or WorldConfig()
    search = search or OracleSearch()
    w = World(gmap, n_robots, world, seeds_for(seed, n_robots).world)  # the episode's start nodes
    starts = [int(s) for s in w.nodes]
    sensed = TruthGraph(gmap, w.lattice, radius_m=world.sensor_range_m)  # scans at the sensor range
    component = sensed.component(starts[0]) & sensed.node_free
    n_cells = gmap.shape[0] * gmap.shape[1]
    reachable = np.zeros(n_cells, bool)
    for i in np.flatnonzero(component):
        reachable[sensed.vis_idx[sensed.vis_ptr[i]:sensed.vis_ptr[i + 1]]] = True
    threshold_cells = int(math.ceil(world.threshold * gmap.free_count - 1e-9))
    target = min(threshold_cells, int(reachable.sum()))
    ids, index, neigh, xy = compact_graph(sensed, component)
    vis = [sensed.vis_idx[sensed.vis_ptr[i]:sensed.vis_ptr[i + 1]] for i in ids]
    if any(index[s] < 0 for s in starts):  # a start outside the first robot's component: no plan covers it
        raise ValueError(f"oracle: start nodes {list(starts)} are not all in one connected component of the map")
    plan = _Plan(neigh, xy, vis, [int(index[s]) for s in starts], n_cells)
    routes: list[list[int]] = [[] for _ in range(n_robots)]
    hit = False
    if _Coverage(plan, routes).count < target:
        seen = np.zeros(n_cells, bool)
        for s in starts:
            seen[sensed.vis_idx[sensed.vis_ptr[s]:sensed.vis_ptr[s + 1]]] = True
        chosen, _ = greedy_cover(sensed.vis_ptr, sensed.vis_idx, np.flatnonzero(component), seen, target)
        covered, hit = _solve(plan, [int(index[c]) for c in chosen], search)
        best = None
        for start in (covered, _rollout(plan, target)):
            improved, h = _improve(plan, start, target, search)
            hit |= h
            if best is None or plan.makespan(improved) < plan.makespan(best) - 1e-9:
                best = improved
        routes = best
    seen_cells = _Coverage(plan, routes).count
    lengths = [plan.length(v, r) for v, r in enumerate(routes)]
    return OracleResult(
        d_oracle_m=round(max(lengths), 4),
        viewpoints=sum(len(r) for r in routes),
        covered_fraction=round(seen_cells / gmap.free_count, 6),
        reached_threshold=seen_cells >= threshold_cells,
        solve_time_s=round(time.perf_counter() - t0, 4),
        route_lengths_m=tuple(round(x, 4) for x in lengths),
        routes=tuple(tuple(int(ids[p]) for p in r) for r in routes),
        start_nodes=tuple(starts),
        hit_time_limit=hit,
    )
