"""Frontier cells: known-free cells with some, but not all, of their 8 neighbours unknown."""

from __future__ import annotations

import numpy as np

from world.geometry import FREE, UNKNOWN


def _unknown_neighbour_count(unknown: np.ndarray) -> np.ndarray:
    """Count of unknown 8-neighbours per cell; cells beyond the map edge count as known."""
    p = np.pad(unknown.astype(np.uint8), 1)
    h, w = unknown.shape
    total = np.zeros((h, w), np.uint8)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            if dr == 1 and dc == 1:
                continue
            total += p[dr : dr + h, dc : dc + w]
    return total


def frontier_mask(belief: np.ndarray) -> np.ndarray:
    """Boolean (H, W) frontier mask of a belief grid."""
    cnt = _unknown_neighbour_count(belief == UNKNOWN)
    return (belief == FREE) & (cnt > 0) & (cnt < 8)


def update_frontier(frontier: np.ndarray, belief: np.ndarray, bbox: tuple[int, int, int, int]) -> None:
    """Recompute ``frontier`` in place where a belief change inside ``bbox`` can have altered it."""
    h, w = belief.shape
    r0, c0, r1, c1 = max(bbox[0] - 1, 0), max(bbox[1] - 1, 0), min(bbox[2] + 1, h), min(bbox[3] + 1, w)
    # one extra ring of context so neighbour counts at the edge of the region are exact
    R0, C0, R1, C1 = max(r0 - 1, 0), max(c0 - 1, 0), min(r1 + 1, h), min(c1 + 1, w)
    # cells one ring inside the context window have all their neighbours in it, so this is exact
    sub = frontier_mask(belief[R0:R1, C0:C1])
    frontier[r0:r1, c0:c1] = sub[r0 - R0 : r1 - R0, c0 - C0 : c1 - C0]
