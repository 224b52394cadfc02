"""Real processes and real Zenoh sessions on loopback."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from waiting import wait_for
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


def run_pids(stderr: str) -> dict[str, int]:
    """The child pids the launcher reports: 'processes: world=PID robot0=PID ...'."""
    line = next(l for l in stderr.splitlines() if l.startswith("processes:"))
    return {k: int(v) for k, v in (kv.split("=") for kv in line.split("(")[0].split()[1:])}


def alive(pid: int) -> bool:
    """A process exists and is not a zombie (a reaped child is gone; an orphan is not)."""
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def named_children() -> list[str]:
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [l for l in out.splitlines() if "bwexplore world" in l or "bwexplore robot" in l]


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
            wait_for(lambda: zenoh.SampleKind.PUT in alive, 10, "the liveliness token")

            def probe() -> bool:  # the route a -> b exists once a probe arrives
                a.put("bw/t", b"probe")
                return b"probe" in got
            wait_for(probe, 10, "the subscription to reach the router")
            got.clear()
            for k in range(20):
                a.put("bw/t", bytes([k]) * 256)
            wait_for(lambda: len([g for g in got if g != b"probe"]) >= 20, 10, "20 messages")
            tok.undeclare()
            wait_for(lambda: zenoh.SampleKind.DELETE in alive, 10, "the token's removal")
    assert [g for g in got if g != b"probe"] == [bytes([k]) * 256 for k in range(20)]  # all, in order
    assert zenoh.SampleKind.PUT in alive and zenoh.SampleKind.DELETE in alive


@pytest.mark.parametrize("planner,steps,extra", [("greedy", 40, []), ("frontier", 40, []), ("mtsp", 12, []),
                                                ("learned", 40, []),
                                                ("learned", 30, ["--message-format", "q4", "--send-policy", "event:1:6"])])
def test_distributed_equals_in_process(tmp_path, planner, steps, extra):
    out = tmp_path / "d.json"
    chosen = [] if planner == "learned" else ["--planner", planner]  # learned: run's and sim's default, as typed
    args = ["--robots", "3", *chosen, "--generate", "4", "--seed", "2", "--max-steps", str(steps), "--loss", "0.1",
            "--latency", "50", *extra]
    r = bw("run", *args, "--summary-json", str(out))
    assert r.returncode == 0, r.stderr + r.stdout
    d = json.loads(out.read_text())
    if planner == "learned":  # the commands as a newcomer types them: sim and run give the same run
        from clirun import cli  # sim plans in one process: this one, as well as a new one

        r = cli("sim", *args, "--summary-json", tmp_path / "s.json", "--quiet")
        assert r.returncode == 0, r.stderr
        s = json.loads((tmp_path / "s.json").read_text())
    else:
        cfg = EpisodeConfig(n_robots=3, seed=2, world=WorldConfig(max_steps=steps), link=LinkConfig(loss=0.1, latency_s=0.05))
        s = Episode(generate_dungeon(4), lambda i: make_planner(planner), cfg).run()
    assert d["trajectories"] == s["trajectories"]
    assert d["upload_bytes"] == s["upload_bytes"] and d["download_bytes"] == s["download_bytes"]
    assert d["messages"] == s["messages"] and d["messages_per_robot"] == s["messages_per_robot"]
    assert d["explored_rate"] == s["explored_rate"] and d["success"] == s["success"]
    assert d["planner_events_per_robot"] == s["planner_events_per_robot"]  # the learned loop rules' counts
    assert sum(d["messages"]["dropped"].values()) > 0  # the lossy link really dropped (and both drivers agree)


def test_debug_timeline_orders_every_phase_of_every_step(tmp_path):
    """With BWEXPLORE_TIMING_DIR (tools/bench_runtime.py), the launcher, the world and each robot
    write their timestamps, and on their one shared clock every step's phases come in protocol
    order across the processes: world puts a scan -> robot receives it -> robot puts its outbox ->
    world has it -> world has all -> world puts the inbox -> robot receives it -> robot puts its
    action -> world has it -> world has all -> world moves."""
    tl, out = tmp_path / "tl", tmp_path / "t.json"
    tl.mkdir()
    r = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--robots", "2", "--planner", "greedy", "--generate", "3",
                        "--max-steps", "6", "--summary-json", str(out)], capture_output=True, text=True, timeout=300,
                       env={**os.environ, Z.TIMING_ENV: str(tl)})
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tl.iterdir()) == ["launcher.json", "robot0.json", "robot1.json", "world.json"]
    ev = {}
    for p in tl.iterdir():
        for label, step, robot, t in json.loads(p.read_text()):
            ev.setdefault((p.stem, label, step, robot), t)
    steps = json.loads(out.read_text())["steps"]
    assert steps == 6
    for k in range(steps):
        for i in range(2):
            chain = [("world", "scan_put", k, i), (f"robot{i}", "scan_rx", k, i), (f"robot{i}", "outbox_put", k, i),
                     ("world", "outbox_rx", k, i), ("world", "outbox_all", k, -1), ("world", "inbox_put", k, i),
                     (f"robot{i}", "inbox_rx", k, i), (f"robot{i}", "action_put", k, i), ("world", "action_rx", k, i),
                     ("world", "action_all", k, -1), ("world", "moved", k, -1)]
            ts = [ev[c] for c in chain]
            assert ts == sorted(ts), (k, i, list(zip(chain, ts)))
    assert ev[("launcher", "launch", -1, -1)] < ev[("world", "up", -1, -1)] < ev[("world", "scans", 0, -1)]


def test_heavy_loss_still_finishes_and_kill_is_reported(tmp_path):
    out = tmp_path / "k.json"
    r = bw("run", "--robots", "4", "--planner", "greedy", "--generate", "7", "--loss", "0.3", "--kill", "2@5", "--summary-json", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads(out.read_text())
    assert s["success"] and s["lost_robots"] == [2]
    assert s["faults"] == [{"fault": "kill", "robot": 2, "at_step": 5, "fired_step": 5, "effect": "robot lost"}]
    assert s["messages"]["dropped"]["loss"] > 0
    traj = s["trajectories"][2]
    assert len(set(traj[6:])) <= 1  # the dead robot never moves again
    assert not [pid for pid in run_pids(r.stderr).values() if alive(pid)]
    logs = next(l for l in r.stderr.splitlines() if l.startswith("processes:")).split("(logs in ")[1].rstrip(")")
    assert not os.path.exists(logs)  # a run that succeeded leaves no temp folder (nor its password file) behind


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
    assert s["missed_deadlines"][1] >= 1 and s["missed_deadlines"][0] == 0  # counted, for the stalled robot only
    # the summary lists the fault, and the deadlines it made the robot miss are the stall's, not the machine's load
    (f,) = s["faults"]
    assert f["fault"] == "stall" and f["robot"] == 1 and f["fired_step"] in (3, 4) and f["missed_deadlines"] >= 1
    assert s["missed_deadlines_from_faults"][1] == s["missed_deadlines"][1]
    assert s["missed_deadlines_from_load"] == [0, 0]
    assert "fault: stall robot 1 at step 3" in r.stdout and "machine's load" not in r.stdout


def test_a_fault_that_cannot_fire_is_refused_before_the_run():
    from launch.cmd_episode import _faults
    from launch.settings import UsageError

    with pytest.raises(UsageError, match="can never fire"):
        _faults(["1@500"], [], 3, max_steps=40)
    with pytest.raises(UsageError, match="can never fire"):
        _faults([], ["2@40:1"], 3, max_steps=40)
    assert _faults(["1@39"], [], 3, max_steps=40).kill == {1: 39}


def test_bad_run_values_are_one_line_errors():
    busy = __import__("socket").socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    for args, needle in ((["--loss", "1.5"], "loss"), (["--bandwidth", "lots"], "bandwidth"), (["--robots", "0"], "--robots"),
                         (["--port", str(port)], "in use"), (["--kill", "9@3"], "robot"),
                         (["--kill", "1@-2"], "fault steps"), (["--deadline", "0"], "--deadline"),
                         (["--robots", "400", "--planner", "learned"], "available")):
        from clirun import cli

        r = cli("run", *args)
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
        wait_for(lambda: Z.port_in_use(port), 60, "the world's router to listen")  # refused, not absent
        with pytest.raises(Z.ConnectError, match="accepted the connection but refused the session"):
            with Z.open_session(Z.make_config("client", connect=[f"tcp/127.0.0.1:{port}"]), retry_s=3):
                pass
        _, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    s = json.loads(out.read_text())
    assert s["lost_robots"] == [] and s["steps"] > 0  # the run went on undisturbed


def test_a_robot_with_a_wrong_password_says_why_in_one_line(tmp_path):
    """It used to wait 33 s and print a ZError traceback that did not name authentication."""
    from comms.security import make_credentials

    users, _ = make_credentials(2, tmp_path)
    port = Z.free_port()
    world = subprocess.Popen([sys.executable, "-m", "launch.cli", "world", "--users", str(users), "--robots", "2",
                              "--generate", "5", "--listen", f"tcp/127.0.0.1:{port}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: Z.port_in_use(port), 60, "the world's router to listen")
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "launch.cli", "robot", "--id", "0", "--robots", "2", "--connect",
                            f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "BWEXPLORE_ZENOH_USER": "robot0", "BWEXPLORE_ZENOH_PASSWORD": "wrong"})
        took = time.monotonic() - t0
    finally:
        world.kill()
        world.wait()
    assert r.returncode == 2 and "refused the session" in r.stderr and "authentication" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert took < 20  # start-up plus the few seconds' grace, not the 30 s retry


def test_malformed_and_forged_messages_are_dropped_not_fatal(tmp_path):
    """Without access control (--insecure), a rogue session floods a robot's outbox key with
    garbage and forged messages, from its router's start to the run's end (not a fixed 3 s, which
    outlasted the run); the channel drops and counts them and the run completes."""
    p, port, out = rogue_run(tmp_path, secure=False)
    try:
        with Z.open_session(Z.make_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as rogue:
            forged = RobotMessage.learned(1, 0, 0.0, 0.0, 0, np.zeros(64, np.float32)).encode()
            t_end = time.monotonic() + 240
            while p.poll() is None and time.monotonic() < t_end:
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


def default_sigint() -> None:
    """In the child before exec: SIGINT as a shell gives it, whatever this test process inherited."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_leaves_no_orphans_and_keeps_the_recording(tmp_path):
    """The launcher reports its children's pids; after Ctrl-C in mid-run every one of them is gone,
    and what was recorded so far is merged into the --record file.
    (Checked to fail: with ProcessGroup.stop() made a no-op, the four children outlive the launcher.)"""
    from launch.recording import verify

    rrd = tmp_path / "cut.rrd"
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--robots", "3", "--planner", "greedy", "--generate", "1",
                          "--max-steps", "500", "--threshold", "1.0", "--record", str(rrd),
                          "--stall", "2@2:60"],  # robot 2 hangs at step 2: the run is still going when Ctrl-C comes
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    line = ""
    while not line.startswith("processes:"):
        line = p.stderr.readline()
        assert line or p.poll() is None, "launcher exited before starting its children"
    pids = run_pids(line)
    logs = line.split("(logs in ")[1].rstrip(")\n")
    assert len(pids) == 4 and all(alive(pid) for pid in pids.values())
    names = named_children()
    assert any(f"{pids['world']} bwexplore world" in l.strip() for l in names), names
    assert any(f"{pids['robot2']} bwexplore robot 2" in l.strip() for l in names), names
    wait_for(lambda: "robots up" in open(os.path.join(logs, "world.log")).read(), 60, "the run to start")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130
    assert not [k for k, pid in pids.items() if alive(pid)]
    assert "partial recording written" in err, err[-500:]
    assert rrd.exists() and verify(rrd)[0]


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


def test_a_crashing_robot_fails_the_run_with_its_error(tmp_path):
    """A robot process that dies of an error fails the run at once, naming the robot and the cause
    (here a corrupt checkpoint reaching the robots: `run` itself refuses it before starting)."""
    from launch.run import Faults, launch
    from launch.settings import RunSettings, TeamSettings

    bad = tmp_path / "garbage.pt"
    bad.write_bytes(os.urandom(512))
    s = RunSettings(team=TeamSettings(robots=2, planner="learned", checkpoint=str(bad)), world=WorldConfig(max_steps=3))
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"robot \d crashed \(exit 1\).*not a bwexplore policy checkpoint"):
        launch(s, Z.free_port(), Faults(), timeout_s=120, workdir=tmp_path / "run")
    assert time.monotonic() - t0 < 30  # not after the world's 60 s start-up timeout
    from clirun import cli  # the refusal before any process starts: the CLI in this process

    r = cli("run", "--robots", "2", "--generate", "1", "--checkpoint", bad)
    assert r.returncode == 2 and "not a bwexplore policy checkpoint" in r.stderr and "Traceback" not in r.stderr


def test_a_lost_robot_that_is_heard_again_rejoins():
    """The world's liveliness bookkeeping with a real Zenoh session: robot 1's token vanishes (a
    stall past the lease) and comes back; it rejoins where it stood, gets this step's scan, and the
    outage is counted. (End to end: run --lease 1 --stall 1@2:3 on a paper map gave outages [0, 1, 0].)"""
    from world.server import ServerConfig, WorldServer

    port = Z.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    srv = WorldServer(generate_dungeon(3), 2, WorldConfig(max_steps=10), LinkConfig(), 0, ServerConfig(listen=(ep,)),
                      log=lambda m: None)
    got = []
    with Z.open_session(Z.make_config("router", listen=[ep])) as s, \
         Z.open_session(Z.make_config("client", connect=[ep])) as robot1:
        srv.session = s
        robot1.declare_subscriber(Z.key_scan(1), lambda smp: got.append(smp.payload.to_bytes()))

        def routed() -> bool:
            s.put(Z.key_scan(1), b"probe")
            return bool(got)
        wait_for(routed, 10, "robot 1's subscription")
        got.clear()
        srv.events.put((1, False))
        srv.check_liveliness()
        assert not srv.world.alive[1] and not srv.channel.alive[1] and srv.lost == [1]
        srv.events.put((1, True))
        srv.check_liveliness()
        assert srv.world.alive[1] and srv.channel.alive[1] and srv.lost == [] and srv.outages == [0, 1]
        wait_for(lambda: any(g != b"probe" for g in got), 10, "the rejoined robot's scan")
    from comms.schema import decode_scan

    scan = decode_scan(next(g for g in got if g != b"probe"))
    assert scan.robot == 1 and scan.step == 0 and scan.node == srv.world.nodes[1]
