"""A robot's belief map: unknown / free / occupied, grown only from its own scans."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from world.geometry import FREE, OCCUPIED, UNKNOWN
from world.sensing import Scan

__all__ = ["Belief", "FREE", "OCCUPIED", "UNKNOWN", "BBox"]

BBox = tuple[int, int, int, int]  # r0, c0, r1, c1 (exclusive ends)


@dataclass
class Belief:
    grid: np.ndarray  # (H, W) int8: -1 unknown, 0 free, 1 occupied

    @classmethod
    def empty(cls, shape: tuple[int, int]) -> "Belief":
        return cls(np.full(shape, UNKNOWN, np.int8))

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape  # type: ignore[return-value]

    def apply(self, scan: Scan) -> BBox | None:
        """Write the scan's observed cells; returns the bounding box of cells that changed, or None.

        Observations overwrite: the true map is static, so a cell seen twice reads the same, and
        a merged foreign map (map sharing) can only fill unknown cells (see ``merge``).
        """
        sub, (rs, cs) = scan.clipped(self.shape)
        region = self.grid[rs, cs]
        seen = sub != UNKNOWN
        changed = seen & (region != sub)
        if not changed.any():
            return None
        region[changed] = sub[changed]
        rows = np.flatnonzero(changed.any(1))
        cols = np.flatnonzero(changed.any(0))
        return rs.start + int(rows[0]), cs.start + int(cols[0]), rs.start + int(rows[-1]) + 1, cs.start + int(cols[-1]) + 1

    def merge(self, other: np.ndarray) -> BBox | None:
        """Fill unknown cells from another robot's belief (map sharing); returns the changed box."""
        if other.shape != self.shape:
            raise ValueError(f"belief shape {other.shape} does not match {self.shape}")
        changed = (self.grid == UNKNOWN) & (other != UNKNOWN)
        if not changed.any():
            return None
        self.grid[changed] = other[changed]
        rows = np.flatnonzero(changed.any(1))
        cols = np.flatnonzero(changed.any(0))
        return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1
