"""The oracle reference (agent.oracle): a plan on the known true map that reaches the threshold, and
the bench's oracle columns with their settings-keyed cache."""

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from agent.episode import Episode, EpisodeConfig
from agent.graph import shortest_paths
from agent.oracle import OracleResult, compact_graph, oracle_distance
from agent.planners import make_planner
from world.core import seeds_for
from world.maps import generate_dungeon
from world.truth import TruthGraph
from world.world import World, WorldConfig


@pytest.fixture(scope="module")
def small():
    return generate_dungeon(1, size_m=50)  # 125 x 125 cells: a second or so for the oracle


@pytest.fixture(scope="module")
def result(small):
    return oracle_distance(small, 2, 0)


def test_oracle_reaches_the_threshold_and_is_deterministic(small, result):
    assert result.d_oracle_m > 0 and result.viewpoints >= 1
    assert result.reached_threshold and result.covered_fraction >= 0.95
    assert result.d_oracle_m == max(result.route_lengths_m)
    again = oracle_distance(small, 2, 0)
    assert again.to_dict() | {"solve_time_s": 0} == result.to_dict() | {"solve_time_s": 0}
    assert OracleResult.from_dict(json.loads(json.dumps(result.to_dict()))) == result


def test_the_oracle_plan_is_executable_in_the_world(small, result):
    """Replayed in the world: the episode's start nodes, valid one-edge moves, the world's own scans
    reach the threshold, and the worst robot travels D_oracle."""
    w = World(small, 2, WorldConfig(), seeds_for(0, 2).world)
    assert tuple(w.nodes) == result.start_nodes
    truth = TruthGraph(small, w.lattice, radius_m=20.0)
    ids, index, neigh, xy = compact_graph(truth, truth.component(w.nodes[0]) & truth.node_free)
    for i in range(2):
        w.sense(i)
    travelled = [0.0, 0.0]
    for i, route in enumerate(result.routes):
        at = w.nodes[i]
        for goal in route:
            _, pred = shortest_paths(neigh, xy, [index[at]])
            path, node = [], int(index[goal])
            while node != index[at]:  # the shortest path at -> goal, read backwards
                path.append(int(ids[node]))
                node = int(pred[0, node])
            for nxt in reversed(path):  # one graph edge a step, a scan at every stop
                assert w.valid_move(at, nxt)
                travelled[i] += float(np.linalg.norm(w.node_xy[nxt] - w.node_xy[at]))
                w.nodes[i] = at = nxt
                w.sense(i)
    assert w.explored_rate >= 0.95
    assert max(travelled) == pytest.approx(result.d_oracle_m, abs=1e-3)


@pytest.mark.parametrize("planner", ["mtsp", "greedy"])
def test_oracle_is_no_longer_than_a_real_planner(small, result, planner):
    ep = Episode(small, lambda i: make_planner(planner), EpisodeConfig(n_robots=2, seed=0))
    assert tuple(ep.world.nodes) == result.start_nodes  # the same starting positions
    s = ep.run()
    assert s["success"]
    assert result.d_oracle_m <= s["distance_max_m"]


def test_bench_oracle_columns_and_cache(tmp_path, small, result, monkeypatch):
    import launch.bench as bench

    # the tables and CSVs are read below; the plots of these six runs are not (test_baselines'
    # bench test checks them), and drawing them cost about half of this test's time
    monkeypatch.setattr(bench, "plot", lambda *a, **k: None)
    mp = tmp_path / "small.png"
    small.to_paper_png(mp)
    out = tmp_path / "b"
    spec = bench.BenchSpec([str(mp)], ["greedy"], [2])
    recs = bench.run_bench(spec, out, progress=False)
    (r,) = recs
    assert r["D_oracle_m"] == result.d_oracle_m
    assert r["D_over_oracle"] == pytest.approx(r["D_m"] / result.d_oracle_m, abs=1e-3) and r["D_over_oracle"] >= 1
    table = (out / "table.md").read_text()
    assert "| D_oracle (m) | D / oracle |" in table
    assert f"| {result.d_oracle_m:.1f} | {r['D_over_oracle']:.2f} |" in table
    row = next(csv.DictReader(open(out / "episodes.csv")))
    assert float(row["D_oracle_m"]) == result.d_oracle_m
    (cached,) = sorted((out / "oracle").glob("*.json"))
    assert not json.loads((out / "episodes" / next((out / "episodes").iterdir()).name).read_text()).get("D_oracle_m")

    def never(args):
        raise AssertionError("the cached oracle should have been reused")

    # same settings: reused, nothing computed
    with monkeypatch.context() as m:
        m.setattr(bench, "_oracle_worker", never)
        assert bench.run_bench(spec, out, progress=False)[0]["D_oracle_m"] == result.d_oracle_m
    # a cached result whose settings differ from the run's is not reused (even under its own name)
    rec = json.loads(cached.read_text())
    rec["settings"]["search"]["solution_limit"] = 1
    rec["d_oracle_m"] = 1e6
    cached.write_text(json.dumps(rec))
    assert bench.run_bench(spec, out, progress=False)[0]["D_oracle_m"] == result.d_oracle_m
    # a changed setting (the seed places the robots) computes a new one beside the old
    other = bench.run_bench(replace(spec, seed=1), out, progress=False)[0]
    assert len(list((out / "oracle").glob("*.json"))) == 2
    assert other["D_oracle_m"] == oracle_distance(small, 2, 1).d_oracle_m
    # a new algorithm version invalidates every cached result
    with monkeypatch.context() as m:
        m.setattr("agent.oracle.ORACLE_VERSION", 10_000)
        bench.run_bench(spec, out, progress=False)
    assert len(list((out / "oracle").glob("*.json"))) == 3
    # off: no oracle, the columns say so
    off = bench.run_bench(replace(spec, oracle=False), out, progress=False)[0]
    assert "D_oracle_m" not in off
    assert "| - | - |" in (out / "table.md").read_text()
    assert next(csv.DictReader(open(out / "episodes.csv")))["D_oracle_m"] == ""
