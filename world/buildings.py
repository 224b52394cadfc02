"""Seeded building maps as a SLAM map of them would look: offices and warehouses, in map_server's format.

The paper's dungeons (5 m blocks, 5 m corridors) never test what real buildings do to a planner:
1-2.5 m corridors, 0.8-1 m doors, thin walls, clutter, open halls. These generators draw such
buildings at 0.05 m per pixel (a typical SLAM resolution) with unknown space outside the walls, so
they go through exactly the loading path of a user's own map (``world.rosmap``): classify, resample
to planning cells, start region.

- **office**: a spine corridor and cross corridors (1-2.5 m wide) split the floor into blocks; each
  block is split into rooms of 3-10 m (binary space partition), or left as an open hall with
  pillars; every room gets a 0.8-1 m door onto a corridor or, when it has no corridor side, onto a
  room already connected; some rooms hold clutter (desks, cabinets) away from their walls.
- **warehouse**: rows of shelving racks (1-1.2 m deep) with 1.5-3 m aisles, cross aisles, an office
  corner with doors, pallets in the open area by the loading docks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from world.maps import GridMap, MapError

RESOLUTION_M = 0.05
PX_FREE, PX_WALL, PX_UNKNOWN = 254, 0, 205  # map_saver's trinary shades
STYLES = ("office", "warehouse")


@dataclass(frozen=True)
class Building:
    """A generated building: the image (map_saver shades, row 0 = top), its resolution, origin and start."""

    image: np.ndarray
    resolution: float
    origin_xy: tuple[float, float]
    start_xy: tuple[float, float]
    name: str

    def classes(self) -> np.ndarray:
        out = np.full(self.image.shape, -1, np.int8)
        out[self.image == PX_FREE] = 0
        out[self.image == PX_WALL] = 1
        return out

    def grid(self, cell_size: float = 0.4) -> GridMap:
        from world.rosmap import grid_from_pixels

        return grid_from_pixels(self.classes(), self.resolution, self.origin_xy, cell_size, self.start_xy, self.name,
                                f"generated {self.name}")

    def write(self, path) -> None:
        from world.rosmap import write_pixels

        write_pixels(self.image, self.resolution, self.origin_xy, path, self.start_xy)


class _Canvas:
    """A floor plan drawn in metres (x right, y up from the lower-left corner) onto pixels."""

    def __init__(self, width_m: float, height_m: float, margin_m: float = 1.0):
        self.m = margin_m
        self.w_px = int(round((width_m + 2 * margin_m) / RESOLUTION_M))
        self.h_px = int(round((height_m + 2 * margin_m) / RESOLUTION_M))
        self.img = np.full((self.h_px, self.w_px), PX_UNKNOWN, np.uint8)

    def _px(self, x0: float, y0: float, x1: float, y1: float) -> tuple[slice, slice]:
        c0 = int(round((x0 + self.m) / RESOLUTION_M))
        c1 = int(round((x1 + self.m) / RESOLUTION_M))
        r1 = self.h_px - int(round((y0 + self.m) / RESOLUTION_M))
        r0 = self.h_px - int(round((y1 + self.m) / RESOLUTION_M))
        return slice(max(0, min(r0, r1)), max(0, max(r0, r1))), slice(max(0, min(c0, c1)), max(0, max(c0, c1)))

    def fill(self, rect: tuple[float, float, float, float], value: int) -> None:
        self.img[self._px(*rect)] = value

    def outline(self, rect: tuple[float, float, float, float], t: float) -> None:
        x0, y0, x1, y1 = rect
        h = t / 2
        for r in ((x0 - h, y0 - h, x1 + h, y0 + h), (x0 - h, y1 - h, x1 + h, y1 + h),
                  (x0 - h, y0 - h, x0 + h, y1 + h), (x1 - h, y0 - h, x1 + h, y1 + h)):
            self.fill(r, PX_WALL)


def _split(rect, rng, min_side: float, max_side: float, out: list) -> None:
    """Binary space partition into rooms with sides in [min_side, max_side] where the rect allows."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    big = max(w, h)
    if big > max_side or (big > 2 * min_side + 1 and rng.random() < 0.35):
        if big < 2 * min_side:
            out.append(rect)
            return
        cut = float(rng.uniform(min_side, big - min_side))
        if w >= h:
            _split((x0, y0, x0 + cut, y1), rng, min_side, max_side, out)
            _split((x0 + cut, y0, x1, y1), rng, min_side, max_side, out)
        else:
            _split((x0, y0, x1, y0 + cut), rng, min_side, max_side, out)
            _split((x0, y0 + cut, x1, y1), rng, min_side, max_side, out)
    else:
        out.append(rect)


def _shared_edge(a, b, eps: float = 1e-6):
    """The wall segment two rects share ((x0, y0, x1, y1) of a line), or None."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    for xa, xb in ((ax1, bx0), (ax0, bx1)):
        if abs(xa - xb) < eps:
            lo, hi = max(ay0, by0), min(ay1, by1)
            if hi - lo > 0:
                return (xa, lo, xa, hi)
    for ya, yb in ((ay1, by0), (ay0, by1)):
        if abs(ya - yb) < eps:
            lo, hi = max(ax0, bx0), min(ax1, bx1)
            if hi - lo > 0:
                return (lo, ya, hi, ya)
    return None


def _touch(room, corridor, t: float):
    """The segment of ``room``'s side that faces ``corridor`` across a wall of thickness ~0."""
    x0, y0, x1, y1 = room
    cx0, cy0, cx1, cy1 = corridor
    eps = t + 1e-6
    if abs(y0 - cy1) < eps or abs(y1 - cy0) < eps:
        lo, hi = max(x0, cx0), min(x1, cx1)
        if hi - lo > 0:
            return (lo, y0 if abs(y0 - cy1) < eps else y1, hi, y0 if abs(y0 - cy1) < eps else y1)
    if abs(x0 - cx1) < eps or abs(x1 - cx0) < eps:
        lo, hi = max(y0, cy0), min(y1, cy1)
        if hi - lo > 0:
            return (x0 if abs(x0 - cx1) < eps else x1, lo, x0 if abs(x0 - cx1) < eps else x1, hi)
    return None


def _door(canvas: _Canvas, seg, rng, t: float, width: float | None = None) -> bool:
    """Cut a door of 0.8-1.0 m into wall segment ``seg``; False when the segment is too short."""
    x0, y0, x1, y1 = seg
    length = max(x1 - x0, y1 - y0)
    width = float(rng.uniform(0.8, 1.0)) if width is None else width
    if length < width + 0.4:
        return False
    at = float(rng.uniform(0.2, length - width - 0.2))
    h = t  # cut through the whole wall thickness
    if y0 == y1:
        canvas.fill((x0 + at, y0 - h, x0 + at + width, y0 + h), PX_FREE)
    else:
        canvas.fill((x0 - h, y0 + at, x0 + h, y0 + at + width), PX_FREE)
    return True


def _clutter(canvas: _Canvas, room, rng, keep_off: float = 1.0) -> None:
    x0, y0, x1, y1 = room
    if x1 - x0 < 2 * keep_off + 1 or y1 - y0 < 2 * keep_off + 1:
        return
    for _ in range(int(rng.integers(1, 4))):
        w, h = float(rng.uniform(0.5, 1.5)), float(rng.uniform(0.5, 1.2))
        ax0, ax1 = x0 + keep_off, x1 - keep_off - w
        ay0, ay1 = y0 + keep_off, y1 - keep_off - h
        if ax1 <= ax0 or ay1 <= ay0:
            continue
        bx, by = float(rng.uniform(ax0, ax1)), float(rng.uniform(ay0, ay1))
        canvas.fill((bx, by, bx + w, by + h), PX_WALL)


def generate_office(seed: int, size_m: tuple[float, float] | None = None) -> Building:
    """A seeded office floor (see the module docstring); ``size_m`` (width, height) default 30-60 m."""
    rng = np.random.default_rng(seed)
    W, H = size_m if size_m is not None else (float(rng.uniform(30, 60)), float(rng.uniform(30, 60)))
    if min(W, H) < 12:
        raise MapError(f"an office needs at least 12 m x 12 m, got {W:g} x {H:g}")
    t = float(rng.uniform(0.1, 0.15))  # wall thickness
    cv = _Canvas(W, H)
    cv.fill((0, 0, W, H), PX_FREE)
    horizontal = W >= H
    L, S = (W, H) if horizontal else (H, W)  # along / across the spine
    spine_w = float(rng.uniform(1.2, 2.5))
    spine_at = float(rng.uniform(0.35, 0.65)) * S
    n_cross = max(1, int(L // 18))
    cross_at = sorted(float(v) for v in rng.uniform(0.1, 0.9, n_cross) * L)
    cross_at = [c for i, c in enumerate(cross_at) if i == 0 or c - cross_at[i - 1] > 8]
    cross_w = [float(rng.uniform(1.0, 2.5)) for _ in cross_at]

    def rect(a0, s0, a1, s1):  # (along, across) -> (x, y)
        return (a0, s0, a1, s1) if horizontal else (s0, a0, s1, a1)

    corridors = [rect(0, spine_at - spine_w / 2, L, spine_at + spine_w / 2)]
    corridors += [rect(c - w / 2, 0, c + w / 2, S) for c, w in zip(cross_at, cross_w)]
    cuts = [0.0] + [v for c, w in zip(cross_at, cross_w) for v in (c - w / 2, c + w / 2)] + [L]
    blocks = []
    for i in range(0, len(cuts), 2):
        a0, a1 = cuts[i], cuts[i + 1]
        if a1 - a0 < 3:
            continue
        blocks.append(rect(a0, 0, a1, spine_at - spine_w / 2))
        blocks.append(rect(a0, spine_at + spine_w / 2, a1, S))
    rooms: list[tuple] = []
    halls: list[tuple] = []
    for b in blocks:
        bw, bh = b[2] - b[0], b[3] - b[1]
        if min(bw, bh) < 3:
            continue
        if rng.random() < 0.15 and max(bw, bh) <= 24:
            halls.append(b)
        else:
            _split(b, rng, 3.0, 10.0, rooms)
    for r in rooms + halls:
        cv.outline(r, t)
    cv.outline((0, 0, W, H), 2 * t)
    # doors: onto a corridor where a room has a corridor side, else onto a connected neighbour
    connected = [False] * len(rooms)
    for k, r in enumerate(rooms):
        sides = [s for s in (_touch(r, c, t) for c in corridors) if s is not None]
        rng.shuffle(sides)
        for s in sides[: 1 + int(rng.random() < 0.2)]:
            connected[k] |= _door(cv, s, rng, t)
    for h in halls:
        sides = [s for s in (_touch(h, c, t) for c in corridors) if s is not None]
        for s in sides[:3]:
            _door(cv, s, rng, t)
        x0, y0, x1, y1 = h  # pillars every 4-6 m
        step = float(rng.uniform(4, 6))
        for px in np.arange(x0 + step, x1 - 1, step):
            for py in np.arange(y0 + step, y1 - 1, step):
                cv.fill((px - 0.25, py - 0.25, px + 0.25, py + 0.25), PX_WALL)
    for _ in range(len(rooms)):
        if all(connected):
            break
        for k, r in enumerate(rooms):
            if connected[k]:
                continue
            for j in rng.permutation(len(rooms)):
                if connected[j]:
                    seg = _shared_edge(r, rooms[j])
                    if seg is not None and _door(cv, seg, rng, t):
                        connected[k] = True
                        break
    for k, r in enumerate(rooms):
        if connected[k] and rng.random() < 0.4:
            _clutter(cv, r, rng)
    # start: in the spine corridor near one end, or in a room
    if rng.random() < 0.5 or not rooms:
        a = float(rng.uniform(1.5, 4.0)) if rng.random() < 0.5 else L - float(rng.uniform(1.5, 4.0))
        sx, sy = (a, spine_at) if horizontal else (spine_at, a)
    else:
        ok = [r for k, r in enumerate(rooms) if connected[k]]
        r = ok[int(rng.integers(len(ok)))]
        sx, sy = (r[0] + r[2]) / 2, (r[1] + r[3]) / 2
        cv.fill((sx - 0.6, sy - 0.6, sx + 0.6, sy + 0.6), PX_FREE)  # clear of clutter
    return Building(cv.img, RESOLUTION_M, (-cv.m, -cv.m), (round(sx, 2), round(sy, 2)), f"office-{seed}")


def generate_warehouse(seed: int, size_m: tuple[float, float] | None = None) -> Building:
    """A seeded warehouse (see the module docstring); ``size_m`` (width, height) default 30-60 x 40-80 m."""
    rng = np.random.default_rng(seed)
    W, H = size_m if size_m is not None else (float(rng.uniform(30, 60)), float(rng.uniform(40, 80)))
    if min(W, H) < 20:
        raise MapError(f"a warehouse needs at least 20 m x 20 m, got {W:g} x {H:g}")
    t = float(rng.uniform(0.15, 0.3))
    cv = _Canvas(W, H)
    cv.fill((0, 0, W, H), PX_FREE)
    cv.outline((0, 0, W, H), t)
    dock = float(rng.uniform(6, 10))  # open strip by the docks (bottom)
    office_w, office_h = float(rng.uniform(8, 14)), float(rng.uniform(6, 9))
    # office corner (top-left): rooms along the top wall, a door each onto the hall
    ox0, oy0 = 0.0, H - office_h
    rooms: list[tuple] = []
    _split((ox0, oy0, ox0 + office_w, H), rng, 3.0, 6.0, rooms)
    for r in rooms:
        cv.outline(r, t)
    hall = (ox0, 0, W, oy0)
    for r in rooms:
        seg = _touch(r, (ox0 + office_w, oy0, W, H), t) or _touch(r, hall, t)
        if seg is None or not _door(cv, seg, rng, t):
            for q in rooms:
                seg = _shared_edge(r, q)
                if q is not r and seg is not None and _door(cv, seg, rng, t):
                    break
    # racks: rows along x, from above the docks to below the office / top wall
    rack_d = float(rng.uniform(1.0, 1.2))
    aisle = float(rng.uniform(1.5, 3.0))
    cross = float(rng.uniform(2.0, 3.0))
    end_gap = float(rng.uniform(2.5, 4.0))
    y = dock
    top = H - end_gap
    n_seg = int(rng.integers(2, 4))
    while y + rack_d < top:
        x_lo = end_gap if y + rack_d < oy0 - end_gap else ox0 + office_w + end_gap
        x_hi = W - end_gap
        if x_hi - x_lo > 4:
            seg_len = (x_hi - x_lo - (n_seg - 1) * cross) / n_seg
            for k in range(n_seg):
                a = x_lo + k * (seg_len + cross)
                if seg_len > 1:
                    cv.fill((a, y, a + seg_len, y + rack_d), PX_WALL)
        y += rack_d + aisle
    for _ in range(int(rng.integers(3, 9))):  # pallets in the dock strip
        px, py = float(rng.uniform(2, W - 3)), float(rng.uniform(2.5, dock - 2.5))
        cv.fill((px, py, px + 1.2, py + 1.0), PX_WALL)
    sx, sy = float(rng.uniform(3, W - 3)), 1.2
    cv.fill((sx - 0.6, sy - 0.6, sx + 0.6, sy + 0.6), PX_FREE)
    return Building(cv.img, RESOLUTION_M, (-cv.m, -cv.m), (round(sx, 2), round(sy, 2)), f"warehouse-{seed}")


def generate_building(style: str, seed: int, size_m: tuple[float, float] | None = None) -> Building:
    if style == "office":
        return generate_office(seed, size_m)
    if style == "warehouse":
        return generate_warehouse(seed, size_m)
    raise MapError(f"unknown building style {style!r}; choose one of {', '.join(STYLES)}")
