"""Real Rerun recordings, checked with Rerun's own tools and read back through the SDK."""

import subprocess
import sys

import cv2
import pytest

from launch.recording import read_columns, verify

WORLD = ["/world/map", "/world/robots", "/world/trajectories", "/world/explored", "/world/explored_rate"]


def default_sigint() -> None:
    """In a child before exec: SIGINT as a shell gives it (default, unblocked), whatever the test
    process inherited or was left with (a child of a process ignoring SIGINT ignores it too)."""
    import signal

    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def bw(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, timeout=timeout)


def entities(table):
    return {c.split(":")[0] for c in table.column_names if c.startswith("/")}


@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory):
    from clirun import cli  # in this process (the recorder is its own process all the same)

    d = tmp_path_factory.mktemp("rec")
    path, out = d / "sim.rrd", d / "s.json"
    r = cli("sim", "--generate", "2", "--robots", "2", "--max-steps", "12", "--loss", "0.3", "--record", str(path),
            "--summary-json", str(out))
    assert r.returncode == 0, r.stderr
    import json

    return path, json.loads(out.read_text())


def test_sim_recording_verifies_and_has_one_row_per_step(sim_recording):
    path, summary = sim_recording
    ok, msg = verify(path)
    assert ok, msg
    t = read_columns(path, ["/**"])
    assert t.column("step").to_pylist() == list(range(summary["steps"] + 1))
    found = entities(t)
    for e in WORLD + ["/channel/links", "/channel/bytes", "/channel/drops", "/settings",
                      "/robots/0/belief", "/robots/1/graph/nodes", "/robots/1/graph/edges", "/robots/0/frontiers",
                      "/robots/1/frontiers_presumed_seen",
                      "/channel/bytes/upload", "/channel/bytes/download", "/channel/drops/loss"]:  # the viewer's panels
        assert e in found, e
    assert "/world/explored:SegmentationImage:buffer" in t.column_names  # the mask that dims the unexplored
    for e in ("/world/robots:Points2D:positions", "/world/explored_rate:Scalars:scalars",
              "/robots/0/graph/nodes:Points2D:positions", "/channel/bytes:Scalars:scalars"):
        assert all(v is not None for v in t.column(e).to_pylist()), e  # one entry per step
    presumed = [p for p in t.column("/robots/1/frontiers_presumed_seen:Points2D:positions").to_pylist() if p]
    assert presumed  # greedy robots do not share maps: some frontier is presumed seen by the team mate
    beliefs = [b is not None for b in t.column("/robots/0/belief:Image:buffer").to_pylist()]
    assert beliefs[0] and sum(beliefs) >= 3  # logged whenever a scan added to it
    labels = [l for row in t.column("/channel/links:LineStrips2D:labels").to_pylist() if row for l in row]
    assert any("delivered" in l for l in labels) and any("loss" in l for l in labels)


def test_render_video_has_a_frame_per_step(sim_recording, tmp_path):
    from clirun import cli  # the video, the GIF and the error from the CLI in this process

    path, summary = sim_recording
    out = tmp_path / "run.mp4"
    r = cli("render", path, "--out", out)
    assert r.returncode == 0, r.stderr
    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == summary["steps"] + 1
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    bright = [int((f.min(axis=2) > 200).sum()) for f in (frames[0], frames[-1])]
    assert bright[1] > 1.5 * bright[0], bright  # the unexplored part is dimmed: the explored area grows
    gif = tmp_path / "run.gif"
    assert cli("render", path, "--out", gif).returncode == 0 and gif.stat().st_size > 1000
    bad = cli("render", tmp_path / "none.rrd")
    assert bad.returncode == 2 and "not found" in bad.stderr


def test_distributed_recording_merges_all_processes_and_survives_a_kill(tmp_path):
    path = tmp_path / "run.rrd"
    r = bw("run", "--robots", "3", "--planner", "greedy", "--generate", "3", "--max-steps", "15", "--kill", "2@6", "--record", str(path))
    assert r.returncode == 0, r.stderr
    ok, msg = verify(path)
    assert ok, msg
    t = read_columns(path, ["/**"])
    found = entities(t)
    for e in WORLD + ["/robots/0/belief", "/robots/1/belief", "/robots/2/belief", "/channel/links"]:
        assert e in found, e
    steps = t.column("step").to_pylist()
    assert steps[0] == 0 and steps == sorted(set(steps))
    killed = [b is not None for b in t.column("/robots/2/belief:Image:buffer").to_pylist()]
    assert 3 <= sum(killed) <= 8  # its rows up to the kill survived


def test_bad_record_path_is_a_clear_error():
    from clirun import cli

    r = cli("sim", "--record", "out.txt")
    assert r.returncode == 2 and ".rrd" in r.stderr


def test_run_record_works_without_the_venv_on_path(tmp_path):
    """The Rerun CLI used to merge and verify is the binary bundled with rerun-sdk, not one found on
    PATH: `.venv/bin/bwexplore run --record` works without an activated venv."""
    import os
    from pathlib import Path

    exe = Path(sys.executable).with_name("bwexplore")
    if not exe.exists():
        pytest.skip("no bwexplore console script next to this interpreter")
    out = tmp_path / "r.rrd"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PATH")} | {"PATH": "/usr/bin:/bin"}
    r = subprocess.run([str(exe), "run", "--robots", "2", "--planner", "greedy", "--generate", "1", "--max-steps", "3",
                        "--record", str(out)], capture_output=True, text=True, timeout=180, env=env)
    assert r.returncode == 0, r.stderr[-1500:]
    assert out.exists() and verify(out)[0]


RECORDING_PRODUCER = """
import sys
import time
from agent.episode import Episode, EpisodeConfig
from agent.planners.greedy import GreedyPlanner
from launch.recording import EpisodeRecorder
from world.maps import generate_dungeon
from world.recorder_config import RecorderConfig

ep = Episode(generate_dungeon(1), lambda i: GreedyPlanner(), EpisodeConfig(n_robots=3, seed=0))
rec = EpisodeRecorder(RecorderConfig(path=sys.argv[1]), 3).attach(ep, {})
try:
    ep.run()
    while True:  # keep producing frames (of the finished episode) until a signal ends us, at about a
        rec.log(ep, [])  # simulation's pace: flat out, it queued hundreds of MB that the signal's flush
        time.sleep(0.02)  # then wrote (and verify read) for seconds
finally:
    rec.close()
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_interrupted_recording_still_verifies(tmp_path, sig):
    """The recorder process logs beside the simulation; Ctrl-C or SIGTERM in mid-run flushes what
    was queued and closes the file (through the simulation's finally blocks), and when the
    simulation is killed outright the recorder notices its parent is gone and closes the file
    itself. (Checked to fail for SIGKILL: with the recorder keeping its own copy of the pipe's sending
    end, it never sees the end of file and the recording is never closed.)"""
    import signal

    from tests.waiting import wait_for

    rrd = tmp_path / "cut.rrd"
    p = subprocess.Popen([sys.executable, "-c", RECORDING_PRODUCER, str(rrd)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    wait_for(lambda: rrd.exists() and rrd.stat().st_size > 200_000, 120, "the recording to grow")
    p.send_signal(getattr(signal, sig))
    p.communicate(timeout=60)
    assert p.returncode != 0
    wait_for(lambda: verify(rrd)[0], 60, "the recording to be closed")
    assert len(read_columns(rrd, ["/world/robots"])) > 3


def test_a_failing_recorder_fails_the_run(tmp_path, dungeon):
    """A recorder that cannot write fails the run with its error (checked to fail: with the status
    check in EpisodeRecorder.close removed, this passes silently)."""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners.greedy import GreedyPlanner
    from launch.recording import EpisodeRecorder, RecorderError
    from world.recorder_config import RecorderConfig
    from world.world import WorldConfig

    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=2, seed=0, world=WorldConfig(max_steps=3)))
    rec = EpisodeRecorder(RecorderConfig(path=str(tmp_path / "no" / "such" / "dir" / "x.rrd")), 2).attach(ep, {})
    with pytest.raises(RecorderError, match="No such file"):
        try:
            ep.run()  # the recorder's death stops the run at the next step ...
        finally:
            rec.close()  # ... or, at the latest, here
    assert ep.world.step_count < 3 or rec.closed


def test_sim_without_recording_never_imports_rerun():
    code = ("import sys; from launch.cli import main; sys.argv = ['bwexplore', 'sim', '--generate', '1', '--robots', '2',"
            " '--max-steps', '3', '--planner', 'learned', '--quiet']\ntry:\n    main()\nexcept SystemExit:\n    pass\n"
            "print('RERUN' if 'rerun' in sys.modules else 'NO-RERUN', 'TORCH' if 'torch' in sys.modules else 'NO-TORCH')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-1000:]
    assert r.stdout.strip().splitlines()[-1] == "NO-RERUN NO-TORCH"


@pytest.mark.parametrize("planner", ["learned", "mtsp"])
def test_recording_never_changes_the_run(dungeon, planner):
    """What a recording extracts per step (agent.view_frame) must not touch the robots' step: the
    same seed gives the same trajectories and bytes with and without it. (Checked to fail: with
    robot_frame calling agent.observe(), the learned robots decide on an observation built before
    receiving and the trajectories part at step 1.)"""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners import make_planner
    from agent.view_frame import robot_frame
    from world.world import WorldConfig

    def run(hook: bool) -> dict:
        ep = Episode(dungeon, lambda i: make_planner(planner), EpisodeConfig(n_robots=3, seed=4, world=WorldConfig(max_steps=25)))
        if hook:
            frames = [robot_frame(r, 0) for r in ep.robots]
            ep.on_step.append(lambda e, rec: frames.extend(robot_frame(r, rec.step) for r in e.robots))
        s = ep.run()
        return {"trajectories": s["trajectories"], "upload": s["upload_bytes"]}

    assert run(True) == run(False)


def test_rows_sent_as_columns_read_back_per_step(tmp_path):
    """Rows buffered per entity and sent as columns come back one per step, each with its own
    length (an empty row is an empty list, a step without a row has none), constants in every row."""
    import numpy as np
    import rerun as rr

    from world.recorder_config import RecorderConfig
    from world.viz import Recorder, segments

    path = tmp_path / "rows.rrd"
    rec = Recorder(RecorderConfig(path=str(path)), 1, send_blueprint=False)
    lengths = {0: 2, 1: 0, 3: 3}  # step 2 has no row
    for step, k in lengths.items():
        rec.at(step, 0.5 * step)
        pts = np.arange(2 * k, dtype=float).reshape(k, 2) + step
        rec.row("p", rr.Points2D, positions=pts, labels=[f"{step}.{j}" for j in range(k)],
                constant=lambda: rr.Points2D.from_fields(radii=[0.7]))
        rec.row("s", rr.LineStrips2D, strips=segments(pts, pts + 1))
        rec.row("x", rr.Scalars, scalars=float(step))
        if step == 1:
            rec.send()  # two sends: the rows of both come back
    with pytest.raises(ValueError, match="2 values in a row of 1"):
        rec.row("p", rr.Points2D, positions=np.zeros((1, 2)), labels=["a", "b"])
    rec.close()
    t = read_columns(path, ["/**"])
    steps = t.column("step").to_pylist()
    assert steps == [0, 1, 3]
    labels = t.column("/p:Points2D:labels").to_pylist()
    assert labels == [["0.0", "0.1"], [], ["3.0", "3.1", "3.2"]]
    assert [len(v) for v in t.column("/s:LineStrips2D:strips").to_pylist()] == [2, 0, 3]
    assert t.column("/s:LineStrips2D:strips").to_pylist()[2][1] == [[5.0, 6.0], [6.0, 7.0]]
    assert t.column("/x:Scalars:scalars").to_pylist() == [[0.0], [1.0], [3.0]]
    assert t.column("/p:Points2D:radii").to_pylist() == [[pytest.approx(0.7)]] * 3


def test_goal_boxes_count_as_many_as_goals(tmp_path):
    """A robot without a goal draws no box: Rerun counts a box batch by its half sizes, so they are
    in each row beside the centres (checked to fail with the half sizes logged static: rows without
    a goal then kept one half size, a box at the origin)."""
    from clirun import cli

    path = tmp_path / "f.rrd"
    r = cli("sim", "--generate", "2", "--robots", "2", "--planner", "frontier", "--max-steps", "6", "--record", path)
    assert r.returncode == 0, r.stderr
    t = read_columns(path, ["/robots/**"])
    centers = t.column("/robots/0/goal:Boxes2D:centers").to_pylist()
    sizes = t.column("/robots/0/goal:Boxes2D:half_sizes").to_pylist()
    rows = [(len(c), len(s)) for c, s in zip(centers, sizes) if c is not None]
    assert rows and all(nc == ns for nc, ns in rows), rows
    assert (0, 0) in rows  # step 0: no goal yet


def test_a_recorder_stopped_mid_run_stops_the_run(tmp_path, dungeon):
    """A recorder that ends before the run (here: SIGTERM to it alone, which closes its file
    cleanly) stops the run at the next step with a clear error, never recording the rest into
    nothing (checked to fail: without the raise in EpisodeRecorder.log, the run finished silently)."""
    import signal

    from agent.episode import Episode, EpisodeConfig
    from agent.planners.greedy import GreedyPlanner
    from launch.recording import EpisodeRecorder, RecorderError
    from tests.waiting import wait_for
    from world.recorder_config import RecorderConfig
    from world.world import WorldConfig

    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=2, seed=0, world=WorldConfig(max_steps=30)))
    rec = EpisodeRecorder(RecorderConfig(path=str(tmp_path / "x.rrd")), 2).attach(ep, {})
    wait_for(lambda: (tmp_path / "x.rrd").exists(), 60, "the recorder to open its file")  # its handlers are set
    rec._proc.send_signal(signal.SIGTERM)
    wait_for(lambda: rec._proc.poll() is not None, 60, "the recorder to exit")
    with pytest.raises(RecorderError, match="ended before the run"):
        ep.run()
    assert ep.world.step_count <= 1
