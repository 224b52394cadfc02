"""The ground-truth graph of the privileged critic: the robots' lattice built on the true map.

Its utility is the unexplored true free area each node would reveal (free cells in line of sight
within the utility radius that the team has not seen yet). Visibility on the true map never
changes, so each node's visible cells are computed once per map and utility is then a gather.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from world.geometry import ray_table, visible_cells_from
from world.lattice import Lattice, build_graph, reachable_from
from world.maps import GridMap


@dataclass
class TruthGraph:
    """Lattice graph of the true map plus per-node visible free cells (flat indices, CSR layout)."""

    gmap: GridMap
    lattice: Lattice
    radius_m: float = 16.0
    node_free: np.ndarray = field(init=False)
    neighbours: np.ndarray = field(init=False)
    edges: np.ndarray = field(init=False)
    vis_ptr: np.ndarray = field(init=False)
    vis_idx: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        grid = self.gmap.grid
        self.node_free, self.neighbours, self.edges = build_graph(grid, self.lattice)
        offsets, lengths = ray_table(self.radius_m / self.gmap.cell_size)
        cells = self.lattice.node_cells()
        h, w = self.gmap.shape
        stamp = np.full(h * w, -1, np.int64)
        buf = np.empty(h * w, np.int64)
        chunks, ptr = [], [0]
        for i, (r, c) in enumerate(cells):
            n = visible_cells_from(self.gmap.occupied, int(r), int(c), offsets, lengths, stamp, i, buf) if self.node_free[i] else 0
            chunks.append(buf[:n].copy())
            ptr.append(ptr[-1] + n)
        self.vis_ptr = np.array(ptr, np.int64)
        self.vis_idx = np.concatenate(chunks) if chunks else np.zeros(0, np.int64)

    def utility(self, explored: np.ndarray) -> np.ndarray:
        """(n_nodes,) count of free cells visible from each node that ``explored`` (H, W bool) lacks."""
        unexplored = (~explored.ravel()).astype(np.int64)
        vals = unexplored[self.vis_idx]
        csum = np.concatenate([[0], np.cumsum(vals)])
        return csum[self.vis_ptr[1:]] - csum[self.vis_ptr[:-1]]

    def component(self, node: int) -> np.ndarray:
        return reachable_from(node, self.edges, self.neighbours)
