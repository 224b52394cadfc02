"""Long scenarios (``python -m pytest -m benchmark``; skipped by default): the paper-table claims
that take minutes, checked on generated maps training never saw."""

import csv
import subprocess
import sys

import pytest

pytestmark = pytest.mark.benchmark


def bench(tmp_path, *args):
    out = tmp_path / "b"
    r = subprocess.run([sys.executable, "-m", "launch.cli", "bench", "--generate", "10", "--seed", "9000",
                        "--out", str(out), "--workers", "2", *args], capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0, r.stderr
    return list(csv.DictReader(open(out / "episodes.csv")))


def test_learned_explores_every_map_at_a_thousandth_of_mtsp_bytes(tmp_path):
    rows = bench(tmp_path, "--robots", "4", "--planners", "learned", "mtsp")
    by = {p: [r for r in rows if r["planner"] == p] for p in ("learned", "mtsp")}
    assert all(r["success"] == "True" for r in by["learned"])
    up = {p: sum(int(r["UV_bytes"]) for r in rs) for p, rs in by.items()}
    assert up["learned"] < 0.01 * up["mtsp"]


def test_a_lossy_slow_link_costs_learned_little(tmp_path):
    ideal = bench(tmp_path / "ideal", "--robots", "4", "--planners", "learned")
    lossy = bench(tmp_path / "lossy", "--robots", "4", "--planners", "learned", "--bandwidth", "9.6kbps", "--loss", "0.3",
                  "--latency", "50")
    d = lambda rs: sum(float(r["D_m"]) for r in rs) / len(rs)  # noqa: E731
    assert all(r["success"] == "True" for r in lossy)
    assert d(lossy) <= 1.15 * d(ideal)


def test_in_offices_the_policy_with_map_changes_is_as_short_as_mtsp(tmp_path):
    """On 10 generated offices (seeds 0-9: never trained or selected on), N = 4, ideal link: the
    shipped policy sending its belief's changes with its vector (learned-global-delta) explores
    every one and its mean D is within 5 % of map-sharing mtsp's, for about the upload of an
    episode of the vector-only learned planner and a fortieth of mtsp's (the 50-office bench: 293.0 m
    against mtsp's 301.6; 20.8 kB against 21.2 and 964 kB: 385 B a step against 292, in fewer steps)."""
    maps = tmp_path / "offices"
    r = subprocess.run([sys.executable, "-m", "launch.cli", "maps", "generate", "--style", "office", "--count", "10",
                        "--seed", "0", "--out", str(maps)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "b"
    r = subprocess.run([sys.executable, "-m", "launch.cli", "bench", "--maps", str(maps), "--robots", "4", "--planners",
                        "learned-global-delta", "learned", "mtsp", "--no-oracle", "--out", str(out), "--workers", "2"],
                       capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    by = {p: [r for r in rows if r["planner"] == p] for p in ("learned-global-delta", "learned", "mtsp")}
    assert all(r["success"] == "True" for rs in by.values() for r in rs)
    d = {p: sum(float(r["D_m"]) for r in rs) / len(rs) for p, rs in by.items()}
    up = {p: sum(int(r["UV_bytes"]) for r in rs) for p, rs in by.items()}
    assert d["learned-global-delta"] <= 1.05 * d["mtsp"], d
    assert up["learned-global-delta"] <= 1.1 * up["learned"] and up["learned-global-delta"] < 0.05 * up["mtsp"], up
