"""`bwexplore sweep`: a grid of links x planners, resumable, with readable tables and plots."""

import csv
import json

from comms.link import LinkConfig
from launch.sweep import SweepSpec, Variant, link_grid, pareto_front, run_sweep, wilson


def test_grid_statistics_and_front():
    cells = link_grid(LinkConfig(jitter_s=0.01), [None, 9600.0], [0.0, 0.3], [0.05], [None], [None])
    assert [(c.bandwidth_bps, c.loss) for c in cells] == [(None, 0.0), (None, 0.3), (9600.0, 0.0), (9600.0, 0.3)]
    assert all(c.jitter_s == 0.01 and c.latency_s == 0.05 for c in cells)
    lo, hi = wilson(10, 10)
    assert 0.69 < lo < 0.73 and hi == 1.0  # all 10 succeeded: still not certain
    assert pareto_front([(10, 200), (100, 150), (50, 250), (1000, 140), (1000, 300)]) == [0, 1, 3]
    assert Variant.parse("learned:q8") == Variant("learned", "q8") and Variant.parse("mtsp").label == "mtsp"
    v = Variant.parse("learned:q4@event:100:16")
    assert v == Variant("learned", "q4", "event:100:16") and v.label == "learned:q4@event:100:16"
    assert Variant.parse("learned@event:100:16").label == "learned:f32@event:100:16"


def test_sweep_resumes_and_keys_every_setting(tmp_path, monkeypatch):
    import launch.sweep

    links = link_grid(LinkConfig(), [None], [0.0, 0.5], [0.0], [None], [None])
    spec = SweepSpec(["generated:5"], [Variant("frontier"), Variant("greedy")], [2], links, max_steps=12)
    rows = run_sweep(spec, tmp_path, workers=1, progress=False)
    assert len(rows) == 4 and {r["loss"] for r in rows} == {0.0, 0.5}
    for f in ("sweep.csv", "summary.csv", "table.md", "pareto.png", "loss.png", "bandwidth.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    with open(tmp_path / "sweep.csv") as f:
        assert [r["planner"] for r in csv.DictReader(f)] == ["frontier", "greedy", "frontier", "greedy"]
    records = sorted((tmp_path / "episodes").glob("*.json"))
    assert len(records) == 4
    # the plots are checked above; the runs below check which episodes run again, not the plots
    # again (three more renderings of them cost most of this test's time)
    monkeypatch.setattr(launch.sweep, "plot", lambda summary, out: None)
    stamp = {p: p.stat().st_mtime_ns for p in records}
    again = run_sweep(spec, tmp_path, workers=1, progress=False)  # everything reused, nothing rerun
    assert again == rows and {p: p.stat().st_mtime_ns for p in records} == stamp
    # a changed setting (max steps) is a different episode: it runs, the old records stay apart
    more = run_sweep(SweepSpec(spec.maps, spec.variants, spec.robots, links, max_steps=13), tmp_path, progress=False)
    assert len(more) == 4 and len(list((tmp_path / "episodes").glob("*.json"))) == 8
    # a damaged record runs again
    records[0].write_text("{")
    assert len(run_sweep(spec, tmp_path, progress=False)) == 4
    assert json.loads(records[0].read_text())["settings"]["max_steps"] == 12
    # losing 50 % of the copies shows in what frontier robots hear
    lossy = [r for r in rows if r["loss"] == 0.5 and r["planner"] == "frontier"][0]
    assert lossy["bytes_per_robot_step"] > 0


def test_cli_rejects_bad_values_before_running(tmp_path):
    """In this process (the CLI the settings build): exit 2 is the one-line user error (an exception
    escaping the command would exit 1), and nothing ran."""
    from clirun import cli

    def sweep(*args):
        return cli("sweep", *args)

    r = sweep("--generate", "1", "--loss", "0,2", "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "loss" in r.stderr.lower() and "Traceback" not in r.stderr, r.stderr
    r = sweep("--generate", "1", "--planners", "frontier:q8", "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "message-format" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = sweep("--generate", "1", "--bandwidth", "fast", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "bandwidth" in r.stderr.lower() and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "a" / "episodes").exists()
