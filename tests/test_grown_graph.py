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
    """Office 3 from (2.5, 3): on the paper's lattice the team never leaves its room (3.7 %); with
    nodes placed on each robot's map as it grows, it reaches theta (checked to fail with the growth
    turned off: ``Explorer.grow_graph`` a no-op)."""
    pytest.importorskip("nav_msgs", reason="the [ros2] extra is not installed (`.ci/run` installs it)")
    from launch.ros2.dry import dry_run

    assert dry_run(office, 3, "greedy", "lattice")["explored"] < 0.1
    grown = dry_run(office, 3, "greedy", "map")
    assert grown["success"] and grown["reason"] == "theta", grown
