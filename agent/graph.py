"""The informative graph a robot plans on: lattice nodes in its known free space, with utilities.

Built on the shared lattice builder in ``world.lattice`` (the ground-truth graph uses the same one
on the true map) and updated incrementally: a belief change inside a box can only alter edges whose
endpoints lie within one stencil reach of it, and utilities of nodes within the utility radius of
it, so only those rows are recomputed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numba as nb
import numpy as np

from agent.belief import BBox
from agent.frontier import frontier_mask, update_frontier
from world.geometry import segment_free, sight_unblocked  # used inside the compiled kernels
from world.lattice import N_STENCIL, Lattice, node_free_mask, pack_neighbours, reachable_from, update_edges

POS_SCALE_M = 40.0  # node positions are given relative to the robot, divided by this
UTILITY_SCALE = 30.0  # the original code divides utilities by 30
N_FEATURES = 5  # dx, dy, utility, guidepost, occupancy
K_ACTIONS = N_STENCIL + 1  # an action is a slot of the current node's neighbour list: stay + 24 stencil neighbours


def team_positions(features: list[np.ndarray]) -> np.ndarray | None:
    """Where the robots of one team step stand, (n, 2) in POS_SCALE_M units relative to the first,
    read back from their observations' features alone (so training data recorded before positions
    mattered still has them): each robot's occupancy feature marks the nodes its team mates were
    last heard at (``observe``), so, when every robot heard every team mate this step, its set of
    team positions relative to itself, with itself at 0, is the team's set shifted by its own
    position; a finite set equals its shift only at one offset, hence that offset is unique. None
    when no offset fits (observations not of one team at one step, or robots holding different,
    stale views of where team mates are: messages lost)."""
    def team_set(f: np.ndarray) -> set[tuple[int, int]]:
        mates = np.rint(f[f[:, 4] == 1, :2] * (POS_SCALE_M * 10)).astype(np.int64)  # 0.1 m grid
        return {(int(a), int(b)) for a, b in mates} | {(0, 0)}

    sets = [team_set(f) for f in features]
    out = np.zeros((len(features), 2), np.float32)
    for i in range(1, len(features)):
        hits = [c for c in sets[0] if {(a - c[0], b - c[1]) for a, b in sets[0]} == sets[i]]
        if len(hits) != 1:
            return None
        out[i] = hits[0]
    return out / np.float32(POS_SCALE_M * 10)


@nb.njit(cache=True, nogil=True)
def _mark_seen_kernel(belief, frontier, seen, r0, c0, radius) -> int:
    """Mark the cells a team mate standing at cell (r0, c0) would have seen within ``radius``
    cells, as far as this robot's belief can tell (known walls block, unknown cells do not).
    Returns how many of them were frontier cells not marked before (0: no utility changes)."""
    h, w = belief.shape
    rad = int(radius)
    r2max = radius * radius
    newly = 0
    for r in range(max(r0 - rad, 0), min(r0 + rad + 1, h)):
        dr = r - r0
        for c in range(max(c0 - rad, 0), min(c0 + rad + 1, w)):
            dc = c - c0
            if not seen[r, c] and dr * dr + dc * dc <= r2max and sight_unblocked(belief, r0, c0, r, c):
                seen[r, c] = True
                if frontier[r, c]:
                    newly += 1
    return newly


@nb.njit(cache=True, nogil=True)
def _utility_kernel(belief, frontier, node_cells, node_free, nodes, radius, out, seen, out_raw, out_any):
    h, w = belief.shape
    rad = int(radius)
    r2max = radius * radius
    for t in range(nodes.shape[0]):
        i = nodes[t]
        if not node_free[i]:
            out[i] = 0
            out_raw[i] = 0
            out_any[i] = 0
            continue
        r0, c0 = node_cells[i, 0], node_cells[i, 1]
        count = 0
        raw = 0
        for r in range(max(r0 - rad, 0), min(r0 + rad + 1, h)):
            dr = r - r0
            for c in range(max(c0 - rad, 0), min(c0 + rad + 1, w)):
                if frontier[r, c]:
                    dc = c - c0
                    if dr * dr + dc * dc <= r2max and segment_free(belief, r0, c0, r, c):
                        raw += 1
                        if not seen[r, c]:
                            count += 1
        out[i] = count if count > 1 else 0  # tiny utilities (<= 1) count as 0
        out_raw[i] = raw if raw > 1 else 0
        out_any[i] = raw  # every frontier cell, a single one too: the last resort (``observe``)


@dataclass(frozen=True)
class GraphStructure:
    """The expensive part of an observation: the connected component around the robot's node,
    its neighbour table and shortest paths from the node. It depends only on the graph (the
    belief) and the node, so it is reused until either changes (e.g. by robots that hold)."""

    ids: np.ndarray  # (n_real,) lattice ids of the component
    index: np.ndarray  # (n_lattice,) lattice id -> compact index, -1 outside
    neighbours: np.ndarray  # (n_real, K) compact, self first, -1 padded
    current: int
    xy: np.ndarray  # (n_real, 2) metres
    dist_m: np.ndarray  # (n_real,) from the current node
    pred: np.ndarray  # (n_real,)


@nb.njit(cache=True, nogil=True)
def _dijkstra(neigh, xy, source):
    """Single-source shortest paths over a compact neighbour table (self first, -1 padded), edge
    length = Euclidean distance; a binary heap with lazy deletion. Ties keep the first-found
    predecessor (neighbour order = nearest first), so results are deterministic."""
    n, k = neigh.shape
    dist = np.full(n, np.inf)
    pred = np.full(n, -9999, np.int64)
    done = np.zeros(n, np.bool_)
    cap = n * k + 1
    hd = np.empty(cap)
    hn = np.empty(cap, np.int64)
    size = 0
    dist[source] = 0.0
    hd[0], hn[0] = 0.0, source
    size = 1
    while size > 0:
        d, u = hd[0], hn[0]
        size -= 1
        if size > 0:  # move the last item to the root and sift it down
            ld, ln = hd[size], hn[size]
            i = 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and hd[c + 1] < hd[c]:
                    c += 1
                if hd[c] < ld:
                    hd[i], hn[i] = hd[c], hn[c]
                    i = c
                else:
                    break
            hd[i], hn[i] = ld, ln
        if done[u]:
            continue
        done[u] = True
        for j in range(1, k):
            v = neigh[u, j]
            if v < 0:
                continue
            dx = xy[v, 0] - xy[u, 0]
            dy = xy[v, 1] - xy[u, 1]
            nd = d + np.sqrt(dx * dx + dy * dy)
            if nd < dist[v]:
                dist[v] = nd
                pred[v] = u
                i = size  # push, sift up
                size += 1
                while i > 0:
                    p = (i - 1) // 2
                    if hd[p] > nd:
                        hd[i], hn[i] = hd[p], hn[p]
                        i = p
                    else:
                        break
                hd[i], hn[i] = nd, v
    return dist, pred


def shortest_paths(neigh: np.ndarray, xy: np.ndarray, sources) -> tuple[np.ndarray, np.ndarray]:
    """The one shortest-path helper (metres over graph edges), used by the observation, the mTSP
    planner and the expert: (dist, pred), each (len(sources), n) for a list of sources."""
    srcs = np.atleast_1d(np.asarray(sources, np.int64))
    out = [_dijkstra(neigh, xy, int(s)) for s in srcs]
    return np.stack([d for d, _ in out]), np.stack([p for _, p in out])


@dataclass
class Observation:
    """Robot i's view of its graph at one step, in compact node indices (0..n-1).

    ``neighbours[j]`` lists node j's graph neighbours (itself first: staying is an action),
    padded with -1; ``node_ids`` maps compact indices back to lattice node ids (-1 for the
    temporary nodes inserted for other robots outside the graph).
    """

    robot: int
    step: int
    node_ids: np.ndarray  # (n,) int
    xy: np.ndarray  # (n, 2) metres
    features: np.ndarray  # (n, 5) float32
    neighbours: np.ndarray  # (n, K) int, -1 padded
    current: int
    utility: np.ndarray  # (n,) raw counts
    dist_m: np.ndarray  # (n,) shortest path length from the current node (inf when unreachable)
    pred: np.ndarray  # (n,) predecessor on that path (-9999 at the source / unreachable)
    structure: GraphStructure | None = None

    @property
    def n_nodes(self) -> int:
        return len(self.node_ids)

    @property
    def n_real(self) -> int:
        return int((self.node_ids >= 0).sum())

    def action_nodes(self) -> np.ndarray:
        """Compact indices of the nodes the robot may move to this step (current node first)."""
        row = self.neighbours[self.current]
        return row[row >= 0]

    def distances_from(self, sources) -> np.ndarray:
        """Graph distances (m) from each compact source node to every real node: (len(sources), n_real)."""
        n_real = self.n_real
        return shortest_paths(self.neighbours[:n_real], self.xy[:n_real], sources)[0]

    def path_to(self, j: int) -> list[int]:
        """Compact node path current -> j (empty when unreachable)."""
        if not np.isfinite(self.dist_m[j]):
            return []
        path = [int(j)]
        while path[-1] != self.current:
            path.append(int(self.pred[path[-1]]))
        return path[::-1]

    def first_step_towards(self, j: int) -> int:
        """Lattice node id of the next waypoint towards compact node j: the farthest node of the
        shortest path that is a direct neighbour (one edge covers up to 2 lattice spacings)."""
        path = self.path_to(j)
        if len(path) < 2:
            return int(self.node_ids[self.current])
        near = set(self.action_nodes().tolist())
        nxt = next(p for p in reversed(path) if p in near)
        return int(self.node_ids[nxt])


class InformativeGraph:
    """Per-robot graph state, kept in lattice index space and compacted on demand."""

    def __init__(self, lattice: Lattice, utility_radius_m: float):
        self.lattice = lattice
        self.node_cells = lattice.node_cells()
        self.node_xy = lattice.node_xy()
        self.neighbours = lattice.neighbour_table()
        n = lattice.n_nodes
        self.node_free = np.zeros(n, bool)
        self.edges = np.zeros(self.neighbours.shape, bool)
        self.utility = np.zeros(n, np.int64)  # frontier cells no team mate has presumably seen
        self.utility_raw = self.utility  # all frontier cells (a separate array once team mates are heard)
        self.utility_any = np.zeros(n, np.int64)  # all frontier cells, a single one counted too
        self.frontier = np.zeros(lattice.shape, bool)
        self.team_seen = np.zeros(lattice.shape, bool)  # cells a team mate presumably saw (``presume_seen``)
        self.presumes = False  # True once ``presume_seen`` ran: ``utility`` then leaves team_seen out
        self.radius_cells = utility_radius_m / lattice.cell_size
        # an edge spans at most this many cells per axis: two squares' lattice offset plus a node's place in
        # its square (the map's last row and column of squares are up to half a square larger)
        self._reach = 3 * lattice.spacing_cells + lattice.spacing_cells // 2 + 1
        self.version = 0  # bumped on every change, so cached structures know they are stale
        self._structure: GraphStructure | None = None
        self._structure_key: tuple[int, int] | None = None

    @classmethod
    def from_arrays(cls, lattice: Lattice, node_free: np.ndarray, edges: np.ndarray, utility: np.ndarray,
                    utility_radius_m: float) -> "InformativeGraph":
        """A graph over given node/edge/utility arrays (e.g. the ground-truth graph), so the critic's
        observation is built by the very same code as the robots'."""
        g = cls(lattice, utility_radius_m)
        g.node_free, g.edges, g.utility, g.utility_raw, g.utility_any = node_free, edges, utility, utility, utility
        return g

    # ---------------------------------------------------------------- updates
    def _nodes_near(self, bbox: BBox, margin: float) -> np.ndarray:
        r0, c0, r1, c1 = bbox
        m = int(np.ceil(margin))
        cells = self.node_cells
        sel = (cells[:, 0] >= r0 - m) & (cells[:, 0] < r1 + m) & (cells[:, 1] >= c0 - m) & (cells[:, 1] < c1 + m)
        return np.flatnonzero(sel)

    def update(self, belief: np.ndarray, bbox: BBox | None, timings: dict | None = None) -> None:
        """Bring frontiers, nodes, edges and utilities up to date after the belief changed in bbox.

        ``timings``, when given, receives the seconds spent on the frontier and on the rest.
        """
        if bbox is None:
            return
        self.version += 1
        t0 = time.perf_counter()
        update_frontier(self.frontier, belief, bbox)
        t1 = time.perf_counter()
        near_edges = self._nodes_near(bbox, self._reach)
        self.node_free[near_edges] = node_free_mask(belief, self.node_cells[near_edges])
        update_edges(belief, self.node_cells, self.node_free, self.neighbours, self.edges, near_edges)
        near_util = self._nodes_near(bbox, self.radius_cells + 1)
        self._utilities(belief, near_util)
        if timings is not None:
            timings["frontier"] = t1 - t0
            timings["graph"] = time.perf_counter() - t1

    def rebuild(self, belief: np.ndarray) -> None:
        """Full recomputation (reference for the incremental path, and after a map merge)."""
        self.version += 1
        self.frontier = frontier_mask(belief)
        self.node_free = node_free_mask(belief, self.node_cells)
        update_edges(belief, self.node_cells, self.node_free, self.neighbours, self.edges)
        self._utilities(belief, np.arange(self.lattice.n_nodes, dtype=np.int64))

    def _utilities(self, belief: np.ndarray, nodes: np.ndarray) -> None:
        _utility_kernel(belief, self.frontier, self.node_cells, self.node_free, nodes, self.radius_cells,
                        self.utility, self.team_seen, self.utility_raw, self.utility_any)

    def presume_seen(self, belief: np.ndarray, nodes) -> None:
        """Team mates stood on these lattice ``nodes``: the cells they would have seen from there
        (within the utility radius, through whatever this belief did not know to be a wall when
        they were heard; a mark is not taken back when a wall turns up later) stop counting
        towards utility. Robots that do not share maps still hear where their team mates
        are; without this, every frontier a team mate has already explored keeps pulling this robot
        there (seen on held-out maps: teams of 4 wandering 10-36 steps through each other's
        explored rooms while the team's coverage stood still). A guess can be wrong (a wall this
        robot has not seen), so ``observe`` falls back to every frontier cell when no presumably
        unseen one is left in its component."""
        if not self.presumes:
            self.utility_raw = self.utility.copy()  # equal so far: nothing was presumed seen
            self.presumes = True
        rad = int(np.ceil(self.radius_cells))
        boxes = []
        for node in nodes:
            r0, c0 = (int(v) for v in self.node_cells[node])
            if _mark_seen_kernel(belief, self.frontier, self.team_seen, r0, c0, self.radius_cells):
                boxes.append((r0 - rad, c0 - rad, r0 + rad + 1, c0 + rad + 1))
        if boxes:  # utilities change only within the utility radius of newly marked frontier cells
            near = np.unique(np.concatenate([self._nodes_near(b, self.radius_cells + 1) for b in boxes]))
            self._utilities(belief, near)

    # ---------------------------------------------------------------- observation
    def structure(self, current_node: int) -> GraphStructure:
        """Component, neighbour table and shortest paths around ``current_node`` (cached until the
        graph changes or the node does)."""
        key = (self.version, int(current_node))
        if self._structure is not None and self._structure_key == key:
            return self._structure
        comp = reachable_from(current_node, self.edges, self.neighbours)
        comp[current_node] = True
        ids = np.flatnonzero(comp)
        index = np.full(self.lattice.n_nodes, -1, np.int64)
        index[ids] = np.arange(len(ids))
        n_real = len(ids)
        # neighbour lists: self first, then graph neighbours nearest first (the stencil's order)
        neigh = pack_neighbours(ids, index, self.edges, self.neighbours, self.node_cells)
        cur = int(index[current_node])
        xy = np.ascontiguousarray(self.node_xy[ids])
        dist, pred = _dijkstra(neigh, xy, cur)
        self._structure = GraphStructure(ids, index, neigh, cur, xy, dist, pred)
        self._structure_key = key
        return self._structure

    def observe(self, robot: int, step: int, current_node: int, other_nodes: dict[int, int] | None = None,
                guidepost_targets: int = 2, visited: np.ndarray | None = None,
                stood_on: np.ndarray | None = None) -> Observation:
        """Compact observation around ``current_node``; ``other_nodes`` maps robot -> lattice node.

        ``visited`` (lattice-sized bool) marks nodes some robot has stood on: their utility reads 0.
        Everything observable from a node was sensed when a robot stood there, so frontier cells
        still counted there cannot be cleared from it (shadow cells at doorways); left in, they
        would pull every planner back to nodes already visited. The graph part comes from
        ``structure`` (cached); the team mates, visited nodes, guidepost and features are a cheap
        overlay on it.

        When nothing else is left, a node that shows a single frontier cell counts (the paper's
        rule reads it as 0).

        ``stood_on`` (lattice-sized bool, robots that do not share maps): the nodes this robot
        itself sensed from. When nothing is left with team mates' nodes read as 0, utilities come
        back at their nodes: what a team mate saw there is not in this robot's belief, and the only
        way to learn what lies beyond is to go (without it, a robot whose start room team mates had
        left stayed there for the rest of the episode: seen in 3 of 4 robots on generated offices).
        """
        other_nodes = other_nodes or {}
        st = self.structure(current_node)
        ids, index, cur = st.ids, st.index, st.current
        extra = list(dict.fromkeys(n for r, n in sorted(other_nodes.items()) if r != robot and index[n] < 0))
        n_real = len(ids)
        n = n_real + len(extra)
        if extra:
            neigh = np.full((n, N_STENCIL + 1), -1, np.int64)
            neigh[:n_real] = st.neighbours
            neigh[n_real:, 0] = np.arange(n_real, n)
            all_ids = np.concatenate([ids, np.array(extra, np.int64)])
        else:
            neigh, all_ids = st.neighbours, ids
        xy = self.node_xy[all_ids]
        util = np.zeros(n, self.utility.dtype)
        # the frontiers no team mate presumably saw; when only presumed-seen ones are left, all of them
        passes = [(self.utility, visited)] + ([(self.utility_raw, visited)] if self.presumes else [])
        # then the tiny utilities the paper's rule reads as 0: a door seen edge-on from every node
        # the robot knows shows one frontier cell, and the node that shows it may be the only way
        # on (seen on generated offices: a team ending with 17 % of the building never entered)
        passes.append((self.utility_any, visited))
        if stood_on is not None:  # last, what its own belief still shows where team mates stood
            passes.append((self.utility_any, stood_on))
        for source, zeroed in passes:
            util[:n_real] = source[ids]
            if zeroed is not None:
                util[:n_real][zeroed[ids]] = 0
            if util.any():
                break
        dist = np.concatenate([st.dist_m, np.full(len(extra), np.inf)]) if extra else st.dist_m
        pred = np.concatenate([st.pred, np.full(len(extra), -9999)]) if extra else st.pred
        guide = self._guidepost(dist, pred, util, cur, guidepost_targets)
        occ = np.zeros(n, np.float32)
        occ[cur] = -1.0
        for r, node in other_nodes.items():
            if r != robot and index[node] >= 0:
                occ[index[node]] = 1.0
        occ[n_real:] = 1.0
        rel = (xy - xy[cur]) / POS_SCALE_M
        feats = np.column_stack([rel, util / UTILITY_SCALE, guide, occ]).astype(np.float32)
        node_ids = np.concatenate([ids, np.full(len(extra), -1, np.int64)]) if extra else ids
        return Observation(robot, step, node_ids, xy, feats, neigh, cur, util, dist, pred, st)

    @staticmethod
    def _guidepost(dist: np.ndarray, pred: np.ndarray, util: np.ndarray, cur: int, k: int) -> np.ndarray:
        """1 on the nodes of the shortest paths to the key utility nodes: the nearest one, and the
        best utility-per-metre ones (up to ``k`` targets in all)."""
        guide = np.zeros(len(util), np.float32)
        cand = np.flatnonzero((util > 0) & np.isfinite(dist))
        if len(cand) == 0:
            return guide
        nearest = cand[np.argmin(dist[cand])]
        score = util[cand] / (dist[cand] + 4.0)
        best = cand[np.argsort(-score, kind="stable")]
        targets = [int(nearest)] + [int(b) for b in best if b != nearest][: max(0, k - 1)]
        for t in targets:
            j = t
            while j != cur and j >= 0:
                guide[j] = 1.0
                j = int(pred[j])
            guide[cur] = 1.0
        return guide
