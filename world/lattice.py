"""The waypoint lattice and its collision-free edges: one builder for beliefs and for the true map.

Nodes sit on a uniform lattice (4 m in the paper). An edge joins two free nodes when the straight
segment between them crosses only free cells. Candidate neighbours are the 24 lattice offsets
within 2*sqrt(2) spacings (11.3 m at 4 m), which is exactly the paper's "k = 25 nearest nodes
(self included), within 12 m" on a full lattice, and keeps the graph symmetric.
"""

from __future__ import annotations

from dataclasses import dataclass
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
    """Node index <-> cell mapping for a map of ``shape`` cells; node id = row_index * n_cols + col_index."""

    shape: tuple[int, int]
    cell_size: float
    spacing_m: float = 4.0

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
    def n_nodes(self) -> int:
        return self.n_rows * self.n_cols

    # The arrays below are computed once per lattice and shared read-only.
    def node_cells(self) -> np.ndarray:
        """(n_nodes, 2) int32 cell (row, col) of every lattice node."""
        return self._node_cells

    def node_xy(self) -> np.ndarray:
        """(n_nodes, 2) float positions in metres (x = column, y = row), at cell centres."""
        return self._node_xy

    def neighbour_table(self) -> np.ndarray:
        """(n_nodes, 24) node id of each stencil neighbour, -1 outside the lattice."""
        return self._neighbours

    @cached_property
    def _node_cells(self) -> np.ndarray:
        s, o = self.spacing_cells, self.offset_cells
        rr, cc = np.meshgrid(o + s * np.arange(self.n_rows), o + s * np.arange(self.n_cols), indexing="ij")
        return _frozen(np.stack([rr.ravel(), cc.ravel()], 1).astype(np.int32))

    @cached_property
    def _node_xy(self) -> np.ndarray:
        cells = self._node_cells
        return _frozen(np.stack([(cells[:, 1] + 0.5), (cells[:, 0] + 0.5)], 1) * self.cell_size)

    @cached_property
    def _neighbours(self) -> np.ndarray:
        ids = np.arange(self.n_nodes).reshape(self.n_rows, self.n_cols)
        out = np.full((self.n_nodes, N_STENCIL), -1, np.int32)
        ri, ci = np.divmod(np.arange(self.n_nodes), self.n_cols)
        for k, (dr, dc) in enumerate(stencil_offsets()):
            r2, c2 = ri + dr, ci + dc
            ok = (r2 >= 0) & (r2 < self.n_rows) & (c2 >= 0) & (c2 < self.n_cols)
            out[ok, k] = ids[r2[ok], c2[ok]]
        return _frozen(out)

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
    return grid[node_cells[:, 0], node_cells[:, 1]] == 0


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
    """Full build: (node_free (n,), neighbours (n, 24), edges (n, 24) bool) for a grid."""
    cells = lattice.node_cells()
    free = node_free_mask(grid, cells)
    neigh = lattice.neighbour_table()
    edges = np.zeros(neigh.shape, bool)
    update_edges(grid, cells, free, neigh, edges)
    return free, neigh, edges
