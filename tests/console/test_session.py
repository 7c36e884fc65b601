"""Drive the real session loop on the simulated device, then read the recording back."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from console.app import simulated_system
from console.inputs import Action
from console.scan_report import _column, _table
from console.session import ALLOWED, ANYWHERE, State, StateMachine, TransitionError, trim_timings
from device.control import TeleopCommand
from pipeline import recording as schema


def test_state_machine_allows_only_documented_transitions() -> None:
    seen = []
    sm = StateMachine(lambda a, b, r: seen.append((a, b, r)))
    with pytest.raises(TransitionError):
        sm.go(State.AUTO_SCAN, "too early")
    for s in (State.TELEOP, State.AUTO_SCAN, State.ANALYZE, State.REVIEW, State.TELEOP):
        sm.go(s, "ok")
    sm.go(State.ESTOP, "button")
    with pytest.raises(TransitionError):
        sm.go(State.AUTO_SCAN, "not from e-stop")
    assert [b for _, b, _ in seen][-1] is State.ESTOP and len(seen) == 6


def _documented_transitions() -> set[tuple[State, State]]:
    """The transition table of docs/console.md ("| from | to | when |"), 'any' and 'A / B' expanded."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "console.md").read_text()
    table = doc[doc.index("| from | to | when |"):].split("\n\n")[0].splitlines()[2:]

    def states(cell: str) -> list[State]:
        cell = cell.strip()
        return list(State) if cell == "any" else [State[name.strip()] for name in cell.split("/")]

    out = set()
    for row in table:
        cells = row.split("|")
        out |= {(a, b) for a in states(cells[1]) for b in states(cells[2]) if a is not b}
    return out


def test_state_machine_is_exactly_the_documented_table() -> None:
    """Every pair of states: allowed by the state machine if and only if docs/console.md's table lists it."""
    documented = _documented_transitions()
    assert (State.CONNECT, State.TELEOP) in documented and (State.REVIEW, State.ESTOP) in documented
    coded = {(a, b) for a in State for b in State if a is not b and (b in ANYWHERE or b in ALLOWED.get(a, set()))}
    assert coded == documented, (coded - documented, documented - coded)
    for a in State:
        for b in State:
            if a is b:
                continue
            sm = StateMachine(lambda *_: None)
            sm.state = a
            if (a, b) in documented:
                sm.go(b, "documented")
                assert sm.state is b
            else:
                with pytest.raises(TransitionError):
                    sm.go(b, "not in the table")


def test_loop_timings_stay_bounded_and_keep_the_newest() -> None:
    a, b, short = list(range(1000)), list(range(1001)), list(range(10))
    trim_timings((a, b, short), keep=1000)
    assert a == list(range(1000)) and short == list(range(10))  # within the bound: untouched
    assert b == list(range(11, 1001))  # over it: the oldest 1 % of the bound (and the excess) dropped
    for _ in range(5000):  # as the control loop does: append, trim when over
        b.append(b[-1] + 1)
        trim_timings((b,), keep=1000)
        assert len(b) <= 1000
    assert b[-1] == 6000 and b == list(range(b[0], 6001))


def _wait(pred, timeout_s: float) -> bool:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.slow
@pytest.mark.expect_log(r"e-stop \(operator e-stop", r"no pose for a frame \(telemetry late\?\)")
def test_teleop_estop_reset_and_recording(tmp_path: Path) -> None:
    out = tmp_path / "session.rrd"
    with simulated_system(subject=3, out=out, live=False, analyze=False) as system:
        s = system.session
        assert s.state is State.TELEOP
        start = s.robot.state().base_from_probe.copy()
        s.set_teleop(TeleopCommand(vy_mm_s=4.0))
        time.sleep(1.0)
        s.set_teleop(TeleopCommand())
        assert _wait(lambda: np.linalg.norm(s.robot.state().base_from_probe[:3, 3] - start[:3, 3]) > 1.5, 2.0)
        s.act(Action.ESTOP)
        assert s.state is State.ESTOP
        assert _wait(lambda: s.robot.state().estopped, 2.0), "the device e-stop was not latched"
        # The probe backed off along -z_e before the latch.
        moved = np.linalg.inv(start) @ s.robot.state().base_from_probe
        assert moved[2, 3] < -2.0
        s.act(Action.RESET)
        assert _wait(lambda: s.state is State.TELEOP, 2.0)
        assert _wait(lambda: system.streamer.stats.frames_disk >= 20, 20.0)  # counted once flushed (0.5 s)
        periods = np.asarray(s.periods_s[10:])
    t = _table(out)
    for entity in (schema.BMODE, schema.PROBE, schema.ROBOT_FORCE, schema.SESSION_STATE, schema.META):
        assert entity in t, entity
    states = [x[0] if isinstance(x, list) else x for x in _column(t[schema.SESSION_STATE], "TextLog:text")]
    assert any("TELEOP -> ESTOP" in x for x in states) and any("ESTOP -> TELEOP" in x for x in states)
    frames = _column(t[schema.BMODE], schema.TIMELINE_FRAME)
    assert frames == sorted(frames) and len(frames) >= 20 and len(set(frames)) == len(frames)
    assert np.median(periods) < 0.02


KILL_SCRIPT = r"""
import sys, time
from pathlib import Path
from console.app import simulated_system
with simulated_system(subject=3, out=Path(sys.argv[1]), live=False, analyze=False) as system:
    while system.streamer.stats.frames_disk < 15:
        time.sleep(0.05)
    print("ready", flush=True)
    time.sleep(60)
"""


@pytest.mark.slow
@pytest.mark.expect_log(r"ends in a message cut short")  # when the kill fell inside a write: read all the same
def test_killed_session_leaves_a_repairable_recording(tmp_path: Path) -> None:
    out = tmp_path / "killed.rrd"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "ready" in line
        time.sleep(0.5)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    t = _table(out)  # readable as it is
    assert len(_column(t[schema.BMODE], schema.TIMELINE_FRAME)) >= 10
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    repaired = tmp_path / "repaired.rrd"
    subprocess.run([rerun, "rrd", "optimize", "--continue-on-error", str(out), "-o", str(repaired)],
                   capture_output=True, timeout=120)
    verify = subprocess.run([rerun, "rrd", "verify", str(repaired)], capture_output=True, text=True, timeout=120)
    assert "1 file verified" in verify.stdout + verify.stderr
    assert len(_column(_table(repaired)[schema.BMODE], schema.TIMELINE_FRAME)) >= 10


@pytest.mark.slow
@pytest.mark.expect_log(r"e-stop \(operator e-stop", r"no pose for a frame \(telemetry late\?\)")
def test_operator_window_drives_the_session_with_posted_keys(tmp_path: Path) -> None:
    import threading

    import pygame

    from console.app import run_window
    from console.inputs import InputMapper

    pygame.init()
    try:
        with simulated_system(subject=3, out=tmp_path / "w.rrd", live=False, analyze=False) as system:
            s = system.session
            start = s.robot.state().base_from_probe.copy()

            def press() -> None:
                time.sleep(0.5)
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_UP))
                time.sleep(1.0)
                pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_UP))
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_SPACE))

            threading.Thread(target=press, daemon=True).start()
            shot = tmp_path / "window.png"
            run_window(s, InputMapper(), duration_s=2.5, screenshot=shot)
            moved = np.linalg.inv(start) @ s.robot.state().base_from_probe
            assert moved[1, 3] > 1.0, (moved[:3, 3], [(b.value, r) for _, _, b, r in s.sm.history])
            assert s.state is State.ESTOP  # space is the e-stop
            assert shot.exists()
    finally:
        pygame.quit()


def test_late_telemetry_is_said_once_an_outage() -> None:
    """A frame newer than the last telemetry is placed at the newest pose; the operator is told once per outage,
    not once per frame (a loaded demo printed it dozens of times)."""
    from types import SimpleNamespace

    from console.session import Session
    from device.base import PoseTimeError

    late = {"on": True}

    def pose_at(t: float) -> np.ndarray:
        if late["on"]:
            raise PoseTimeError("after the newest sample")
        return np.eye(4)

    said: list[str] = []
    stub = SimpleNamespace(
        poses=SimpleNamespace(pose_at=pose_at, span_s=(0.0, 1.0)),
        robot=SimpleNamespace(state=lambda: SimpleNamespace(base_from_probe=2 * np.eye(4))),
        _message=said.append, frames_without_pose=0, frames_with_late_pose=0, _late_pose_run=0)
    for _ in range(3):
        assert Session._pose_at(stub, 5.0)[0, 0] == 2.0  # type: ignore[arg-type]  # the newest pose
    late["on"] = False
    assert Session._pose_at(stub, 5.0)[0, 0] == 1.0  # type: ignore[arg-type]  # caught up
    late["on"] = True
    Session._pose_at(stub, 6.0)  # type: ignore[arg-type]  # a second outage is said again
    assert len(said) == 2 and "newest pose" in said[0]
    assert stub.frames_with_late_pose == 4
