"""Grid geometry shared by the world (true map) and the robots (beliefs): line of sight and rays.

Grids here use the belief convention: int8 with 0 = free, 1 = occupied, -1 = unknown. A true map
is simply a grid with no unknown cells, which is what lets one kernel serve both sides.
The loops are compiled with numba (cached on disk), since ray casting and collision checks are
the simulator's hot paths and a Python loop per cell would cost ~100x more.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba as nb
import numpy as np

FREE, OCCUPIED, UNKNOWN = 0, 1, -1


@nb.njit(cache=True, nogil=True)
def segment_free(grid: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> bool:
    """True when every cell on the Bresenham line r0,c0 -> r1,c1 (both ends included) is free.

    Traced from the lexicographically smaller end, so the answer is symmetric: Bresenham's cells
    depend on the direction, and an asymmetric test would give one-way graph edges.
    """
    if r0 > r1 or (r0 == r1 and c0 > c1):
        r0, c0, r1, c1 = r1, c1, r0, c0
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    err = dc - dr
    r, c = r0, c0
    h, w = grid.shape
    while True:
        if r < 0 or c < 0 or r >= h or c >= w or grid[r, c] != 0:
            return False
        if r == r1 and c == c1:
            return True
        e2 = 2 * err
        if e2 > -dr:
            err -= dr
            c += sc
        if e2 < dc:
            err += dc
            r += sr


@lru_cache(maxsize=8)
def ray_table(range_cells: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell offsets along evenly spaced rays from a cell centre, up to ``range_cells``.

    Returns (offsets (n_rays, n_steps, 2) int32, lengths (n_rays,) int32). Rays are spaced so that
    neighbouring rays are under half a cell apart at full range, so every cell in the disk is
    crossed by some ray; offsets are de-duplicated so each ray lists each cell once, in order.
    """
    n_rays = int(math.ceil(2 * math.pi * range_cells * 2))
    step = 0.02  # fine sampling = (nearly) exact grid traversal: rays cannot slip between diagonal walls
    n_samples = int(math.ceil(range_cells / step)) + 1
    rays: list[list[tuple[int, int]]] = []
    for k in range(n_rays):
        a = 2 * math.pi * k / n_rays
        ca, sa = math.cos(a), math.sin(a)
        cells: list[tuple[int, int]] = []
        for s in range(n_samples):
            d = s * step
            dr = int(math.floor(0.5 + d * sa))
            dc = int(math.floor(0.5 + d * ca))
            if dr * dr + dc * dc > range_cells * range_cells:
                break
            if not cells or cells[-1] != (dr, dc):
                cells.append((dr, dc))
        rays.append(cells)
    longest = max(len(c) for c in rays)
    offsets = np.zeros((n_rays, longest, 2), np.int32)
    lengths = np.zeros(n_rays, np.int32)
    for k, cells in enumerate(rays):
        offsets[k, : len(cells)] = cells
        lengths[k] = len(cells)
    return offsets, lengths


@nb.njit(cache=True, nogil=True)
def _cast(occupied: np.ndarray, r: int, c: int, offsets: np.ndarray, lengths: np.ndarray, out: np.ndarray) -> None:
    h, w = occupied.shape
    rad = (out.shape[0] - 1) // 2
    for k in range(offsets.shape[0]):
        for s in range(lengths[k]):
            rr = r + offsets[k, s, 0]
            cc = c + offsets[k, s, 1]
            if rr < 0 or cc < 0 or rr >= h or cc >= w:
                break
            wr = offsets[k, s, 0] + rad
            wc = offsets[k, s, 1] + rad
            if occupied[rr, cc]:
                out[wr, wc] = 1
                break
            out[wr, wc] = 0


def cast_rays(occupied: np.ndarray, cell: tuple[int, int], range_cells: float) -> tuple[np.ndarray, tuple[int, int]]:
    """360-degree scan from ``cell``: a window of -1 (unseen) / 0 (free) / 1 (occupied, first hit).

    Returns (window, (row0, col0)) where row0, col0 is the map cell of the window's top-left
    corner; the window may extend beyond the map, such cells stay -1.
    """
    offsets, lengths = ray_table(float(range_cells))
    rad = int(math.floor(range_cells))
    out = np.full((2 * rad + 1, 2 * rad + 1), -1, np.int8)
    _cast(occupied, int(cell[0]), int(cell[1]), offsets, lengths, out)
    return out, (int(cell[0]) - rad, int(cell[1]) - rad)


@nb.njit(cache=True, nogil=True)
def visible_cells_from(occupied: np.ndarray, r: int, c: int, offsets: np.ndarray, lengths: np.ndarray,
                       stamp: np.ndarray, tag: int, out: np.ndarray) -> int:
    """Flat indices of the free cells seen from (r, c), each once; returns how many were written."""
    h, w = occupied.shape
    n = 0
    for k in range(offsets.shape[0]):
        for s in range(lengths[k]):
            rr = r + offsets[k, s, 0]
            cc = c + offsets[k, s, 1]
            if rr < 0 or cc < 0 or rr >= h or cc >= w or occupied[rr, cc]:
                break
            idx = rr * w + cc
            if stamp[idx] != tag:
                stamp[idx] = tag
                out[n] = idx
                n += 1
    return n
