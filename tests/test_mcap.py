"""MCAP export (launch/ros2_export.py): a real recorded run, converted, read back with the mcap
reader and the ROS 2 (CDR) decoder of mcap_ros2, checked against the same seeded episode rerun here."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launch.ros2_export import (RecordingError, TOPIC_TYPES, encode_grid, encode_markers, encode_path, encode_pose,
                                export_mcap, marker, marker_as_ros, msgdef)

SIM = ["--robots", "2", "--generate", "3", "--max-steps", "8", "--planner", "greedy"]


def bwexplore(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("bwexplore")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "launch.cli"]
    r = subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=timeout, cwd=cwd)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r


def read_mcap(path: Path) -> tuple[dict, list]:
    """(channel topic -> schema name, [(topic, log_time, decoded message)]) in log-time order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        msgs = [(ch.topic, m.log_time, dec) for _, ch, m, dec in reader.iter_decoded_messages(log_time_order=True)]
    return schemas, msgs


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def grid_of(msg) -> np.ndarray:
    """An OccupancyGrid's data back in image row order (row 0 at the top)."""
    return np.asarray(msg.data, np.int8).reshape(msg.info.height, msg.info.width)[::-1]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from clirun import cli  # in this process; `run --mcap` below is the console script

    d = tmp_path_factory.mktemp("mcap")
    r = cli("sim", *SIM, "--record", "run.rrd", cwd=d)
    assert r.returncode == 0, r.stderr
    stats = export_mcap(d / "run.rrd", d / "run.mcap")
    schemas, msgs = read_mcap(d / "run.mcap")
    return d, stats, schemas, msgs


@pytest.fixture(scope="module")
def episode_trace():
    """The same seeded episode in-process: per step, the clock, robot positions and beliefs."""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners import make_planner
    from comms.link import LinkConfig
    from world.maps import generate_dungeon
    from world.world import WorldConfig

    gmap = generate_dungeon(3)
    cfg = EpisodeConfig(n_robots=2, seed=0, world=WorldConfig(max_steps=8), link=LinkConfig())
    trace = []

    def snap(ep, _rec=None):
        w = ep.world
        trace.append({"step": w.step_count, "clock_s": w.clock_s, "xy": w.node_xy[w.nodes].copy(),
                      "beliefs": [r.belief.grid.copy() for r in ep.robots]})

    ep = Episode(gmap, lambda i: make_planner("greedy", None), cfg, on_step=snap)
    snap(ep)
    ep.run()
    return gmap, trace


def test_every_topic_has_its_ros2_schema(exported):
    _, stats, schemas, msgs = exported
    want = {}
    for pattern, schema in TOPIC_TYPES.items():
        for i in range(2):
            want[pattern.format(i=i)] = schema
    assert schemas == want
    counts = {}
    for topic, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == stats["topics"] and stats["messages"] == len(msgs)
    assert stats["steps"] == 8 and stats["robots"] == 2 and stats["bytes"] == (exported[0] / "run.mcap").stat().st_size


def test_message_definitions_are_embedded_as_ros2_bag_writes_them():
    text = msgdef("nav_msgs/msg/OccupancyGrid")
    assert text.startswith("std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n")
    blocks = text.split("=" * 80 + "\n")
    assert [b.splitlines()[0] for b in blocks[1:]] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: nav_msgs/MapMetaData",
        "MSG: geometry_msgs/Pose", "MSG: geometry_msgs/Point", "MSG: geometry_msgs/Quaternion"]
    stats_def = msgdef("bwexplore_msgs/msg/ChannelStats")
    assert "uint64[] upload_bytes" in stats_def and "MSG: std_msgs/Header" in stats_def


def test_fast_encoders_write_the_bytes_of_mcap_ros2s_encoder():
    from mcap_ros2._dynamic import serialize_dynamic

    def ref(schema, msg):
        return bytes(serialize_dynamic(schema, msgdef(schema))[schema](msg))

    t = 12_345_678_901
    ms = [marker(t, "", 0, 1.0, action=3),
          marker(t, "nodes", 7, 0.72, np.array([[1.5, 2.25], [3.0, 4.0]]),
                 np.array([[1, 0, 0, 1], [0.2, 0.4, 0.6, 0.8]], np.float32)),
          marker(t, "labels", 9, 1.2, text="0->1 37 B loss", at=(5.0, 6.5), mid=3, color=(0.5, 0.5, 0.5, 1.0)),
          marker(t, "edges", 5, 0.1, np.array([[0.0, 0.0], [1.0, 1.0]]), color=(0.1, 0.2, 0.3, 0.4))]
    assert encode_markers(ms) == ref("visualization_msgs/msg/MarkerArray", {"markers": [marker_as_ros(m) for m in ms]})
    pose = (1.0, 2.0, 0.38268343236508984, 0.9238795325112867)

    def ros_pose(ts, p):
        return {"header": {"stamp": {"sec": ts // 10**9, "nanosec": ts % 10**9}, "frame_id": "map"},
                "pose": {"position": {"x": p[0], "y": p[1], "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": p[2], "w": p[3]}}}

    assert encode_pose(t, pose) == ref("geometry_msgs/msg/PoseStamped", ros_pose(t, pose))
    path = [(0, (0.0, 0.0, 0.0, 1.0)), (t, pose)]
    assert encode_path(t, path) == ref("nav_msgs/msg/Path", {"header": ros_pose(t, pose)["header"],
                                                            "poses": [ros_pose(a, b) for a, b in path]})
    grid = np.array([[-1, 0, 100], [0, 0, -1]], np.int8)
    assert encode_grid(t, grid, 0.4) == ref("nav_msgs/msg/OccupancyGrid", {
        "header": ros_pose(t, pose)["header"],
        "info": {"map_load_time": {"sec": 0, "nanosec": 0}, "resolution": 0.4, "width": 3, "height": 2,
                 "origin": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"w": 1.0}}},
        "data": [0, 0, -1, -1, 0, 100]})  # bottom row first


def test_occupancy_grids_match_the_beliefs_cell_by_cell(exported, episode_trace):
    _, _, _, msgs = exported
    gmap, trace = episode_trace
    by_time: dict[int, list] = {}
    for s in trace:
        by_time.setdefault(round(s["clock_s"] * 1e9), []).append(s)
    world_map = [m for topic, _, m in msgs if topic == "/world/map"]
    assert len(world_map) == 1
    m = world_map[0]
    assert m.info.resolution == pytest.approx(gmap.cell_size) and (m.info.height, m.info.width) == gmap.occupied.shape
    assert (m.info.origin.position.x, m.info.origin.position.y, m.info.origin.orientation.w) == (0.0, 0.0, 1.0)
    assert np.array_equal(grid_of(m), np.where(gmap.occupied, 100, 0))
    checked = 0
    for i in range(2):
        grids = [(t, m) for topic, t, m in msgs if topic == f"/robot_{i}/belief"]
        assert grids, f"robot {i} wrote no belief"
        prev = None
        for t, m in grids:
            assert stamp_ns(m.header) == t and m.header.frame_id == "map"
            assert m.info.resolution == pytest.approx(gmap.cell_size)
            got = grid_of(m)
            assert set(np.unique(got)) <= {-1, 0, 100}
            assert prev is None or not np.array_equal(prev, got), "a grid is written only when it changes"
            prev = got
            steps = [s for k, v in by_time.items() if abs(k - t) <= 1000 for s in v]
            assert steps, f"belief stamp {t} is no step's time"
            want = [np.where(s["beliefs"][i] == 1, 100, s["beliefs"][i]).astype(np.int8) for s in steps]
            assert any(np.array_equal(got, w) for w in want), f"robot {i} belief at t={t} differs"
            checked += 1
    assert checked >= 4


def test_pose_timestamps_follow_the_step_clock(exported, episode_trace):
    _, _, _, msgs = exported
    gmap, trace = episode_trace
    clock = [round(s["clock_s"] * 1e9) for s in trace]
    stats = [(t, m) for topic, t, m in msgs if topic == "/channel/stats"]
    assert [m.step for _, m in stats] == list(range(len(trace)))
    height_m = gmap.occupied.shape[0] * gmap.cell_size
    for i in range(2):
        poses = [(t, m) for topic, t, m in msgs if topic == f"/robot_{i}/pose"]
        assert len(poses) == len(trace)  # one per step, step 0 included
        times = [t for t, _ in poses]
        assert times == sorted(times)
        assert all(stamp_ns(m.header) == t for t, m in poses)
        assert all(abs(t - c) <= 1000 for t, c in zip(times, clock))
        assert times == [t for t, _ in stats]
        for (_, m), s in zip(poses, trace):  # ROS frame: y up from the map's bottom edge
            x, y = s["xy"][i]
            assert (m.pose.position.x, m.pose.position.y) == pytest.approx((x, height_m - y))
            q = m.pose.orientation
            assert q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w == pytest.approx(1.0)
        path = [m for topic, _, m in msgs if topic == f"/robot_{i}/path"][-1]
        assert [stamp_ns(p.header) for p in path.poses] == sorted(stamp_ns(p.header) for p in path.poses)


def test_graph_links_and_stats_decode(exported):
    _, _, _, msgs = exported
    graph = [m for topic, _, m in msgs if topic == "/robot_0/graph"]
    nodes = [mk for mk in graph[0].markers if mk.ns == "nodes"]
    assert nodes and nodes[0].type == 7 and len(nodes[0].points) == len(nodes[0].colors) > 0
    assert any(mk.ns == "edges" and mk.type == 5 and len(mk.points) % 2 == 0 for mk in graph[0].markers)
    links = [m for topic, _, m in msgs if topic == "/channel/links"]
    assert all(m.markers[0].action == 3 for m in links)
    delivered = [mk for m in links for mk in m.markers if mk.ns == "delivered"]
    assert delivered and all(mk.type == 5 for mk in delivered)
    last = [m for topic, _, m in msgs if topic == "/channel/stats"][-1]
    assert len(last.upload_bytes) == len(last.download_bytes) == 2 and sum(last.upload_bytes) > 0
    assert len(last.drop_causes) == len(last.drops) and "loss" in last.drop_causes


def test_not_a_bwexplore_recording_is_a_one_line_error(tmp_path):
    import rerun as rr

    text = tmp_path / "notes.rrd"
    text.write_text("not a recording\n")
    other = tmp_path / "other.rrd"
    rec = rr.RecordingStream("someone-else", recording_id="x")
    rec.save(str(other))
    rec.log("points", rr.Points2D([[1.0, 2.0]]))
    rec.flush()
    rec.disconnect()
    for bad in (text, other, tmp_path / "missing.rrd"):
        with pytest.raises(ValueError) as exc:
            export_mcap(bad, tmp_path / "out.mcap")
        assert isinstance(exc.value, RecordingError)
        msg = str(exc.value)
        assert "\n" not in msg and str(bad) in msg


def test_a_killed_robots_run_still_exports(tmp_path):
    """`run --mcap` (recording to a temporary .rrd, then converting) with robot 1 killed mid-run."""
    r = bwexplore("run", "--robots", "2", "--generate", "3", "--max-steps", "10", "--planner", "greedy",
                  "--kill", "1@3", "--mcap", "run.mcap", cwd=tmp_path)
    assert "run.mcap" in r.stdout and not list(tmp_path.glob("*.rrd"))  # the recording was only a means
    schemas, msgs = read_mcap(tmp_path / "run.mcap")
    stats = {"steps": max(m.step for topic, _, m in msgs if topic == "/channel/stats")}
    assert set(schemas) == {p.format(i=i) for p in TOPIC_TYPES for i in range(2)}
    steps = {m.step: t for topic, t, m in msgs if topic == "/channel/stats"}
    assert sorted(steps) == list(range(stats["steps"] + 1))
    killed = [t for topic, t, _ in msgs if topic == "/robot_1/belief"]
    alive = [t for topic, t, _ in msgs if topic == "/robot_0/belief"]
    # robot 1 logged up to its death (the kill lands at step 3, give or take the step in flight), robot 0 on
    assert killed and max(killed) <= steps[5] < max(alive)
    for i in range(2):  # the world still places both robots every step
        assert len([1 for topic, _, _ in msgs if topic == f"/robot_{i}/pose"]) == stats["steps"] + 1


def test_export_is_deterministic_and_reading_in_windows_changes_nothing(exported, tmp_path, monkeypatch):
    import launch.ros2_export as X

    d, stats, _, _ = exported
    monkeypatch.setattr(X, "STEP_WINDOW", 3)  # the recording read 3 steps at a time instead of all at once
    again = export_mcap(d / "run.rrd", tmp_path / "again.mcap")
    assert again["topics"] == stats["topics"]
    assert (tmp_path / "again.mcap").read_bytes() == (d / "run.mcap").read_bytes()


def test_sim_mcap_and_export_cli(tmp_path, exported):
    from clirun import cli

    r = cli("sim", "--robots", "2", "--generate", "3", "--max-steps", "5", "--mcap", "sim.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    schemas, msgs = read_mcap(tmp_path / "sim.mcap")
    assert set(schemas) == {p.format(i=i) for p in TOPIC_TYPES for i in range(2)}
    assert "mcap: sim.mcap" in r.stderr  # the runner's output
    # `export` of a `sim --record` recording (the module's, also 2 robots), in this process
    shutil.copy(exported[0] / "run.rrd", tmp_path / "sim.rrd")
    r = cli("export", "sim.rrd", "--mcap", "again.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert read_mcap(tmp_path / "again.mcap")[0] == schemas and "ROS 2 messages" in r.stderr  # the runner's output

    for args, needle in ((["export", "sim.rrd", "--mcap", "x.txt"], "must end in .mcap"),
                         (["export", "sim.rrd", "--mcap", "no/such/dir/x.mcap"], "does not exist"),
                         (["export", "nothing.rrd", "--mcap", "x.mcap"], "nothing.rrd"),
                         (["sim", "--generate", "3", "--mcap", "no/such/dir/x.mcap"], "does not exist")):
        bad = cli(*args, cwd=tmp_path)
        assert bad.returncode == 2 and needle in bad.stderr and "Traceback" not in bad.stderr, (args, bad.stderr)
