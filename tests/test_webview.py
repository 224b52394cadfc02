"""The web viewer in a real browser: headless Chromium, driven by selenium through chromedriver,
opens the address a short `bwexplore sim --viewer web:PORT` prints, waits for the viewer to draw
and checks the screenshot; and no viewer process or port outlives the command.

The screenshot is kept in the test's tmp folder and copied to ``test-artifacts/webview.png``.
Skipped (with the reason) only where chromium or chromedriver is not installed; `.ci/run`
installs both (Debian packages ``chromium`` and ``chromium-driver``).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from launch.recording import RERUN_BIN, rerun_cli
from world.images import robot_colour
from world.viz import panel_titles

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
CHROMEDRIVER = shutil.which("chromedriver")
needs_browser = pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER),
    reason="the browser test needs chromium and chromedriver (Debian: apt-get install chromium chromium-driver; "
           ".ci/run installs them)")
ROBOTS = 3
MAP_FREE = (235, 235, 235)  # world.viz.grid_image: a free cell of the true map


def free_port_pair() -> int:
    """A loopback port P with P + 1 free too (the viewer takes both)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        if p < 65535 and not listening(p) and not listening(p + 1):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", p + 1))
                except OSError:
                    continue
            return p
    raise RuntimeError("no free port pair")


def listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def viewer_pids(port: int) -> list[int]:
    """Processes of the bundled rerun binary serving the web viewer on ``port``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if argv and Path(argv[0].decode(errors="replace")).name == RERUN_BIN.name \
                and b"--web-viewer-port" in argv and str(port).encode() in argv:
            out.append(int(d.name))
    return out


class Output:
    """A child's stdout, read line by line in a thread; wait for a line matching a pattern."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self.lines.append(None)
            self._cv.notify_all()

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        rx = re.compile(pattern)
        t_end = time.monotonic() + timeout
        with self._cv:
            while True:
                for ln in self.lines:
                    if ln is None:
                        raise AssertionError(f"output ended without {pattern!r}:\n" + "\n".join(self.text()))
                    m = rx.search(ln)
                    if m:
                        return m
                left = t_end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {pattern!r} within {timeout} s:\n" + "\n".join(self.text()))
                self._cv.wait(left)

    def text(self) -> list[str]:
        return [ln for ln in self.lines if ln is not None]


def chrome(profile: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    # software rendering costs per pixel: keep the page small (900 x 570 draws the world panel at
    # about 330 x 330 px: some 20,000 free-map pixels and 600 of each robot's colour, against the
    # 3,000 and 40 asked; 1200 x 760 took 3-5 s longer on two loaded cores)
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=900,570",
              "--force-device-scale-factor=1", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
              "--js-flags=--no-wasm-tier-up",  # 40 MB of wasm: skip the optimising recompile on a small CPU
              "--no-first-run", "--disable-extensions", "--mute-audio", f"--user-data-dir={profile}"):
        opts.add_argument(a)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    # The viewer logs its shader compiler's debug output to the console, tens of thousands of
    # lines that chromedriver collects: the harness mutes the page's debug/info console (halves
    # the time to the first frame on a small CPU); warnings and errors still go through.
    driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {
        "source": "console.debug = console.log = console.info = () => {};"})
    return driver


def patient(ask, t_end: float):
    """``ask()``, asked again while the page is too busy to answer (a software rasteriser compiles
    the viewer's shaders on the page's thread: a first frame can block it for many seconds)."""
    from selenium.common.exceptions import TimeoutException

    while True:
        try:
            return ask()
        except TimeoutException:
            assert time.monotonic() < t_end, "the page stayed unresponsive"


def colour_pixels(img: np.ndarray, rgb, tol: int = 10) -> int:
    return int((np.abs(img.astype(np.int16) - np.array(rgb, np.int16)) <= tol).all(axis=2).sum())


def world_panel(img: np.ndarray) -> np.ndarray:
    """The screenshot's world view: the left 9/21 of the viewer (blueprint column shares 9:4:8),
    between the viewer's top bar and its time panel."""
    h, w = img.shape[:2]
    return img[40:h - 40, : int(w * 0.42)]


def world_drawn(img: np.ndarray) -> dict:
    panel = world_panel(img)
    return {"free": colour_pixels(panel, MAP_FREE, 3),
            **{f"robot {i}": colour_pixels(panel, robot_colour(i)) for i in range(ROBOTS)}}


@needs_browser
def test_sim_with_web_viewer_draws_in_a_browser_and_leaves_nothing(tmp_path):
    t0 = time.monotonic()

    def phase(what: str) -> None:  # shown by pytest when the test fails: where the time went
        print(f"{time.monotonic() - t0:6.1f} s  {what}", flush=True)

    port = free_port_pair()
    cmd = [sys.executable, "-m", "launch.cli", "sim", "--generate", "2", "--robots", str(ROBOTS), "--planner", "frontier",
           "--max-steps", "20", "--loss", "0.3", "--seed", "1", "--viewer", f"web:{port}", "--viewer-linger", "120"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=os.environ | {"PYTHONPATH": str(ROOT)})
    try:
        out = Output(proc.stdout)
        driver = chrome(tmp_path / "chrome-profile")  # while the sim starts
        phase("chromium started")
        try:
            url = out.wait_for(r"^viewer: open (http://127\.0\.0\.1:\d+/\S+)$", 60).group(1)
            assert f":{port}/" in url and f"%3A{port + 1}%2Fproxy" in url
            phase("viewer address printed")
            pids = viewer_pids(port)
            assert len(pids) == 1 and listening(port) and listening(port + 1)  # the checks below can fail
            driver.set_script_timeout(30)
            # the printed address, as a person opens it (plus: WebGL, as the software rasteriser here has no WebGPU)
            driver.get(url + "&renderer=webgl")
            t_end = time.monotonic() + 60
            while not patient(lambda: driver.execute_script("return !!window._handle"), t_end):  # the app started
                assert time.monotonic() < t_end, "the Rerun web viewer did not start"
                time.sleep(0.2)
            phase("viewer app started in the page")
            out.wait_for(r"^viewer: serving ", 60)  # the episode is over: the proxy holds all of it
            phase("episode over")
            t_end, img, seen, last, drawn_at = time.monotonic() + 90, None, {}, None, None
            # the viewer has drawn the map and every robot, and is done loading: two equal frames (or,
            # on a starved CPU, 20 s of drawing what has arrived so far)
            while True:
                panic = patient(lambda: driver.execute_script(
                    "return window._handle.has_panicked() ? window._handle.panic_message() || 'panic' : null"), t_end)
                assert panic is None, f"the viewer crashed: {panic}"
                png = patient(driver.get_screenshot_as_png, t_end)
                img = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                seen = world_drawn(img)
                phase(f"screenshot: {seen}")
                drawn = seen["free"] > 3000 and all(seen[f"robot {i}"] >= 40 for i in range(ROBOTS))
                if drawn:
                    drawn_at = drawn_at or time.monotonic()
                    if (last is not None and np.array_equal(world_panel(img), last)) or time.monotonic() - drawn_at > 20:
                        break
                last = world_panel(img) if drawn else None
                assert time.monotonic() < t_end, f"the world view was not drawn: pixels {seen}"
                time.sleep(0.5)
            shot = tmp_path / "webview.png"
            cv2.imwrite(str(shot), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            ARTIFACTS.mkdir(exist_ok=True)
            shutil.copy(shot, ARTIFACTS / "webview.png")
            # panel titles: the blueprint the page is showing, saved by the viewer itself
            bp = bytes(driver.execute_script("return Array.from(window._handle.save_blueprint())"))
            (tmp_path / "active.rbl").write_bytes(bp)
        finally:
            driver.quit()
        printed = rerun_cli("rrd", "print", "-vvv", str(tmp_path / "active.rbl")).stdout
        names = set(re.findall(r"\[([^\[\]]+)\]", printed))
        missing = [t for t in panel_titles(ROBOTS) if t not in names]
        assert not missing, f"panels not in the viewer's blueprint: {missing}"
        assert viewer_pids(port) == pids and proc.poll() is None  # still serving (linger)
        proc.send_signal(signal.SIGINT)  # Ctrl-C ends the linger
        assert proc.wait(timeout=20) == 0, "\n".join(out.text())
        phase("sim exited after Ctrl-C")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not viewer_pids(port), "a viewer process outlived the command"
    assert not listening(port) and not listening(port + 1), "a viewer port is still open"


def _tiny_recording(path: Path) -> None:
    import rerun as rr

    rec = rr.RecordingStream("bwexplore", recording_id="tiny")
    rec.save(str(path))
    rec.log("world/robots", rr.Points2D([[1.0, 2.0]]))
    rec.flush()
    rec.disconnect()


def test_view_serves_a_recording_then_stops_and_bad_viewer_flags_are_one_line_errors(tmp_path):
    rrd = tmp_path / "tiny.rrd"
    _tiny_recording(rrd)
    port = free_port_pair()
    proc = subprocess.Popen([sys.executable, "-m", "launch.cli", "view", str(rrd), "--port", str(port), "--linger", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=os.environ | {"PYTHONPATH": str(ROOT)})
    try:
        out = Output(proc.stdout)
        out.wait_for(rf"^viewer: serving http://127\.0\.0\.1:{port}/\?url=rerun%2Bhttp%3A%2F%2F127\.0\.0\.1%3A{port + 1}", 30)
        assert len(viewer_pids(port)) == 1 and listening(port) and listening(port + 1)
        assert proc.wait(timeout=30) == 0, "\n".join(out.text())  # --linger ran out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not viewer_pids(port) and not listening(port) and not listening(port + 1)

    from clirun import cli as bw

    for args, words in ((["view", str(tmp_path / "none.rrd")], "not found"),
                        (["view", str(tmp_path / "notes.txt")], "not found"),
                        (["sim", "--max-steps", "1", "--viewer", "web:x"], "port must be a number"),
                        (["sim", "--max-steps", "1", "--viewer-linger", "5"], "--viewer web"),
                        (["robot", "--id", "0", "--viewer", "web"], "hosted by")):
        r = bw(*args)
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
