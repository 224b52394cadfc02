"""Real processes and real Zenoh sessions on loopback."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from comms import zenoh_io as Z
from comms.link import LinkConfig
from comms.schema import RobotMessage
from world.maps import generate_dungeon
from world.world import WorldConfig


def bw(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, timeout=timeout)


def children_of(pid):
    out = subprocess.run(["ps", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout
    return [l for l in out.splitlines() if "launch.cli" in l and ("world" in l or "robot" in l)]


def test_router_client_delivery_and_liveliness():
    port = Z.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    got, alive = [], []
    with Z.open_session(Z.make_config("router", listen=[ep])) as router:
        router.liveliness().declare_subscriber("bw/alive/**", lambda s: alive.append(s.kind), history=True)
        with Z.open_session(Z.make_config("client", connect=[ep])) as a, \
             Z.open_session(Z.make_config("client", connect=[ep])) as b:
            b.declare_subscriber("bw/t", lambda s: got.append(s.payload.to_bytes()))
            tok = a.liveliness().declare_token("bw/alive/robot/0")
            time.sleep(0.3)
            for k in range(20):
                a.put("bw/t", bytes([k]) * 256)
            time.sleep(0.5)
            tok.undeclare()
            time.sleep(0.3)
    assert len(got) == 20
    assert zenoh.SampleKind.PUT in alive and zenoh.SampleKind.DELETE in alive


@pytest.mark.parametrize("planner", ["greedy", "frontier", "learned"])
def test_distributed_equals_in_process(tmp_path, planner):
    out = tmp_path / "d.json"
    r = bw("run", "--robots", "3", "--planner", planner, "--generate", "4", "--seed", "2", "--max-steps", "40",
           "--loss", "0.1", "--latency", "50", "--summary-json", str(out))
    assert r.returncode == 0, r.stderr + r.stdout
    d = json.loads(out.read_text())
    cfg = EpisodeConfig(n_robots=3, seed=2, world=WorldConfig(max_steps=40), link=LinkConfig(loss=0.1, latency_s=0.05))
    s = Episode(generate_dungeon(4), lambda i: make_planner(planner), cfg).run()
    assert d["trajectories"] == s["trajectories"]
    assert d["upload_bytes"] == s["upload_bytes"] and d["download_bytes"] == s["download_bytes"]
    assert d["messages"] == s["messages"]


def test_heavy_loss_still_finishes_and_kill_is_reported(tmp_path):
    out = tmp_path / "k.json"
    r = bw("run", "--robots", "4", "--planner", "greedy", "--generate", "7", "--loss", "0.3", "--kill", "2@5", "--summary-json", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    assert s["success"] and s["lost_robots"] == [2]
    assert s["messages"]["dropped"]["loss"] > 0
    traj = s["trajectories"][2]
    assert len(set(traj[6:])) <= 1  # the dead robot never moves again
    assert not children_of(os.getpid())


def test_stalled_robot_holds_then_resumes(tmp_path):
    out = tmp_path / "s.json"
    r = bw("run", "--robots", "2", "--planner", "greedy", "--generate", "3", "--max-steps", "12", "--deadline", "1", "--stall", "1@3:3",
           "--summary-json", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    t = s["trajectories"][1]
    holds = sum(1 for a, b in zip(t, t[1:]) if a == b)
    assert holds >= 1 and s["lost_robots"] == []
    assert len(set(t[6:])) > 1  # it moves again after the stall


def test_bad_run_values_are_one_line_errors():
    busy = __import__("socket").socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    for args, needle in ((["--loss", "1.5"], "loss"), (["--bandwidth", "lots"], "bandwidth"), (["--robots", "0"], "--robots"),
                         (["--port", str(port)], "in use"), (["--kill", "9@3"], "robot")):
        r = bw("run", *args, timeout=60)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    busy.close()


def rogue_run(tmp_path, secure: bool):
    port = Z.free_port()
    out = tmp_path / "m.json"
    args = ["--robots", "2", "--planner", "greedy", "--generate", "5", "--max-steps", "15", "--port", str(port), "--summary-json", str(out)]
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", *args] + ([] if secure else ["--insecure"]),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return p, port, out


def test_rogue_session_is_refused_by_a_secure_run(tmp_path):
    p, port, out = rogue_run(tmp_path, secure=True)
    try:
        time.sleep(1.5)
        with pytest.raises(zenoh.ZError):
            with Z.open_session(Z.make_config("client", connect=[f"tcp/127.0.0.1:{port}"]), retry_s=3):
                pass
        _, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert json.loads(out.read_text())["messages"]["dropped"]["malformed"] == 0


def test_malformed_and_forged_messages_are_dropped_not_fatal(tmp_path):
    """Without access control (--insecure), a rogue session floods a robot's outbox key with
    garbage and forged messages; the channel drops and counts them and the run completes."""
    p, port, out = rogue_run(tmp_path, secure=False)
    try:
        with Z.open_session(Z.make_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as rogue:
            forged = RobotMessage.learned(1, 0, 0.0, 0.0, 0, np.zeros(64, np.float32)).encode()
            for _ in range(60):
                rogue.put(Z.key_outbox(0), b"\x92\x01garbage")
                rogue.put(Z.key_outbox(0), forged)  # claims robot 1 on robot 0's key
                time.sleep(0.05)
        _, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    s = json.loads(out.read_text())
    assert s["steps"] == 15 or s["success"]
    assert s["messages"]["dropped"]["malformed"] > 0


def test_ctrl_c_leaves_no_orphans():
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--robots", "3", "--planner", "greedy", "--generate", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(4)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=30)
    time.sleep(0.5)
    assert not [l for l in children_of(p.pid) if f" {p.pid} " in l or "launch.cli world" in l or "launch.cli robot" in l]


def test_bandwidth_cap_holds_back_maps_but_not_small_messages(tmp_path):
    res = {}
    for planner in ("mtsp", "frontier"):
        out = tmp_path / f"{planner}.json"
        r = bw("run", "--robots", "3", "--planner", planner, "--generate", "6", "--max-steps", "8",
               "--bandwidth", "9.6kbps", "--queue", "2", "--summary-json", str(out))
        assert r.returncode == 0, r.stderr
        res[planner] = json.loads(out.read_text())["messages"]
    m, f = res["mtsp"], res["frontier"]
    assert m["delivered"] < 0.5 * m["sent"] and m["dropped"]["queue"] + m["in_flight"] > 0  # 62.5 kB maps: 52 s each
    assert f["delivered"] == f["sent"] and f["in_flight"] == 0
