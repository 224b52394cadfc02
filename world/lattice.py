"""The waypoint lattice and its collision-free edges: one builder for beliefs and for the true map.

Nodes sit on a uniform lattice (4 m in the paper). An edge joins two free nodes when the straight
segment between them crosses only free cells. Candidate neighbours are the 24 lattice offsets
within 2*sqrt(2) spacings (11.3 m at 4 m), which is exactly the paper's "k = 25 nearest nodes
(self included), within 12 m" on a full lattice, and keeps the graph symmetric.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numba as nb
import numpy as np

from world.geometry import segment_free

N_STENCIL = 24


def stencil_offsets() -> np.ndarray:
    """The 24 neighbour offsets (d_row, d_col) in lattice units, nearest first (ties in fixed order)."""
    offs = [(i, j) for i in range(-2, 3) for j in range(-2, 3) if (i, j) != (0, 0)]
    offs.sort(key=lambda o: (o[0] ** 2 + o[1] ** 2, o[0], o[1]))
    return np.array(offs, np.int32)


@dataclass(frozen=True)
class LatticeSpec:
    """How a map becomes a graph: node spacing and the utility radius. The world owns it and sends it
    to every robot with its first scan, so robots have no second copy of these numbers."""

    spacing_m: float
    utility_radius_m: float


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class Lattice:
    """Node index <-> cell mapping for a map of ``shape`` cells, one lattice square per lattice point;
    square id = row_index * n_cols + col_index.

    Without ``cells`` every node stands on its lattice point, one per square (the paper's lattice):
    node id = square id. With ``cells`` (``world.placement``: where the nodes stand on this map) each
    square has ``slots`` nodes: node ``k * n_squares + b`` is square b's k-th (the second one, where
    a square holds a corridor beside a room, say); a node whose cell row is -1 does not exist.
    ``placement`` names that layout (a content hash), so two lattices compare equal only when their
    nodes stand in the same places.
    """

    shape: tuple[int, int]
    cell_size: float
    spacing_m: float = 4.0
    cells: np.ndarray | None = field(default=None, compare=False, repr=False)
    placement: str = ""
    slots: int = 1

    @classmethod
    def placed(cls, shape: tuple[int, int], cell_size: float, spacing_m: float, cells: np.ndarray) -> "Lattice":
        import hashlib

        cells = np.array(cells, np.int32)  # its own copy: the placement is frozen below
        base = cls(tuple(shape), cell_size, spacing_m)
        slots, rest = divmod(len(cells), base.n_squares)
        if cells.ndim != 2 or cells.shape[1] != 2 or rest or slots not in (1, 2):
            raise ValueError(f"node placement of shape {cells.shape} for a lattice of {base.n_squares} squares")
        real = cells[:, 0] >= 0
        if (cells[real] < 0).any() or (cells[real, 0] >= shape[0]).any() or (cells[real, 1] >= shape[1]).any():
            raise ValueError("node placement holds cells outside the map")
        cells.flags.writeable = False
        key = hashlib.sha1(cells.tobytes()).hexdigest()[:12]
        return cls(tuple(int(v) for v in shape), cell_size, spacing_m, cells, key, slots)

    @property
    def spacing_cells(self) -> int:
        return max(1, int(round(self.spacing_m / self.cell_size)))

    @property
    def offset_cells(self) -> int:
        return self.spacing_cells // 2

    @property
    def n_rows(self) -> int:
        return (self.shape[0] - self.offset_cells - 1) // self.spacing_cells + 1

    @property
    def n_cols(self) -> int:
        return (self.shape[1] - self.offset_cells - 1) // self.spacing_cells + 1

    @property
    def n_squares(self) -> int:
        return self.n_rows * self.n_cols

    @property
    def n_nodes(self) -> int:
        return self.n_squares * self.slots

    # The arrays below are computed once per lattice and shared read-only.
    def node_cells(self) -> np.ndarray:
        """(n_nodes, 2) int32 cell (row, col) of every node (row -1: the node does not exist)."""
        return self._node_cells

    def node_exists(self) -> np.ndarray:
        """(n_nodes,) bool: the node stands somewhere on this map."""
        return self._node_exists

    def node_xy(self) -> np.ndarray:
        """(n_nodes, 2) float positions in metres (x = column, y = row), at cell centres."""
        return self._node_xy

    def neighbour_table(self) -> np.ndarray:
        """(n_nodes, M) node id of each candidate neighbour, -1 outside the lattice: the 24 stencil
        squares' nodes (M = 24 with one node a square; with two, their first nodes in stencil order,
        the square's other node, then their second nodes: M = 49)."""
        return self._neighbours

    def points(self) -> np.ndarray:
        """(n_squares, 2) int32 lattice point of every square."""
        return self._points

    @cached_property
    def _points(self) -> np.ndarray:
        s, o = self.spacing_cells, self.offset_cells
        rr, cc = np.meshgrid(o + s * np.arange(self.n_rows), o + s * np.arange(self.n_cols), indexing="ij")
        return _frozen(np.stack([rr.ravel(), cc.ravel()], 1).astype(np.int32))

    @cached_property
    def _node_cells(self) -> np.ndarray:
        return self.cells if self.cells is not None else self._points

    @cached_property
    def _node_exists(self) -> np.ndarray:
        return _frozen(self._node_cells[:, 0] >= 0)

    @cached_property
    def _node_xy(self) -> np.ndarray:
        cells = self._node_cells
        return _frozen(np.stack([(cells[:, 1] + 0.5), (cells[:, 0] + 0.5)], 1) * self.cell_size)

    @cached_property
    def _neighbours(self) -> np.ndarray:
        nsq = self.n_squares
        ids = np.arange(nsq).reshape(self.n_rows, self.n_cols)
        stencil = np.full((nsq, N_STENCIL), -1, np.int32)
        ri, ci = np.divmod(np.arange(nsq), self.n_cols)
        for k, (dr, dc) in enumerate(stencil_offsets()):
            r2, c2 = ri + dr, ci + dc
            ok = (r2 >= 0) & (r2 < self.n_rows) & (c2 >= 0) & (c2 < self.n_cols)
            stencil[ok, k] = ids[r2[ok], c2[ok]]
        if self.slots == 1:
            return _frozen(stencil)
        second = np.where(stencil >= 0, stencil + nsq, -1)
        own = np.arange(nsq, dtype=np.int32)
        first_rows = np.concatenate([stencil, (own + nsq)[:, None], second], 1)
        second_rows = np.concatenate([stencil, own[:, None], second], 1)
        return _frozen(np.concatenate([first_rows, second_rows], 0).astype(np.int32))

    def square_at(self, cell: tuple[int, int]) -> int:
        """The lattice square holding a cell (square b covers rows s*i .. s*i + s - 1; the last row and
        column of squares also take the map's remaining cells)."""
        s = self.spacing_cells
        return min(int(cell[0]) // s, self.n_rows - 1) * self.n_cols + min(int(cell[1]) // s, self.n_cols - 1)

    def nearest_node(self, cell: tuple[int, int]) -> int:
        s, o = self.spacing_cells, self.offset_cells
        i = int(np.clip(round((cell[0] - o) / s), 0, self.n_rows - 1))
        j = int(np.clip(round((cell[1] - o) / s), 0, self.n_cols - 1))
        return i * self.n_cols + j


@nb.njit(cache=True, nogil=True)
def _edges_kernel(grid, node_cells, node_free, neighbours, nodes, edges):
    for t in range(nodes.shape[0]):
        i = nodes[t]
        for k in range(neighbours.shape[1]):
            j = neighbours[i, k]
            ok = False
            if j >= 0 and node_free[i] and node_free[j]:
                ok = segment_free(grid, node_cells[i, 0], node_cells[i, 1], node_cells[j, 0], node_cells[j, 1])
            edges[i, k] = ok


def node_free_mask(grid: np.ndarray, node_cells: np.ndarray) -> np.ndarray:
    """Which nodes exist and stand on a cell ``grid`` knows free."""
    real = node_cells[:, 0] >= 0
    out = np.zeros(len(node_cells), bool)
    out[real] = grid[node_cells[real, 0], node_cells[real, 1]] == 0
    return out


def pack_neighbours(ids: np.ndarray, index: np.ndarray, edges: np.ndarray, neighbours: np.ndarray,
                    cells: np.ndarray, width: int = N_STENCIL + 1) -> np.ndarray:
    """The compact neighbour table of the nodes ``ids`` (index: node id -> compact, -1 outside): each
    row itself first, then its graph neighbours nearest first (squared cell distance, ties in
    candidate order: the stencil's), at most ``width - 1`` of them, -1 padded. With one node a
    square this is the stencil's own order; a node with more edges than slots keeps the nearest."""
    n = len(ids)
    out = np.full((n, width), -1, np.int64)
    out[:, 0] = np.arange(n)
    e = edges[ids]
    cand = np.where(e, neighbours[ids], 0)
    targets = index[cand]
    valid = e & (targets >= 0)
    d = cells[cand] - cells[ids][:, None, :]
    d2 = np.where(valid, (d.astype(np.int64) ** 2).sum(-1), np.iinfo(np.int64).max)
    order = np.argsort(d2, axis=1, kind="stable")[:, : width - 1]
    picked = np.take_along_axis(np.where(valid, targets, -1), order, 1)
    out[:, 1 : 1 + picked.shape[1]] = picked
    return out


def update_edges(
    grid: np.ndarray,
    node_cells: np.ndarray,
    node_free: np.ndarray,
    neighbours: np.ndarray,
    edges: np.ndarray,
    nodes: np.ndarray | None = None,
) -> None:
    """Recompute the edge rows of ``nodes`` (all when None) in place: edges[i, k] = segment free."""
    if nodes is None:
        nodes = np.arange(len(node_cells), dtype=np.int64)
    _edges_kernel(grid, node_cells, node_free, neighbours, np.asarray(nodes, np.int64), edges)


@nb.njit(cache=True, nogil=True)
def reachable_from(start: int, edges: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Boolean mask of nodes connected to ``start`` through edges (breadth-first)."""
    n = edges.shape[0]
    seen = np.zeros(n, np.bool_)
    queue = np.empty(n, np.int64)
    seen[start] = True
    queue[0] = start
    head, tail = 0, 1
    while head < tail:
        i = queue[head]
        head += 1
        for k in range(edges.shape[1]):
            if edges[i, k]:
                j = neighbours[i, k]
                if not seen[j]:
                    seen[j] = True
                    queue[tail] = j
                    tail += 1
    return seen


def build_graph(grid: np.ndarray, lattice: Lattice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full build: (node_free (n,), neighbours (n, M), edges (n, M) bool) for a grid."""
    cells = lattice.node_cells()
    free = node_free_mask(grid, cells)
    neigh = lattice.neighbour_table()
    edges = np.zeros(neigh.shape, bool)
    update_edges(grid, cells, free, neigh, edges)
    return free, neigh, edges
