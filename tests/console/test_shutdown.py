"""SIGTERM and SIGHUP shut the console down as Ctrl-C does; its child processes die with it even on SIGKILL;
what a killed session left behind is reclaimed at the next start (console.cli, device.lifeline)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from device import lifeline

ENV = dict(os.environ, SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy")


def _children(pid: int) -> set[int]:
    """Every descendant of ``pid`` (from /proc)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _wait(pred, timeout_s: float) -> bool:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.05)
    return False


def _verified(path: Path) -> bool:
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    out = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    return "1 file verified" in out.stdout + out.stderr


pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")


def test_a_busy_child_dies_with_its_killed_parent() -> None:
    parent_code = textwrap.dedent("""
        import subprocess, sys, time
        child = subprocess.Popen([sys.executable, "-c", "import os, sys; from device.lifeline import "
                                  "die_with_parent; die_with_parent(int(sys.argv[1])); print('up', flush=True)\\n"
                                  "while True: pass", str(__import__('os').getpid())], stdout=subprocess.PIPE,
                                 text=True)
        assert child.stdout.readline().strip() == "up"
        print(child.pid, flush=True)
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.kill()
        parent.wait(timeout=10)
        assert _wait(lambda: not _alive(child), 10.0), "the busy child outlived its SIGKILLed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


@pytest.mark.expect_log(r"leftover\(s\) of a session that did not close")
def test_leftovers_of_dead_sessions_are_reclaimed_and_live_ones_kept(tmp_path: Path) -> None:
    shm, tmp = tmp_path / "shm", tmp_path / "tmp"
    shm.mkdir()
    tmp.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    (shm / f"carotid_{dead_pid}_ab12cd34").write_bytes(b"x")
    (shm / f"carotid_{os.getpid()}_ab12cd34").write_bytes(b"x")  # ours: alive
    (shm / "psm_other").write_bytes(b"x")  # not ours: never touched
    stale, live, young = tmp / "carotid-sim-stale", tmp / "carotid-sim-live", tmp / "carotid-sim-young"
    for d in (stale, live, young):
        d.mkdir()
    (stale / "robot.tty").symlink_to("/dev/pts/does-not-exist")
    (live / "robot.tty").symlink_to(sys.executable)  # an existing terminal stands in
    (young / "robot.tty").symlink_to("/dev/pts/does-not-exist")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    os.utime(live, (old, old))
    removed = lifeline.reclaim_stale(shm_dir=shm, tmp_dir=tmp)
    assert sorted(Path(p).name for p in removed) == sorted([f"carotid_{dead_pid}_ab12cd34", "carotid-sim-stale"])
    assert (shm / f"carotid_{os.getpid()}_ab12cd34").exists() and (shm / "psm_other").exists()
    assert live.exists() and young.exists() and not stale.exists()


SESSION_SCRIPT = r"""
import sys, time
from pathlib import Path
from console.app import simulated_system
with simulated_system(subject=3, out=Path(sys.argv[1]), live=False, analyze=True) as system:
    while system.streamer.stats.frames_disk < 10:
        time.sleep(0.05)
    print("ready", flush=True)
    time.sleep(120)
"""


@pytest.mark.slow
@pytest.mark.expect_log(r"leftover\(s\) of a session that did not close")
def test_sigkill_leaves_no_child_process_and_the_next_start_reclaims_the_rest(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", SESSION_SCRIPT, str(tmp_path / "k.rrd")], stdout=subprocess.PIPE,
                            text=True, env=ENV)
    try:
        assert proc.stdout is not None
        assert "ready" in proc.stdout.readline()
        kids = _children(proc.pid)
        assert len(kids) >= 3, kids  # firmware, scanner, analysis worker (and multiprocessing's helpers)
        proc.kill()
        proc.wait(timeout=10)
        assert _wait(lambda: not any(_alive(k) for k in kids), 20.0), [k for k in kids if _alive(k)]
    finally:
        if proc.poll() is None:
            proc.kill()
    shm_left = [p for p in Path("/dev/shm").glob(f"carotid_{proc.pid}_*")]
    lifeline.reclaim_stale(min_age_s=0.0)
    assert not any(p.exists() for p in shm_left)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_shut_the_demo_down_like_ctrl_c(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "t.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "console.cli", "demo", "--headless", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        # Wait for a recording with frames in it and the helper processes up.
        assert _wait(lambda: out.exists() and out.stat().st_size > 2_000_000, 90.0)
        kids = _children(proc.pid)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and f"terminated ({sig.name})" in err, err
    assert _verified(out), "no footer: the recording was not closed"
    assert _wait(lambda: not any(_alive(k) for k in kids), 20.0)


WINDOW_SCRIPT = r"""
import sys
from pathlib import Path
import pygame
from console.app import run_window, simulated_system
from console.inputs import InputMapper
pygame.init()
with simulated_system(subject=3, out=Path(sys.argv[1]), live=False, analyze=True) as system:
    print("ready", flush=True)
    run_window(system.session, InputMapper(), duration_s=120)
"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="needs Xvfb")
def test_the_display_going_away_closes_the_session_like_ctrl_c(tmp_path: Path) -> None:
    display = f":{80 + os.getpid() % 9}"
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1280x900x24"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    out = tmp_path / "w.rrd"
    env = {k: v for k, v in ENV.items() if k != "SDL_VIDEODRIVER"}
    env.update(DISPLAY=display, SDL_VIDEODRIVER="x11", PYGAME_HIDE_SUPPORT_PROMPT="1")
    proc = None
    try:
        time.sleep(1.0)
        proc = subprocess.Popen([sys.executable, "-c", WINDOW_SCRIPT, str(out)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env)
        assert proc.stdout is not None and "ready" in proc.stdout.readline()
        assert _wait(lambda: out.stat().st_size > 1_000_000, 60.0)
        kids = _children(proc.pid)
        xvfb.terminate()  # the X server goes away under the operator window
        xvfb.wait(timeout=10)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 1, err
        assert "display went away" in err and "session closed" in err and "Traceback" not in err, err
        assert _verified(out), "no footer: the recording was not closed"
        assert _wait(lambda: not any(_alive(k) for k in kids), 20.0)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        if xvfb.poll() is None:
            xvfb.kill()
