"""Where the waypoints stand: the paper's lattice points where free, more nodes where a building needs them.

The paper puts a node on every 4 m lattice point that happens to be free. In a building that misses
a 1-2 m corridor the lattice does not hit and a 0.8 m door no segment between two lattice points
passes through, so a team never leaves its start room. Here every lattice square (the ``spacing``
x ``spacing`` cells of a lattice point) has up to two node slots, filled by a breadth-first search
from the start:

1. **Join.** A node joins when a joined node of its 24-square stencil sees it and the straight way
   to it with the world's own sensor (rays, range; so the segment is collision-free), and it sees
   that node and the way back: an edge the team can find from either end, not only one that exists
   (a door seen at a grazing angle from far away shows a streak of floor, not the line to a node
   behind it; and the rays from the two ends of a segment past a door jamb cross different cells,
   so a robot that came in through a door seen from the corridor side may not see it from inside:
   on generated office 42 one robot stayed in such a room for 125 of 128 steps). First nodes start
   on their lattice points, so on the paper's maps (5 m blocks) the search joins the paper's graph
   and adds nothing.
2. **Place where it stalls.** When no more nodes join, every square near the joined graph that
   still has free cells no joined node in or around it (the 3 x 3 squares) sees gets a node: its
   first slot if that one has not joined, else its second (a corridor beside a room in one square).
   The node stands on the square's free cell that sees the most of those unseen cells, then the
   one clearest of walls (capped at ``cap_m``), then the one nearest the lattice point, among the
   cells that see a joined node of the stencil and are seen by it, with the way, as in 1. The
   search then goes on from the new node.

Nodes that joined never move. The placement is a property of the map, computed once by the world
from the true map (like the lattice's size) and handed to every robot with its first scan. A robot
uses a node only once its own scans show the node's cell free, and an edge only where it knows the
segment free, so where a node stands tells it nothing it could plan with before seeing it. A
robot with its SLAM map alone (no world: a real team) computes the same placement on its map as
it grows (``GrowingPlacement``, with nodes at frontiers besides; there a node moves only when the
map takes its cell back). Node ids, the 24-slot stencil (slots nearest first) and the features
are the paper's, so the learned policy reads the observation it was trained on.
"""

from __future__ import annotations

import cv2
import numba as nb
import numpy as np

from world.geometry import ray_table, segment_free, visible_cells_from
from world.lattice import Lattice

CLEARANCE_CAP_M = 0.8
FRONTIER_NEAR_M = 0.8  # a frontier cell no joined node stands this near gets one (a map that grows)
FRONTIER_REACH_M = 2.0  # ... on a free cell at most this far from the frontier (nearest first)
FRONTIER_TRIES = 32  # cells of a square tried for a frontier node, nearest the frontier first


@nb.njit(cache=True, nogil=True)
def _better(clear: float, d2: int, best_clear: float, best_d2: int) -> bool:
    return clear > best_clear or (clear == best_clear and d2 < best_d2)


@nb.njit(cache=True, nogil=True)
def _block_bounds(b: int, n_rows: int, n_cols: int, s: int, h: int, w: int):
    bi, bj = b // n_cols, b % n_cols
    r0, c0 = bi * s, bj * s
    r1 = h if bi == n_rows - 1 else min(h, r0 + s)
    c1 = w if bj == n_cols - 1 else min(w, c0 + s)
    return r0, r1, c0, c1


@nb.njit(cache=True, nogil=True)
def _served(grid, r, c, v, cells, neighbours, joined, nsq) -> bool:
    """Is cell (r, c) of square v in line of sight of a joined node of v or of the 8 squares around it?
    (Nearer than the 24-square stencil a candidate may link to, so a corridor seen only from two
    squares away still gets a node of its own, and the chain of nodes along it goes on.)"""
    for slot in range(2):
        j = v + slot * nsq
        if j < joined.shape[0] and joined[j] and segment_free(grid, r, c, cells[j, 0], cells[j, 1]):
            return True
    for k in range(8):  # the stencil's first 8 entries: the squares at offsets (-1..1, -1..1)
        for slot in range(2):
            j = neighbours[v, k]
            if j < 0:
                continue
            j += slot * nsq
            if j < joined.shape[0] and joined[j] and segment_free(grid, r, c, cells[j, 0], cells[j, 1]):
                return True
    return False


@nb.njit(cache=True, nogil=True)
def _sees(occupied, ar, ac, br, bc, offsets, lengths, stamp, buf, seen) -> bool:
    """Does a robot standing on cell (ar, ac) see cell (br, bc) and every cell of the segment to it
    with the world's sensor? Not symmetric: the rays from each end cross different cells beside a
    door jamb. ``seen`` is an all-ones int8 grid and ``stamp`` all -1 (any other tag marks a cell
    cast), both left as found."""
    flat = seen.reshape(-1)
    n = visible_cells_from(occupied, ar, ac, offsets, lengths, stamp, 0, buf)
    for t in range(n):
        flat[buf[t]] = 0
    ok = seen[br, bc] == 0 and segment_free(seen, ar, ac, br, bc)
    for t in range(n):
        flat[buf[t]] = 1
        stamp[buf[t]] = -1
    return ok


@nb.njit(cache=True, nogil=True)
def _observable(occupied, r0, r1, c0, c1, v, cells, neighbours, joined, offsets, lengths, stamp, buf, seen, ok):
    """ok[r - r0, c - c0] = a robot standing on some joined node near square v sees cell (r, c)
    and every cell of the segment to it with the world's own sensor (rays, range): an edge the
    team can find, not only one that exists (a door seen at a grazing angle from far away shows a
    streak of floor, not the straight line to a node behind it). ``seen`` is an all-ones int8 grid
    of the map's shape: the cells a node sees are set to 0 (free, to ``segment_free``) while its
    segments are tested, then back to 1."""
    h, w = occupied.shape
    ok[:, :] = False
    flat = seen.reshape(-1)
    for k in range(-1, neighbours.shape[1]):
        j = v if k < 0 else neighbours[v, k]
        if j < 0 or not joined[j]:
            continue
        n = visible_cells_from(occupied, cells[j, 0], cells[j, 1], offsets, lengths, stamp, j, buf)
        for t in range(n):
            flat[buf[t]] = 0
        for r in range(r0, r1):
            for c in range(c0, c1):
                if not ok[r - r0, c - c0] and seen[r, c] == 0 and segment_free(seen, cells[j, 0], cells[j, 1], r, c):
                    ok[r - r0, c - c0] = True
        for t in range(n):
            flat[buf[t]] = 1
            stamp[buf[t]] = -1  # unmarked again: the next call (maybe for this node, same tag) starts clean


@nb.njit(cache=True, nogil=True)
def _place_square(grid, free, clear, v, points, n_rows, n_cols, s, cap, neighbours, cells, joined,
                  offsets, lengths, stamp, buf, seen):
    """Best cell of square v for a new node: it must see a joined node; it should see as many of the
    square's unserved free cells (seen from no joined node near it) as it can, then stand clear of
    walls, then near the lattice point. (-1, -1) when no cell is unserved or none sees a joined node."""
    h, w = free.shape
    r0, r1, c0, c1 = _block_bounds(v, n_rows, n_cols, s, h, w)
    nu = 0
    ur = np.empty((r1 - r0) * (c1 - c0), np.int64)
    uc = np.empty_like(ur)
    for r in range(r0, r1):
        for c in range(c0, c1):
            if free[r, c] and not _served(grid, r, c, v, cells, neighbours, joined, n_rows * n_cols):
                ur[nu], uc[nu] = r, c
                nu += 1
    if nu == 0:
        return -1, -1
    lr, lc = points[v, 0], points[v, 1]
    ok = np.zeros((r1 - r0, c1 - c0), np.bool_)
    _observable(grid != 0, r0, r1, c0, c1, v, cells, neighbours, joined, offsets, lengths, stamp, buf, seen, ok)
    occ = grid != 0
    # each observable cell's score, once: unserved cells it sees, then clearance, then nearness
    n_seen = np.zeros((r1 - r0, c1 - c0), np.int64)
    cl = np.zeros((r1 - r0, c1 - c0))
    d2 = np.zeros((r1 - r0, c1 - c0), np.int64)
    for r in range(r0, r1):
        for c in range(c0, c1):
            if free[r, c] and ok[r - r0, c - c0]:
                for t in range(nu):
                    if segment_free(grid, r, c, ur[t], uc[t]):
                        n_seen[r - r0, c - c0] += 1
                cl[r - r0, c - c0] = min(clear[r, c], cap)
                d2[r - r0, c - c0] = (r - lr) * (r - lr) + (c - lc) * (c - lc)
    while True:  # the best cell that also sees a joined node back (a robot finds the edge from either end)
        best_n, best_c, best_d2, br, bc = 0, -1.0, 1 << 30, -1, -1
        for r in range(r0, r1):
            for c in range(c0, c1):
                if not free[r, c] or not ok[r - r0, c - c0]:
                    continue
                n, clr, dd = n_seen[r - r0, c - c0], cl[r - r0, c - c0], d2[r - r0, c - c0]
                if n > best_n or (n == best_n and n > 0 and _better(clr, dd, best_c, best_d2)):
                    best_n, best_c, best_d2, br, bc = n, clr, dd, r, c
        if br < 0:
            return -1, -1
        for k in range(-1, neighbours.shape[1]):  # v itself, then its stencil (both slots, as the table lists them)
            j = v if k < 0 else neighbours[v, k]
            if j >= 0 and joined[j] and \
                    _sees(occ, cells[j, 0], cells[j, 1], br, bc, offsets, lengths, stamp, buf, seen) and \
                    _sees(occ, br, bc, cells[j, 0], cells[j, 1], offsets, lengths, stamp, buf, seen):
                return br, bc
        ok[br - r0, bc - c0] = False


@nb.njit(cache=True, nogil=True)
def _connect(grid, free, clear, points, n_rows, n_cols, s, cap, neighbours, joined, cells, offsets, lengths):
    """Breadth-first join from the ``joined`` nodes (the start's; or those placed on a smaller map
    before, ``GrowingPlacement``); new nodes where the search stalls (module docstring). ``cells``
    (2 n_squares, 2): unjoined first nodes on their lattice points, unjoined second nodes absent (-1).
    ``joined`` and ``cells`` are updated in place."""
    h, w = free.shape
    nsq = n_rows * n_cols
    n = cells.shape[0]
    has = np.zeros(nsq, np.bool_)  # the square holds free space
    for b in range(nsq):
        r0, r1, c0, c1 = _block_bounds(b, n_rows, n_cols, s, h, w)
        for r in range(r0, r1):
            for c in range(c0, c1):
                if free[r, c]:
                    has[b] = True
    dirty = np.ones(nsq, np.bool_)  # squares whose neighbourhood gained a joined node since last looked at
    stamp = np.full(h * w, -1, np.int64)
    buf = np.empty(h * w, np.int64)
    seen = np.ones((h, w), np.int8)
    flat_seen = seen.reshape(-1)
    occ = grid != 0
    queue = np.empty(n, np.int64)
    candidates = np.empty(neighbours.shape[1], np.int64)
    head, tail = 0, 0
    for j in range(n):
        if joined[j]:
            queue[tail] = j
            tail += 1
    while True:
        while head < tail:
            u = queue[head]
            head += 1
            # what a robot on u sees (the sensor's rays): u's edges must be ones the team can find
            nvis = visible_cells_from(occ, cells[u, 0], cells[u, 1], offsets, lengths, stamp, u, buf)
            for t in range(nvis):
                flat_seen[buf[t]] = 0
            ahead = 0  # the stencil's nodes u sees, and the way to them
            for k in range(neighbours.shape[1]):
                v = neighbours[u, k]
                if v >= 0 and not joined[v] and cells[v, 0] >= 0 and seen[cells[v, 0], cells[v, 1]] == 0 and \
                        segment_free(seen, cells[u, 0], cells[u, 1], cells[v, 0], cells[v, 1]):
                    candidates[ahead] = v
                    ahead += 1
            for t in range(nvis):
                flat_seen[buf[t]] = 1
                stamp[buf[t]] = -1
            for t in range(ahead):  # ... that see u back: a robot finds the edge from either end
                v = candidates[t]
                if _sees(occ, cells[v, 0], cells[v, 1], cells[u, 0], cells[u, 1], offsets, lengths, stamp, buf, seen):
                    joined[v] = True
                    queue[tail] = v
                    tail += 1
            sq = u % nsq
            dirty[sq] = True
            for k in range(24):
                j = neighbours[sq, k]
                if j >= 0:
                    dirty[j % nsq] = True
        moved = False
        for v in range(nsq):
            if not has[v] or not dirty[v] or (joined[v] and joined[v + nsq]):
                continue
            dirty[v] = False
            near = joined[v]
            for k in range(neighbours.shape[1]):
                j = neighbours[v, k]
                if j >= 0 and joined[j]:
                    near = True
                    break
            if not near:
                continue
            br, bc = _place_square(grid, free, clear, v, points, n_rows, n_cols, s, cap, neighbours, cells, joined,
                                   offsets, lengths, stamp, buf, seen)
            if br >= 0:
                node = v if not joined[v] else v + nsq  # the square's first node, else its second
                cells[node, 0], cells[node, 1] = br, bc
                joined[node] = True
                queue[tail] = node
                tail += 1
                moved = True
        if not moved:
            return


def clearance(free: np.ndarray) -> np.ndarray:
    """Euclidean distance (cells) from each free cell to the nearest cell that is not free."""
    padded = np.pad(free.astype(np.uint8), 1)  # beyond the map counts as wall
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1].astype(np.float64)


def place_nodes(occupied: np.ndarray, start_cell: tuple[int, int], lattice: Lattice, sensor_range_m: float = 20.0,
                cap_m: float = CLEARANCE_CAP_M) -> np.ndarray:
    """(2 n_squares, 2) int32 cells of the lattice's nodes on a map (``occupied``: True = wall or
    unknown), two slots a square (row -1: no such node), connected from ``start_cell`` (free); one
    slot a square where no square needed a second."""
    sr, sc = (int(v) for v in start_cell)
    if occupied[sr, sc]:
        raise ValueError(f"start cell {start_cell} is not free")
    placement = GrowingPlacement(lattice.shape, lattice.cell_size, lattice.spacing_m, sensor_range_m, cap_m)
    placement.grow(occupied, (sr, sc))
    cells = placement.cells
    nsq = len(cells) // 2
    if (cells[nsq:, 0] < 0).all():
        cells = cells[:nsq]  # no square needed a second node: the paper's one node a square
    cells = cells.copy()
    cells.flags.writeable = False
    return cells


class GrowingPlacement:
    """The same placement on a map that grows: a robot's own SLAM map, where no world knows the true
    map (`ros2 explore` on a real team). Each ``grow`` joins what the map now shows from the nodes
    joined before, which stay where they stand (a node a robot stood on or is heading for must not
    move), so a corridor or a room behind a door gets its nodes once the robot's scans show it free
    and seen from a node. Unknown cells count as walls: a node stands only on known free space, and
    an edge only where the map shows the way. Always two slots a square, so node ids and the
    neighbour table keep their shape from one map to the next."""

    def __init__(self, shape: tuple[int, int], cell_size: float, spacing_m: float, sensor_range_m: float = 20.0,
                 cap_m: float = CLEARANCE_CAP_M):
        self.plain = Lattice(tuple(shape), cell_size, spacing_m)
        nsq = self.plain.n_squares
        self.points = np.ascontiguousarray(self.plain.points())
        self.cells = np.concatenate([self.points, np.full((nsq, 2), -1, np.int32)], 0)
        self.joined = np.zeros(2 * nsq, np.bool_)
        self.cap_cells = cap_m / cell_size
        # the same for every map: two slots a square's neighbour table, and the sensor's rays
        self.neighbours = np.ascontiguousarray(Lattice.placed(shape, cell_size, spacing_m, self.cells).neighbour_table())
        self.rays = ray_table(sensor_range_m / cell_size)

    def lattice(self) -> Lattice:
        """The joined nodes (the rest do not exist yet: a lattice point no joined node has seen may
        still be placed elsewhere in its square, and a robot must not stand on or name it before)."""
        return Lattice.placed(self.plain.shape, self.plain.cell_size, self.plain.spacing_m, self._joined_cells())

    def _joined_cells(self) -> np.ndarray:
        return np.where(self.joined[:, None], self.cells, -1)

    def grow(self, occupied: np.ndarray, start_cell: tuple[int, int], unknown: np.ndarray | None = None) -> bool:
        """Join and place on ``occupied`` (True: wall or unknown); ``start_cell``: where the robot stands
        (the nearest free cell to it), the first node's place while none has joined; ``unknown``
        (True: never seen), for frontier nodes (``_frontier_nodes``). Returns whether ``lattice()``
        changed: a node joined (on its lattice point too), was placed, or went."""
        free = np.ascontiguousarray(~occupied)
        grid = np.ascontiguousarray(occupied.astype(np.int8))
        before = self._joined_cells()
        nsq = self.plain.n_squares
        gone = self.joined & ~free[self.cells[:, 0].clip(0), self.cells[:, 1].clip(0)]
        if gone.any():  # a SLAM map can take back a free cell: that node is placed again
            self.joined[gone] = False
            idx = np.flatnonzero(gone)
            self.cells[idx] = np.where((idx < nsq)[:, None], self.points[idx % nsq], -1)
        if not self.joined.any():
            open_cells = np.argwhere(free)
            if len(open_cells) == 0:
                return not np.array_equal(self._joined_cells(), before)
            # where the robot stands; a SLAM map may not show that cell free yet: the nearest that is
            sr, sc = (int(v) for v in open_cells[np.argmin(((open_cells - np.asarray(start_cell)) ** 2).sum(1))])
            start = self.plain.square_at((sr, sc))
            lr, lc = (int(v) for v in self.cells[start])
            if not (free[lr, lc] and segment_free(grid, lr, lc, sr, sc)):
                self.cells[start] = (sr, sc)
            self.joined[start] = True
        clear = clearance(free)
        self._join(grid, free, clear)
        while unknown is not None and self._frontier_nodes(grid, free, unknown):
            self._join(grid, free, clear)
        return not np.array_equal(self._joined_cells(), before)

    def _join(self, grid: np.ndarray, free: np.ndarray, clear: np.ndarray) -> None:
        """``_connect`` from the joined nodes: ``cells`` and ``joined`` are updated in place."""
        p = self.plain
        _connect(grid, free, clear, self.points, p.n_rows, p.n_cols, p.spacing_cells, self.cap_cells,
                 self.neighbours, self.joined, self.cells, *self.rays)

    def _frontier_nodes(self, grid: np.ndarray, free: np.ndarray, unknown: np.ndarray) -> bool:
        """Nodes at frontiers no joined node stands near. On a map that grows, every known cell was seen
        from somewhere, so the placement's rule (free cells no node sees) finds nothing behind a door:
        the doorway shows a streak of floor and the unknown beyond it. A square with frontier cells
        (known free beside unknown) farther than FRONTIER_NEAR_M from every joined node, and a slot
        left, gets a node on its free cell nearest them (at most FRONTIER_REACH_M away) that a joined
        node of its stencil reaches by a segment the map shows free (the robot's own edge rule: the
        map is what its scans saw, so no second sight test); standing there, a robot looks through.
        Returns whether any was placed."""
        h, w = free.shape
        near, reach = FRONTIER_NEAR_M / self.plain.cell_size, FRONTIER_REACH_M / self.plain.cell_size
        frontier = free & (cv2.dilate(unknown.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
        nodes = np.zeros((h, w), np.uint8)
        j = self.cells[self.joined]
        nodes[j[:, 0], j[:, 1]] = 1
        far = frontier & (cv2.distanceTransform(1 - nodes, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) > near)
        if not far.any():
            return False
        to_far = cv2.distanceTransform((~far).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        nsq, neigh = self.plain.n_squares, self.neighbours
        s, rows, cols = self.plain.spacing_cells, self.plain.n_rows, self.plain.n_cols
        placed = False
        for v in sorted({self.plain.square_at((int(r), int(c))) for r, c in np.argwhere(far)}):
            slot = v if not self.joined[v] else v + nsq if not self.joined[v + nsq] else -1
            if slot < 0:
                continue
            r0, r1, c0, c1 = _block_bounds(v, rows, cols, s, h, w)
            cand = np.argwhere(free[r0:r1, c0:c1]) + (r0, c0)
            dist = to_far[cand[:, 0], cand[:, 1]]
            order = np.argsort(dist, kind="stable")
            cand = cand[order[dist[order] <= reach]][:FRONTIER_TRIES]
            links = [k for k in (v, *neigh[v]) if k >= 0 and self.joined[k]]
            for r, c in cand:
                if any(segment_free(grid, self.cells[k, 0], self.cells[k, 1], r, c) for k in links):
                    self.cells[slot] = (r, c)
                    self.joined[slot] = True
                    placed = True
                    break
        return placed
