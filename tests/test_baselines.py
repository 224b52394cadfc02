import csv
import io
import subprocess
import sys

import numpy as np
import pytest

from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from agent.planners.mtsp import cover_viewpoints, solve_min_max_routes
from comms.schema import RobotMessage
from world.world import WorldConfig


def test_min_max_routing_small_instance():
    # two vehicles at 0 and 1 on a line; places at x = -10, -9, 10, 11. Min-max: each takes its side.
    xs = np.array([0.0, 1.0, -10.0, -9.0, 10.0, 11.0])
    cost = np.abs(xs[:, None] - xs[None, :])
    routes = solve_min_max_routes(cost, 2)
    visited = sorted(p for r in routes for p in r)
    assert visited == [2, 3, 4, 5]
    sides = [{np.sign(xs[p]) for p in r} for r in routes]
    assert all(len(s) == 1 for s in sides) and sides[0] != sides[1]
    # longest route: vehicle at 1 goes 10, 11 (10 m); vehicle at 0 goes -9, -10 (10 m)
    lengths = [sum(cost[a, b] for a, b in zip([v] + r, r)) for v, r in enumerate(routes)]
    assert max(lengths) == pytest.approx(10.0)
    assert solve_min_max_routes(cost, 2) == routes  # deterministic


def test_viewpoint_cover_observes_every_coverable_frontier(dungeon):
    ep = Episode(dungeon, lambda i: make_planner("greedy"), EpisodeConfig(n_robots=2, seed=0, world=WorldConfig(max_steps=6)))
    ep.run()
    r = ep.robots[0]
    g = r.graph
    cand = np.flatnonzero(g.utility > 0)
    chosen, cover, fr = cover_viewpoints(r.belief.grid, g.frontier, g.node_cells, cand, g.radius_cells, 1000)
    assert len(fr) > 0 and len(chosen) > 0
    coverable = cover.any(0)
    assert coverable.sum() > 0
    assert (cover[chosen].any(0) == coverable).all()
    assert len(chosen) < len(cand)  # a cover, not every candidate


def test_mtsp_deterministic_and_map_bytes_are_encoded_sizes(dungeon):
    cfg = EpisodeConfig(n_robots=3, seed=2, world=WorldConfig(max_steps=8))
    a = Episode(dungeon, lambda i: make_planner("mtsp"), cfg)
    sa = a.run()
    b = Episode(dungeon, lambda i: make_planner("mtsp"), EpisodeConfig(n_robots=3, seed=2, world=WorldConfig(max_steps=8)))
    sb = b.run()
    assert sa["trajectories"] == sb["trajectories"]
    # the robots solved the same shared problem: identical routes
    assert a.robots[0].planner.last_routes == a.robots[1].planner.last_routes
    h, w = dungeon.shape
    one = len(RobotMessage.with_map(0, 1, 1.0, 2.0, 3, np.zeros((h, w), np.int8)).encode())
    assert sa["upload_bytes"][0] >= sa["steps"] * h * w
    steps = sa["steps"]
    assert abs(sa["upload_bytes"][0] - steps * one) <= steps * 8  # only small header ints differ
    assert sa["download_bytes"][0] == sa["upload_bytes"][1] + sa["upload_bytes"][2]  # ideal channel
    # compressed-size accounting lives in bench only (nothing else reads it)
    from launch.bench import BenchSpec, run_one

    rec = run_one(BenchSpec(["generated:3"], ["mtsp"], [3], max_steps=8, seed=2), 0, "generated:3", "mtsp", 3)
    assert 0 < rec["UV_z_bytes"] < rec["UV_bytes"] / 5


def test_frontier_message_fits_learned_budget(dungeon):
    ep = Episode(dungeon, lambda i: make_planner("frontier"), EpisodeConfig(n_robots=4, seed=0))
    s = ep.run()
    assert s["success"]
    per_msg = s["upload_bytes"][0] / s["steps"]
    assert per_msg <= 256


def test_bench_cli_resumes_and_is_reproducible(tmp_path, monkeypatch):
    """The first bench runs as a command of its own with a pool of two workers; the resumed, the
    fresh and the changed runs are the CLI in this process with one worker (no pool forked from
    the test process), so the fresh folder's CSV equal to the first also says the pool changes no
    number."""
    from clirun import cli

    from world.maps import generate_dungeon

    maps = tmp_path / "maps"  # two 50 m dungeons: the oracle (on by default) solves each in about a second
    maps.mkdir()
    for k in range(2):
        generate_dungeon(k, size_m=50).to_paper_png(maps / f"d{k}.png")
    out = tmp_path / "b"
    args = ["bench", "--maps", str(maps), "--robots", "2", "3", "--planners", "frontier", "greedy", "--max-steps", "20"]
    r = subprocess.run([sys.executable, "-m", "launch.cli", *args, "--workers", "2", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    csv1 = (out / "episodes.csv").read_text()
    assert len(csv1.strip().splitlines()) == 1 + 2 * 2 * 2
    assert "| frontier | 2 |" in (out / "table.md").read_text()
    assert (out / "distance.png").stat().st_size > 1000 and (out / "bytes.png").stat().st_size > 1000
    files = sorted((out / "episodes").glob("*.json"))
    stamp = {f: f.stat().st_mtime_ns for f in files}
    import launch.bench

    monkeypatch.setattr(launch.bench, "plot", lambda *a, **k: None)  # the plots are checked above, not below
    r = cli(*args, "--workers", "1", "--out", out)
    assert r.returncode == 0, r.stderr
    assert all(f.stat().st_mtime_ns == stamp[f] for f in files)  # nothing re-run
    # reproducible: a fresh folder gives the same CSV except wall-clock columns
    out2 = tmp_path / "c"
    r = cli(*args, "--workers", "1", "--out", out2)
    assert r.returncode == 0, r.stderr
    def strip(text: str) -> list[dict]:  # drop the wall-clock columns
        return [{k: v for k, v in row.items() if k not in ("T_ms", "wall_s")} for row in csv.DictReader(io.StringIO(text))]
    assert strip((out2 / "episodes.csv").read_text()) == strip(csv1)
    # a changed setting never reuses an episode made with another one, and the table says what ran
    r = cli(*args, "--workers", "1", "--out", out, "--loss", "0.5")
    assert r.returncode == 0, r.stderr
    assert len(list((out / "episodes").glob("*.json"))) == 2 * len(files)  # all re-run, none reused
    table = (out / "table.md").read_text()
    assert "loss=0.5" in table.splitlines()[0], table.splitlines()[0]
    rows = strip((out / "episodes.csv").read_text())
    assert rows != strip(csv1)  # new numbers (lossy links), not the cached ones


@pytest.mark.parametrize("args,needle", [
    (["--generate", "1", "--planners", "nope"], "unknown planner"),
    (["--maps", "EMPTY"], "no maps in it"),
    (["--generate", "1", "--threshold", "1.2"], "--threshold"),
    (["--generate", "1", "--threshold", "0"], "--threshold"),
])
def test_bench_bad_arguments(tmp_path, args, needle):
    from clirun import cli

    args = [str(tmp_path) if a == "EMPTY" else a for a in args]
    r = cli("bench", *args, "--out", tmp_path / "o")
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_planner_whose_logic_changed_is_benchmarked_again(monkeypatch):
    """Records are keyed by the planner's decision-logic version (from 2 on), so a bump is a new
    episode; version-1 planners keep their old keys."""
    import dataclasses

    from agent import planners
    from launch.bench import BenchSpec, episode_key, episode_settings

    spec = BenchSpec(maps=["generated:1"], planners=["learned", "mtsp"], robots=[4])
    learned = episode_settings(spec, 0, "generated:1", "learned", 4, "abc")
    mtsp = episode_settings(spec, 0, "generated:1", "mtsp", 4, None)
    assert learned["planner_version"] == planners.planner_version("learned") >= 2
    assert mtsp["planner_version"] == planners.planner_version("mtsp") >= 2
    monkeypatch.setitem(planners.PLANNERS, "mtsp", dataclasses.replace(planners.PLANNERS["mtsp"], version=1))
    assert "planner_version" not in episode_settings(spec, 0, "generated:1", "mtsp", 4, None)

    monkeypatch.setitem(planners.PLANNERS, "learned", dataclasses.replace(planners.PLANNERS["learned"], version=99))
    assert episode_key(episode_settings(spec, 0, "generated:1", "learned", 4, "abc")) != episode_key(learned)
