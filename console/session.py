"""The session: state machine CONNECT -> TELEOP -> AUTO_SCAN -> ANALYZE -> REVIEW, with ESTOP and FAULT from
every state, and the loops that run it.

Transitions (each is logged into the recording under ``session/state``):

| from | to | when |
|---|---|---|
| CONNECT | TELEOP | robot and image source connected |
| TELEOP | AUTO_SCAN | operator: start scan (records F_d and x_desire, seed §II.C) |
| AUTO_SCAN | TELEOP | operator: abort |
| AUTO_SCAN | ANALYZE | the scan covered its length |
| ANALYZE | REVIEW | analysis finished (or was skipped, saying why) |
| REVIEW | TELEOP | operator: new scan |
| any | ESTOP | operator e-stop (key / button), the device's own e-stop: motion stops, the probe retracts |
| any | FAULT | safety stop (force limit: the envelope retracts), lost link, a device error |
| ESTOP, FAULT | TELEOP | operator reset, once the cause is gone (e-stop released, force low, link back) |
| FAULT | AUTO_SCAN | operator reset after a lost link paused the scan, once the link is back: the same scan resumes |

Threads: the **control loop** (``control_hz``, default 100 Hz) reads the newest telemetry, steps teleoperation
or the scan controller and commands the robot through the safety envelope; the **frame loop** reads images,
pairs each with the pose at its time, runs the detector and hands everything to the ``Streamer`` (which logs
off both loops). The caller's thread (the operator window or a script) feeds operator input.
"""

from __future__ import annotations

import enum
import gc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from console.hud import HudModel
from console.inputs import Action
from console.stream import FrameRecord, Streamer, TelemetryRecord
from device.base import (
    DeviceError,
    EndOfStreamError,
    EStopError,
    EventKind,
    FrameSource,
    Listeners,
    NoPoseError,
    PoseTimeError,
    Robot,
    RobotEvent,
    RobotLostError,
    SafetyStopError,
)
from device.control import ScanConfig, ScanController, ScanPhase, TeleopCommand, TeleopController
from device.frames import translation
from device.priority import raise_thread_priority
from device.safety import DEFAULT_FORCE_LIMIT_N, DEFAULT_RETRACT_MM, retract_target
from device.timesync import PoseBuffer
from pipeline.detection import CCADetector, Detection

log = logging.getLogger(__name__)


class AnalysisState(enum.Enum):
    """Where the analysis of the last finished scan is (a reset after a stop returns to ANALYZE or REVIEW)."""

    NONE = "none"  # no scan analysed in this session yet, or a new scan started
    RUNNING = "running"
    DONE = "done"  # finished or failed: the recording is intact either way


class State(enum.Enum):
    CONNECT = "CONNECT"
    TELEOP = "TELEOP"
    AUTO_SCAN = "AUTO_SCAN"
    ANALYZE = "ANALYZE"
    REVIEW = "REVIEW"
    ESTOP = "ESTOP"
    FAULT = "FAULT"


ALLOWED: dict[State, set[State]] = {
    State.CONNECT: {State.TELEOP},
    State.TELEOP: {State.AUTO_SCAN},
    State.AUTO_SCAN: {State.TELEOP, State.ANALYZE},
    State.ANALYZE: {State.REVIEW},
    State.REVIEW: {State.TELEOP},
    # A stop during the analysis does not lose the finished scan: reset returns to ANALYZE, or REVIEW if done.
    State.ESTOP: {State.TELEOP, State.ANALYZE, State.REVIEW},
    # A lost link during the scan pauses it (FAULT): reset once the link is back resumes the same scan.
    State.FAULT: {State.TELEOP, State.ANALYZE, State.REVIEW, State.AUTO_SCAN},
}
ANYWHERE = {State.ESTOP, State.FAULT}
FRAME_WAIT_S = 1.0
FRAME_SILENT_S = 1.0
"""Frames stopped: no new one for this long after they had been arriving (warned once per outage)."""
FIRST_FRAME_S = 10.0
"""The image source gave no frame this long after the session started (warned once)."""
STALE_STATE_S = 0.1
"""The control loop computes no setpoint from telemetry older than this (the host's watchdog, docs/protocol.md
section 7): a step that finds only older telemetry (its reader late) sends nothing."""
TIMING_KEEP = 360_000
"""Control-loop timings kept in memory (an hour at 100 Hz); beyond it the oldest 1 % go at a time."""


def trim_timings(lists: tuple[list[float], ...], keep: int = TIMING_KEEP) -> None:
    """Drop the oldest entries of lists longer than ``keep``, a hundredth of ``keep`` at a time: this runs in
    the control loop, and trimming 1 % every 36 s costs about 1 ms a time where trimming half every half hour
    cost 7 ms, most of a 10 ms period, at once (measured on this machine)."""
    for lst in lists:
        if len(lst) > keep:
            del lst[: len(lst) - keep + max(keep // 100, 1)]


class TransitionError(RuntimeError):
    pass


class StateMachine:
    """The session states and their allowed transitions; ``on_change(old, new, reason)`` is told of each."""

    def __init__(self, on_change: Callable[[State, State, str], None] | None = None) -> None:
        self.state = State.CONNECT
        self._on_change = on_change
        self._lock = threading.RLock()
        self.history: list[tuple[float, State, State, str]] = []

    def can(self, new: State) -> bool:
        return new in ANYWHERE or new in ALLOWED[self.state]

    def go(self, new: State, reason: str) -> None:
        with self._lock:
            old = self.state
            if old is new:
                return
            if not self.can(new):
                raise TransitionError(f"cannot go from {old.value} to {new.value} ({reason})")
            self.state = new
            self.history.append((time.monotonic(), old, new, reason))
        log.info("session: %s -> %s (%s)", old.value, new.value, reason)
        if self._on_change:
            self._on_change(old, new, reason)


@dataclass(frozen=True, kw_only=True)
class SessionConfig:
    scan: ScanConfig = field(default_factory=ScanConfig)
    control_hz: float = 100.0
    detection_max_age_s: float = 0.25
    """A detection older than this does not steer the servo (the CCA counts as not seen)."""
    retract_mm: float = DEFAULT_RETRACT_MM
    retract_wait_s: float = 0.4
    control_priority: bool = True
    """Ask the kernel for a real-time (else raised) priority for the control loop's thread, best effort
    (``device.priority``); ``Session.control_priority`` says what it got."""
    resume_settle_s: float = 0.5
    """A scan resumed after a lost link holds y_e this long (force and servo settle again) before it goes on."""
    resume_max_offset_mm: float = 3.0
    """A scan paused by a lost link resumes only if the probe is within this distance (and 3 degrees) of where
    it stopped: else something moved it, and a new scan is needed."""

    def __post_init__(self) -> None:
        if not 50.0 <= self.control_hz <= 1000.0:
            raise ValueError(f"control_hz must be within 50..1000 Hz, got {self.control_hz}")


@dataclass
class LinkPause:
    """A scan paused by a lost link, and its resumption (host monotonic times, s; offsets along y_e, mm)."""

    t_lost_s: float
    """When the session took the fault (the host watchdog or a refused command): no setpoint after it."""
    last_command_s: float
    """When the last setpoint of the scan was handed to the robot before the fault."""
    y_stop_mm: float
    """Where the probe was along the scan (y_e from the start pose) at the newest telemetry before the loss."""
    frame: int
    stop_base_from_probe: np.ndarray = field(repr=False)
    t_back_s: float = float("nan")
    """Telemetry back (the link recovered)."""
    t_resumed_s: float = float("nan")
    y_resume_mm: float = float("nan")
    """Where the scan resumed (the measured pose when the operator confirmed)."""
    moved_mm: float = float("nan")
    """How far the probe was from its stop pose when the scan resumed (the robot held: about 0)."""
    outcome: str = "paused"
    """paused, resumed, or why the scan could not resume."""


@dataclass
class ScanRecord:
    """Frames of the automatic scan, kept in memory for the analysis after it."""

    start_frame: int = -1
    end_frame: int = -1
    target_force_n: float = float("nan")
    x_desire_px: float = float("nan")
    frames: list[np.ndarray] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    force_n: list[float] = field(default_factory=list)


class Session:
    """Runs one operator session over a robot (already wrapped in ``SafeRobot``) and a frame source."""

    def __init__(
        self,
        robot: Robot,
        frames: FrameSource,
        detector: CCADetector,
        streamer: Streamer,
        config: SessionConfig | None = None,
        *,
        mm_per_col: float,
        force_limit_n: float = DEFAULT_FORCE_LIMIT_N,
        on_scan_done: Callable[[ScanRecord], Any] | None = None,
    ) -> None:
        self.robot = robot
        self.frames = frames
        self.detector = detector
        self.streamer = streamer
        self.config = config or SessionConfig()
        self.mm_per_col = mm_per_col
        self.force_limit_n = force_limit_n
        self.sm = StateMachine(self._on_transition)
        self.poses = PoseBuffer(max_gap_s=0.2)
        self._teleop_cmd = TeleopCommand()
        self._actions: list[Action] = []
        self._lock = threading.Lock()
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self._latest_det: Any = None
        self._latest_det_t = -1.0
        self._latest_frame: Any = None
        self._latest_frame_index = -1
        self._latest_frame_t = 0.0
        self._new_frame = threading.Condition()
        self._frame_count = 0
        self.scan: ScanController | None = None
        self.scan_record = ScanRecord()
        self.on_scan_done = on_scan_done
        self.analysis_summary: Any = None
        self._analysis_state = AnalysisState.NONE
        """What a reset after a stop during ANALYZE returns to (``AnalysisState``)."""
        self.frames_without_pose = 0
        self.frames_with_late_pose = 0
        """Frames placed at the newest pose because the telemetry for their time was late (said once an outage)."""
        self._late_pose_run = 0
        """Frames not recorded because no pose was known at their time (only before the first telemetry)."""
        self.messages: list[str] = []
        self.periods_s: list[float] = []
        """Control loop: time between the starts of successive steps."""
        self.step_s: list[float] = []
        """Control loop: how long each step took (its own work, including the robot command)."""
        self.wake_late_s: list[float] = []
        """Control loop: how late each step started after its scheduled time (waiting for a CPU or the GIL)."""
        self.fault_reason = ""
        self.control_priority = "normal"
        """The scheduling priority the control loop's thread got (``device.priority``)."""
        self._teleop: TeleopController | None = None
        self._retract_until = 0.0
        self._retract_target: np.ndarray | None = None
        self._remove: list[Callable[[], None]] = []
        self._transition_listeners = Listeners("session transition")
        self.recording_failure: str | None = None
        """Why the recording stopped (``Streamer.failure``): the session is in FAULT and cannot be reset."""
        self.stale_steps = 0
        """Control steps that sent nothing because the newest telemetry was older than ``STALE_STATE_S``."""
        self.link_pauses: list[LinkPause] = []
        """Every scan paused by a lost link, with when it stopped and where it resumed."""
        self._pause: LinkPause | None = None
        """The pause in force: the scan (``self.scan``, held) waits for the link and the operator's reset."""
        self._fault_lock = threading.RLock()
        self._last_command_t = 0.0

    # ------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """CONNECT: connect the robot and the frame source, then TELEOP, then start the loops."""
        self._event("session starting: connecting the robot and the image source")
        # A full garbage collection walks every object the process holds, some 240,000 once torch, the models
        # and rerun are loaded: about 100 ms on the 2-core machine with every thread stopped, the control loop
        # and the link reader too (the link's watchdog is 100 ms). What exists now lives as long as the session:
        # moved out of the collector's sight, so a collection walks only what the session makes. (Without a
        # collection first: that would be the 100 ms pause itself, and the link may already be up.)
        gc.freeze()
        try:
            if not self.robot.is_connected:
                self.robot.connect()
            if not self.frames.is_connected:
                self.frames.connect()
        except DeviceError as exc:
            self._fault(f"connect failed: {exc}")
            raise
        self._remove.append(self.poses.attach(self.robot))
        self._remove.append(self.robot.add_event_listener(self._on_robot_event))
        state = self.robot.wait_state(1.0)
        self._teleop = TeleopController(state.base_from_probe)
        self.sm.go(State.TELEOP, "robot and image source connected")
        self._running.set()
        for target, name in (
            (self._control_loop, "control"),
            (self._frame_loop, "frames"),
            (self._detect_loop, "detect"),
        ):
            t = threading.Thread(target=target, name=f"session-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._running.clear()
        for t in self._threads:
            t.join(timeout=3.0)
        self._threads.clear()
        for remove in self._remove:
            remove()
        self._remove.clear()
        self._event("session stopped")

    # ------------------------------------------------------------------------------------------ operator
    @property
    def state(self) -> State:
        return self.sm.state

    def set_teleop(self, command: TeleopCommand) -> None:
        with self._lock:
            self._teleop_cmd = command

    def act(self, action: Action) -> None:
        """An operator action (key or button); handled by the control loop within one period."""
        if action is Action.ESTOP:
            self._estop("operator e-stop")  # at once, not after the queue
            return
        with self._lock:
            self._actions.append(action)

    def _handle(self, action: Action) -> None:
        s = self.sm.state
        if action is Action.START_SCAN and s is State.TELEOP:
            self._start_scan()
        elif action is Action.PAUSE and s is State.AUTO_SCAN and self.scan:
            if self.scan.phase is ScanPhase.PAUSED:
                self.scan.resume()
                self._event("scan resumed by the operator")
            else:
                self.scan.pause()
                self._event("scan paused by the operator")
        elif action is Action.ABORT and s is State.AUTO_SCAN and self.scan:
            self.scan.abort()
        elif action is Action.ABORT and s is State.FAULT and self._pause is not None:
            self._drop_paused_scan("aborted by the operator")
        elif action is Action.RESET and s in (State.ESTOP, State.FAULT):
            self._reset()
        elif action is Action.START_SCAN and s is State.REVIEW:
            self._reanchor()
            with self._lock:
                self._analysis_state = AnalysisState.NONE
            self.sm.go(State.TELEOP, "operator: new scan")
        elif action is Action.HOME and s is State.TELEOP and self._teleop:
            self._teleop.reanchor(self.robot.home_base_from_probe)

    def _start_scan(self) -> None:
        det, det_t = self.latest_detection()
        if det is None or time.monotonic() - det_t > self.config.detection_max_age_s:
            self._message("cannot start the scan: no CCA detected in the current image")
            return
        state = self.robot.state()
        if state.force_n < 0.5:
            self._message(f"cannot start the scan: contact force {state.force_n:.2f} N; press the probe on")
            return
        x_desire = det.centre[0]
        self.scan = ScanController(
            self.config.scan,
            start_base_from_probe=state.base_from_probe,
            target_force_n=state.force_n,
            x_desire_px=x_desire,
            mm_per_col=self.mm_per_col,
        )
        self.scan_record = ScanRecord(start_frame=self._frame_count, target_force_n=state.force_n, x_desire_px=x_desire)
        self.streamer.scan_marker(start_frame=self._frame_count, target_force_n=state.force_n, x_desire_px=x_desire)
        self.sm.go(State.AUTO_SCAN, f"operator: start scan (F_d = {state.force_n:.2f} N, x_desire = {x_desire:.1f} px)")

    # ------------------------------------------------------------------------------------------ safety
    def _estop(self, reason: str) -> None:
        if self.sm.state is State.ESTOP:
            return
        self.sm.go(State.ESTOP, reason)
        # Stop and retract: one setpoint 5 mm back along -z_e, then latch the device e-stop once it is done.
        try:
            pose = retract_target(self.robot.state().base_from_probe, self.config.retract_mm)
            self.robot.command(pose)
            self._retract_target = pose
            self._retract_until = time.monotonic() + self.config.retract_wait_s
        except (DeviceError, ValueError) as exc:
            log.warning("e-stop: retract not possible (%s); latching the e-stop now", exc)
            self._retract_until = 0.0
        if self._retract_until == 0.0:
            self._latch_estop(reason)

    def _latch_estop(self, reason: str) -> None:
        try:
            self.robot.estop(reason)
        except DeviceError as exc:
            log.error("e-stop could not be sent to the robot: %s", exc)

    def _fault(self, reason: str, *, link: bool = False) -> None:
        """FAULT. ``link``: the cause is a lost link; during the scan that pauses it (``LinkPause``) instead of
        ending it: reset once the link is back resumes it. Another cause on top of it ends the paused scan."""
        with self._fault_lock:
            pause = self._pause
            if link and pause is not None:  # the same loss, reported again (event, refused command)
                self._event(f"link lost (scan paused): {reason}", level="WARN")
                return
            if pause is not None:
                self._drop_paused_scan(f"a second fault ({reason})")
            elif link and self.sm.state is State.AUTO_SCAN and self.scan is not None and not self.scan.finished:
                reason = self._pause_scan(reason)
            self.fault_reason = reason
            if self.sm.state not in (State.FAULT, State.ESTOP):
                self.sm.go(State.FAULT, reason)
        self._message(f"FAULT: {reason}")

    def _pause_scan(self, cause: str) -> str:
        """Hold the scan at a lost link; returns the fault's text for the operator."""
        scan = self.scan
        assert scan is not None
        scan.hold()
        try:  # where the probe was at the newest telemetry (the robot holds there)
            pose = self.poses.pose_at(self.poses.span_s[1])
        except PoseTimeError:
            pose = scan.start @ translation(scan.x, scan.y, scan.z)
        y = scan.offsets_of(pose)[1]
        self._pause = LinkPause(t_lost_s=time.monotonic(), last_command_s=self._last_command_t, y_stop_mm=y,
                                frame=self._frame_count, stop_base_from_probe=pose)
        self.link_pauses.append(self._pause)
        self._event(f"scan paused by a lost link at y = {y:+.2f} mm ({scan.progress:.0%} of "
                    f"{scan.config.length_mm:g} mm; {cause}); motion commands stopped", level="WARN")
        return (f"link lost: scan paused at y = {y:+.1f} mm ({scan.progress:.0%}); reset once the link is back "
                "resumes it, abort ends it")

    def _drop_paused_scan(self, why: str) -> None:
        """The paused scan cannot resume: end its record (the frames so far stay in the recording)."""
        with self._fault_lock:
            pause, self._pause = self._pause, None
            scan, self.scan = self.scan, None
        if pause is None:
            return
        pause.outcome = why
        if scan is not None:
            scan.abort()
        self.scan_record.end_frame = self._frame_count - 1
        self.streamer.scan_marker(start_frame=self.scan_record.start_frame, end_frame=self.scan_record.end_frame,
                                  target_force_n=self.scan_record.target_force_n,
                                  x_desire_px=self.scan_record.x_desire_px)
        self._message(f"the scan paused at y = {pause.y_stop_mm:+.1f} mm is ended: {why}; start a new scan")

    def _resume_scan(self) -> bool:
        """After the operator's reset with the link back: the paused scan goes on from where the probe is,
        if it is where it stopped. True when it resumed."""
        pause, scan = self._pause, self.scan
        assert pause is not None and scan is not None
        state = self.robot.wait_state(0.5)  # fresh telemetry, after the link came back
        here = state.base_from_probe
        rel = np.linalg.inv(pause.stop_base_from_probe) @ here
        moved = float(np.linalg.norm(rel[:3, 3]))
        turned = float(np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
        if moved > self.config.resume_max_offset_mm or turned > 3.0:
            self._drop_paused_scan(f"the probe is {moved:.1f} mm and {turned:.1f} deg from where it stopped")
            return False
        _, y, _ = scan.resume_from(here, settle_s=self.config.resume_settle_s)
        with self._fault_lock:
            self._pause = None
        pause.t_resumed_s = time.monotonic()
        pause.y_resume_mm = y
        pause.moved_mm = moved
        pause.outcome = "resumed"
        self.fault_reason = ""
        self.messages.clear()  # they stay in the recording's session/events
        self._event(f"scan resumed at y = {y:+.2f} mm (paused at y = {pause.y_stop_mm:+.2f} mm, the probe "
                    f"{moved:.2f} mm from its stop pose) {pause.t_resumed_s - pause.t_lost_s:.1f} s after the loss")
        self.sm.go(State.AUTO_SCAN, f"operator reset: link back, the scan resumes at y = {y:+.1f} mm")
        return True

    def _reset(self) -> None:
        if self.recording_failure:
            self._message(f"cannot reset: {self.recording_failure}; close the console (the recording so far is "
                          "kept)")
            return
        try:
            if self.sm.state is State.ESTOP:
                self.robot.reset_estop()
            clear = getattr(self.robot, "clear_fault", None)
            if clear:
                clear()
        except DeviceError as exc:
            self._message(f"cannot reset yet: {exc}")
            return
        if self._pause is not None and self.sm.state is State.FAULT:
            try:
                if self._resume_scan():
                    return
            except DeviceError as exc:
                self._message(f"cannot resume the scan yet: {exc}")
                return
        self._reanchor()
        self.scan = None
        self.fault_reason = ""
        self.messages.clear()  # they stay in the recording's session/events
        with self._lock:
            analysis = self._analysis_state
        if analysis is AnalysisState.RUNNING:
            self.sm.go(State.ANALYZE, "operator reset: the scan's analysis goes on")
            with self._lock:
                finished = self._analysis_state is AnalysisState.DONE
            if finished and self.sm.state is State.ANALYZE:
                self.sm.go(State.REVIEW, "analysis finished")
        elif analysis is AnalysisState.DONE:
            self.sm.go(State.REVIEW, "operator reset: the scan's analysis had finished")
        else:
            self.sm.go(State.TELEOP, "operator reset")

    def _reanchor(self) -> None:
        try:
            state = self.robot.state()
        except DeviceError:
            return
        if self._teleop:
            self._teleop.reanchor(state.base_from_probe)

    def _on_robot_event(self, event: RobotEvent) -> None:
        kind = event.kind
        warn = kind in (EventKind.LOST, EventKind.SAFETY_STOP, EventKind.ESTOP)
        self._event(f"robot: {event.message}", level="WARN" if warn else "INFO")
        if kind in (EventKind.LOST, EventKind.SAFETY_STOP):
            # A lost link (not telemetry without a pose, not a force stop) pauses a scan rather than ending it.
            link = ("no platform pose" not in event.message) if kind is EventKind.LOST else "link lost" in event.message
            self._fault(event.message, link=link)
        elif kind is EventKind.RECOVERED and self._pause is not None:
            pause = self._pause
            pause.t_back_s = time.monotonic()
            self._message(f"link back after {pause.t_back_s - pause.t_lost_s:.2f} s: reset resumes the scan paused "
                          f"at y = {pause.y_stop_mm:+.1f} mm")
        elif kind is EventKind.ESTOP and self.sm.state is not State.ESTOP:
            self.sm.go(State.ESTOP, f"device e-stop: {event.message}")

    # ------------------------------------------------------------------------------------------ loops
    def _control_loop(self) -> None:
        if self.config.control_priority:
            self.control_priority = raise_thread_priority("the control loop")
        period = 1.0 / self.config.control_hz
        next_t = time.monotonic()
        last = next_t
        while self._running.is_set():
            now = time.monotonic()
            self.periods_s.append(now - last)
            self.wake_late_s.append(max(now - next_t, 0.0))
            dt = now - last
            last = now
            try:
                self._control_step(dt)
            except (RobotLostError, SafetyStopError) as exc:
                link = not isinstance(exc, NoPoseError) and (
                    isinstance(exc, RobotLostError) or getattr(self.robot, "fault", None) == "link lost")
                self._fault(str(exc), link=link)
            except EStopError as exc:
                if self.sm.state is not State.ESTOP:
                    self.sm.go(State.ESTOP, str(exc))
            except DeviceError as exc:
                self._fault(f"device error: {exc}")
            except ValueError as exc:  # an unreachable pose: hold and tell the operator
                self._message(f"command refused: {exc}")
                self._reanchor()
            done = time.monotonic()
            self.step_s.append(done - now)
            if len(self.step_s) > TIMING_KEEP:  # a long session keeps the last hour of loop timings
                trim_timings((self.periods_s, self.step_s, self.wake_late_s))
            next_t += period
            delay = next_t - done
            if delay > 0:
                time.sleep(delay)
            else:  # overran: start the next step now, but yield a moment (a real-time thread must not spin)
                time.sleep(0.0005)
                next_t = time.monotonic()

    def _control_step(self, dt: float) -> None:
        failure = self.streamer.failure
        if failure and not self.recording_failure:  # nothing more is recorded: stop the scan, hold, say so
            self.recording_failure = failure
            self._fault(failure)
        with self._lock:
            actions, self._actions = self._actions, []
            cmd = self._teleop_cmd
        for a in actions:
            self._handle(a)
        s = self.sm.state
        if s is State.ESTOP and self._retract_until:
            if time.monotonic() < self._retract_until and self._retract_target is not None:
                try:  # the envelope limits each step: keep commanding the retract target until it is reached
                    self.robot.command(self._retract_target)
                except (DeviceError, ValueError) as exc:
                    log.warning("e-stop retract interrupted: %s", exc)
                    self._retract_until = time.monotonic()
            if time.monotonic() >= self._retract_until:
                self._retract_until = 0.0
                self._retract_target = None
                self._latch_estop("operator e-stop (after retract)")
        if s in (State.ESTOP, State.FAULT, State.CONNECT):
            return
        state = self.robot.state()
        t_state = getattr(state, "t_s", None)
        if t_state is not None and time.monotonic() - t_state > STALE_STATE_S and s in (State.TELEOP, State.AUTO_SCAN):
            # The link's reader is late (docs/protocol.md H9: not a lost link): no setpoint is computed from
            # telemetry older than the host's watchdog; the robot keeps its last one until fresh telemetry.
            self.stale_steps += 1
            return
        target_force = self.scan.target_force_n if (self.scan and s is State.AUTO_SCAN) else None
        self.streamer.telemetry(
            TelemetryRecord(
                t_s=state.t_s,
                force_n=state.force_n,
                force_target_n=target_force,
                motor_angles_rad=state.motor_angles_rad,
                imu_quat_xyzw=state.imu_quat_xyzw,
            )
        )
        if s is State.TELEOP and self._teleop is not None:
            if cmd.is_zero and not self._teleop.moving:
                return
            sent = self.robot.command(self._teleop.step(dt, cmd))
            if "workspace" in sent.clamps:  # at the edge: never let the target run outside the workspace
                self._teleop.reanchor(sent.base_from_probe, stop=False)
        elif s is State.AUTO_SCAN and self.scan is not None:
            det, det_t = self.latest_detection()
            fresh = det is not None and time.monotonic() - det_t <= self.config.detection_max_age_s
            centre = det.centre[0] if fresh and det is not None else None
            step = self.scan.step(dt, force_n=state.force_n, box_centre_x_px=centre)
            if self.scan.finished:
                self._finish_scan()
                return
            if self.scan.held:  # paused by a lost link a moment ago (on the reader's thread): send nothing
                return
            self.robot.command(step.base_from_probe)
            self._last_command_t = time.monotonic()

    def _finish_scan(self) -> None:
        assert self.scan is not None
        self.scan_record.end_frame = self._frame_count - 1
        self.streamer.scan_marker(
            start_frame=self.scan_record.start_frame,
            end_frame=self.scan_record.end_frame,
            target_force_n=self.scan_record.target_force_n,
            x_desire_px=self.scan_record.x_desire_px,
        )
        if self.scan.phase is ScanPhase.ABORTED:
            self._reanchor()
            self.sm.go(State.TELEOP, "operator: scan aborted")
            self.scan = None
            return
        self._reanchor()
        self.sm.go(State.ANALYZE, f"scan complete: frames {self.scan_record.start_frame}..{self.scan_record.end_frame}")
        record = self.scan_record
        self.scan = None
        if self.on_scan_done is not None:
            with self._lock:
                self._analysis_state = AnalysisState.RUNNING
            threading.Thread(target=self._analyze, args=(record,), name="session-analyze", daemon=True).start()
        else:
            self.sm.go(State.REVIEW, "no analysis configured")

    def _analyze(self, record: ScanRecord) -> None:
        try:
            assert self.on_scan_done is not None
            self.analysis_summary = self.on_scan_done(record)
            reason = "analysis finished"
        except Exception as exc:  # the recording is safe; the analysis can be rerun with carotid analyze
            log.error("analysis failed: %s", exc)
            reason = f"analysis failed ({exc}); rerun it with carotid analyze"
            self._message(reason)
        with self._lock:
            self._analysis_state = AnalysisState.DONE
        if self.sm.state is State.ANALYZE:  # (a reset racing this checks again after its own transition)
            self.sm.go(State.REVIEW, reason)

    def _frame_loop(self) -> None:
        started = time.monotonic()
        last_frame: float | None = None  # when the last frame arrived
        silent_told = ended_told = False
        while self._running.is_set():
            try:
                frame = self.frames.read(timeout_s=FRAME_WAIT_S)
            except EndOfStreamError as exc:  # said once; a video file loops only when asked (--loop-video)
                if self._running.is_set() and not ended_told:
                    ended_told = True
                    self._message(f"image source ended: {exc}; nothing more is recorded (a video file can loop: "
                                  "--loop-video)")
                time.sleep(0.2)
                continue
            except DeviceError as exc:
                # Only when frames really stop: once after they had been coming for FRAME_SILENT_S, or when the
                # first one has not come FIRST_FRAME_S after the start (a scanner starting up takes seconds).
                now = time.monotonic()
                silent = (now - last_frame >= FRAME_SILENT_S) if last_frame is not None else \
                    (now - started >= FIRST_FRAME_S)
                if self._running.is_set() and silent and not silent_told:
                    silent_told = True
                    self._message(f"image source: {exc}" if last_frame is not None else
                                  f"image source: no frame yet {now - started:.0f} s after the start ({exc})")
                if self._running.is_set():
                    time.sleep(0.1)
                continue
            arrived = time.monotonic()
            if silent_told:
                self._event(f"image source: frames again after {arrived - (last_frame or started):.1f} s")
                silent_told = False
            last_frame = arrived
            t = frame.t_s + self.frames.time_offset_s
            pose = self._pose_at(t)
            if pose is None:
                continue
            try:
                force = self.robot.state().force_n
            except DeviceError:
                force = float("nan")
            index = self._frame_count
            # Every frame is recorded, whatever the detector's pace; its box is logged when it is ready.
            self.streamer.frame(
                FrameRecord(
                    index=index,
                    t_s=t,
                    image=frame.image,
                    base_from_probe=pose,
                    force_n=force,
                    mm_per_row=frame.mm_per_row or 0.0,
                    mm_per_col=frame.mm_per_col or 0.0,
                    arrived_s=arrived,
                )
            )
            with self._new_frame:
                self._latest_frame = frame
                self._latest_frame_index = index
                self._latest_frame_t = t
                self._new_frame.notify_all()
            self._frame_count += 1
            if self.sm.state is State.AUTO_SCAN:
                rec = self.scan_record
                rec.frames.append(frame.image)
                rec.times_s.append(t)
                rec.poses.append(pose)
                rec.force_n.append(force)

    def _detect_loop(self) -> None:
        """The detector on the newest frame, at its own pace: the servo and the window use its latest box."""
        last = -1
        while self._running.is_set():
            with self._new_frame:
                if self._latest_frame_index <= last:
                    self._new_frame.wait(timeout=0.5)
                    continue
                frame, index, t = self._latest_frame, self._latest_frame_index, self._latest_frame_t
            last = index
            if self.sm.state is State.ANALYZE:  # nothing steers by the box now, and the analysis needs the CPU
                continue
            try:
                det = self.detector(frame.image)
            except Exception as exc:  # a detector failure must not stop the recording
                log.error("detector failed on frame %d: %s", index, exc)
                det = None
            with self._lock:
                self._latest_det = det
                self._latest_det_t = time.monotonic()
            box = None if det is None else (float(det.x0), float(det.y0), float(det.x1), float(det.y1))
            self.streamer.detection(index, t, box, 0.0 if det is None else float(det.score))

    def _pose_at(self, t: float) -> np.ndarray | None:
        for _ in range(20):  # the frame can be newer than the last telemetry by a few ms: wait for it
            try:
                pose = self.poses.pose_at(t)
                if self._late_pose_run:
                    log.info("poses caught up with the frames after %d frame(s) placed at the newest pose",
                             self._late_pose_run)
                    self._late_pose_run = 0
                return pose
            except PoseTimeError:
                try:
                    start = self.poses.span_s[0]
                except PoseTimeError:
                    start = 0.0
                if t < start:  # acquired before the first telemetry: it cannot be placed, so it is not recorded
                    self.frames_without_pose += 1
                    if self.frames_without_pose == 1:
                        log.warning("a frame older than the first robot telemetry was not recorded (no pose)")
                    return None
                time.sleep(0.003)
        try:
            pose = self.robot.state().base_from_probe
        except DeviceError:  # the link is lost: the robot holds, so the newest known pose is where it is
            try:
                pose = self.poses.pose_at(self.poses.span_s[1])
            except (PoseTimeError, AttributeError):
                return None
        self.frames_with_late_pose += 1
        self._late_pose_run += 1
        if self._late_pose_run == 1:  # once an outage, not once a frame
            self._message("no pose for a frame (telemetry late?): using the newest pose until the telemetry "
                          "catches up")
        return pose

    # ------------------------------------------------------------------------------------------ views
    def latest_detection(self) -> tuple[Detection | None, float]:
        """The detector's newest answer and when it came (``time.monotonic``): what the servo steers by."""
        with self._lock:
            return self._latest_det, self._latest_det_t

    @property
    def image_cols(self) -> int | None:
        """The width (pixels) of the newest frame, None before the first one."""
        frame = self._latest_frame
        return None if frame is None else int(frame.image.shape[1])

    def add_transition_listener(self, listener: Callable[[State, State], None]) -> Callable[[], None]:
        """``listener(old, new)`` after each state change (on the thread that made it; keep it short); returns
        the function that removes it."""
        return self._transition_listeners.add(listener)

    def _on_transition(self, old: State, new: State, reason: str) -> None:
        self._transition_listeners.notify(old, new)  # (a listener's bug is logged, never breaks the session)
        if new is State.ESTOP and self._pause is not None:  # an e-stop ends a scan paused by a lost link
            self._drop_paused_scan("e-stop")
        if new is State.REVIEW:
            self.streamer.layout(review=True)
        elif old is State.REVIEW:
            self.streamer.layout(review=False)
        level = "WARN" if new in ANYWHERE else "INFO"
        self.streamer.event(
            time.monotonic(), f"{old.value} -> {new.value}: {reason}", level=level, state=True, frame=self._frame_count
        )

    def _event(self, text: str, level: str = "INFO") -> None:
        self.streamer.event(time.monotonic(), text, level=level, frame=self._frame_count)

    def _message(self, text: str) -> None:
        log.warning("%s", text)
        self.messages.append(text)
        self._event(text, level="WARN")

    def hud_model(self, *, speed_scale: float = 1.0, help_lines: list[tuple[str, str]] | None = None) -> HudModel:
        with self._lock:
            frame, det = self._latest_frame, self._latest_det
        try:
            state = self.robot.state()
            force, link = state.force_n, "connected"
        except DeviceError as exc:
            force, link = float("nan"), f"LOST ({exc})"[:50]
        scan = self.scan
        m = HudModel(
            state=self.sm.state.value,
            state_detail=self.fault_reason if self.sm.state is State.FAULT else (scan.phase.value if scan else ""),
            image=None if frame is None else frame.image,
            box=None if det is None else (det.x0, det.y0, det.x1, det.y1),
            box_score=0.0 if det is None else det.score,
            detector_name=getattr(self.detector, "name", type(self.detector).__name__),
            x_desire_px=scan.x_desire_px if scan else None,
            force_n=force,
            target_force_n=scan.target_force_n if scan else None,
            force_limit_n=self.force_limit_n,
            progress=scan.progress if scan else (1.0 if self.sm.state in (State.ANALYZE, State.REVIEW) else None),
            scan_phase=scan.phase.value if scan else "",
            speed_scale=speed_scale,
            link=link,
            frames_live_dropped=self.streamer.stats.live_dropped,
            frames_disk_dropped=self.streamer.stats.disk_dropped,
            frames_recorded=self.streamer.stats.frames_disk,
            recording=str(self.streamer.config.path),
            messages=list(self.messages[-4:]),
            help=help_lines or [],
            mm_per_px=None if frame is None else frame.mm_per_col,
        )
        return m
