"""A map drawn with the waypoint graph its team can reach: what `bwexplore maps show` writes.

Whether a building works is mostly whether its graph passes its doors and corridors; one picture
answers that: reachable nodes (blue; a square's second node orange), their edges, the explorable
area (light green: what a robot on some reachable node could see) against free space it cannot
(light grey), walls, unknown space and the start region.
"""

from __future__ import annotations

import cv2
import numpy as np

from world.maps import GridMap
from world.world import World, WorldConfig


def draw_graph(m: GridMap, scale: int = 4, config: WorldConfig | None = None) -> tuple[np.ndarray, dict]:
    """(RGB image, {'nodes', 'second', 'edges', 'free_m2', 'explorable_m2'}) of ``m``'s reachable graph."""
    w = World(m, 1, config or WorldConfig())
    lat, t = w.lattice, w.truth
    reach = t.component(w.nodes[0])
    img = np.full(m.shape + (3,), 200, np.uint8)
    img[w.explorable] = (205, 235, 200)
    img[m.occupied] = (70, 70, 70)
    if m.unknown is not None:
        img[m.unknown] = (150, 150, 165)
    img[m.start_mask & w.explorable] = (150, 210, 150)
    big = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    cells = lat.node_cells()

    def px(i: int) -> tuple[int, int]:
        r, c = cells[i]
        return int((c + 0.5) * scale), int((r + 0.5) * scale)

    ids = np.flatnonzero(reach)
    n_edges = 0
    for i in ids:
        for k, j in enumerate(t.neighbours[i]):
            if t.edges[i, k] and j > i and reach[j]:
                cv2.line(big, px(i), px(j), (120, 150, 200), 1, cv2.LINE_AA)
                n_edges += 1
    second = 0
    for i in ids:
        is_second = i >= lat.n_squares
        second += int(is_second)
        cv2.circle(big, px(i), max(2, scale // 2 + 1), (230, 130, 30) if is_second else (30, 70, 200), -1, cv2.LINE_AA)
    cell_m2 = m.cell_size ** 2
    return big, {"nodes": int(len(ids)), "second": second, "edges": n_edges,
                 "free_m2": m.free_count * cell_m2, "explorable_m2": w.explorable_count * cell_m2}
