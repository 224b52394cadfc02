"""Bad inputs and faults, each with its expected outcome, run as a user would run them (not a test).

    python tools/fault_matrix.py [--only NAME ...] [--list]

Every case starts real `bwexplore` processes (the console entry point, loopback Zenoh, real files)
and checks what a user would see: the exit code, one line on stderr rather than a traceback, what
is left on disk, what the summary says. It prints one row per case and a total, `N cases, N as
expected`, and exits 1 if any case is not. Run it on an older checkout to see which defects it had:
`PYTHONPATH=/path/to/old python tools/fault_matrix.py` (cases whose flags that checkout lacks fail
there too). Cases are bounded in time; the whole table takes a few minutes on two cores.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENTRY = ("import sys\ntry:\n    from launch.entry import main\nexcept ImportError:  # a checkout from before launch.entry\n"
         "    from launch.cli import main\nsys.argv[0] = 'bwexplore'\nmain()")


def bw(args: list[str], timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", ENTRY, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "CI": "1", **(env or {})})


def one_line_error(r: subprocess.CompletedProcess, needle: str, code: int = 2) -> tuple[bool, str]:
    err = r.stderr.strip()
    ok = r.returncode == code and needle in err and "Traceback" not in err and len(err.splitlines()) == 1
    return ok, f"exit {r.returncode}: {err.splitlines()[-1][:110] if err else '(nothing on stderr)'}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout: float = 60) -> None:
    """Until something accepts TCP connections on 127.0.0.1:port (a world up), for at most ``timeout``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)


# ------------------------------------------------------------------ cases
def hostile_checkpoint(tmp: Path):
    import torch

    target = tmp / "pwned.txt"

    class Evil:
        def __reduce__(self):
            return (open, (str(target), "w"))

    torch.save({"policy": Evil(), "net_config": {}}, tmp / "evil.pt")
    r = bw(["sim", "--generate", "1", "--robots", "2", "--planner", "learned", "--checkpoint", str(tmp / "evil.pt"),
            "--max-steps", "2"])
    ok, detail = one_line_error(r, "refused")
    return ok and not target.exists(), ("code ran: the file appeared; " if target.exists() else "") + detail


def world_port_in_use(tmp: Path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        try:
            r = bw(["world", "--listen", f"tcp/127.0.0.1:{port}", "--insecure", "--generate", "1", "--robots", "2"],
                   timeout=30)
        except subprocess.TimeoutExpired:
            return False, "still waiting after 30 s, silent"
    return one_line_error(r, "in use")


def robot_wrong_password(tmp: Path):
    users = tmp / "users.txt"
    users.write_text("robot0:right0\nrobot1:right1\noperator:op\n")
    users.chmod(0o600)
    port = free_port()
    world = subprocess.Popen([sys.executable, "-c", ENTRY, "world", "--users", str(users), "--robots", "2",
                              "--generate", "5", "--listen", f"tcp/127.0.0.1:{port}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(port)
        t0 = time.monotonic()
        try:
            r = bw(["robot", "--id", "0", "--robots", "2", "--connect", f"tcp/127.0.0.1:{port}"], timeout=60,
                   env={"BWEXPLORE_ZENOH_USER": "robot0", "BWEXPLORE_ZENOH_PASSWORD": "wrong"})
        except subprocess.TimeoutExpired:
            return False, "no answer in 60 s"
        took = time.monotonic() - t0
    finally:
        world.kill()
        world.wait()
    ok, detail = one_line_error(r, "refused the session")
    return ok and took < 20, f"{took:.0f} s, {detail}"


def faults_in_summary(tmp: Path):
    out = tmp / "f.json"
    r = bw(["run", "--generate", "1", "--robots", "3", "--planner", "greedy", "--max-steps", "20", "--kill", "1@5",
            "--stall", "2@3:4", "--deadline", "1", "--summary-json", str(out), "--quiet"], timeout=240)
    if r.returncode != 0 or not out.exists():
        return False, f"exit {r.returncode}: {r.stderr.strip().splitlines()[-1][:100] if r.stderr.strip() else ''}"
    s = json.loads(out.read_text())
    faults = {f["fault"]: f for f in s.get("faults", [])}
    ok = ("kill" in faults and faults["kill"]["fired_step"] == 5 and "stall" in faults
          and s.get("missed_deadlines_from_load", [1])[2] == 0 and "machine's load" not in r.stdout)
    return ok, f"faults {sorted(faults)}, missed {s.get('missed_deadlines')}, from faults {s.get('missed_deadlines_from_faults')}"


def fault_that_cannot_fire(tmp: Path):
    return one_line_error(bw(["run", "--generate", "1", "--robots", "3", "--max-steps", "40", "--kill", "1@500"]),
                          "can never fire")


def rerun_off_with_record(tmp: Path):
    rrd = tmp / "r.rrd"
    r = bw(["sim", "--generate", "1", "--robots", "2", "--max-steps", "3", "--record", str(rrd), "--quiet"],
           env={"RERUN": "off"})
    ok = r.returncode == 0 and rrd.exists() and rrd.stat().st_size > 10_000
    tail = r.stderr.strip().splitlines()[-1][:100] if r.stderr.strip() else ""
    return ok, f"exit {r.returncode}, recording {'written' if rrd.exists() else 'missing'}; {tail}"


def ctrl_c_in_start_up(tmp: Path):
    p = subprocess.Popen([sys.executable, "-c", ENTRY, "run", "--generate", "1", "--robots", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    ok = p.returncode == 130 and "Traceback" not in err
    return ok, f"exit {p.returncode}: {err.strip().splitlines()[-1][:100] if err.strip() else '(nothing)'}"


def interrupted_run_leaves_no_temp_folder(tmp: Path):
    before = set(glob.glob(os.path.join(tempfile.gettempdir(), "bwexplore-run-*")))
    # a stalled robot holds the run mid-episode for a minute, however fast this machine is
    p = subprocess.Popen([sys.executable, "-c", ENTRY, "run", "--generate", "1", "--robots", "4", "--planner", "greedy",
                          "--stall", "0@1:60", "--deadline", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    t_end = time.monotonic() + 60  # until its robot processes are up (the run's folder made, the episode under way)
    while time.monotonic() < t_end and not subprocess.run(["pgrep", "-f", "bwexplore robot"], capture_output=True).stdout:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    left = set(glob.glob(os.path.join(tempfile.gettempdir(), "bwexplore-run-*"))) - before
    return p.returncode == 130 and not left, f"exit {p.returncode}, left behind: {sorted(left) or 'nothing'}"


def bad_flag_values(tmp: Path):
    cases = [(["sim", "--robots", "abc"], "robots"), (["sim", "--threshold", "2"], "threshold"),
             (["sim", "--loss", "1.5"], "loss"), (["sim", "--start", "x,y", "--generate", "1"], "--start")]
    bad = []
    for args, needle in cases:
        r = bw(args)
        if r.returncode != 2 or "Traceback" in r.stderr:
            bad.append(" ".join(args))
    return not bad, f"{len(cases) - len(bad)} of {len(cases)} refused in one line" + (f"; not: {bad}" if bad else "")


def hostile_map_files(tmp: Path):
    (tmp / "garbage.png").write_bytes(b"not a png at all")
    (tmp / "m.yaml").write_text("image: nowhere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    (tmp / "t.yaml").write_text("image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\n")
    (tmp / "y.yaml").write_text(": : not yaml [\n")
    results = [one_line_error(bw(["sim", "--map", str(tmp / f), "--robots", "2"]), f) for f in
               ("garbage.png", "m.yaml", "t.yaml", "y.yaml")]
    ok = all(o for o, _ in results)
    return ok, "; ".join(f"{'ok' if o else 'NOT'} {d.split(': ', 2)[-1][:40]}" for o, d in results)


def start_in_a_wall(tmp: Path):
    from world.buildings import generate_building

    generate_building("office", 2).write(tmp / "o.yaml")
    return one_line_error(bw(["sim", "--map", str(tmp / "o.yaml"), "--start", "0,5", "--robots", "2"]),
                          "nearest free point")


def two_runs_at_once(tmp: Path):
    ps = [subprocess.Popen([sys.executable, "-c", ENTRY, "run", "--generate", str(k), "--robots", "2", "--planner",
                            "greedy", "--max-steps", "10", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
          for k in (1, 2)]
    codes = [p.wait(timeout=240) for p in ps]
    return codes == [0, 0], f"exit codes {codes}"


def nan_and_inf_flags(tmp: Path):
    cases = [["sim", "--latency", "nan"], ["sim", "--loss", "inf"], ["run", "--timeout", "nan"], ["sim", "--threshold", "nan"],
             ["train", "--lr", "inf"], ["ros2", "sim", "--insecure", "--speed", "nan"]]
    bad = [" ".join(a) for a in cases if not one_line_error(bw(a), "finite")[0]]
    return not bad, f"{len(cases) - len(bad)} of {len(cases)} refused in one line" + (f"; not: {bad}" if bad else "")


def plain_endpoint_with_tls(tmp: Path):
    r = bw(["certs", "--out", str(tmp / "c"), "--host", "127.0.0.1", "--robots", "1"])
    if r.returncode != 0:
        return False, f"certs: exit {r.returncode} {r.stderr.strip()[-80:]}"
    a = one_line_error(bw(["world", "--insecure", "--tls", str(tmp / "c"), "--listen", f"tcp/127.0.0.1:{free_port()}"]),
                       "tls/HOST:PORT")
    b = one_line_error(bw(["robot", "--id", "0", "--robots", "1", "--connect", f"tls/127.0.0.1:{free_port()}"]),
                       "needs --tls")
    return a[0] and b[0], f"{a[1][:50]}; {b[1][:50]}"


def robot_of_another_authority(tmp: Path):
    """Mutual TLS: a robot whose certificates another authority signed is refused, in one line."""
    for d in ("team", "other"):
        bw(["certs", "--out", str(tmp / d), "--host", "127.0.0.1", "--robots", "1"])
    port = free_port()
    world = subprocess.Popen([sys.executable, "-c", ENTRY, "world", "--insecure", "--tls", str(tmp / "team"),
                              "--robots", "1", "--generate", "5", "--listen", f"tls/127.0.0.1:{port}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(port)
        r = bw(["robot", "--id", "0", "--robots", "1", "--tls", str(tmp / "other"), "--connect", f"tls/127.0.0.1:{port}"],
               timeout=60)
    finally:
        world.kill()
        world.wait()
    return one_line_error(r, "refused the session")


def run_over_tls(tmp: Path):
    out = tmp / "s.json"
    r = bw(["run", "--generate", "3", "--robots", "2", "--planner", "greedy", "--max-steps", "8", "--tls", "--quiet",
            "--summary-json", str(out)])
    ok = r.returncode == 0 and out.exists() and json.loads(out.read_text())["steps"] > 0
    return ok, f"exit {r.returncode}" + (f", {json.loads(out.read_text())['steps']} steps" if out.exists() else "")


def sigterm_mid_run(tmp: Path):
    before = set(glob.glob(os.path.join(tempfile.gettempdir(), "bwexplore-run-*")))
    p = subprocess.Popen([sys.executable, "-c", ENTRY, "run", "--generate", "2", "--robots", "3", "--planner", "greedy",
                          "--deadline", "30", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "CI": "1"})
    t_end = time.monotonic() + 60  # until its robot processes are up (the run under way)
    while time.monotonic() < t_end and not subprocess.run(["pgrep", "-f", "bwexplore robot"], capture_output=True).stdout:
        time.sleep(0.1)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    left = set(glob.glob(os.path.join(tempfile.gettempdir(), "bwexplore-run-*"))) - before
    orphans = subprocess.run(["pgrep", "-f", "bwexplore robot|bwexplore world"], capture_output=True, text=True).stdout.split()
    ok = p.returncode != 0 and "Traceback" not in err and not left and not orphans
    return ok, f"exit {p.returncode}, temp folders left {len(left)}, orphans {len(orphans)}"


def hostile_scenario_files(tmp: Path):
    files = {"not-toml.toml": "loss = = 3\n", "unknown-key.toml": "lossy = 0.3\n", "bad-value.toml": "loss = 1.5\n",
             "nan.toml": "latency = nan\n"}
    results = []
    for name, text in files.items():
        (tmp / name).write_text(text)
        results.append(one_line_error(bw(["sim", "--generate", "1", "--scenario", str(tmp / name)]), name))  # names the file
    ok = all(o for o, _ in results)
    return ok, "; ".join(f"{'ok' if o else 'NOT'} {n}" for (o, _), n in zip(results, files))


def hostile_wire_bytes(tmp: Path):
    """A rogue session (an --insecure run: no access control) floods robot 0's outbox with garbage and
    forged messages: the channel drops and counts them, and the run completes."""
    import numpy as np

    from comms import zenoh_io as Z
    from comms.schema import RobotMessage

    port, out = free_port(), tmp / "s.json"
    p = subprocess.Popen([sys.executable, "-c", ENTRY, "run", "--robots", "2", "--planner", "greedy", "--generate", "5",
                          "--max-steps", "15", "--port", str(port), "--insecure", "--quiet", "--summary-json", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env={**os.environ, "CI": "1"})
    try:
        wait_for_port(port)
        with Z.open_session(Z.make_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as rogue:
            # garbage, and a well-formed message that claims robot 1 on robot 0's key, taking turns
            payloads = (b"\x92\x01garbage", RobotMessage.learned(1, 0, 0.0, 0.0, 0, np.zeros(64, np.float32)).encode())
            for k in range(120):
                rogue.put(Z.key_outbox(0), payloads[k % 2])
                time.sleep(0.025)
        _, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
    if p.returncode != 0 or not out.exists():
        return False, f"exit {p.returncode}: {err.strip().splitlines()[-1][:90] if err.strip() else ''}"
    dropped = json.loads(out.read_text())["messages"]["dropped"]["malformed"]
    return dropped > 0, f"run completed, {dropped} malformed copies dropped and counted"


def committed_results_name_the_checkpoint(tmp: Path):
    """Every committed result of the shipped policy names its sha256 (else it may be stale, silently)."""
    import hashlib
    import re

    root = Path(__file__).resolve().parents[1]
    sha = hashlib.sha256((root / "agent" / "checkpoints" / "learned.pt").read_bytes()).hexdigest()
    docs = [root / "agent" / "checkpoints" / "README.md", root / "docs" / "buildings" / "README.md",
            root / "docs" / "scaling" / "README.md"]
    stale = [str(d.relative_to(root)) for d in docs
             if not d.exists() or not any(sha.startswith(h) for h in re.findall(r"\b[0-9a-f]{12,64}\b", d.read_text()))]
    return not stale, f"{len(docs) - len(stale)} of {len(docs)} name checkpoint {sha[:12]}" + (f"; not: {stale}" if stale else "")


def ros2_without_the_extra(tmp: Path):
    code = ("import sys\nfor m in ('rclpy', 'nav_msgs', 'nav_msgs.msg'):\n    sys.modules[m] = None\n" + ENTRY)
    r = subprocess.run([sys.executable, "-c", code, "ros2", "sim", "--insecure", "--generate", "1"], capture_output=True,
                       text=True, timeout=60, env={**os.environ, "CI": "1"})
    return one_line_error(r, "pip install -e '.[ros2]'")


CASES = [
    ("hostile checkpoint pickle", hostile_checkpoint),
    ("world on a port in use", world_port_in_use),
    ("robot with a wrong password", robot_wrong_password),
    ("kill + stall listed in the summary", faults_in_summary),
    ("a fault that cannot fire", fault_that_cannot_fire),
    ("RERUN=off with --record", rerun_off_with_record),
    ("Ctrl-C during start-up", ctrl_c_in_start_up),
    ("Ctrl-C mid-run: no temp folder left", interrupted_run_leaves_no_temp_folder),
    ("bad flag values", bad_flag_values),
    ("hostile map files", hostile_map_files),
    ("start in a wall", start_in_a_wall),
    ("two runs at once", two_runs_at_once),
    ("nan and inf flag values", nan_and_inf_flags),
    ("--tls with a tcp/ endpoint, tls/ without --tls", plain_endpoint_with_tls),
    ("robot of another authority (mutual TLS)", robot_of_another_authority),
    ("run --tls on loopback", run_over_tls),
    ("SIGTERM mid-run: no temp folder, no orphans", sigterm_mid_run),
    ("ros2 commands without the extra", ros2_without_the_extra),
    ("hostile scenario files", hostile_scenario_files),
    ("hostile wire bytes from a rogue session", hostile_wire_bytes),
    ("committed results name the shipped checkpoint", committed_results_name_the_checkpoint),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="run only cases whose name contains one of these words")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    a = ap.parse_args()
    cases = [c for c in CASES if not a.only or any(w in c[0] for w in a.only)]
    if a.list:
        print("\n".join(name for name, _ in cases))
        return
    good = 0
    t_all = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bwexplore-faults-") as d:
        for k, (name, fn) in enumerate(cases):
            tmp = Path(d) / f"case{k}"
            tmp.mkdir()
            t0 = time.monotonic()
            try:
                ok, detail = fn(tmp)
            except Exception as exc:  # noqa: BLE001 -- a case that breaks is a case not as expected
                ok, detail = False, f"{type(exc).__name__}: {str(exc)[:100]}"
            good += ok
            print(f"{'ok ' if ok else 'NOT'} | {name:38s} | {time.monotonic() - t0:5.1f} s | {detail}", flush=True)
    print(f"{len(cases)} cases, {good} as expected ({time.monotonic() - t_all:.0f} s)")
    sys.exit(0 if good == len(cases) else 1)


if __name__ == "__main__":
    main()
