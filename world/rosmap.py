"""ROS map_server maps (YAML + PGM/PNG) in and out, resampled to the planning cell size.

Read as map_server defines them (nav2_map_server's map_io): ``image`` (relative to the YAML),
``resolution`` (m per pixel), ``origin`` [x, y, yaw] = the map-frame pose of the image's lower-left
pixel (x right, y up; image row 0 is the top; a yaw is warned about and ignored, as most of ROS
does), ``negate``, ``occupied_thresh``, ``free_thresh`` and ``mode``: occupancy p = (255 - v) / 255
(v / 255 when negated; colour averaged); p > occupied_thresh is a wall, p < free_thresh free. Where
bwexplore must decide what map_server leaves graded: ``scale``'s in-between pixels (map_server:
occupancy 1..99) and transparent pixels are unknown here, and ``raw`` (the pixel is the
OccupancyGrid value, 0..100, above that unknown) is thresholded in percent, because exploration
needs each cell free, wall or unknown.

Unknown cells are neither free nor walls to see through: they block motion and sight (as walls do)
and never count as space to explore. Resampling to the planning cells (0.4 m default) is
conservative for walls and fair to passages: a cell is a wall when any wall pixel falls in it (a
one-pixel wall stays closed), else free when at least as many of its pixels are free as unknown;
walls are then closed diagonally (two wall cells touching only at a corner get a third) so no
straight segment slips between them. A 0.8 m door keeps at least one free 0.4 m cell, so it is
passable. Free space not connected to the start is dropped (no robot could reach it).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numba as nb
import numpy as np

from world.maps import GridMap, MapError, free_component, start_region

WALL, FREE, UNKNOWN = 1, 0, -1
MODES = ("trinary", "scale", "raw")
START_KEY = "bwexplore_start"  # an optional [x, y] in the YAML: where the team starts (map_server ignores it)


@dataclass(frozen=True)
class RosMapMeta:
    """The YAML's fields, checked."""

    image: Path
    resolution: float
    origin: tuple[float, float, float]
    negate: bool = False
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    mode: str = "trinary"
    start: tuple[float, float] | None = None


def read_meta(path: str | os.PathLike) -> RosMapMeta:
    import yaml

    path = Path(path)
    if not path.exists():
        raise MapError(f"{path}: file not found")
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: not a readable YAML file ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise MapError(f"{path}: a map YAML must be a mapping with image, resolution and origin")
    for key in ("image", "resolution", "origin"):
        if key not in doc:
            raise MapError(f"{path}: missing '{key}' (a map_server YAML needs image, resolution and origin)")

    def number(key: str, default: float | None = None) -> float:
        v = doc.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MapError(f"{path}: '{key}' must be a finite number, got {v!r}")
        return float(v)

    res = number("resolution")
    if res <= 0:
        raise MapError(f"{path}: 'resolution' must be positive (metres per pixel), got {res}")
    origin = doc["origin"]
    if not (isinstance(origin, (list, tuple)) and len(origin) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)):
        raise MapError(f"{path}: 'origin' must be [x, y, yaw] in metres and radians, got {origin!r}")
    occ, free = number("occupied_thresh", 0.65), number("free_thresh", 0.196)
    if not (0.0 <= free <= occ <= 1.0):
        raise MapError(f"{path}: thresholds must satisfy 0 <= free_thresh ({free}) <= occupied_thresh ({occ}) <= 1")
    mode = str(doc.get("mode", "trinary")).lower()
    if mode not in MODES:
        raise MapError(f"{path}: 'mode' must be one of {', '.join(MODES)}, got {doc.get('mode')!r}")
    negate = doc.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise MapError(f"{path}: 'negate' must be 0 or 1, got {negate!r}")
    start = doc.get(START_KEY)
    if start is not None and not (isinstance(start, (list, tuple)) and len(start) == 2
                                  and all(isinstance(v, (int, float)) for v in start)):
        raise MapError(f"{path}: '{START_KEY}' must be [x, y] in metres, got {start!r}")
    image = Path(str(doc["image"]))
    if not image.is_absolute():
        image = path.parent / image
    o = [float(v) for v in origin]
    if o[2] != 0.0:
        import sys

        print(f"warning: {path}: origin yaw {o[2]:g} rad is ignored (as most of ROS does): the map is used unrotated",
              file=sys.stderr)
    return RosMapMeta(image, res, (o[0], o[1], o[2]), bool(negate), occ, free, mode,
                      None if start is None else (float(start[0]), float(start[1])))


def classify_pixels(meta: RosMapMeta, source: str = "") -> np.ndarray:
    """(H, W) int8 per image pixel: 1 wall, 0 free, -1 unknown (image row 0 = the top)."""
    if not meta.image.exists():
        raise MapError(f"{source or meta.image}: the map's image file {meta.image} is not found")
    raw = cv2.imread(str(meta.image), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise MapError(f"{meta.image}: not a readable image (PGM or PNG expected)")
    if raw.dtype == np.uint16:
        raw = (raw // 257).astype(np.uint8)
    if raw.dtype != np.uint8:
        raise MapError(f"{meta.image}: expected 8-bit pixels, got {raw.dtype}")
    alpha = None
    if raw.ndim == 3:
        if raw.shape[2] == 4:
            alpha = raw[..., 3]
        value = raw[..., :3].astype(np.float64).mean(axis=2)
    else:
        value = raw.astype(np.float64)
    out = np.full(value.shape, UNKNOWN, np.int8)
    if meta.mode == "raw":
        out[(value <= 100) & (value >= meta.occupied_thresh * 100)] = WALL
        out[(value <= 100) & (value <= meta.free_thresh * 100)] = FREE
        return out
    p = value / 255.0 if meta.negate else (255.0 - value) / 255.0
    out[p > meta.occupied_thresh] = WALL
    out[p < meta.free_thresh] = FREE
    if alpha is not None and meta.mode == "scale":  # map_server: scale mode reads transparency as unknown
        out[alpha < 255] = UNKNOWN
    return out


def resample(pixels: np.ndarray, resolution: float, cell_size: float) -> np.ndarray:
    """Pixels (1 wall / 0 free / -1 unknown, row 0 = top) to cells of ``cell_size`` metres, anchored at
    the lower-left corner (the origin stays exact); cells past the image's top or right edge that it
    only partly covers count only the pixels they hold."""
    h, w = pixels.shape
    f = cell_size / resolution
    if f < 1 - 1e-9:
        raise MapError(f"planning cell size {cell_size} m is finer than the map's {resolution} m pixels")
    hc, wc = int(math.ceil(h / f - 1e-9)), int(math.ceil(w / f - 1e-9))

    def spans(n_px: int, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
        k = np.arange(n_px)  # pixel index from the lower-left corner
        first = np.minimum((k * resolution / cell_size + 1e-9).astype(np.int64), n_cells - 1)
        last = np.minimum((((k + 1) * resolution - 1e-9) / cell_size).astype(np.int64), n_cells - 1)
        return first, last

    fi = int(round(f))
    if abs(f - fi) < 1e-9:  # whole pixels per cell (the usual case): count by reshaping, no index arrays
        pad = np.full((hc * fi, wc * fi), 127, np.int8)  # 127: no pixel (past the image's top or right edge)
        pad[hc * fi - h:, :w] = pixels
        blocks = pad.reshape(hc, fi, wc, fi)
        counts = np.stack([(blocks == cls).sum(axis=(1, 3)) for cls in (WALL, FREE, UNKNOWN)])
        return _classify(counts)
    rf, rl = spans(h, hc)  # pixel rows counted from the bottom: the cell rows they overlap
    cf, cl = spans(w, wc)
    bottom_up = pixels[::-1]  # counted bottom-up, so the grid is flipped back below
    R0, C0 = np.meshgrid(rf, cf, indexing="ij")
    R1, C1 = np.meshgrid(rl, cl, indexing="ij")
    counts = np.zeros((3, hc * wc), np.int64)  # wall, free, unknown pixels overlapping each cell
    # each pixel counts once in every cell it overlaps (up to four where it straddles cell edges)
    for rr, cc, keep in ((R0, C0, None), (R1, C0, R1 != R0), (R0, C1, C1 != C0), (R1, C1, (R1 != R0) & (C1 != C0))):
        flat = (rr * wc + cc).ravel()
        vals = bottom_up.ravel()
        if keep is not None:
            k = keep.ravel()
            flat, vals = flat[k], vals[k]
        for plane, cls in enumerate((WALL, FREE, UNKNOWN)):
            counts[plane] += np.bincount(flat, weights=(vals == cls), minlength=hc * wc).astype(np.int64)
    return _classify(counts.reshape(3, hc, wc)[:, ::-1])


def _classify(counts: np.ndarray) -> np.ndarray:
    """Cells from their (wall, free, unknown) pixel counts, row 0 = top (see the module docstring)."""
    hc, wc = counts.shape[1:]
    wall = open_jambs(counts[0] > 0, counts[0] / np.maximum(1, counts.sum(0)))
    free = ~wall & (counts[1] > 0) & (counts[1] >= counts[2])
    cells = np.full((hc, wc), UNKNOWN, np.int8)
    cells[free] = FREE
    cells[wall] = WALL
    return cells


JAMB_COVERAGE = 0.5  # a wall cell less than half wall, at the end of a wall, is a door's jamb


def open_jambs(wall: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """Give doors back the cells their jambs took: a wall cell with less than JAMB_COVERAGE of its
    area wall becomes free when that joins nothing that was apart (the open cells around it form one
    run: the end of a wall, with the door on one side) and the wall it ends goes on beside it (a
    wall cell that is no candidate itself, so pillars and furniture made of thin cells stay). Without this a 0.8 m door,
    wherever it falls between 0.4 m cells, keeps a single free cell in most placements, and a range
    sensor sees through a one-cell gap only straight on. A wall's middle cells (open on two sides, or
    between two wall cells) and corners stay walls, so no wall is ever opened, only shortened at a free end; cells are
    taken one at a time, each tested on the walls left by the ones before."""
    out = wall.copy()
    _open_jambs(out, coverage, JAMB_COVERAGE)
    return out


_RING = np.array([(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)], np.int64)


@nb.njit(cache=True, nogil=True)
def _one_open_group(wall, r, c) -> bool:
    """Do the open cells around wall cell (r, c) form one run around it? Consecutive ring cells touch
    side by side; two cells touching only at a corner beside (r, c) squeeze between walls, which
    ``close_diagonals`` forbids, so they do not count as joined. One run: freeing (r, c) joins
    nothing that was apart."""
    h, w = wall.shape
    opened = np.zeros(8, np.bool_)
    for k in range(8):
        rr, cc = r + _RING[k, 0], c + _RING[k, 1]
        opened[k] = 0 <= rr < h and 0 <= cc < w and not wall[rr, cc]
    runs = 0
    for k in range(8):
        if opened[k] and not opened[k - 1]:  # k - 1 = -1 wraps to the last ring cell
            runs += 1
    return runs == 1  # all open (runs == 0) is a speck of its own: an obstacle, never a jamb


@nb.njit(cache=True, nogil=True)
def _open_jambs(wall, coverage, limit):
    h, w = wall.shape
    cand = np.zeros((h, w), np.bool_)
    for r in range(h):  # the ends of walls as drawn (never the cells a freed end exposes)
        for c in range(w):
            n = r == 0 or wall[r - 1, c]
            s_ = r == h - 1 or wall[r + 1, c]
            w_ = c == 0 or wall[r, c - 1]
            e = c == w - 1 or wall[r, c + 1]
            inside = (n and s_) or (w_ and e)  # the middle of a wall line (the map's edge counts as wall)
            cand[r, c] = wall[r, c] and coverage[r, c] < limit and not inside and _one_open_group(wall, r, c)
    for r in range(h):
        for c in range(w):
            if not cand[r, c] or not _one_open_group(wall, r, c):  # still safe beside the ones freed before
                continue
            anchored = False  # the wall it ends goes on (a side neighbour that is no candidate): a pillar or
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):  # a desk, all of whose cells are thin, stays
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w and wall[rr, cc] and not cand[rr, cc]:
                    anchored = True
            if anchored:
                wall[r, c] = False


def close_diagonals(blocked: np.ndarray) -> np.ndarray:
    """Make blocked space 4-connected: where two blocked cells touch only at a corner, block one
    of the two free cells beside them (the upper one), so no 8-connected path or segment slips
    through a diagonal wall."""
    b = blocked.copy()
    for _ in range(64):
        a, bb, c, d = b[:-1, :-1], b[:-1, 1:], b[1:, :-1], b[1:, 1:]
        p1 = a & d & ~bb & ~c  # blocked on the main diagonal: block the top-right one
        p2 = bb & c & ~a & ~d  # on the anti-diagonal: block the top-left one
        if not (p1.any() or p2.any()):
            return b
        b[:-1, 1:] |= p1
        b[:-1, :-1] |= p2
    return b


def load_ros_map(path: str | os.PathLike, cell_size: float = 0.4, start_xy: tuple[float, float] | None = None,
                 start_size_m: float = 5.0) -> GridMap:
    """A map_server map as a GridMap at ``cell_size`` metres per cell, its start region a
    ``start_size_m`` square around ``start_xy`` (map frame, metres; default: the YAML's
    ``bwexplore_start``, else the most open point of the largest free area)."""
    path = Path(path)
    meta = read_meta(path)
    if not (isinstance(cell_size, (int, float)) and math.isfinite(cell_size) and cell_size > 0):
        raise MapError(f"{path}: the planning cell size must be a positive number of metres, got {cell_size!r}")
    pixels = classify_pixels(meta, str(path))
    return grid_from_pixels(pixels, meta.resolution, meta.origin[:2], cell_size,
                            start_xy if start_xy is not None else meta.start, path.stem, str(path), start_size_m)


def grid_from_pixels(pixels: np.ndarray, resolution: float, origin_xy: tuple[float, float], cell_size: float,
                     start_xy: tuple[float, float] | None, name: str, source: str,
                     start_size_m: float = 5.0) -> GridMap:
    """Classified pixels (1 wall, 0 free, -1 unknown; row 0 = top) as a GridMap of ``cell_size`` cells."""
    if not (pixels == FREE).any():
        raise MapError(f"{source}: the map has no free space (check negate and the thresholds)")
    cells = resample(pixels, resolution, cell_size)
    blocked = close_diagonals(cells != FREE)
    if blocked.all():
        raise MapError(f"{source}: no free space is left at {cell_size} m cells (try a smaller --cell-size)")
    gm = GridMap(blocked, np.zeros_like(blocked), cell_size, name, origin_xy=(float(origin_xy[0]), float(origin_xy[1])),
                 unknown=blocked & (cells == UNKNOWN))
    xy = start_xy if start_xy is not None else most_open_point(gm)
    return start_region(gm, xy, start_size_m, source, drop_unreachable=True)


def most_open_point(gm: GridMap) -> tuple[float, float]:
    """The free cell of the largest free area farthest from any wall (map frame, metres)."""
    from world.placement import clearance

    comp = free_component(~gm.occupied, None)
    clear = np.where(comp, clearance(~gm.occupied), -1.0)
    r, c = np.unravel_index(int(np.argmax(clear)), clear.shape)
    return gm.cell_to_xy(int(r), int(c))


def write_ros_map(gm: GridMap, path: str | os.PathLike, start_xy: tuple[float, float] | None = None) -> Path:
    """Write ``gm`` as map_server YAML + PGM (254 free, 0 wall, 205 unknown; trinary, 0.65 / 0.196)."""
    path = Path(path)
    img = np.full(gm.shape, 254, np.uint8)
    img[gm.occupied] = 0
    if gm.unknown is not None:
        img[gm.unknown] = 205
    return write_pixels(img, gm.cell_size, gm.origin_xy, path, start_xy)


def write_pixels(img: np.ndarray, resolution: float, origin_xy: tuple[float, float], path: Path,
                 start_xy: tuple[float, float] | None = None) -> Path:
    """A uint8 image (254 free, 0 wall, 205 unknown; row 0 = top) as map_server YAML + PGM."""
    path = Path(path)
    pgm = path.with_suffix(".pgm")
    if not cv2.imwrite(str(pgm), img):
        raise MapError(f"{pgm}: could not write the image (does the folder exist and is it writable?)")
    lines = [f"image: {pgm.name}", "mode: trinary", f"resolution: {resolution:g}",
             f"origin: [{origin_xy[0]:g}, {origin_xy[1]:g}, 0.0]", "negate: 0", "occupied_thresh: 0.65",
             "free_thresh: 0.196"]
    if start_xy is not None:
        lines.append(f"{START_KEY}: [{start_xy[0]:g}, {start_xy[1]:g}]")
    path.write_text("\n".join(lines) + "\n")
    return path
