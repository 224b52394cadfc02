"""Still images of maps and episodes (PNG via opencv), and the one robot palette.

The palette is shared by everything that draws a robot: these PNGs, the Rerun recording
(``world.viz``, ``agent.viz``) and the rendered videos (``launch.recording``), so robot 2 is the
same blue everywhere. This module does not import Rerun.
"""

from __future__ import annotations

import cv2
import numpy as np

# (name, RGB): Sasha Trubetskoy's 16 distinct colours, the ones that stand out on a light map first,
# red and green last (the radio links are green when delivered, red when dropped). The name goes
# into panel titles ("robot 0 belief (blue)").
ROBOT_PALETTE: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("blue", (0, 130, 200)), ("orange", (245, 130, 48)), ("purple", (145, 30, 180)), ("magenta", (240, 50, 230)),
    ("teal", (0, 128, 128)), ("brown", (170, 110, 40)), ("navy", (0, 0, 128)), ("olive", (128, 128, 0)),
    ("maroon", (128, 0, 0)), ("cyan", (70, 240, 240)), ("lime", (210, 245, 60)), ("pink", (250, 190, 212)),
    ("apricot", (255, 215, 180)), ("mint", (170, 255, 195)), ("red", (230, 25, 75)), ("green", (60, 180, 75)),
)
COLOURS = np.array([rgb for _, rgb in ROBOT_PALETTE], np.uint8)  # (16, 3) RGB


def robot_colour(i: int) -> tuple[int, int, int]:
    return ROBOT_PALETTE[i % len(ROBOT_PALETTE)][1]


def robot_colour_name(i: int) -> str:
    return ROBOT_PALETTE[i % len(ROBOT_PALETTE)][0]


def draw_episode(occupied: np.ndarray, beliefs: list[np.ndarray], trajectories_xy: list[np.ndarray],
                 cell_size: float, scale: int = 3) -> np.ndarray:
    """RGB image: true walls, the union of the robots' known free space, unexplored free space,
    and each robot's trajectory (circle = start, square = end)."""
    known_free = np.zeros(occupied.shape, bool)
    known_occ = np.zeros(occupied.shape, bool)
    for b in beliefs:
        known_free |= b == 0
        known_occ |= b == 1
    img = np.full(occupied.shape + (3,), 255, np.uint8)
    img[~occupied] = (205, 205, 205)  # free but not explored
    img[known_free] = (250, 250, 250)
    img[occupied] = (120, 120, 120)
    img[known_occ] = (30, 30, 30)
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    px = scale / cell_size
    for i, traj in enumerate(trajectories_xy):
        col = robot_colour(i)
        pts = np.round(np.asarray(traj) * px).astype(np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, col, max(1, scale // 2), cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in pts[0]), 2 * scale, col, -1, cv2.LINE_AA)
        e = pts[-1]
        cv2.rectangle(img, (int(e[0]) - 2 * scale, int(e[1]) - 2 * scale), (int(e[0]) + 2 * scale, int(e[1]) + 2 * scale), col, -1)
    return img


def write_rgb(path: str, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write image (does the folder exist?)")
