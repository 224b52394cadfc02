import numpy as np
import pytest

from agent.belief import Belief
from agent.frontier import frontier_mask, update_frontier
from agent.graph import InformativeGraph
from world.lattice import Lattice, stencil_offsets
from world.sensing import RangeSensor


def brute_frontier(b):
    h, w = b.shape
    out = np.zeros_like(b, bool)
    for r in range(h):
        for c in range(w):
            if b[r, c] != 0:
                continue
            nbrs = [b[r + dr, c + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                    if (dr or dc) and 0 <= r + dr < h and 0 <= c + dc < w]
            unk = sum(v == -1 for v in nbrs)
            out[r, c] = 0 < unk < 8
    return out


def bresenham_cells(r0, c0, r1, c1):
    """Reference: the Bresenham line's cells traced from (r0, c0), both ends included."""
    cells = []
    dr, dc = abs(r1 - r0), abs(c1 - c0)
    sr, sc = (1 if r1 > r0 else -1), (1 if c1 > c0 else -1)
    err, r, c = dc - dr, r0, c0
    while True:
        cells.append((r, c))
        if (r, c) == (r1, c1):
            return cells
        e2 = 2 * err
        if e2 > -dr:
            err -= dr
            c += sc
        if e2 < dc:
            err += dc
            r += sr


def bresenham_free(grid, r0, c0, r1, c1):
    if (r0, c0) > (r1, c1):
        r0, c0, r1, c1 = r1, c1, r0, c0
    return all(grid[p] == 0 for p in bresenham_cells(r0, c0, r1, c1))


def test_frontier_definition_and_incremental_update():
    rng = np.random.default_rng(0)
    b = rng.choice(np.array([-1, 0, 1], np.int8), size=(40, 40), p=[0.4, 0.5, 0.1])
    assert np.array_equal(frontier_mask(b), brute_frontier(b))
    f = frontier_mask(b)
    b2 = b.copy()
    b2[10:15, 20:26] = 0
    update_frontier(f, b2, (10, 20, 15, 26))
    assert np.array_equal(f, brute_frontier(b2))


@pytest.fixture(scope="module")
def explored(dungeon):
    """A belief after a few scans around the start, and its graph."""
    lat = Lattice(dungeon.shape, dungeon.cell_size)
    belief = Belief.empty(dungeon.shape)
    g = InformativeGraph(lat, 16.0)
    sensor = RangeSensor()
    cells = lat.node_cells()
    start = lat.nearest_node(dungeon.start_center_cell())
    for _ in range(6):
        g.update(belief.grid, belief.apply(sensor.scan(dungeon.occupied, tuple(cells[start]))))
        obs = g.observe(0, 0, start)
        far = obs.action_nodes()[-1]
        start = int(obs.node_ids[far])
    return dungeon, lat, belief, g, start


def test_edges_collision_free_and_k_nearest(explored):
    gmap, lat, belief, g, node = explored
    cells = lat.node_cells()
    offs = stencil_offsets()
    d = np.hypot(offs[:, 0], offs[:, 1]) * lat.spacing_m
    assert len(offs) == 24 and np.all(np.diff(d) >= 0) and d.max() <= 12.0  # k = 25 with self, within 12 m
    n_edges = 0
    for i in np.flatnonzero(g.node_free):
        for k, j in enumerate(g.neighbours[i]):
            if j < 0:
                continue
            expect = bool(g.node_free[j]) and bresenham_free(belief.grid, *cells[i], *cells[j])
            assert g.edges[i, k] == expect
            n_edges += expect
            if expect:
                assert not gmap.occupied[tuple(cells[i])] and not gmap.occupied[tuple(cells[j])]
    assert n_edges > 50
    for i in range(lat.n_nodes):  # undirected: every edge is listed from both ends
        for k, j in enumerate(g.neighbours[i]):
            if j >= 0 and g.edges[i, k]:
                assert g.edges[j][list(g.neighbours[j]).index(i)]


def test_utility_counts_visible_frontiers_within_range(explored):
    _, lat, belief, g, _ = explored
    cells = lat.node_cells()
    fr = np.argwhere(g.frontier)
    R = 16.0 / lat.cell_size
    checked = 0
    for i in np.flatnonzero(g.node_free)[:40]:
        r0, c0 = cells[i]
        cnt = sum(1 for (r, c) in fr if (r - r0) ** 2 + (c - c0) ** 2 <= R * R and bresenham_free(belief.grid, r0, c0, r, c))
        assert g.utility[i] == (cnt if cnt > 1 else 0)
        checked += cnt > 1
    assert checked > 0


def test_incremental_update_equals_rebuild(explored):
    _, lat, belief, g, _ = explored
    full = InformativeGraph(lat, 16.0)
    full.rebuild(belief.grid)
    assert np.array_equal(full.frontier, g.frontier)
    assert np.array_equal(full.node_free, g.node_free)
    assert np.array_equal(full.edges, g.edges)
    assert np.array_equal(full.utility, g.utility)


def test_observation_structure(explored):
    _, lat, belief, g, node = explored
    far_node = lat.n_nodes - 1  # a robot somewhere unexplored becomes a temporary node
    obs = g.observe(0, 3, node, {1: far_node, 0: node})
    n = obs.n_nodes
    assert obs.features.shape == (n, 5) and obs.features.dtype == np.float32
    assert obs.node_ids[-1] == -1 and obs.features[-1, 4] == 1.0  # temporary node, other robot
    assert obs.features[obs.current, 4] == -1.0 and np.allclose(obs.features[obs.current, :2], 0)
    assert (obs.neighbours[:, 0] == np.arange(n)).all()  # staying is always an action
    real = obs.node_ids >= 0
    for j in range(n):
        row = obs.neighbours[j]
        valid = row[row >= 0]
        assert len(valid) == len(set(valid.tolist()))
        assert (row[len(valid):] == -1).all()  # left-packed padding
        if not real[j]:
            assert len(valid) == 1  # temporary nodes have no edges
    assert np.isfinite(obs.dist_m[real]).all()  # every real node is connected to the robot
    guide = obs.features[:, 3]
    assert (obs.utility > 0).any()  # the fixture's partial belief has frontiers: the guidepost must show
    assert guide[obs.current] == 1 and guide.sum() >= 2
    # the guidepost marks whole shortest paths: every marked node's predecessor is marked too
    for j in np.flatnonzero(guide):
        if j != obs.current:
            assert guide[obs.pred[j]] == 1
    # the cached graph part is reused for a new overlay and gives the same observation
    again = g.observe(0, 3, node, {1: far_node, 0: node})
    assert again.structure is obs.structure and np.array_equal(again.features, obs.features)


def sight_unblocked(grid, r0, c0, r1, c1):
    """Reference: no known wall on the Bresenham line traced from (r0, c0)."""
    return all(grid[p] != 1 for p in bresenham_cells(r0, c0, r1, c1))


def _fresh_graph(lat, belief):
    g = InformativeGraph(lat, 16.0)
    g.rebuild(belief.grid)
    return g


def test_presumed_seen_frontiers_leave_utility_against_reference(explored):
    """A team mate heard on a node: cells within the utility radius that no known wall hides from
    it are presumed seen, and frontier cells among them stop counting (the raw count stays)."""
    _, lat, belief, g0, _ = explored
    g = _fresh_graph(lat, belief)
    cells = lat.node_cells()
    mate = int(np.argmax(np.where(g.node_free, g.utility, -1)))  # where a team mate would see the most
    before = g.utility.copy()
    g.presume_seen(belief.grid, [mate])
    R = 16.0 / lat.cell_size
    r0, c0 = cells[mate]
    h, w = belief.grid.shape
    seen = np.zeros_like(g.team_seen)
    for r in range(max(int(r0 - R), 0), min(int(r0 + R) + 1, h)):
        for c in range(max(int(c0 - R), 0), min(int(c0 + R) + 1, w)):
            if (r - r0) ** 2 + (c - c0) ** 2 <= R * R and sight_unblocked(belief.grid, r0, c0, r, c):
                seen[r, c] = True
    assert np.array_equal(g.team_seen, seen)
    in_range = sum(1 for r in range(h) for c in range(w) if (r - r0) ** 2 + (c - c0) ** 2 <= R * R)
    assert 0 < seen.sum() < in_range  # known walls hide some cells in range
    fr = np.argwhere(g.frontier & ~seen)
    changed = 0
    for i in np.flatnonzero(g.node_free):
        r1, c1 = cells[i]
        if (r1 - r0) ** 2 + (c1 - c0) ** 2 > (2 * R + 2) ** 2:
            continue
        cnt = sum(1 for (r, c) in fr if (r - r1) ** 2 + (c - c1) ** 2 <= R * R and bresenham_free(belief.grid, r1, c1, r, c))
        assert g.utility[i] == (cnt if cnt > 1 else 0)
        changed += g.utility[i] != before[i]
    assert changed > 0 and g.utility[mate] < before[mate]
    assert np.array_equal(g.utility_raw, before) and np.array_equal(g0.utility, before)


def test_presumed_seen_survives_incremental_updates(explored):
    """Marks stay: a later belief change updates utilities as a full rebuild with the marks does."""
    dungeon, lat, belief0, _, node = explored
    belief = Belief(belief0.grid.copy())
    g = _fresh_graph(lat, belief)
    obs = g.observe(0, 0, node)
    g.presume_seen(belief.grid, [int(np.argmax(np.where(g.node_free, g.utility, -1)))])
    far = int(obs.node_ids[obs.action_nodes()[-1]])
    g.update(belief.grid, belief.apply(RangeSensor().scan(dungeon.occupied, tuple(lat.node_cells()[far]))))
    full = InformativeGraph(lat, 16.0)
    full.team_seen = g.team_seen.copy()
    full.utility_raw = full.utility.copy()
    full.rebuild(belief.grid)
    assert np.array_equal(full.utility, g.utility) and np.array_equal(full.utility_raw, g.utility_raw)
    assert (g.utility != g.utility_raw).any()


def test_observation_falls_back_to_all_frontiers_when_all_are_presumed_seen(explored):
    """A guess can be wrong: with every frontier presumed seen the observation counts them all
    (else a team would stop short of its coverage goal)."""
    _, lat, belief, _, node = explored
    g = _fresh_graph(lat, belief)
    g.presume_seen(belief.grid, np.flatnonzero(g.node_free))
    assert not g.utility.any() and g.utility_raw.any()
    obs = g.observe(0, 0, node)
    assert np.array_equal(obs.utility[:obs.n_real], g.utility_raw[obs.node_ids[:obs.n_real]])
    assert obs.utility.any()
    visited = np.zeros(lat.n_nodes, bool)  # nodes robots stood on read 0 in the fallback too
    visited[obs.node_ids[np.argmax(obs.utility)]] = True
    obs_v = g.observe(0, 0, node, visited=visited)
    want = np.where(visited[obs.node_ids[:obs.n_real]], 0, g.utility_raw[obs.node_ids[:obs.n_real]])
    assert np.array_equal(obs_v.utility[:obs.n_real], want) and obs_v.utility.any()
