import json
import subprocess
import sys

import numpy as np
import pytest

from agent.planners import make_planner
from agent.episode import Episode, EpisodeConfig
from agent.planners.greedy import GreedyPlanner
from world.world import WorldConfig


def run(gmap, seed, n=4, steps=128):
    ep = Episode(gmap, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=n, seed=seed, world=WorldConfig(max_steps=steps)))
    return ep, ep.run()


def test_same_seed_same_trajectories(dungeon):
    _, a = run(dungeon, 3, steps=40)
    _, b = run(dungeon, 3, steps=40)
    assert a["trajectories"] == b["trajectories"] and a["upload_bytes"] == b["upload_bytes"]


def test_greedy_explores_and_metrics_are_consistent(dungeon):
    ep, s = run(dungeon, 0)
    assert s["success"] and s["explored_rate"] >= 0.95
    assert s["distance_max_m"] == max(s["distance_per_robot_m"])
    xy = ep.world.node_xy
    for traj, d in zip(s["trajectories"], s["distance_per_robot_m"]):
        length = sum(np.linalg.norm(xy[b] - xy[a]) for a, b in zip(traj, traj[1:]))
        assert length == pytest.approx(d, abs=1e-3)


def test_robots_never_share_a_node_and_moves_are_edges(dungeon):
    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=6, seed=1))
    assert len(set(ep.world.nodes)) == 6
    for _ in range(25):
        before = list(ep.world.nodes)
        rec = ep.step()
        assert len(set(rec.nodes)) == 6, rec.report.reason
        for a, b in zip(before, rec.nodes):
            assert ep.world.valid_move(a, b)


def test_conflict_later_arrival_takes_nearest_free_neighbour(dungeon):
    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=2, seed=0))
    w = ep.world
    a = w.nodes[0]
    rep = w.move([a, a])  # robot 1 asks for robot 0's node; robot 0 stays (arrives first)
    assert rep.granted[0] == a and rep.granted[1] != a and rep.reason[1] == "conflict"
    assert rep.step_distance_m[1] > 0  # a free neighbour existed next to the start


def test_sim_cli_writes_summary(tmp_path):
    from clirun import cli  # in this process (a new one's sim: test_sim_progress_line_on_a_terminal_only)

    out = tmp_path / "s.json"
    img = tmp_path / "e.png"
    r = cli("sim", "--generate", "2", "--robots", "3", "--seed", "1", "--max-steps", "30", "--summary-json", out,
            "--image", img)
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    for k in ("success", "explored_rate", "steps", "distance_max_m", "distance_per_robot_m",
              "planning_time_s_per_robot", "seed", "map"):
        assert k in s
    assert len(s["distance_per_robot_m"]) == 3 and s["steps"] <= 30 and img.stat().st_size > 1000


@pytest.mark.parametrize("args,needle", [
    (["--robots", "0"], "--robots"), (["--threshold", "1.5"], "--threshold"), (["--loss", "-0.1"], "loss"),
    (["--planner", "nope"], "--planner must be one of"), (["--map", "/no/such.png"], "not found"),
    (["--gilbert", "0.1"], "gilbert"),
    (["--record", "/no/such/dir/x.rrd"], "does not exist"), (["--image", "/no/such/dir/x.png"], "does not exist"),
    (["--planner", "greedy", "--message-ablation", "zero"], "learned planners"),
    (["--message-ablation", "half"], "--message-ablation must be one of zero, shuffle"),
])
def test_sim_cli_bad_values_one_line(args, needle):
    """In process (the CLI the settings build): exit 2, one line, nothing run."""
    from typer.testing import CliRunner

    from launch.cli import app

    r = CliRunner().invoke(app, ["sim", *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_parallel_env_seed():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_seed_test

    from agent.env import ExplorationEnv

    parallel_seed_test(lambda: ExplorationEnv(3, config=EpisodeConfig(world=WorldConfig(max_steps=12))), num_cycles=12)


@pytest.mark.parametrize("planner", ["greedy", "frontier", "mtsp"])
def test_one_observation_per_robot_per_step(dungeon, planner):
    ep = Episode(dungeon, lambda i: make_planner(planner), EpisodeConfig(n_robots=3, seed=1, world=WorldConfig(max_steps=6)))
    ep.run()
    assert [r.observation_builds for r in ep.robots] == [ep.world.step_count] * 3
    assert [r.decisions for r in ep.robots] == [ep.world.step_count] * 3


def test_parallel_env_api():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from agent.env import ExplorationEnv

    env = ExplorationEnv(3, config=EpisodeConfig(world=WorldConfig(max_steps=25)))
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=4)
    o = obs["robot_0"]
    assert env.observation_space("robot_0").contains(o)
    obs2, rew, term, trunc, info = env.step({a: 0 for a in env.agents})
    assert set(rew) == set(env.possible_agents) and all(np.isfinite(list(rew.values())))


def test_sim_progress_line_on_a_terminal_only():
    """On a pseudo-terminal (util-linux `script`) sim and run draw the progress line, sim --quiet
    does not; piped (the runner's streams, in this process) nothing is drawn. The three terminal
    commands run side by side, and the piped one here meanwhile: none waits for another."""
    import shutil

    from clirun import cli  # not a terminal: the runner's streams, in this process

    cmd = [sys.executable, "-m", "launch.cli", "sim", "--generate", "2", "--robots", "2", "--max-steps", "4"]
    run = [sys.executable, "-m", "launch.cli", "run", "--generate", "2", "--robots", "2", "--max-steps", "4", "--planner",
           "greedy"]
    ttys = {}
    if shutil.which("script") is not None:
        ttys = {name: subprocess.Popen(["script", "-qec", " ".join(c), "/dev/null"], stdin=subprocess.DEVNULL,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                for name, c in (("sim", cmd), ("quiet", cmd + ["--quiet"]), ("run", run))}
    try:
        piped = cli(*cmd[3:])
        assert piped.returncode == 0 and "\rstep" not in piped.stderr, piped.stderr  # quiet in logs and pipes
        if not ttys:
            pytest.skip("util-linux `script` (a pseudo-terminal) is not installed")
        out = {name: p.communicate(timeout=120)[0] for name, p in ttys.items()}
    finally:
        for p in ttys.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    assert ttys["sim"].returncode == 0 and "step    4/4" in out["sim"] and "explored" in out["sim"]
    assert ttys["quiet"].returncode == 0 and "step    4/4" not in out["quiet"]
    assert ttys["run"].returncode == 0 and "step    4/4" in out["run"] and "missed deadlines 0" in out["run"]  # from the world


@pytest.mark.parametrize("planner,presumes", [("greedy", True), ("mtsp", False)])
def test_only_robots_without_map_sharing_presume_what_team_mates_saw(dungeon, planner, presumes):
    """Every node a team mate was heard on is presumed from (positions in any message of the inbox,
    not only the newest); a map-sharing robot knows what its team mates saw and presumes nothing."""
    ep = Episode(dungeon, lambda i: make_planner(planner), EpisodeConfig(n_robots=3, seed=2, world=WorldConfig(max_steps=6)))
    positions = [list(map(int, ep.world.nodes))]  # where each robot stood when it composed a message
    ep.on_step.append(lambda e, rec: positions.append(list(rec.nodes)))
    ep.run()
    heard = [{p[j] for p in positions[:-1] for j in range(3) if j != i} for i in range(3)]  # the last: never sent
    for i, r in enumerate(ep.robots):
        assert r.presumes_team_sight == presumes
        if presumes:
            assert r.graph.team_seen.any() and all(r.presumed_from[n] for n in heard[i])
        else:
            assert not r.graph.team_seen.any() and r.graph.utility_raw is r.graph.utility


def test_a_delayed_position_is_presumed_from_too(dungeon):
    """Two messages of one sender in one inbox (a delayed one and the newest): both positions."""
    from comms.schema import Payload, RobotMessage

    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=2, seed=0))
    r = ep.robots[0]
    lat = ep.world.lattice
    free = np.flatnonzero(ep.world.truth.node_free)
    a, b = (int(n) for n in free[[len(free) // 3, 2 * len(free) // 3]])
    xy = lat.node_xy()
    inbox = [RobotMessage.of(1, 5, *map(float, xy[a]), a, Payload()), RobotMessage.of(1, 6, *map(float, xy[b]), b, Payload())]
    latest = r.receive(inbox)
    assert [m.node for m in latest] == [b] and r.others[1] == b
    assert r.presumed_from[a] and r.presumed_from[b]
