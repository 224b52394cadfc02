"""A graph placed on a robot's own map as it grows (`ros2 explore --graph map`, a real team with no
world): nodes that joined never move, and a team that has only its scans leaves the start room."""

import numpy as np
import pytest

from world.buildings import generate_office
from world.geometry import FREE, UNKNOWN
from world.lattice import Lattice
from world.maps import start_region
from world.placement import GrowingPlacement, place_nodes
from world.world import World, WorldConfig


@pytest.fixture(scope="module")
def office():
    return start_region(generate_office(3).grid(), (2.5, 3.0), 5.0, "office 3")


def test_grown_nodes_stay_put_and_reach_the_rooms_the_scans_show(office):
    """Scans from the world's nodes, one by one, as a robot's map would grow: every node that joined
    stands where it stood, on known free space; on the whole map, the grown graph holds about as
    many nodes as the world's one-time placement (104 against 102; the paper's lattice has 51 free
    points here, none in the corridors). Checked to fail with every grow starting afresh from where
    the robot stands."""
    world = World(office, 1, WorldConfig(), 0)
    belief = np.full(office.shape, UNKNOWN, np.int8)
    g = GrowingPlacement(office.shape, office.cell_size, 4.0)
    start = office.start_free_cell()
    placed = place_nodes(office.occupied, start, Lattice(office.shape, office.cell_size, 4.0))  # the world's
    order = np.flatnonzero(world.lattice.node_exists())
    rng = np.random.default_rng(0)
    before_cells, before_joined = g.cells.copy(), g.joined.copy()
    for k, node in enumerate([world.nodes[0], *rng.permutation(order)]):
        at = tuple(int(v) for v in world.lattice.node_cells()[node])
        scan = world.sensor.scan(office.occupied, at)
        sub, sl = scan.clipped(office.shape)
        region = belief[sl]
        region[sub != UNKNOWN] = sub[sub != UNKNOWN]
        g.grow(belief != FREE, at if k else start)  # where the robot stands now, as `ros2 explore` gives it
        assert np.array_equal(g.cells[before_joined], before_cells[before_joined]), "a joined node moved"
        assert (belief[g.cells[g.joined, 0], g.cells[g.joined, 1]] == FREE).all(), "a node off known free space"
        before_cells, before_joined = g.cells.copy(), g.joined.copy()
    n_world = int((placed[:, 0] >= 0).sum())
    assert g.joined.sum() >= 0.8 * n_world, (g.joined.sum(), n_world)
    assert g.lattice().n_nodes == 2 * Lattice(office.shape, office.cell_size, 4.0).n_squares  # ids keep their shape


def test_a_team_with_only_its_own_maps_leaves_the_start_room(office):
    """Office 3 from (2.5, 3), the building planner (learned-global-delta: the shipped policy with map
    changes, 189.6 m): on the paper's lattice the team never leaves its room (3.7 %); with nodes
    placed on each robot's map as it grows, it reaches theta (checked to fail with the growth turned
    off: ``Explorer.grow_graph`` a no-op)."""
    pytest.importorskip("nav_msgs", reason="the [ros2] extra is not installed (`.ci/run` installs it)")
    from launch.ros2.dry import dry_run

    assert dry_run(office, 3, "learned-global-delta", "lattice")["explored"] < 0.1
    grown = dry_run(office, 3, "learned-global-delta", "map")
    assert grown["success"] and grown["reason"] == "theta", grown


def _two_rooms():
    """16 x 24 m: two rooms, a 1.2 m door between them (column 30, rows 18-20); the west room and the
    doorway known, the east room unknown, as a robot in the west room has mapped it."""
    from world.geometry import OCCUPIED

    truth = np.full((40, 60), FREE, np.int8)
    truth[[0, -1], :] = OCCUPIED
    truth[:, [0, -1]] = OCCUPIED
    truth[:, 30] = OCCUPIED
    truth[18:21, 30] = FREE
    belief = truth.copy()
    belief[:, 31:] = UNKNOWN
    return truth, belief


def test_a_node_stands_at_a_door_the_map_shows_only_as_a_frontier():
    """Every known cell of the west room is seen from its nodes, so the placement's own rule adds
    nothing at the door; the frontier rule puts a node within 2 m of it (checked to fail with the
    rule off: ``unknown`` not passed), and when the map takes that cell back (a SLAM correction) the
    node is gone from the lattice the robot plans on."""
    from world.geometry import OCCUPIED

    _, belief = _two_rooms()
    door = np.array([[18, 30], [19, 30], [20, 30]])

    def nearest_to_door(g: GrowingPlacement) -> float:
        cells = g.lattice().node_cells()
        cells = cells[cells[:, 0] >= 0]
        return float(np.min(np.hypot(*(cells[:, None, :] - door[None, :, :]).transpose(2, 0, 1))))

    plain = GrowingPlacement(belief.shape, 0.4, 4.0)
    plain.grow(belief != FREE, (20, 10))
    assert nearest_to_door(plain) > 5  # 2 m: no node near the door
    g = GrowingPlacement(belief.shape, 0.4, 4.0)
    g.grow(belief != FREE, (20, 10), belief == UNKNOWN)
    assert nearest_to_door(g) <= 5
    cells = g.lattice().node_cells()
    at_door = int(np.argmin(np.min(np.hypot(*(cells[:, None, :] - door[None, :, :]).transpose(2, 0, 1)), 1)
                             + 1e9 * (cells[:, 0] < 0)))
    r, c = cells[at_door]
    belief[r, c] = OCCUPIED  # the map takes the node's cell back
    g.grow(belief != FREE, (20, 10), belief == UNKNOWN)
    after = g.lattice().node_cells()[at_door]
    assert tuple(after) != (r, c) and (after[0] < 0 or belief[after[0], after[1]] == FREE)


def test_the_world_placement_is_what_it_was():
    """``place_nodes`` became one ``GrowingPlacement.grow`` from the start: the world's graphs are the
    same, node for node (these hashes came from the code before it, and match)."""
    from world.buildings import generate_warehouse
    from world.world import placed_lattice

    assert placed_lattice(generate_office(3).grid(), 4.0, 20.0).placement == "74a13a28458a"
    assert placed_lattice(generate_warehouse(1).grid(), 4.0, 20.0).placement == "214e0c64eee1"
