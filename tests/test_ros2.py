"""ROS 2, live: real rclpy over Fast DDS on this machine (localhost discovery, a private domain per
test), real `bwexplore ros2` processes, real Zenoh between the nodes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from comms import zenoh_io as Z
from waiting import wait_for

rclpy = pytest.importorskip("rclpy", reason="the [ros2] extra is not installed (`.ci/run` installs it)")

ROOT = Path(__file__).resolve().parents[1]
_domains = iter(range(61, 100))


@pytest.fixture
def ros_env(monkeypatch):
    """A private ROS_DOMAIN_ID, discovery on this machine only, for this process and its children."""
    env = {"ROS_DOMAIN_ID": str(next(_domains)), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "CI": "1"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    return os.environ.copy()


class Listener:
    """An rclpy node in the test process, spun on its own thread, with its own context."""

    def __init__(self, name: str):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(name, context=self.ctx)
        from rclpy.executors import SingleThreadedExecutor

        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.got: dict[str, list] = {}
        self.thread = threading.Thread(target=self._spin, daemon=True)

    def _spin(self):
        while self.ctx.ok():
            try:
                self.ex.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001 -- shutting down
                return

    def listen(self, msg_type, topic: str, qos=10):
        self.got[topic] = []
        self.node.create_subscription(msg_type, topic, lambda m: self.got[topic].append(m), qos)

    def start(self):
        self.thread.start()
        return self

    def close(self):
        self.ctx.try_shutdown()
        self.thread.join(5)


def latched():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)


def bw(*args: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "launch.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, env=env)


def test_a_node_against_the_simulator_plans_on_its_graph():
    """`ros2 sim` announces the world's waypoint graph (world.placement: nodes behind doors and in
    corridors the 4 m lattice misses); it reads back as the same cells, and an explorer given it
    plans on that lattice. The node's planning grid of a published map is the map's own grid (its
    resolution travels as float32: 87 cells of 0.4 m once came out as 88)."""
    import types

    import msgpack

    from launch.ros2 import msgs as M
    from launch.ros2.explore import Explorer, TeamMember
    from launch.ros2.radio import Graph
    from launch.ros2.settings import ExploreSettings
    from launch.ros2.sim import RosSim
    from world.buildings import generate_office
    from world.lattice import Lattice
    from world.world import World, WorldConfig

    gmap = generate_office(3).grid()
    world = World(gmap, 3, WorldConfig(), 0)
    assert world.lattice.slots == 2  # an office: placed nodes beside the lattice points
    g = Graph.parse(msgpack.unpackb(RosSim.graph_message(types.SimpleNamespace(world=world, gmap=gmap))))
    assert g.shape == gmap.shape and g.cell_size == gmap.cell_size and g.origin_xy == tuple(gmap.origin_xy)
    assert np.array_equal(g.cells, world.lattice.node_cells())
    msg = M.occupancy_grid(gmap.grid.astype(np.int8), M.PlanningFrame(gmap.origin_xy, gmap.shape, gmap.cell_size), "map", 0.0)
    msg.info.resolution = float(np.float32(msg.info.resolution))  # as it arrives over DDS: a float32
    frame = M.PlanningFrame.of_grid(msg, 0.4)
    assert frame.shape == gmap.shape
    ex = Explorer(TeamMember(0, 3, planner="greedy"), ExploreSettings(), frame,
                  Lattice.placed(frame.shape, frame.cell_size, g.spacing_m, g.cells))
    assert ex.agent.lattice == world.lattice and ex.agent.lattice != Lattice(gmap.shape, gmap.cell_size, 4.0)
    for bad in (["graph", [2, 2], 0.4, 4.0, b"x", [0, 0]], ["tick", 1], ["graph", [], 0.4, 4.0, b"", [0, 0]],
                ["graph", {}, 0.4, 4.0, b"", [0, 0]], ["graph", [2, 2], float("nan"), 4.0, b"", [0, 0]],
                ["graph", [2, 2], 0.4, 4.0, "text", [0, 0]], ["graph", [0, 2], 0.4, 4.0, b"", [0, 0]], None, 7):
        assert Graph.parse(bad) is None, bad  # whatever is put on the control key, a node never fails on it


def test_a_node_fed_a_hand_made_map_sends_a_goal_into_known_free_space(ros_env):
    """0.05 m resolution, origin (-12.3, 4.7), values 0 / 100 / -1 (no negate): a walled room whose
    south-west quarter is known free, the rest unknown (checked to fail with the rows resampled
    unflipped). The goal must be in the map frame and on a known
    free pixel of that map."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import OccupancyGrid

    res, ox, oy, w, h = 0.05, -12.3, 4.7, 400, 300  # 20 m x 15 m
    data = np.full((h, w), -1, np.int8)  # row 0 at the origin (the bottom)
    data[10:110, 10:120] = 0  # known free, a south-west corner: x in [-11.8, -6.3], y in [5.2, 10.2]
    data[5:10, 5:395] = 100
    data[290:295, 5:395] = 100
    data[5:295, 5:10] = 100
    msg = OccupancyGrid()
    msg.header.frame_id = "map"
    msg.info.resolution, msg.info.width, msg.info.height = res, w, h
    msg.info.origin.position.x, msg.info.origin.position.y = ox, oy
    msg.info.origin.orientation.w = 1.0
    msg.data = data.reshape(-1).tolist()
    pose = PoseStamped()
    pose.header.frame_id = "map"
    pose.pose.position.x, pose.pose.position.y = -9.0, 7.0  # inside the known free corner
    pose.pose.orientation.w = 1.0

    from visualization_msgs.msg import MarkerArray

    t = Listener("hand_made_map_test")
    t.listen(PoseStamped, "/robot0/goal_pose")
    t.listen(MarkerArray, "/robot0/exploration/markers")
    map_pub = t.node.create_publisher(OccupancyGrid, "/robot0/map", latched())
    pose_pub = t.node.create_publisher(PoseStamped, "/robot0/pose", 10)
    t.start()
    map_pub.publish(msg)
    p = bw("ros2", "explore", "--robot", "0", "--robots", "1", "--peer", env=ros_env)
    try:
        def goal_came() -> bool:
            pose_pub.publish(pose)
            return bool(t.got["/robot0/goal_pose"])

        def graph_markers() -> list:  # the markers published after its first decision hold its graph
            return [m for ma in t.got["/robot0/exploration/markers"] for m in ma.markers if m.ns == "graph" and m.points]

        wait_for(lambda: p.poll() is not None or (goal_came() and graph_markers()), 90,
                 "a goal and graph markers from the explore node", poll_s=0.2)
        assert p.poll() is None, p.communicate()[1][-2000:]
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
        t.close()
    assert p.returncode == 0, err[-2000:]
    g = t.got["/robot0/goal_pose"][0]
    assert g.header.frame_id == "map"
    gx, gy = g.pose.position.x, g.pose.position.y
    col, row = int(math.floor((gx - ox) / res)), int(math.floor((gy - oy) / res))
    assert 0 <= row < h and 0 <= col < w and data[row, col] == 0, (gx, gy, row, col)
    assert "ended by signal" in out  # stopped cleanly on SIGINT
    graph = graph_markers()[-1]
    on_free = [data[int(math.floor((q.y - oy) / res)), int(math.floor((q.x - ox) / res))] == 0 for q in graph.points]
    assert graph.points and all(on_free), on_free  # the nodes it knows free are free in the map's frame


def small_map(tmp_path: Path) -> list[str]:
    """A 60 m dungeon (1481 m2 free, a third of a generated 100 m one): a team reaches theta in about
    55 simulated seconds instead of 220, so the run is mostly its processes' start-up."""
    from world.maps import generate_dungeon

    path = tmp_path / "dungeon-7-60m.png"
    generate_dungeon(7, size_m=60).to_paper_png(path)
    return ["--map", str(path)]


def _team(tmp_path: Path, env: dict, seed: int, kill: int | None = None, world: list[str] = ("--generate", "7"),
          planner: list[str] = ()):
    """`ros2 sim` with 3 robots (secure, 9.6 kbps / 10 % loss) and 3 explore nodes (learned planner);
    a listener checks every robot's goals and maps. With ``kill``: SIGKILL that node once it has
    sent a few goals. ``world``: the sim's map flags; ``planner``: the nodes' planner flags."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import OccupancyGrid
    from std_msgs.msg import String

    from comms.security import ENV_PASSWORD, ENV_USER, make_credentials

    users, creds = make_credentials(3, tmp_path)
    port = Z.free_port()
    out = tmp_path / "sim.json"
    t = Listener("team_test")
    for i in range(3):
        t.listen(PoseStamped, f"/robot{i}/goal_pose")
        t.listen(OccupancyGrid, f"/robot{i}/map", latched())
    t.listen(String, "/world/status", latched())
    t.start()
    sim = bw("ros2", "sim", "--robots", "3", *world, "--seed", str(seed), "--users", str(users),
             "--listen", f"tcp/127.0.0.1:{port}", "--bandwidth", "9.6kbps", "--loss", "0.1", "--time-scale", "50",
             "--summary-json", str(out), env=env)
    # messages on new decisions only (as run sends one a step): no wall-clock re-sends to reorder the loss draws
    nodes = [bw("ros2", "explore", "--robot", str(i), "--robots", "3", "--seed", str(seed), "--connect",
                f"tcp/127.0.0.1:{port}", "--send-period", "1000", *planner,
                env=env | {ENV_USER: f"robot{i}", ENV_PASSWORD: creds[f"robot{i}"]})
             for i in range(3)]
    try:
        if kill is not None:
            wait_for(lambda: len(t.got[f"/robot{kill}/goal_pose"]) >= 4 or sim.poll() is not None, 120,
                     f"robot {kill}'s first goals")
            nodes[kill].kill()
        sim_out, sim_err = sim.communicate(timeout=400)
        assert sim.returncode == 0, sim_err[-3000:]
        for k, p in enumerate(nodes):
            if k != kill:
                _, err = p.communicate(timeout=60)
                assert p.returncode == 0, err[-2000:]
        for i in range(3):
            assert t.got[f"/robot{i}/goal_pose"], f"robot {i} published no goal"
            assert t.got[f"/robot{i}/map"], f"robot {i}'s map was never published"
        wait_for(lambda: any('"done"' in m.data for m in t.got["/world/status"]), 10, "the world's done status")
    finally:
        for p in [sim, *nodes]:
            if p.poll() is None:
                p.kill()
                p.communicate()
        t.close()
    return json.loads(out.read_text())


def _run_reference(seed: int) -> dict:
    """The step-synchronous episode on the team test's map, seed and link: in-process `sim`, which
    gives `run`'s episode (tests/test_runtime.py: distributed == in-process)."""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners import make_planner
    from comms.link import LinkConfig
    from world.maps import generate_dungeon
    from world.world import WorldConfig

    return Episode(generate_dungeon(7), lambda i: make_planner("learned"),
                   EpisodeConfig(n_robots=3, seed=seed, world=WorldConfig(),
                                 link=LinkConfig(bandwidth_bps=9600.0, loss=0.1))).run()


def test_ros2_sim_team_explores_to_theta_near_run(tmp_path, ros_env):
    """3 `ros2 sim` robots and 3 explore nodes (learned, secure, 9.6 kbps / 10 % loss) on generated
    map 7 reach theta; every robot published goals and maps; the simulator's channel applied the
    link; the lockstep clock ran in syncs and never gave up on a live node; and D is within 15 % of
    `run`'s on the same map, seed and link.

    The lockstep clock makes the episode a function of the seed (the benchmark test below runs it
    twice), so this ratio is the same on any machine. It is seed 0's, fixed before measuring; D
    against run is no bound for every seed: they differ because robots decide asynchronously, each
    when it arrives, without `run`'s step-end wait for the slowest, scan along the way, not only at
    nodes, replace a goal whose utility is gone before reaching it, and which team message reaches
    whom by a decision depends on the order of arrivals. Over seeds 0-5 on this map
    (tools/ros2_vs_run.py --send-period 1000) the ratio was 0.90, 1.27, 1.32, 0.73, 0.59, 0.97
    (run's D spreads over 176-320 m, the simulator's over 188-274 m; seed 0: 210.1 m against 233.9)."""
    s = _team(tmp_path, ros_env, seed=0)
    assert s["success"] and s["done_reason"] == "theta" and s["lost_robots"] == []
    assert s["clock"] == "lockstep" and s["clock_hold_timeouts"] == 0 and s["syncs"] > 10
    assert s["messages"]["dropped"]["loss"] > 0  # the simulator's channel applied the link
    ref = _run_reference(seed=0)
    assert ref["success"]
    assert abs(s["distance_max_m"] - ref["distance_max_m"]) <= 0.15 * ref["distance_max_m"], \
        (s["distance_max_m"], ref["distance_max_m"])


@pytest.mark.benchmark
def test_ros2_sim_gives_the_same_episode_twice(tmp_path, ros_env):
    """The lockstep simulator gives the same episode twice for one seed (its syncs: every node acts
    on the same inputs at the same simulated times, however loaded the machine)."""
    s = _team(tmp_path, ros_env, seed=0)
    (tmp_path / "again").mkdir()
    again = _team(tmp_path / "again", ros_env, seed=0)
    same = ("distance_per_robot_m", "goals_per_robot", "decisions_by_trigger", "upload_bytes", "download_bytes",
            "messages", "sim_time_s", "syncs")
    assert {k: again[k] for k in same} == {k: s[k] for k in same}


def small_office(tmp_path: Path) -> list[str]:
    """A 30 x 24 m generated office (rooms off 1-2.5 m corridors, 0.8-1 m doors) as map_server YAML."""
    from world.buildings import generate_office

    path = tmp_path / "office-5.yaml"
    generate_office(5, (30.0, 24.0)).write(path)
    return ["--map", str(path)]


def test_killing_one_explore_node_the_others_finish(tmp_path, ros_env):
    """In an office, as a building team runs (learned-global-delta, q4 vectors, on the simulator's
    graph): robot 2's node is killed; the others explore on and end the episode themselves, and the
    summary names it lost. Where the kill lands on robot 2's way depends on the machine's timing:
    mostly the others reach theta; twice in about eight full-suite runs they ended `nothing_left` at
    94.5 % (theta 95 %; likely the node robot 2 last named on its way, which the others count
    visited though it never scanned there). So: they end it, not the clock, and explore nearly all."""
    s = _team(tmp_path, ros_env, seed=1, kill=2, world=small_office(tmp_path),
              planner=["--planner", "learned-global-delta", "--message-format", "q4"])
    assert s["lost_robots"] == [2]
    assert s["done_reason"] in ("theta", "nothing_left") and s["explored_rate"] >= 0.9, s["done_reason"]


def test_without_the_extra_ros2_commands_say_what_to_install(tmp_path):
    code = ("import sys\nfor m in ('rclpy', 'nav_msgs', 'nav_msgs.msg'):\n    sys.modules[m] = None\n"
            "from launch.cli import main\nsys.argv = ['bwexplore'] + sys.argv[1:]\nmain()")
    for args in (["ros2", "explore", "--robot", "0", "--robots", "1", "--peer"],
                 ["ros2", "sim", "--insecure", "--generate", "1"]):
        r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and "pip install -e '.[ros2]'" in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def _live_run(args: list[str], topics: dict, env: dict) -> Listener:
    """Run a `bwexplore` command with a listener on ``topics`` (latched); every topic must arrive."""
    t = Listener("live_test")
    for name, kind in topics.items():
        t.listen(kind, name, latched())
    t.start()
    try:
        r = subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, timeout=180,
                           cwd=ROOT, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        try:
            wait_for(lambda: all(t.got[k] for k in topics), 20, "every live topic")
        except AssertionError:
            raise AssertionError(f"live topics never received: {[k for k in topics if not t.got[k]]}") from None
    finally:
        t.close()
    return t


def test_sim_publishes_the_run_live(ros_env):
    """`sim --ros2`: a separate rclpy subscriber gets the MCAP export's topics, in the map frame."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import OccupancyGrid, Path
    from visualization_msgs.msg import MarkerArray

    topics = {"/world/map": OccupancyGrid, "/robot_0/belief": OccupancyGrid, "/robot_1/pose": PoseStamped,
              "/robot_1/path": Path, "/robot_0/graph": MarkerArray, "/channel/links": MarkerArray}
    t = _live_run(["sim", "--robots", "2", "--generate", "3", "--ros2", "--quiet"], topics, ros_env)
    m = t.got["/world/map"][-1]
    assert m.header.frame_id == "map" and (m.info.width, m.info.height) == (250, 250)
    vals = np.frombuffer(bytes(memoryview(m.data).cast("B")), np.int8)
    assert set(np.unique(vals)) <= {0, 100} and (vals == 100).any()
    belief = np.frombuffer(bytes(memoryview(t.got["/robot_0/belief"][-1].data).cast("B")), np.int8)
    assert (belief == -1).any() and (belief == 0).any()  # explored in part
    assert len(t.got["/robot_1/path"][-1].poses) >= 2  # the robot moved


def test_run_publishes_the_run_live_from_its_processes(ros_env):
    """`run --ros2`: the world process publishes the world's topics, each robot process its own belief."""
    from nav_msgs.msg import OccupancyGrid, Path

    topics = {"/world/map": OccupancyGrid, "/robot_0/belief": OccupancyGrid, "/robot_1/belief": OccupancyGrid,
              "/robot_1/path": Path}
    # robot 0 stalls 4 s at step 2, so the run outlasts DDS discovery on a loaded machine (seen in CI: a
    # 2-second run can be over before a robot process's publishers are matched); beliefs change after it
    t = _live_run(["run", "--robots", "2", "--generate", "3", "--planner", "greedy", "--max-steps", "20", "--ros2",
                   "--stall", "0@2:4", "--deadline", "10", "--quiet"], topics, ros_env)
    assert len(t.got["/robot_1/path"][-1].poses) >= 2


def test_the_goal_is_replaced_once_the_map_shows_its_utility_gone():
    """The node takes each SLAM map into its graph as it comes, not only at decisions: a goal whose
    frontier the map has since filled in is replaced at once ("utility_gone"), not after the robot
    drove there. (Before, maps were applied only at decisions, so this trigger never fired.)"""
    from launch.ros2.explore import Explorer, TeamMember
    from launch.ros2.msgs import PlanningFrame
    from launch.ros2.settings import ExploreSettings
    from world.geometry import FREE, OCCUPIED, UNKNOWN

    frame = PlanningFrame((0.0, 0.0), (50, 50), 0.4)  # 20 m x 20 m
    truth = np.full((50, 50), FREE, np.int8)
    truth[[0, -1], :] = OCCUPIED
    truth[:, [0, -1]] = OCCUPIED
    seen = np.full((50, 50), UNKNOWN, np.int8)
    seen[:, :25] = truth[:, :25]  # the west half known: the frontier runs down the middle
    ex = Explorer(TeamMember(0, 1, planner="greedy"), ExploreSettings(), frame)
    ex.on_map(seen)
    ex.on_pose(3.0, 10.0)
    d = ex.decide(0.0)
    assert ex.goal_had_utility and not d.nothing_left
    assert ex.due(0.5) is None  # far from the goal, nothing changed
    ex.on_map(truth)  # SLAM has since seen the whole room
    ex.apply_map()
    assert ex.due(0.6) == "utility_gone"


def test_a_node_counts_only_the_nodes_it_stood_at_as_visited():
    """A SLAM map taken in on the way leaves the nearest node unvisited (a visited node's leftover
    frontiers read 0: claimed, every node the robot passed near read as seen from, and a team in an
    office stopped at 87 % with nothing left); a decision within --arrive of a node visits it."""
    from launch.ros2.explore import Explorer, TeamMember
    from launch.ros2.msgs import PlanningFrame
    from launch.ros2.settings import ExploreSettings
    from world.geometry import FREE, OCCUPIED

    frame = PlanningFrame((0.0, 0.0), (50, 50), 0.4)
    grid = np.full((50, 50), FREE, np.int8)
    grid[[0, -1], :] = OCCUPIED
    grid[:, [0, -1]] = OCCUPIED
    # the plain lattice: its nodes exist before the first decision (a grown graph's come with it)
    ex = Explorer(TeamMember(0, 1, planner="greedy"), ExploreSettings(graph="lattice"), frame)
    ex.on_map(grid)
    at = ex.agent.node_xy[ex.agent.lattice.node_cells()[:, 0] >= 0]
    a, b = (frame.to_map(p) for p in (at[6], at[7]))  # two neighbouring nodes, 4 m apart
    ex.on_pose(*a)
    ex.decide(0.0)
    node_a = ex.agent.node
    assert ex.agent.visited[node_a]
    ex.on_pose(a[0] + 0.7 * (b[0] - a[0]), a[1] + 0.7 * (b[1] - a[1]))  # on the way: nearer b, 1.2 m off
    ex.on_map(grid.copy())
    ex.apply_map()
    node_b = ex.current_node()
    assert node_b != node_a and not ex.agent.visited[node_b] and ex.agent.node == node_a
    ex.decide(0.5)  # a decision on the way (its goal's utility gone, a timeout): placed at b, not there
    assert ex.agent.node == node_b and not ex.agent.visited[node_b]
    ex.on_pose(*b)
    ex.decide(1.0)
    assert ex.agent.visited[node_b]


def _bare_sim(**sim):
    """A `ros2 sim` world without ROS or Zenoh (its clock and motion only), on the 60 m dungeon."""
    from comms.link import LinkConfig
    from launch.ros2.settings import SimSettings
    from launch.ros2.sim import RosSim
    from world.maps import generate_dungeon
    from world.world import WorldConfig

    logs: list[str] = []
    rs = RosSim(generate_dungeon(7, size_m=60), 3, WorldConfig(), LinkConfig(), 0, SimSettings(time_scale=10, **sim),
                ["tcp/127.0.0.1:1"], None, log=logs.append)
    return rs, logs


def _free_goal_near(rs, i: int, metres: float) -> tuple[float, float]:
    """A free cell straight in line of sight of robot i, about ``metres`` away (internal metres)."""
    from world.geometry import segment_free

    r0, c0 = rs.cell_of(rs.robots[i].xy)
    k = int(metres / rs.cs)
    for dr, dc in [(0, 1), (1, 0), (0, -1), (-1, 0)]:
        rr, cc = r0 + dr * k, c0 + dc * k
        if 0 <= rr < rs.free.shape[0] and 0 <= cc < rs.free.shape[1] and rs.free[rr, cc] \
                and segment_free(rs.world.grid, r0, c0, rr, cc):
            return (cc + 0.5) * rs.cs, (rr + 0.5) * rs.cs
    raise AssertionError("no free cell in line of sight")


def test_a_lockstep_sync_ends_when_every_live_node_has_acted_and_never_hangs():
    """Lockstep: a sync is a publish period or less (an arrival is a sync of its own); it ends only
    when every live node's status names it and the goals and team messages that status counts
    have come (they travel apart from it); a lost node is not waited for, a silent live one only
    up to --decision-wait (counted); a node reads its part of the announcement. (Checked to fail with ``unanswered`` ignoring the goal and message counts.)"""
    import msgpack

    from launch.ros2.radio import Radio, RadioConfig

    rs, logs = _bare_sim(decision_wait_s=5.0, publish_period_s=2.0)
    rs.set_goal(0, _free_goal_near(rs, 0, 1.2))  # a short leg: it arrives before the period is up
    rs.set_goal(1, _free_goal_near(rs, 1, 8.0))
    assert rs.sync_dt() == pytest.approx(rs.until_next_arrival_s()) and rs.sync_dt() < 2.0
    rs.move(rs.sync_dt())
    assert not rs.robots[0].path and rs.robots[0].arrived and rs.robots[1].path  # arrived at the sync's end
    assert rs.sync_dt() == pytest.approx(2.0)  # no arrival within a period: a period
    k = 4
    for r in rs.robots:
        r.status, r.goals_in, r.msgs_in = {"sync": k, "goals": 2, "sent": 3}, 2, 3
    assert rs.unanswered(k) == [] and rs.answered(k, 0.0, 1.0)
    rs.robots[0].status = {"sync": k - 1, "goals": 2, "sent": 3}  # still on the last sync
    rs.robots[1].goals_in = 1  # its status came before its goal
    rs.robots[2].msgs_in = 2  # ... before its team message
    assert rs.unanswered(k) == [0, 1, 2] and not rs.answered(k, 0.0, 4.9)
    rs.robots[0].alive = False  # lost (its liveliness lapsed): not waited for
    rs.robots[1].goals_in, rs.robots[2].msgs_in = 2, 3
    assert rs.unanswered(k) == [] and rs.hold_timeouts == 0
    rs.robots[0].alive, rs.robots[1].status = True, {}  # a silent live node: let go after --decision-wait
    assert not rs.answered(k, 0.0, 4.9) and rs.answered(k, 0.0, 5.1)
    assert rs.hold_timeouts == 1 and "did not act on sync 4" in logs[-1]
    rs.t_sim, rs.robots[2].map_stamp, rs.robots[2].pose_stamp, rs.robots[2].inboxes = 12.5, 100.25, 101.5, 7
    radio = Radio(2, 3, RadioConfig())
    radio.q.put(("control", rs.tick_message(k)))
    radio.q.put(("control", msgpack.packb(["done", 0])))
    radio.poll()
    assert radio.sync.k == k and radio.sync.t_s == 12.5 and (radio.sync.map_stamp, radio.sync.pose_stamp) == (100.25, 101.5)
    assert radio.sync.inboxes == 7 and radio.done
    radio.q.put(("control", rs.tick_message(k - 1)))  # an older one re-sent: the latest is kept
    radio.poll()
    assert radio.sync.k == k


def test_an_arrived_node_decides_on_the_map_that_shows_the_goal():
    """On reaching its goal the node waits (up to --map-wait) for a map stamped at or after the
    pose that reached it, so it decides on the view from the goal, as `run`'s robots do."""
    from launch.ros2.explore import Explorer, TeamMember
    from launch.ros2.msgs import PlanningFrame
    from launch.ros2.settings import ExploreSettings
    from world.geometry import FREE, OCCUPIED, UNKNOWN

    frame = PlanningFrame((0.0, 0.0), (50, 50), 0.4)
    seen = np.full((50, 50), UNKNOWN, np.int8)
    seen[1:-1, 1:25] = FREE
    seen[[0, -1], :] = OCCUPIED
    ex = Explorer(TeamMember(0, 1, planner="greedy"), ExploreSettings(map_wait_s=2.0), frame)
    ex.on_map(seen, stamp=10.0)
    ex.on_pose(3.0, 10.0, stamp=10.0)
    d = ex.decide(0.0)
    ex.on_pose(*d.goal_xy, stamp=20.0)  # at the goal; the latest map is from before
    assert ex.due(1.0) is None and ex.due(2.9) is None
    ex.on_map(seen, stamp=20.0)  # the map with the view from the goal
    assert ex.due(3.0) == "arrived"
    ex.decide(3.0)
    ex.on_pose(*ex.goal.goal_xy, stamp=30.0)
    assert ex.due(3.1) is None and ex.due(5.2) == "arrived"  # no such map: decided on the old one after 2 s
