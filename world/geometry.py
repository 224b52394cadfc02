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
def _line_clear(grid: np.ndarray, r0: int, c0: int, r1: int, c1: int, walls_only: bool) -> bool:
    """Walk the Bresenham line traced from r0,c0 to r1,c1 (both ends included): False at the first
    cell outside the grid, or not free (``walls_only``: known occupied; unknown cells pass)."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    err = dc - dr
    r, c = r0, c0
    h, w = grid.shape
    while True:
        if r < 0 or c < 0 or r >= h or c >= w:
            return False
        v = grid[r, c]
        if (v == OCCUPIED) if walls_only else (v != FREE):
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


@nb.njit(cache=True, nogil=True)
def segment_free(grid: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> bool:
    """True when every cell on the Bresenham line r0,c0 -> r1,c1 (both ends included) is free.

    Traced from the lexicographically smaller end, so the answer is symmetric: Bresenham's cells
    depend on the direction, and an asymmetric test would give one-way graph edges.
    """
    if r0 > r1 or (r0 == r1 and c0 > c1):
        return _line_clear(grid, r1, c1, r0, c0, False)
    return _line_clear(grid, r0, c0, r1, c1, False)


@nb.njit(cache=True, nogil=True)
def sight_unblocked(grid: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> bool:
    """True when no cell on the Bresenham line traced from r0,c0 to r1,c1 is known occupied: what
    an observer at r0,c0 could see, as far as a belief can tell (unknown cells let the line pass)."""
    return _line_clear(grid, r0, c0, r1, c1, True)


@lru_cache(maxsize=8)
def ray_table(range_cells: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell offsets along evenly spaced rays from a cell centre, up to ``range_cells``.

    Returns (offsets (n_rays, n_steps, 2) int32, lengths (n_rays,) int32). Rays are spaced so that
    neighbouring rays are under half a cell apart at full range, so every cell in the disk is
    crossed by some ray; offsets are de-duplicated so each ray lists each cell once, in order.

    Each ray is sampled every 0.02 cells, a sample's cell is floor(0.5 + d * sin/cos(angle)), the
    ray ends before its first sample outside the range disk, and consecutive samples in the same
    cell give that cell once. The samples are computed as numpy arrays, a block of rays at a time,
    with per element the same IEEE operations in the same order as the scalar loop this replaced
    (kept as the reference in tests/test_sensor.py) and the angles' cos/sin from ``math``, so the
    table is bit-for-bit the loop's, ~20-40x faster (the loop cost ~1 s of each process's start-up).
    """
    n_rays = int(math.ceil(2 * math.pi * range_cells * 2))
    step = 0.02  # fine sampling = (nearly) exact grid traversal: rays cannot slip between diagonal walls
    n_samples = max(0, int(math.ceil(range_cells / step)) + 1)
    if n_rays <= 0:
        raise ValueError(f"ray_table: range {range_cells!r} cells gives no rays")
    angles = [2 * math.pi * k / n_rays for k in range(n_rays)]
    cos_all = np.array([math.cos(a) for a in angles])[:, None]  # math's, as the scalar loop's
    sin_all = np.array([math.sin(a) for a in angles])[:, None]
    d = np.arange(n_samples, dtype=np.float64) * step  # == s * step in Python floats
    sample = np.arange(n_samples)[None, :]
    r2 = range_cells * range_cells
    rows_r: list[np.ndarray] = []
    rows_c: list[np.ndarray] = []
    counts: list[np.ndarray] = []
    for k0 in range(0, n_rays, 32):  # 32 rays at a time: the temporaries stay in cache (~2x faster)
        dr = d * sin_all[k0 : k0 + 32]  # (rays, samples); in place: the same IEEE operations, fewer temporaries
        dr += 0.5
        np.floor(dr, out=dr)  # whole numbers, exact in float64: squared and compared exactly
        dc = d * cos_all[k0 : k0 + 32]
        dc += 0.5
        np.floor(dc, out=dc)
        dist2 = dr * dr
        dist2 += dc * dc
        outside = dist2 > r2
        stop = np.where(outside.any(axis=1), outside.argmax(axis=1), n_samples)  # first sample past range
        keep = sample < stop[:, None]
        keep[:, 1:] &= (dr[:, 1:] != dr[:, :-1]) | (dc[:, 1:] != dc[:, :-1])  # a new cell along the ray
        rows_r.append(dr[keep])  # row-major: ray by ray, each in sample order
        rows_c.append(dc[keep])
        counts.append(keep.sum(axis=1))
    lengths = np.concatenate(counts).astype(np.int32)
    ray = np.repeat(np.arange(n_rays), lengths)
    slot = np.arange(ray.size) - (np.cumsum(lengths) - lengths)[ray]
    offsets = np.zeros((n_rays, int(lengths.max()), 2), np.int32)
    offsets[ray, slot, 0] = np.concatenate(rows_r)
    offsets[ray, slot, 1] = np.concatenate(rows_c)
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
