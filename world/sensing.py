"""The range sensor: what a robot at a cell sees of the true map."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from world.geometry import cast_rays


@dataclass
class Scan:
    """One 360-degree scan: a square window of -1 unseen / 0 free / 1 occupied around the robot.

    ``origin`` is the map cell (row, col) of the window's top-left corner. A window rather than a
    list of rays keeps the belief update a single masked copy and the wire format one byte a cell.
    """

    window: np.ndarray  # (2R+1, 2R+1) int8
    origin: tuple[int, int]
    cell: tuple[int, int]  # the robot's cell when it scanned

    def clipped(self, shape: tuple[int, int]) -> tuple[np.ndarray, tuple[slice, slice]]:
        """The part of the window inside a map of ``shape``, and the map slices it covers."""
        r0, c0 = self.origin
        h, w = self.window.shape
        rr0, cc0 = max(r0, 0), max(c0, 0)
        rr1, cc1 = min(r0 + h, shape[0]), min(c0 + w, shape[1])
        sub = self.window[rr0 - r0 : rr1 - r0, cc0 - c0 : cc1 - c0]
        return sub, (slice(rr0, rr1), slice(cc0, cc1))


@dataclass(frozen=True)
class RangeSensor:
    """360-degree range sensor; rays stop at (and report) the first occupied cell."""

    range_m: float = 20.0
    cell_size: float = 0.4

    @property
    def range_cells(self) -> float:
        return self.range_m / self.cell_size

    def scan(self, occupied: np.ndarray, cell: tuple[int, int]) -> Scan:
        window, origin = cast_rays(occupied, cell, self.range_cells)
        scan = Scan(window, origin, (int(cell[0]), int(cell[1])))
        complete_wall_surface(scan, occupied)
        return scan


def complete_wall_surface(scan: Scan, occupied: np.ndarray) -> None:
    """Mark walls 8-adjacent to seen free cells as seen (in place).

    Rays sampled on a grid can slip diagonally past a wall corner, leaving a wall cell next to
    seen free space unknown; such a free cell would then stay a frontier forever and trap any
    frontier-driven planner. A real range sensor sees the wall surface bounding what it sees.
    """
    sub, sl = scan.clipped(occupied.shape)  # a view: writing it writes the scan's window
    near_free = cv2.dilate((sub == 0).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    sub[near_free & (sub == -1) & occupied[sl]] = 1
