"""Occupancy maps: the paper's PNG format, plain occupancy files, and a seeded dungeon generator.

Everything downstream (sensing, graphs, metrics) consumes a :class:`GridMap`, so every map source
ends in the same validated structure and a bad file is rejected here, once, with a message that
names the file and the problem.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

# Pixel values of the paper's data set (marmotlab ARiADNE / Bandwidth-Limited-Multi-Robot-Exploration).
PAPER_OCCUPIED = 127
PAPER_FREE = 195
PAPER_START = 208
PAPER_CELL_SIZE_M = 0.4  # after the 2x2 min-pool of a 500 px image covering 100 m


class MapError(ValueError):
    """A map file or map parameters that cannot be used; the message names the file and the fix."""


@dataclass
class GridMap:
    """A validated 2-D world: which cells are occupied, where robots start, how big a cell is."""

    occupied: np.ndarray  # (H, W) bool, True = wall
    start_mask: np.ndarray  # (H, W) bool, free cells of the start region
    cell_size: float = PAPER_CELL_SIZE_M  # metres per cell
    name: str = "map"
    origin_xy: tuple[float, float] = (0.0, 0.0)  # map-frame (x right, y up) metres of the grid's lower-left corner
    unknown: np.ndarray | None = None  # (H, W) bool: cells the map file leaves unknown (also in ``occupied``)
    free_count: int = field(init=False)

    def __post_init__(self) -> None:
        self.occupied = np.ascontiguousarray(self.occupied, dtype=bool)
        self.start_mask = np.ascontiguousarray(self.start_mask, dtype=bool)
        self.free_count = int((~self.occupied).sum())

    # ROS's map frame: x right, y up from ``origin_xy``; grid row 0 is the top (as in the image)
    def cell_to_xy(self, r: int, c: int) -> tuple[float, float]:
        """Map-frame metres of a cell's centre."""
        return (self.origin_xy[0] + (c + 0.5) * self.cell_size,
                self.origin_xy[1] + (self.shape[0] - r - 0.5) * self.cell_size)

    def xy_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """The cell holding map-frame point (x, y) (may lie outside the grid)."""
        c = int(np.floor((x - self.origin_xy[0]) / self.cell_size))
        r = self.shape[0] - 1 - int(np.floor((y - self.origin_xy[1]) / self.cell_size))
        return r, c

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # type: ignore[return-value]

    @property
    def grid(self) -> np.ndarray:
        """int8 grid in the belief convention (0 free, 1 occupied), for the shared geometry kernels."""
        return self.occupied.astype(np.int8)

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.shape
        return w * self.cell_size, h * self.cell_size

    def start_center_cell(self) -> tuple[int, int]:
        rows, cols = np.nonzero(self.start_mask)
        return int(round(rows.mean())), int(round(cols.mean()))

    def start_free_cell(self) -> tuple[int, int]:
        """The start region's cell nearest its centre (the centre itself may be a wall)."""
        rows, cols = np.nonzero(self.start_mask)
        r, c = self.start_center_cell()
        i = int(np.argmin((rows - r) ** 2 + (cols - c) ** 2))
        return int(rows[i]), int(cols[i])

    def to_paper_png(self, path: str | os.PathLike) -> None:
        """Write the paper's format (2x upsampled, 127/195/208) so generated maps load like shipped ones."""
        img = np.full(self.shape, PAPER_FREE, np.uint8)
        img[self.occupied] = PAPER_OCCUPIED
        img[self.start_mask] = PAPER_START
        img = np.kron(img, np.ones((2, 2), np.uint8))
        if not cv2.imwrite(str(path), img):
            raise MapError(f"{path}: could not write the PNG (does the folder exist and is it writable?)")


def _validate(m: GridMap, source: str) -> GridMap:
    if m.occupied.ndim != 2 or min(m.shape) < 8:
        raise MapError(f"{source}: map must be a 2-D grid of at least 8x8 cells, got shape {m.occupied.shape}")
    if m.cell_size <= 0:
        raise MapError(f"{source}: cell size must be positive, got {m.cell_size}")
    if not m.start_mask.any():
        raise MapError(f"{source}: no free start region (paper format: pixels of value {PAPER_START})")
    if (m.start_mask & m.occupied).any():
        raise MapError(f"{source}: the start region overlaps walls")
    if m.free_count == 0:
        raise MapError(f"{source}: the map has no free space")
    free = (~m.occupied).astype(np.uint8)
    _, labels = cv2.connectedComponents(free, connectivity=8)
    start_labels = np.unique(labels[m.start_mask])
    reachable = np.isin(labels, start_labels) & ~m.occupied
    unreachable = m.free_count - int(reachable.sum())
    if len(start_labels) > 1:
        raise MapError(f"{source}: the start region is split into {len(start_labels)} disconnected parts")
    if unreachable > 0:
        raise MapError(
            f"{source}: {unreachable} free cells are not connected to the start region "
            "(fill them as walls or connect them)"
        )
    return m


def free_component(free: np.ndarray, seed: np.ndarray | tuple[int, int] | None) -> np.ndarray:
    """Free cells 8-connected to ``seed`` (a cell or a mask); None: the largest free area."""
    n, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
    if seed is None:
        sizes = np.bincount(labels[free], minlength=n)
        return (labels == int(np.argmax(sizes))) & free if n > 1 else free.copy()
    keys = np.unique(labels[seed]) if isinstance(seed, np.ndarray) else np.array([labels[seed]])
    return np.isin(labels, keys[keys > 0]) & free


def nearest_free_xy(gm: GridMap, r: int, c: int) -> tuple[float, float]:
    rows, cols = np.nonzero(~gm.occupied)
    i = int(np.argmin((rows - r) ** 2 + (cols - c) ** 2))
    return gm.cell_to_xy(int(rows[i]), int(cols[i]))


def start_region(gm: GridMap, xy: tuple[float, float], size_m: float, source: str,
                 drop_unreachable: bool = False) -> GridMap:
    """``gm`` with its start region a ``size_m`` square around map-frame point ``xy`` (its free part
    connected to that point). ``drop_unreachable``: free space not connected to the start becomes
    blocked (a SLAM map's laser streaks outside the building); otherwise it is an error."""
    x, y = (float(v) for v in xy)
    if not (np.isfinite(x) and np.isfinite(y)):
        raise MapError(f"{source}: start ({x}, {y}) must be finite metres")
    r, c = gm.xy_to_cell(x, y)
    h, w = gm.shape
    if not (0 <= r < h and 0 <= c < w):
        nx, ny = nearest_free_xy(gm, min(max(r, 0), h - 1), min(max(c, 0), w - 1))
        x0, y0 = gm.origin_xy
        raise MapError(f"{source}: start ({x:g}, {y:g}) m lies outside the map (x {x0:g} to {x0 + w * gm.cell_size:g}, "
                       f"y {y0:g} to {y0 + h * gm.cell_size:g}); nearest free point: ({nx:.2f}, {ny:.2f})")
    if gm.occupied[r, c]:
        nx, ny = nearest_free_xy(gm, r, c)
        what = "unknown space" if gm.unknown is not None and gm.unknown[r, c] else "a wall"
        raise MapError(f"{source}: start ({x:g}, {y:g}) m lies in {what}; nearest free point: ({nx:.2f}, {ny:.2f})")
    occupied = gm.occupied.copy()
    unknown = gm.unknown
    if drop_unreachable:
        dropped = ~occupied & ~free_component(~occupied, (r, c))
        occupied |= dropped
        if unknown is not None:
            unknown = unknown | dropped  # free space no robot reaches: written back as unknown, not as walls
    half = max(0, int(round(size_m / gm.cell_size / 2)))
    square = np.zeros_like(occupied)
    square[max(0, r - half): r + half + 1, max(0, c - half): c + half + 1] = True
    start = free_component(square & ~occupied, (r, c))
    return _validate(GridMap(occupied, start, gm.cell_size, gm.name, gm.origin_xy, unknown), source)


def _read_gray(path: Path) -> np.ndarray:
    if not path.exists():
        raise MapError(f"{path}: file not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise MapError(f"{path}: not a readable image (expected a grayscale PNG)")
    if raw.ndim == 3:
        if raw.shape[2] in (3, 4) and np.all(raw[..., 0] == raw[..., 1]) and np.all(raw[..., 1] == raw[..., 2]):
            raw = raw[..., 0]
        else:
            raise MapError(f"{path}: colour image; expected single-channel grayscale (mode L)")
    if raw.dtype != np.uint8:
        raise MapError(f"{path}: expected 8-bit pixels, got {raw.dtype}")
    return raw


def load_paper_png(path: str | os.PathLike, pool: int = 2) -> GridMap:
    """Load the paper's format: 127 occupied, 195 free, 208 start, min-pooled ``pool`` x ``pool``."""
    path = Path(path)
    img = _read_gray(path)
    known = np.isin(img, (PAPER_OCCUPIED, PAPER_FREE, PAPER_START))
    if known.mean() < 0.99:
        bad = np.unique(img[~known])[:5].tolist()
        raise MapError(
            f"{path}: not the paper's map format (pixels must be {PAPER_OCCUPIED}/{PAPER_FREE}/{PAPER_START}; "
            f"found values like {bad}); for a plain occupancy image (dark = wall, light = free) give --cell-size METRES"
        )
    h, w = img.shape
    h2, w2 = h // pool, w // pool
    if h2 < 8 or w2 < 8:
        raise MapError(f"{path}: image of {w}x{h} px is too small")
    # Snap stray values to the nearest class so min-pool ordering (occupied < free < start) holds.
    classes = np.array([PAPER_OCCUPIED, PAPER_FREE, PAPER_START])
    snapped = classes[np.abs(img[..., None].astype(int) - classes).argmin(-1)]
    pooled = snapped[: h2 * pool, : w2 * pool].reshape(h2, pool, w2, pool).min(axis=(1, 3))
    m = GridMap(
        occupied=pooled == PAPER_OCCUPIED,
        start_mask=pooled == PAPER_START,
        cell_size=PAPER_CELL_SIZE_M * 2 / pool,
        name=path.stem,
    )
    return _validate(m, str(path))


def load_occupancy(
    path: str | os.PathLike,
    cell_size: float,
    start_xy_m: tuple[float, float] | None = None,
    start_size_m: float = 5.0,
) -> GridMap:
    """Load a plain occupancy grid: PNG (dark < 128 = wall) or NPY (nonzero = wall), any size.

    Plain files carry no start region, so it is a square of ``start_size_m`` around ``start_xy_m``
    (metres, x right, y down), or around the free cell nearest the map centre when not given.
    """
    path = Path(path)
    if cell_size is None or cell_size <= 0:
        raise MapError(f"{path}: a plain occupancy map needs a positive cell size in metres")
    if path.suffix.lower() == ".npy":
        if not path.exists():
            raise MapError(f"{path}: file not found")
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # numpy raises several types for corrupt files
            raise MapError(f"{path}: not a readable .npy array ({exc})") from None
        if arr.ndim != 2:
            raise MapError(f"{path}: expected a 2-D array, got shape {arr.shape}")
        occupied = arr != 0
    else:
        occupied = _read_gray(path) < 128
    h, w = occupied.shape
    if start_xy_m is None:
        rows, cols = np.nonzero(~occupied)
        if len(rows) == 0:
            raise MapError(f"{path}: the map has no free space")
        i = int(np.argmin((rows - h / 2) ** 2 + (cols - w / 2) ** 2))
        r, c = int(rows[i]), int(cols[i])
    else:
        c, r = int(start_xy_m[0] / cell_size), int(start_xy_m[1] / cell_size)
        if not (0 <= r < h and 0 <= c < w):
            raise MapError(f"{path}: start {start_xy_m} m lies outside the {w * cell_size}x{h * cell_size} m map")
        if occupied[r, c]:
            raise MapError(f"{path}: start {start_xy_m} m lies in a wall")
    half = max(0, int(round(start_size_m / cell_size / 2)))
    start = np.zeros_like(occupied)
    start[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = True
    start &= ~occupied
    # keep only the part of the square connected to the chosen cell
    _, labels = cv2.connectedComponents(start.astype(np.uint8), connectivity=8)
    start = labels == labels[r, c]
    return _validate(GridMap(occupied, start, cell_size, path.stem), str(path))


def load_map(path: str | os.PathLike, cell_size: float | None = None,
             start_xy: tuple[float, float] | None = None) -> GridMap:
    """Load any supported map: a map_server YAML (resampled to ``cell_size``, default 0.4 m), the
    paper's PNG when it looks like one, else a plain occupancy grid; ``start_xy`` (map frame,
    metres: x right, y up from the map's lower-left corner or the YAML's origin) moves the start."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        from world.rosmap import load_ros_map

        return load_ros_map(path, PAPER_CELL_SIZE_M if cell_size is None else cell_size, start_xy)
    m = _load_grid(path, cell_size)
    return m if start_xy is None else start_region(m, start_xy, 5.0, str(path))


def _load_grid(path: Path, cell_size: float | None) -> GridMap:
    if path.suffix.lower() == ".png" and cell_size is None:
        return load_paper_png(path)
    if cell_size is None:
        raise MapError(f"{path}: plain occupancy maps need --cell-size (metres per cell)")
    return load_occupancy(path, cell_size)


MAP_SUFFIXES = (".png", ".npy", ".yaml", ".yml")


def map_files(folder: str | os.PathLike) -> list[Path]:
    """The map files of a folder (the paper's PNGs, plain NPYs, map_server YAMLs), in natural name
    order (1, 2, ..., 10, ...; other names after the numbered ones, alphabetically)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MapError(f"{folder}: not a folder of maps")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in MAP_SUFFIXES),
                   key=lambda p: (0, len(p.stem), p.stem) if p.stem.isdigit() else (1, 0, p.stem))
    if not files:
        raise MapError(f"{folder}: no maps in it (.png, .npy or map_server .yaml)")
    return files


# --------------------------------------------------------------------------------------------
# Procedural dungeon generator
# --------------------------------------------------------------------------------------------


def generate_dungeon(
    seed: int,
    size_m: float = 100.0,
    cell_size: float = PAPER_CELL_SIZE_M,
    block_m: float = 5.0,
    free_fraction: tuple[float, float] = (0.35, 0.40),
) -> GridMap:
    """A seeded dungeon of the paper's kind: rooms on a 5 m block grid joined by 1-block corridors.

    The paper's maps are built from 5 m blocks (25 px at 0.2 m) with a 1-block margin, a start
    block inside one room, and about 35-40 % free space; this reproduces those statistics so
    training and tests need no shipped data.
    """
    rng = np.random.default_rng(seed)
    nb = int(round(size_m / block_m))  # blocks per side
    target = rng.uniform(*free_fraction)
    blocks = np.zeros((nb, nb), bool)  # True = free
    rooms: list[tuple[int, int, int, int]] = []  # r0, c0, r1, c1 inclusive, in blocks
    lo, hi = 1, nb - 2  # keep a 1-block wall margin

    def carve_room() -> tuple[int, int, int, int] | None:
        for _ in range(50):
            h, w = int(rng.integers(2, 5)), int(rng.integers(2, 6))
            if rng.random() < 0.5:
                h, w = w, h
            r0 = int(rng.integers(lo, hi - h + 2))
            c0 = int(rng.integers(lo, hi - w + 2))
            r1, c1 = r0 + h - 1, c0 + w - 1
            # rooms keep one wall block between them, like the paper's maps
            if blocks[max(lo, r0 - 1) : r1 + 2, max(lo, c0 - 1) : c1 + 2].any():
                continue
            blocks[r0 : r1 + 1, c0 : c1 + 1] = True
            return r0, c0, r1, c1
        return None

    def carve_corridor(a: tuple[int, int], b: tuple[int, int]) -> None:
        (ra, ca), (rb, cb) = a, b
        if rng.random() < 0.5:
            blocks[min(ra, rb) : max(ra, rb) + 1, ca] = True
            blocks[rb, min(ca, cb) : max(ca, cb) + 1] = True
        else:
            blocks[ra, min(ca, cb) : max(ca, cb) + 1] = True
            blocks[min(ra, rb) : max(ra, rb) + 1, cb] = True

    def room_cell(room: tuple[int, int, int, int]) -> tuple[int, int]:
        r0, c0, r1, c1 = room
        return int(rng.integers(r0, r1 + 1)), int(rng.integers(c0, c1 + 1))

    for _ in range(200):
        if blocks.mean() >= target:
            break
        room = carve_room()
        if room is None:
            # no space for another room: add a loop corridor between two rooms instead
            if len(rooms) >= 2:
                i, j = rng.choice(len(rooms), 2, replace=False)
                carve_corridor(room_cell(rooms[i]), room_cell(rooms[j]))
            continue
        if rooms:
            # join to the nearest existing room: a tree of corridors keeps every room reachable
            cr = ((room[0] + room[2]) / 2, (room[1] + room[3]) / 2)
            d = [abs((q[0] + q[2]) / 2 - cr[0]) + abs((q[1] + q[3]) / 2 - cr[1]) for q in rooms]
            carve_corridor(room_cell(room), room_cell(rooms[int(np.argmin(d))]))
        rooms.append(room)

    # start block: a random block of a random room
    start_room = rooms[int(rng.integers(len(rooms)))]
    sr, sc = room_cell(start_room)
    n = int(round(size_m / cell_size))
    cell_block = np.minimum((np.arange(n) + 0.5) * cell_size // block_m, nb - 1).astype(int)
    occupied = ~blocks[cell_block[:, None], cell_block[None, :]]
    start = (cell_block[:, None] == sr) & (cell_block[None, :] == sc)
    return _validate(GridMap(occupied, start, cell_size, f"dungeon-{seed}"), f"generated map seed {seed}")


def draw_map(m: GridMap, scale: int = 2) -> np.ndarray:
    """An RGB preview: walls dark grey, free light grey, start region green."""
    img = np.full(m.shape + (3,), 200, np.uint8)
    img[m.occupied] = (90, 90, 90)
    img[m.start_mask] = (120, 200, 120)
    return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
