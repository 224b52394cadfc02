"""Hardening (issue 30): a checkpoint cannot run code; a world on a taken port says so."""

import subprocess
import sys

import pytest
import torch

from agent.checkpoint import CheckpointError, read_checkpoint
from agent.planners import make_planner


class _Hostile:
    """Pickles as a call to open(target, 'w'): a file appears if the loader runs the pickle."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return (open, (self.target, "w"))


def hostile_checkpoint(tmp_path):
    target = tmp_path / "pwned.txt"
    p = tmp_path / "evil.pt"
    torch.save({"policy": _Hostile(target), "net_config": {}}, p)
    return p, target


def test_a_hostile_pickle_runs_nothing_and_is_a_one_line_error(tmp_path):
    p, target = hostile_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="refused") as e:
        make_planner("learned", str(p))
    assert not target.exists()
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_the_cli_refuses_a_hostile_checkpoint_before_running(tmp_path):
    """In this process (the CLI the settings build): exit 2 is the one-line user error (an exception
    escaping the command would exit 1)."""
    from clirun import cli

    p, target = hostile_checkpoint(tmp_path)
    r = cli("sim", "--generate", "1", "--robots", "2", "--planner", "learned", "--checkpoint", p, "--max-steps", "2")
    assert r.returncode == 2 and "refused" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not target.exists()


def test_the_shipped_policy_loads_with_the_tensors_only_loader():
    from agent.planners import DEFAULT_CHECKPOINT

    blob = read_checkpoint(DEFAULT_CHECKPOINT)
    assert {"policy", "net_config"} <= set(blob)


def test_a_world_on_a_port_in_use_fails_in_one_line():
    """A second `bwexplore world` on a taken port used to start, print nothing and listen nowhere."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "launch.cli", "world", "--listen", f"tcp/127.0.0.1:{port}",
                            "--insecure", "--generate", "1", "--robots", "2"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and f"port {port} is in use" in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and time.monotonic() - t0 < 30


def test_an_explicit_record_beats_rerun_off_in_the_environment(tmp_path, monkeypatch):
    """RERUN=off (Rerun's documented switch) used to crash the recording with "No application id found".
    The CLI in this process with RERUN=off in its environment: the recorder it starts is a process
    of its own, which would inherit the switch."""
    from clirun import cli
    from launch.recording import verify

    rrd = tmp_path / "r.rrd"
    monkeypatch.setenv("RERUN", "off")
    r = cli("sim", "--generate", "1", "--robots", "2", "--max-steps", "3", "--record", rrd, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "RERUN=off in the environment ignored" in r.stderr_only
    ok, out = verify(rrd)  # a complete recording, read back
    assert ok, out


def test_ctrl_c_during_start_up_is_one_line_not_a_traceback():
    """The console script (launch.entry) catches an interrupt that lands while the command modules
    are still importing (the first second of every command)."""
    import signal
    import time

    code = "import sys; sys.argv = ['bwexplore', 'run', '--generate', '1', '--robots', '2']; " \
           "from launch.entry import main; main()"

    def default_sigint() -> None:  # in the child before exec: SIGINT as a shell gives it (a test run
        # started in the background by a script ignores SIGINT, and so would the child: it ran to the end)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=default_sigint)
    time.sleep(0.2)  # inside the imports (they take well over a second here)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("interrupted")




def test_signal_policy_raises_within_its_block_and_restores_the_old_handlers():
    """launch.signals (the one place process signal handlers are installed): inside ``raising_on``
    a signal raises the chosen exception, and the handlers it replaced come back after the block,
    however it ends; a process that does not record keeps the defaults."""
    import os
    import signal
    import time

    from launch import signals

    sig = signal.SIGUSR1  # default action: terminate, so a handler that was not installed fails loudly
    before = signal.getsignal(sig)
    with pytest.raises(SystemExit) as stopped:
        with signals.raising_on(signals.exit_status, sig):
            os.kill(os.getpid(), sig)
            time.sleep(5)  # the handler runs in this (main) thread at once
    assert stopped.value.code == 128 + sig
    assert signal.getsignal(sig) is before
    with pytest.raises(KeyboardInterrupt), signals.raising_on(signals.interrupt, sig):
        os.kill(os.getpid(), sig)
        time.sleep(5)
    assert signal.getsignal(sig) is before
    stop = (signal.SIGINT, signal.SIGTERM)
    old = [signal.getsignal(s) for s in stop]
    with signals.closing_on_signals(False):
        assert [signal.getsignal(s) for s in stop] == old
    with signals.closing_on_signals(True):
        assert all(signal.getsignal(s) is not h for s, h in zip(stop, old))
    assert [signal.getsignal(s) for s in stop] == old


def test_a_checkpoint_write_that_fails_leaves_the_previous_file_whole(tmp_path):
    """save_whole writes beside the file and renames: a write that dies half-way (here: an object
    torch cannot pickle, after the header is out) leaves what a resumed run reads unchanged."""
    import torch

    from agent.checkpoint import read_checkpoint, save_whole

    path = tmp_path / "ckpt.pt"
    save_whole({"iteration": 3, "w": torch.ones(4)}, path)
    with pytest.raises(Exception):
        save_whole({"iteration": 4, "w": torch.zeros(4), "hook": lambda: None}, path)
    blob = read_checkpoint(path)
    assert blob["iteration"] == 3 and torch.equal(blob["w"], torch.ones(4))
