"""A lost link during the scan pauses it (FAULT) and the operator's reset, once the link is back, resumes the
same scan from where the probe stopped (docs/console.md, "A lost link during the scan")."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from console.inputs import Action
from console.session import Session, SessionConfig, State
from device.base import EndOfStreamError, EventKind, RobotEvent, RobotLostError
from device.control import ScanConfig, ScanController, ScanPhase

# What these sessions tell the operator on purpose (the guard in tests/conftest.py fails any other warning).
pytestmark = pytest.mark.expect_log(r"^FAULT: ", r"^cannot reset yet: the link is still lost", r"^link back after",
                                    r"^no pose for a frame", r"^the scan paused at y = .* is ended: ")


class _Quiet:
    failure = None

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: self.calls.append((name, a, k))


def _pose(x: float = 0.0, y: float = 0.0, z: float = 100.0) -> np.ndarray:
    p = np.eye(4)
    p[:3, 3] = (x, y, z)
    return p


class _Robot:
    """The safety envelope's view of a robot: lost or not, a fault to clear, commands counted."""

    def __init__(self) -> None:
        self.lost = False
        self.fault: str | None = None
        self.pose = _pose()
        self.commands: list[np.ndarray] = []

    def state(self) -> Any:
        if self.lost:
            raise RobotLostError("robot lost: no telemetry for 100 ms")
        return SimpleNamespace(base_from_probe=self.pose.copy(), force_n=5.0, t_s=time.monotonic(),
                               motor_angles_rad=np.zeros(6), imu_quat_xyzw=np.array([0, 0, 0, 1.0]))

    def wait_state(self, timeout_s: float = 0.5) -> Any:
        return self.state()

    def clear_fault(self) -> None:
        if self.lost:
            raise RobotLostError("the link is still lost; cannot clear 'link lost'")
        self.fault = None

    def command(self, pose: np.ndarray) -> Any:
        if self.fault or self.lost:
            raise RobotLostError("refused")
        self.commands.append(pose)
        self.pose = pose.copy()
        return SimpleNamespace(clamps=[], base_from_probe=pose)


def _scanning(**config: Any) -> tuple[Session, _Robot, _Quiet]:
    robot, streamer = _Robot(), _Quiet()
    s = Session(robot, _Quiet(), None, streamer, SessionConfig(scan=ScanConfig(settle_s=0.0, length_mm=10.0),  # type: ignore[arg-type]
                                                                **config), mm_per_col=0.08)
    s.sm.go(State.TELEOP, "test")
    s.scan = ScanController(s.config.scan, start_base_from_probe=robot.pose, target_force_n=5.0, x_desire_px=200.0,
                            mm_per_col=0.08)
    s.scan_record.start_frame = 0
    s.sm.go(State.AUTO_SCAN, "test")
    s._latest_det, s._latest_det_t = SimpleNamespace(centre=(200.0, 100.0)), 1e12  # always fresh
    for k in range(100):  # 1 s of scan: 4 mm along y_e, telemetry into the pose buffer as the reader would
        s._control_step(0.01)
        s.poses.append(float(k), robot.pose)
    assert s.scan.y == pytest.approx(4.0, abs=0.05)
    s._frame_count = 30  # as if the frame loop had recorded some
    return s, robot, streamer


def _lose_link(s: Session, robot: _Robot) -> None:
    robot.lost, robot.fault = True, "link lost"
    s._on_robot_event(RobotEvent(kind=EventKind.LOST, message="robot lost: no telemetry for 100 ms"))
    s._on_robot_event(RobotEvent(kind=EventKind.SAFETY_STOP, message="safe robot: safety stop: link lost"))


def _events(streamer: _Quiet) -> list[str]:
    return [a[1] for name, a, _ in streamer.calls if name == "event"]


def test_a_lost_link_pauses_the_scan_and_reset_resumes_it_where_it_stopped() -> None:
    s, robot, streamer = _scanning()
    scan, record = s.scan, s.scan_record
    stopped_at = robot.pose.copy()
    _lose_link(s, robot)
    assert s.state is State.FAULT and s.scan is scan and scan.held
    assert "link lost: scan paused at y = +4.0 mm" in s.fault_reason, s.fault_reason
    sent = len(robot.commands)
    s._control_step(0.01)  # FAULT: nothing is commanded
    with pytest.raises(RobotLostError):  # a command that raced the loss is refused: the same pause, said once
        robot.command(stopped_at)
    s._fault("robot lost: refused", link=True)
    assert len(robot.commands) == sent and s.fault_reason.startswith("link lost: scan paused")
    s._handle(Action.RESET)  # the link is still down: refused, the scan stays paused
    assert s.state is State.FAULT and scan.held
    robot.lost = False
    s._on_robot_event(RobotEvent(kind=EventKind.RECOVERED, message="telemetry back"))
    assert any("reset resumes the scan paused at y = +4.0 mm" in m for m in s.messages)
    s._handle(Action.RESET)
    assert s.state is State.AUTO_SCAN and s.scan is scan and s.scan_record is record
    pause = s.link_pauses[-1]
    assert pause.outcome == "resumed" and pause.y_resume_mm == pytest.approx(pause.y_stop_mm)
    assert pause.moved_mm == pytest.approx(0.0) and pause.t_lost_s <= pause.t_back_s <= pause.t_resumed_s
    s._control_step(0.01)
    assert scan.phase is ScanPhase.RESUMING and np.allclose(robot.commands[-1], stopped_at, atol=1e-6)
    for _ in range(100):  # 0.5 s settling at the stop, then on along the neck
        s._control_step(0.01)
    assert 5.5 < scan.y < 6.5 and s.state is State.AUTO_SCAN
    while s.state is State.AUTO_SCAN:
        s._control_step(0.01)
    assert s.state is State.REVIEW and scan.phase is ScanPhase.DONE  # one scan, to its end
    text = " | ".join(_events(streamer))
    for said in ("scan paused by a lost link at y = +4.0", "link back after", "scan resumed at y = +4.0",
                 "AUTO_SCAN -> FAULT", "FAULT -> AUTO_SCAN", "AUTO_SCAN -> ANALYZE"):
        assert said in text, said


def test_a_probe_moved_while_the_link_was_down_ends_the_scan() -> None:
    s, robot, _ = _scanning()
    _lose_link(s, robot)
    robot.lost = False
    robot.pose = _pose(y=9.0)  # 5 mm from where it stopped
    s._handle(Action.RESET)
    assert s.state is State.TELEOP and s.scan is None
    assert "from where it stopped" in s.link_pauses[-1].outcome


def test_abort_ends_a_paused_scan_and_reset_returns_to_teleop() -> None:
    s, robot, streamer = _scanning()
    _lose_link(s, robot)
    s._handle(Action.ABORT)
    assert s.state is State.FAULT and s.scan is None and s.link_pauses[-1].outcome == "aborted by the operator"
    robot.lost = False
    s._handle(Action.RESET)
    assert s.state is State.TELEOP
    ends = [k for name, _, k in streamer.calls if name == "scan_marker" and k.get("end_frame", -1) >= 0]
    assert ends, "the ended scan's marker was not written"


def test_a_force_stop_during_the_scan_is_not_a_pause() -> None:
    s, _, _ = _scanning()
    s._on_robot_event(RobotEvent(kind=EventKind.SAFETY_STOP,
                                 message="safe robot: safety stop: contact force 13.0 N over the 12 N limit"))
    assert s.state is State.FAULT and not s.link_pauses
    s._handle(Action.RESET)
    assert s.state is State.TELEOP and s.scan is None


def test_another_fault_while_paused_ends_the_scan() -> None:
    s, robot, _ = _scanning()
    _lose_link(s, robot)
    s._fault("device error: motor driver fault")
    assert s.scan is None and "a second fault" in s.link_pauses[-1].outcome


def test_frames_while_the_link_is_lost_are_placed_at_the_newest_pose() -> None:
    """The robot holds while the link is down: a frame then is recorded at the newest known pose, not dropped
    (no frame lost on disk)."""
    s, robot, _ = _scanning()
    _lose_link(s, robot)
    pose = s._pose_at(1e6)  # long after the newest telemetry
    assert pose is not None and np.allclose(pose, robot.pose)


@pytest.mark.slow
@pytest.mark.expect_log()  # a whole simulated session over a pulled cable: the link's and the session's warnings
def test_a_pulled_cable_mid_scan_pauses_and_the_same_scan_resumes_on_the_simulated_robot(tmp_path: Any) -> None:
    """The whole console on the simulated robot: a 300 ms cable pull in the middle of the scan stops the
    commands within the host's watchdog, the scan pauses, the scripted operator's reset resumes it where the
    robot held, and the one scan runs to its end with frames from both parts; no frame is lost on disk."""
    from console.app import ScriptedOperator, simulated_system

    config = SessionConfig(scan=ScanConfig(length_mm=10.0, speed_mm_s=4.0))
    with simulated_system(subject=3, out=tmp_path / "pull.rrd", live=False, analyze=False, config=config,
                          link_faults="seed=0") as system:
        s = system.session
        operator = ScriptedOperator(s, start_y_mm=-5.0)
        pulled = False
        t0 = time.monotonic()
        # 240 s: once, in a fresh-clone CI run on a loaded host, the scripted operator had not started the scan
        # within 120 s (the whole session takes about 20 s when the host is free)
        while time.monotonic() - t0 < 240.0 and operator.step():
            if not pulled and s.state is State.AUTO_SCAN and s.scan is not None and s.scan.progress > 0.3:
                system.sim.wire.pull_now(0.3)
                pulled = True
            time.sleep(0.05)
        pulls = system.sim.wire.pull_log
        record, pauses, stats = s.scan_record, list(s.link_pauses), system.streamer.stats
        history = [(a, b) for _, a, b, _ in s.sm.history]
    assert pulled and s.state is State.REVIEW, (history, operator.log[-12:], round(time.monotonic() - t0, 1))
    assert (State.AUTO_SCAN, State.FAULT) in history and (State.FAULT, State.AUTO_SCAN) in history
    ours = [p for p in pauses if pulls[0][0] <= p.t_lost_s <= pulls[0][1] + 0.5]
    assert ours, (pulls, pauses, history)
    pause = ours[0]
    assert pause.outcome == "resumed", pause
    assert pause.t_lost_s - pulls[0][0] < 0.1 + 0.15, (pause, pulls)  # the watchdog plus a loaded host's slack
    assert abs(pause.y_resume_mm - pause.y_stop_mm) < 1.0 and pause.moved_mm < 1.0
    before = sum(1 for f in range(record.start_frame, pause.frame))
    assert before > 0 and len(record.frames) > before, (before, len(record.frames))  # both parts, one record
    assert stats.disk_dropped == 0


def test_no_setpoint_is_computed_from_telemetry_older_than_the_watchdog() -> None:
    """docs/protocol.md section 7: a late link reader is not a lost link (H9), but the control loop sends no
    setpoint from telemetry older than 100 ms; it goes on once telemetry is fresh again."""
    s, robot, _ = _scanning()
    fresh_state = robot.state
    robot.state = lambda: SimpleNamespace(**{**vars(fresh_state()), "t_s": time.monotonic() - 0.15})  # type: ignore[method-assign]
    y, sent = s.scan.y, len(robot.commands)
    for _ in range(5):
        s._control_step(0.01)
    assert len(robot.commands) == sent and s.scan.y == y and s.stale_steps == 5 and s.state is State.AUTO_SCAN
    robot.state = fresh_state  # type: ignore[method-assign]
    s._control_step(0.01)
    assert len(robot.commands) == sent + 1 and s.scan.y > y


@pytest.mark.expect_log(r"^image source ended: none")
def test_a_session_starts_with_what_exists_out_of_the_collectors_sight() -> None:
    """Session.start freezes the objects the process holds (torch, the models, rerun: a 100 ms full collection
    with every thread stopped, longer than the link's watchdog), so a collection walks only the session's own."""
    import gc

    class _Live(_Robot):
        is_connected = True

        def add_state_listener(self, fn: Any) -> Any:
            return lambda: None

        add_event_listener = add_state_listener

    class _NoFrames(_Quiet):
        is_connected = True
        name = "none"

        def read(self, timeout_s: float = 1.0) -> Any:
            time.sleep(0.01)
            raise EndOfStreamError("none: no frames")

    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    s = Session(_Live(), _NoFrames(), None, _Quiet(), SessionConfig(), mm_per_col=0.08)  # type: ignore[arg-type]
    try:
        s.start()
        assert gc.get_freeze_count() > 1000
    finally:
        s.stop()
