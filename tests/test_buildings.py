"""Real buildings: map_server YAML maps, start poses, a graph through doors and corridors, explorable
area and honest termination (issue 28)."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from world.buildings import generate_building, generate_office
from world.lattice import Lattice, build_graph, reachable_from
from world.maps import MapError, free_component, generate_dungeon, load_map
from world.rosmap import close_diagonals, load_ros_map, resample, write_pixels
from world.world import World, WorldConfig


def write_yaml(tmp_path, name, image_name, lines):
    p = tmp_path / name
    p.write_text("\n".join([f"image: {image_name}"] + lines) + "\n")
    return p


def test_yaml_with_negate_origin_and_png_gives_the_hand_computed_grid_and_start(tmp_path):
    # 40 x 30 px at 0.1 m, negate 1 (white = wall), origin (-2, 3): 0.4 m cells are 4 x 4 px,
    # anchored at the lower-left pixel, so the grid is 10 columns x 8 rows (the top row holds 2 px rows)
    img = np.zeros((30, 40), np.uint8)  # 0 -> p = 0 -> free (negated)
    img[0, :] = img[-1, :] = 255
    img[:, 0] = img[:, -1] = 255
    img[:, 21] = 255  # a one-pixel wall in cell column 5 ...
    img[8:16, 21] = 0  # ... with a 0.8 m door in image rows 8-15
    img[18:26, 4:12] = 128  # p = 0.5: unknown (cells rows 5-6, columns 1-2)
    cv2.imwrite(str(tmp_path / "floor.png"), img)
    y = write_yaml(tmp_path, "floor.yaml", "floor.png", ["resolution: 0.1", "origin: [-2.0, 3.0, 0.0]", "negate: 1",
                                                      "occupied_thresh: 0.65", "free_thresh: 0.196", "mode: trinary"])
    start = (-0.6, 3.6)  # cell column floor((x + 2) / 0.4) = 3, row 7 - floor((y - 3) / 0.4) = 6
    m = load_map(y, start_xy=start)
    assert m.shape == (8, 10) and m.cell_size == 0.4 and m.origin_xy == (-2.0, 3.0)
    assert m.xy_to_cell(*start) == (6, 3) and m.start_mask[6, 3]
    assert m.cell_to_xy(6, 3) == pytest.approx((-0.6, 3.6))
    wall_col = m.occupied[:, 5]
    # the wall is closed except the door: cells of rows 2-4 (row 3 whole door pixels, rows 2 and 4 the
    # jambs' cells: 2 wall pixels of 16 at the end of the wall, given back to the door)
    assert wall_col.tolist() == [True, True, False, False, False, True, True, True]
    assert m.unknown[5:7, 1:3].all() and m.occupied[5:7, 1:3].all()
    assert not m.unknown[:, 5:].any()
    assert m.occupied[0].all() and m.occupied[-1].all()  # the top row's 2 px rows include the border


@pytest.mark.parametrize("angle_deg", [0, 17, 30, 45, 61, 90, 123])
def test_a_one_pixel_wall_is_never_crossed(angle_deg):
    h = w = 400  # 20 m at 0.05 m
    img = np.zeros((h, w), np.int8)  # free
    img[[0, -1], :] = 1
    img[:, [0, -1]] = 1
    t = np.deg2rad(angle_deg)
    c = np.array([h / 2, w / 2])
    for s in np.linspace(-400, 400, 8000):  # a one-pixel straight wall through the centre, edge to edge
        r, q = (c + s * np.array([np.sin(t), np.cos(t)])).astype(int)
        if 0 <= r < h and 0 <= q < w:
            img[r, q] = 1
    cells = resample(img, 0.05, 0.4)
    free = ~close_diagonals(cells != 0)
    n, _ = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
    assert n - 1 == 2  # two sides, never joined by an 8-connected path (so by no segment either)


def corridor_and_door_building():
    """Room A (start), a 1 m corridor off the lattice rows to room B, a 0.8 m door in a one-pixel
    wall from B to room C: 0.05 m pixels, 1 wall 0 free -1 unknown."""
    px = lambda m: int(round(m / 0.05))  # noqa: E731
    img = np.full((px(24), px(36)), -1, np.int8)

    def box(x0, y0, x1, y1, v):  # metres, y down from the top
        img[px(y0):px(y1), px(x0):px(x1)] = v

    box(0, 0, 36, 24, 1)
    box(0.2, 0.2, 10, 10, 0)  # room A
    box(10, 3.3, 18, 4.3, 0)  # 1 m corridor, rows 8.25-10.75 cells: between lattice rows 5 and 15
    box(18, 0.2, 35.8, 23.8, 0)  # rooms B and C ...
    img[:, px(27)] = 1  # ... split by a one-pixel wall
    box(26.9, 15.1, 27.1, 15.9, 0)  # with a 0.8 m door
    return img


def test_corridor_and_door_the_old_lattice_missed_are_crossed():
    from world.rosmap import grid_from_pixels

    m = grid_from_pixels(corridor_and_door_building(), 0.05, (0.0, 0.0), 0.4, (4.0, 19.0), "test", "test")
    old = Lattice(m.shape, m.cell_size, 4.0)
    free, neigh, edges = build_graph(m.grid, old)
    start_old = int(np.argmin(np.where(free, np.abs(old.node_cells() - m.start_free_cell()).sum(1), 1 << 30)))
    reach_old = reachable_from(start_old, edges, neigh)
    cols_old = old.node_cells()[reach_old][:, 1]
    assert cols_old.max() * m.cell_size < 10.5  # the old lattice never left room A

    w = World(m, 4, WorldConfig())
    reach = w.truth.component(w.nodes[0])
    xs = w.lattice.node_cells()[reach][:, 1] * m.cell_size
    assert (xs > 12).any() and (xs > 19).any() and (xs > 28).any()  # corridor, room B, room C (behind the door)
    assert w.explorable_count >= 0.97 * m.free_count
    s = Episode(m, lambda i: make_planner("mtsp"), EpisodeConfig(n_robots=4, seed=1)).run()
    assert s["success"] and s["done_reason"] == "theta"


def test_placement_keeps_the_papers_lattice_on_its_maps():
    m = generate_dungeon(9000)
    w = World(m, 4)
    assert w.lattice.slots == 1
    assert np.array_equal(w.lattice.node_cells(), Lattice(m.shape, m.cell_size, 4.0).node_cells())


@pytest.mark.parametrize("planner", ["greedy", "frontier", "mtsp", "learned"])
def test_no_planner_walks_on_once_nothing_is_left(planner):
    """A small office, theta 1.0 (beyond reach: some explorable cells show only as tiny utilities):
    D never grows over 10 steps in which the explored area stands still, and the team ends as done."""
    m = generate_office(3, (16.0, 14.0)).grid()
    hist = []
    ep = Episode(m, lambda i: make_planner(planner), EpisodeConfig(n_robots=3, seed=0, world=WorldConfig(threshold=1.0, max_steps=100)),
                 on_step=lambda e, rec: hist.append((int(e.world.explored.sum()), float(e.world.distance_m.sum()))))
    s = ep.run()
    for k in range(len(hist) - 10):
        if hist[k][0] == hist[k + 10][0]:
            assert hist[k + 10][1] == hist[k][1], f"{planner}: D grew with nothing new explored from step {k}"
    assert s["done_reason"] in ("theta", "nothing_left"), s["done_reason"]
    assert s["steps"] < 100


def test_summary_reports_areas_and_why_it_ended():
    m = generate_building("warehouse", 1).grid()
    s = Episode(m, lambda i: make_planner("mtsp"), EpisodeConfig(n_robots=4, seed=0)).run()
    assert s["done_reason"] == "theta" and s["success"]
    assert s["explored_area_m2"] >= 0.95 * s["explorable_area_m2"]
    assert s["explorable_area_m2"] <= s["free_area_m2"] and s["explorable_area_m2"] >= 0.95 * s["free_area_m2"]
    assert s["free_area_m2"] == pytest.approx(m.free_count * 0.16)


@pytest.mark.parametrize("case,needle", [
    ("missing_image", "image file .*nope.pgm is not found"),
    ("bad_threshold", "thresholds must satisfy"),
    ("no_free", "no free space"),
    ("bad_mode", "'mode' must be one of"),
    ("no_origin", "missing 'origin'"),
])
def test_bad_yaml_maps_are_one_line_errors(tmp_path, case, needle):
    img = np.full((40, 40), 254, np.uint8)
    img[0] = 0
    if case == "no_free":
        img[:] = 0
    cv2.imwrite(str(tmp_path / "m.pgm"), img)
    lines = ["resolution: 0.05", "origin: [0, 0, 0]", "occupied_thresh: 0.65", "free_thresh: 0.196"]
    image = "m.pgm"
    if case == "missing_image":
        image = "nope.pgm"
    if case == "bad_threshold":
        lines[2] = "occupied_thresh: 0.1"
    if case == "bad_mode":
        lines.append("mode: fuzzy")
    if case == "no_origin":
        lines = lines[:1] + lines[2:]
    y = write_yaml(tmp_path, "m.yaml", image, lines)
    with pytest.raises(MapError, match=needle) as e:
        load_ros_map(y)
    assert "\n" not in str(e.value) and "m.yaml" in str(e.value) or "nope.pgm" in str(e.value)


def test_a_start_in_a_wall_names_the_nearest_free_point(tmp_path):
    b = generate_building("office", 2)
    b.write(tmp_path / "o.yaml")
    with pytest.raises(MapError, match=r"lies in a wall; nearest free point: \(") as e:
        load_map(tmp_path / "o.yaml", start_xy=(0.0, 5.0))  # on the outer wall
    assert "\n" not in str(e.value)
    with pytest.raises(MapError, match=r"lies in unknown space; nearest free point: \("):
        load_map(tmp_path / "o.yaml", start_xy=(-0.9, -0.9))  # outside the building
    with pytest.raises(MapError, match="outside the map"):
        load_map(tmp_path / "o.yaml", start_xy=(500.0, 0.0))


def test_sim_runs_on_a_generated_office_yaml_with_a_start(tmp_path):
    r = subprocess.run([sys.executable, "-m", "launch.cli", "maps", "generate", "--style", "office", "--count", "1",
                        "--seed", "5", "--size", "24,20", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    y = tmp_path / "office_00005.yaml"
    m = load_map(y)
    x, yy = m.cell_to_xy(*m.start_free_cell())
    out = tmp_path / "s.json"
    r = subprocess.run([sys.executable, "-m", "launch.cli", "sim", "--map", str(y), "--start", f"{x:.2f},{yy:.2f}",
                        "--robots", "4", "--planner", "mtsp", "--summary-json", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    s = json.loads(out.read_text())
    assert s["success"] and s["done_reason"] == "theta"
    assert s["explorable_area_m2"] >= 0.95 * s["free_area_m2"]
    # the start is where it was asked: every robot's first node is near it
    w = World(load_map(y, start_xy=(x, yy)), 4)
    d = [np.hypot(*(np.array(w.lattice.node_xy()[t[0]]) - w.lattice.node_xy()[w.nodes[0]])) for t in s["trajectories"]]
    assert max(d) < 12


def test_distributed_run_on_a_building_equals_in_process(tmp_path):
    """The node placement (two nodes in some squares) travels to the robot processes with the
    first scan: a run over Zenoh gives the in-process trajectories and bytes."""
    b = generate_building("office", 7, (24.0, 20.0))
    b.write(tmp_path / "o.yaml")
    out = tmp_path / "d.json"
    r = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--map", str(tmp_path / "o.yaml"), "--robots", "3",
                        "--planner", "learned", "--max-steps", "25", "--loss", "0.1", "--summary-json", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    d = json.loads(out.read_text())
    from comms.link import LinkConfig

    m = load_map(tmp_path / "o.yaml")
    assert World(m, 3).lattice.slots == 2  # the case that needs the placement on the wire
    cfg = EpisodeConfig(n_robots=3, seed=0, world=WorldConfig(max_steps=25), link=LinkConfig(loss=0.1))
    s = Episode(m, lambda i: make_planner("learned"), cfg).run()
    assert d["trajectories"] == s["trajectories"] and d["upload_bytes"] == s["upload_bytes"]
    assert d["done_reason"] == s["done_reason"] and d["explorable_area_m2"] == s["explorable_area_m2"]


@pytest.mark.parametrize("offset_px", [-1, 0, 3])  # -1: 5 + 5 px over two cells, every cell under half wall
def test_pillars_and_desks_survive_the_resampling(offset_px):
    """Door jambs are given back only at the end of a wall that goes on: a 0.5 m pillar, each of
    whose cells is under half wall, stays an obstacle wherever it falls between cells."""
    img = np.zeros((160, 160), np.int8)  # 8 m at 0.05 m, free
    img[[0, -1], :] = 1
    img[:, [0, -1]] = 1
    r0 = 60 + offset_px
    img[r0:r0 + 10, r0:r0 + 10] = 1  # 0.5 m pillar
    img[100:102, 30:50] = 1  # a 1 m x 0.1 m shelf board
    cells = resample(img, 0.05, 0.4)
    assert (cells[7:11, 7:11] == 1).any()  # the pillar
    assert (cells[12:14, 3:7] == 1).any()  # the board


def test_a_robot_leaves_the_start_room_its_team_mates_left_first():
    """Robots that do not share maps read the nodes team mates stood on as explored. In a generated
    office three of four learned robots once found every node of their own graph so marked (the
    start room; what lay beyond the door only team mates had seen) and stayed there for 40-127 of
    128 steps. Now a robot goes back to its own belief's utilities there and leaves the room."""
    m = generate_office(1).grid()
    ep = Episode(m, lambda i: make_planner("learned"), EpisodeConfig(n_robots=4, seed=1))
    s = ep.run()
    stops = [ev.get("stopped_nothing_left", 0) for ev in s["planner_events_per_robot"]]
    assert max(stops) <= 3, stops
    assert s["success"], s["done_reason"]


def test_the_team_starts_on_the_start_points_side_of_a_wall():
    """A start 0.5 m from a wall: the start region straddles it. Robots take the nodes in straight
    sight of the start cell first. They once took the nearest nodes on both sides (in a generated
    office: one in the corridor and three in a room whose door the three never saw from inside,
    so they stayed all episode)."""
    from world.geometry import segment_free
    from world.rosmap import grid_from_pixels

    px = lambda m: int(round(m / 0.05))  # noqa: E731
    img = np.ones((px(20), px(30)), np.int8)  # 1 wall 0 free, y down from the top
    img[px(0.2):px(19.8), px(0.2):px(29.8)] = 0
    img[:, px(15):px(15.2)] = 1  # a wall between two halls ...
    img[px(18):px(19), px(15):px(15.2)] = 0  # ... with a door far from the start
    m = grid_from_pixels(img, 0.05, (0.0, 0.0), 0.4, (14.5, 10.0), "test", "test")
    sr, sc = m.start_free_cell()
    cells = World(m, 4).lattice.node_cells()
    for seed in range(5):
        nodes = World(m, 4).start_nodes(seed)
        assert all(segment_free(m.grid, int(cells[n][0]), int(cells[n][1]), sr, sc) for n in nodes), seed
        assert all(cells[n][1] * m.cell_size < 15 for n in nodes), seed  # all in the start's hall


def test_a_door_that_shows_one_frontier_cell_is_still_entered(tmp_path):
    """The paper's rule reads a utility of one frontier cell as 0. In a generated office the only
    way into a fifth of the building showed one frontier cell from every node the team knew, and
    mtsp ended as nothing_left at 83 %. Once nothing else is left, such a node counts."""
    m = load_map_like_generated(32, tmp_path)
    s = Episode(m, lambda i: make_planner("mtsp"), EpisodeConfig(n_robots=4, seed=32)).run()
    assert s["success"], (s["done_reason"], s["explored_rate"])


def load_map_like_generated(seed: int, folder):
    """The office `bwexplore maps generate --style office --seed SEED` writes, loaded from its YAML."""
    path = folder / f"office_{seed:05d}.yaml"
    generate_office(seed).write(path)
    return load_map(path)


def test_every_node_joins_by_an_edge_seen_from_both_ends(tmp_path):
    """The rays from the two ends of a segment past a door jamb cross different cells. Nodes once
    joined where only the far end saw the way, and in generated office 42 a learned robot that came
    in by such an edge never saw it from inside: it stayed in that room 125 of 128 steps and the
    team ran out of steps. Now, from the start node, the edges whose two ends see each other and
    the way (each robot's own sensor: ``cast_rays``) reach nearly every node of the map."""
    from world.geometry import cast_rays, segment_free

    m = load_map_like_generated(42, tmp_path)
    w = World(m, 4)
    cells, neigh = w.lattice.node_cells(), w.lattice.neighbour_table()
    occupied = m.grid != 0
    rng = WorldConfig().sensor_range_m / m.cell_size
    placed = np.flatnonzero(cells[:, 0] >= 0)

    def seen_from(j: int) -> np.ndarray:  # the cells a robot on node j sees free, in map coordinates
        win, (r0, c0) = cast_rays(occupied, tuple(cells[j]), rng)
        out = np.zeros(m.shape, bool)
        rr, cc = np.nonzero(win == 0)
        keep = (rr + r0 >= 0) & (rr + r0 < m.shape[0]) & (cc + c0 >= 0) & (cc + c0 < m.shape[1])
        out[rr[keep] + r0, cc[keep] + c0] = True
        return out

    sight = {j: seen_from(j) for j in placed}

    def sees(a: int, b: int) -> bool:  # the edge a -> b (robots' own test of it) on what a robot on a sees
        known = np.where(sight[a], 0, 1).astype(np.int8)  # 0 free, 1 not seen free
        return segment_free(known, *(int(v) for v in cells[a]), *(int(v) for v in cells[b]))

    start = w.nodes[0]
    reached, todo = {start}, [start]
    while todo:
        u = todo.pop()
        for v in neigh[u]:
            if v >= 0 and cells[v, 0] >= 0 and v not in reached and sees(u, v) and sees(v, u):
                reached.add(int(v))
                todo.append(int(v))
    # 169 of 182 (the rest: lattice points no join reached, in clutter; the world's graph keeps
    # them); before the two-way rule, 94 of 181
    assert len(reached) >= 0.9 * len(placed), (len(reached), len(placed))
    s = Episode(m, lambda i: make_planner("learned"), EpisodeConfig(n_robots=4, seed=42)).run()
    assert s["success"], (s["done_reason"], s["explored_rate"], s["distance_per_robot_m"])
