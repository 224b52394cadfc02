"""The compiled ray caster against a slow, obviously correct reference.

Reference: a cell within range is visible when a straight segment from the robot's cell centre to
a point of the cell, sampled every 0.01 cells, meets no wall before entering the cell (a wall
cell is then seen as the first wall met). With only the cell's centre as target point this is
the strict reference; with a 5 x 5 grid of points in the cell it is the generous one. The caster
(a fan of rays traversing the grid) must see every cell the strict reference sees and no
cell the generous one does not, allowing 1 % of the cells at grazing corners; on open ground
it sees every cell of the disk not within one cell of the range circle.
"""

import math

import numpy as np
import pytest

from world.geometry import cast_rays, ray_table
from world.sensing import RangeSensor
from world.world import WorldConfig


def reference_scan(occ, r, c, R, points=(0.5,)):
    rad = int(math.floor(R))
    out = np.full((2 * rad + 1, 2 * rad + 1), -1, np.int8)
    h, w = occ.shape
    for dr in range(-rad, rad + 1):
        for dc in range(-rad, rad + 1):
            if dr * dr + dc * dc > R * R:
                continue
            tr, tc = r + dr, c + dc
            if not (0 <= tr < h and 0 <= tc < w):
                continue
            for py in points:
                for px in points:
                    if segment_reaches(occ, r, c, tr, tc, py, px):
                        out[dr + rad, dc + rad] = 1 if occ[tr, tc] else 0
    return out


def segment_reaches(occ, r, c, tr, tc, py, px):
    """The segment's samples k = 0..n, in order: it reaches the target when the first sample that is
    in the target cell or in a wall is in the target cell (or none is). All samples at once, with
    the same arithmetic as a loop over k (a loop in Python made each random map take 4 s)."""
    ty, tx = tr + py - (r + 0.5), tc + px - (c + 0.5)
    n = max(1, int(math.hypot(ty, tx) / 0.01))
    k = np.arange(n + 1)
    cr, cc = np.floor(r + 0.5 + ty * k / n).astype(int), np.floor(c + 0.5 + tx * k / n).astype(int)
    at = (cr == tr) & (cc == tc)
    stop = at | occ[cr, cc]  # every sample lies between two points of the map: no index leaves it
    return not stop.any() or bool(at[np.argmax(stop)])


@pytest.mark.parametrize("seed", range(4))
def test_caster_matches_reference_on_random_maps(seed):
    rng = np.random.default_rng(seed)
    occ = rng.random((60, 60)) < 0.06
    r, c = rng.integers(15, 45, 2)
    occ[r, c] = False
    R = 12.0
    fast, origin = cast_rays(occ, (int(r), int(c)), R)
    strict = reference_scan(occ, int(r), int(c), R) >= 0
    generous = reference_scan(occ, int(r), int(c), R, points=(0.1, 0.3, 0.5, 0.7, 0.9)) >= 0
    seen = fast >= 0
    assert strict.sum() > 100
    missed = (strict & ~seen).sum()
    extra = (seen & ~generous).sum()
    assert missed + extra <= 0.01 * seen.sum(), f"missed {missed}, extra {extra} of {seen.sum()}"
    # a wall is never reported where the map is free, nor free where it is a wall
    rr, cc = np.nonzero(fast >= 0)
    truth = occ[rr + origin[0], cc + origin[1]]
    assert np.array_equal(fast[rr, cc] == 1, truth)


def test_open_ground_sees_full_disk():
    occ = np.zeros((80, 80), bool)
    R = 20.0
    fast, _ = cast_rays(occ, (40, 40), R)
    rad = int(R)
    dr, dc = np.mgrid[-rad : rad + 1, -rad : rad + 1]
    d = np.hypot(dr, dc)
    assert (fast[d <= R - 1] == 0).all()
    assert (fast[d > R + 0.01] == -1).all()


def test_rays_stop_at_first_wall():
    occ = np.zeros((50, 50), bool)
    occ[:, 30] = True  # a wall at column 30; robot at column 20
    fast, (r0, c0) = cast_rays(occ, (25, 20), 15.0)
    cols = np.arange(fast.shape[1]) + c0
    assert (fast[:, cols > 30] == -1).all()
    assert (fast[15, cols == 30] == 1).all()


def slow_ray_table(range_cells):
    """The scalar loop ray_table was before it was vectorised (commit fb6c393), kept as its reference."""
    n_rays = int(math.ceil(2 * math.pi * range_cells * 2))
    step = 0.02
    n_samples = int(math.ceil(range_cells / step)) + 1
    rays = []
    for k in range(n_rays):
        a = 2 * math.pi * k / n_rays
        ca, sa = math.cos(a), math.sin(a)
        cells = []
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


_CFG = WorldConfig()
_CELL = RangeSensor().cell_size


# Every range the simulator builds a table for (several name the same value), and the tests' own.
_RANGES = {
    "sensor-default": RangeSensor().range_cells,  # 20 m / 0.4 m = 50 cells
    "world-sensor": _CFG.sensor_range_m / _CELL,  # what World gives its RangeSensor
    "utility-radius": _CFG.utility_radius_m / _CELL,  # TruthGraph's visibility radius, 16 m / 0.4 m = 40 cells
    "caster-tests": 12.0, "wall-test": 15.0, "open-ground": 20.0,
    "tiny": 0.3, "one": 1.0, "half": 2.5, "odd": 7.49, "near-whole": 19.999,
}


@pytest.mark.parametrize("range_cells", sorted(set(_RANGES.values())))
def test_ray_table_equals_slow_reference(range_cells):
    ray_table.cache_clear()  # build it here, not whatever an earlier test left cached
    offsets, lengths = ray_table(float(range_cells))
    ref_offsets, ref_lengths = slow_ray_table(float(range_cells))
    assert offsets.dtype == ref_offsets.dtype == np.int32 and lengths.dtype == ref_lengths.dtype == np.int32
    assert offsets.shape == ref_offsets.shape and lengths.shape == ref_lengths.shape
    assert np.array_equal(lengths, ref_lengths)
    assert np.array_equal(offsets, ref_offsets)  # including the zero padding past each ray's length


def test_ray_table_is_cached_and_rejects_empty_range():
    a = ray_table(50.0)
    assert ray_table(50.0)[0] is a[0]
    with pytest.raises(ValueError):
        ray_table(0.0)
