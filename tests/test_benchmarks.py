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
