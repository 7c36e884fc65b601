"""The safety envelope: a ``Robot`` around any ``Robot`` that limits every command and watches every sample.

Per command, in order:

1. refused while the e-stop is latched (``EStopError``), the link is lost (``RobotLostError``) or a safety
   stop has not been cleared (``SafetyStopError``);
2. workspace clamp: the probe pose relative to home (in home axes, which are B's) is clipped per axis to
   ``x_mm``, ``y_mm``, ``z_mm`` and its rotation vector per component to ``tilt_rad``;
3. velocity and acceleration limits on the step from the last sent pose (translation and rotation separately,
   with a braking curve so a far target is approached without overshoot beyond ``max_accel · dt²``);
4. inverse kinematics (an unreachable pose raises ``UnreachablePoseError`` and nothing is sent);
5. the inner robot's command; the returned ``SentCommand`` holds the request, what went out and the names of
   the limits that changed it. Every clamp is logged at WARNING (a streak of the same clamp is summarised
   once a second rather than logged 30 times).

Per telemetry sample (on the reader thread): contact force above ``force_limit_n`` stops and retracts: the
probe is sent ``retract_mm`` back along its own ``-z_E`` and further commands are refused until
``clear_fault()``. A lost link is a safety stop too: after the link recovers the operator clears it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from device import frames
from device.base import (
    EStopError,
    EventKind,
    EventListener,
    Listeners,
    Robot,
    RobotEvent,
    RobotLostError,
    RobotState,
    SafetyStopError,
    SentCommand,
    StateListener,
)
from device.frames import Array
from device.kinematics import Kinematics

log = logging.getLogger(__name__)

DEFAULT_FORCE_LIMIT_N = 12.0
DEFAULT_RETRACT_MM = 5.0
"""How far the probe backs off along its own -z_E when it stops for force (here) or an e-stop (the session)."""


def retract_target(base_from_probe: Array, retract_mm: float) -> Array:
    """The pose ``retract_mm`` back along the probe's own axis (-z_E), away from the patient, from
    ``base_from_probe``: where both stops send the probe (this envelope's force stop, the session's e-stop)."""
    return base_from_probe @ frames.translation(0.0, 0.0, -retract_mm)
"""The host's contact-force limit, N (``SafetyLimits.force_limit_n``; the session and the HUD show it). The
firmware's own limit (``device.sim.firmware``: 30 N) is a separate, higher last line of defence."""


@dataclass(frozen=True, kw_only=True)
class SafetyLimits:
    """The envelope. Workspace bounds are offsets from home in mm (x, y, z of B) and rad (per rotation-vector
    component); the defaults are the mechanism's guaranteed workspace (``device.kinematics.Geometry``)."""

    x_mm: tuple[float, float] = (-10.0, 10.0)
    y_mm: tuple[float, float] = (-25.0, 25.0)
    z_mm: tuple[float, float] = (-10.0, 10.0)
    tilt_rad: float = math.radians(10.0)
    max_speed_mm_s: float = 30.0
    max_angular_speed_rad_s: float = math.radians(30.0)
    max_accel_mm_s2: float = 300.0
    max_angular_accel_rad_s2: float = math.radians(300.0)
    max_dt_s: float = 0.05
    """A command after a longer pause is limited as if it came this long after the previous one."""
    force_limit_n: float = DEFAULT_FORCE_LIMIT_N
    retract_mm: float = DEFAULT_RETRACT_MM
    """How far the probe backs off along -z_E when the force limit trips."""
    clamp_log_interval_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("x_mm", "y_mm", "z_mm"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 <= hi):
                raise ValueError(f"SafetyLimits.{name} must be (low, high) around home with low <= 0 <= high")
        positive = (
            "tilt_rad",
            "max_speed_mm_s",
            "max_angular_speed_rad_s",
            "max_accel_mm_s2",
            "max_angular_accel_rad_s2",
            "max_dt_s",
            "force_limit_n",
            "clamp_log_interval_s",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SafetyLimits.{name} must be > 0, got {v!r}")
        if not self.retract_mm >= 0:
            raise ValueError(f"SafetyLimits.retract_mm must be >= 0 mm, got {self.retract_mm}")
        if self.tilt_rad > math.radians(30.0):
            raise ValueError("SafetyLimits.tilt_rad above 30° is beyond any sensible neck scan; lower it")


@dataclass
class _Motion:
    pose: Array
    v_mm_s: Array = field(default_factory=lambda: np.zeros(3))
    w_rad_s: Array = field(default_factory=lambda: np.zeros(3))
    t_s: float = 0.0


def _clamp_level(kind: str) -> int:
    return logging.WARNING if kind == "workspace" else logging.INFO


class _ClampLog:
    """One line for the first clamp of a kind; a summary per interval while the same clamp keeps happening.

    Workspace clamps are WARNINGs (the operator pushed against a limit). Velocity and acceleration clamps are
    the envelope's ramps doing their job on a brisk stick or a step in the scan's command: INFO, so that a
    normal session's terminal is not a wall of warnings (every clamp is still in each ``SentCommand``)."""

    def __init__(self, interval_s: float) -> None:
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def log(self, kind: str, message: str) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is None or now - last >= self._interval:
            n = self._suppressed.pop(kind, 0)
            extra = (
                f" (and {n} more like it in the last {now - last:.1f} s)" if n and last is not None else ""
            )
            log.log(_clamp_level(kind), "safety clamp, %s%s", message, extra)
            self._last[kind] = now
        else:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1

    def reset(self, kind: str) -> None:
        n = self._suppressed.pop(kind, 0)
        if n:
            log.log(_clamp_level(kind), "safety clamp, %s: %d more commands clamped before it ended", kind, n)
        self._last.pop(kind, None)


class SafeRobot(Robot):
    """The safety envelope around ``inner`` (connected by this object's ``connect()`` unless already)."""

    def __init__(self, inner: Robot, limits: SafetyLimits | None = None) -> None:
        self.inner = inner
        self.limits = limits or SafetyLimits()
        self.name = f"safe {inner.name}"
        self._lock = threading.RLock()
        self._motion: _Motion | None = None
        self._fault: str | None = None
        self._unsubscribe: list[Callable[[], None]] = []
        self._connected = False
        self._owns_inner = False
        self._clamp_log = _ClampLog(self.limits.clamp_log_interval_s)
        self._event_listeners = Listeners(f"{self.name} event")
        self.retract_commands: list[SentCommand] = []

    # ------------------------------------------------------------------------------------------ lifecycle
    @property
    def is_connected(self) -> bool:
        return self._connected and self.inner.is_connected

    def _connect(self) -> None:
        if not self.inner.is_connected:
            self.inner.connect()
            self._owns_inner = True
        self._unsubscribe = [
            self.inner.add_state_listener(self._on_state),
            self.inner.add_event_listener(self._on_event),
        ]
        self._motion = None
        self._fault = None
        self._connected = True

    def _disconnect(self) -> None:
        for fn in self._unsubscribe:
            fn()
        self._unsubscribe = []
        self._connected = False
        if self._owns_inner:
            self.inner.disconnect()
            self._owns_inner = False

    # ------------------------------------------------------------------------------------------ delegation
    @property
    def kinematics(self) -> Kinematics:
        return self.inner.kinematics

    @property
    def lost(self) -> bool:
        return self.inner.lost

    @property
    def fault(self) -> str | None:
        """Why the envelope stopped the robot, or None."""
        return self._fault

    def state(self) -> RobotState:
        return self.inner.state()

    def wait_state(self, timeout_s: float = 0.5) -> RobotState:
        return self.inner.wait_state(timeout_s)

    def estop(self, reason: str = "") -> None:
        self.inner.estop(reason)

    def reset_estop(self) -> None:
        self.inner.reset_estop()
        with self._lock:
            self._motion = None

    def add_state_listener(self, listener: StateListener) -> Callable[[], None]:
        return self.inner.add_state_listener(listener)

    def add_event_listener(self, listener: EventListener) -> Callable[[], None]:
        remove_own = self._event_listeners.add(listener)
        remove_inner = self.inner.add_event_listener(listener)

        def remove() -> None:
            remove_inner()
            remove_own()

        return remove

    # ------------------------------------------------------------------------------------------ faults
    def clear_fault(self) -> None:
        """Acknowledge a safety stop. Refused while its cause persists (force still high, link still lost)."""
        with self._lock:
            if self._fault is None:
                return
            if self.inner.lost:
                raise RobotLostError(f"{self.name}: the link is still lost; cannot clear '{self._fault}'")
            force = self.inner.state().force_n
            if force > self.limits.force_limit_n:
                raise SafetyStopError(
                    f"{self.name}: contact force is still {force:.1f} N "
                    f"(limit {self.limits.force_limit_n:g} N); "
                    "lift the probe before clearing the stop"
                )
            log.warning("%s: safety stop '%s' cleared by the operator", self.name, self._fault)
            self._fault = None
            self._motion = None
        self._emit(EventKind.FAULT_CLEARED, f"{self.name}: safety stop cleared")

    def _trip(self, reason: str) -> bool:
        with self._lock:
            if self._fault is not None:
                return False
            self._fault = reason
        log.warning("%s: SAFETY STOP: %s", self.name, reason)
        self._emit(EventKind.SAFETY_STOP, f"{self.name}: safety stop: {reason}")
        return True

    def _on_event(self, event: RobotEvent) -> None:
        if event.kind == EventKind.LOST:
            self._trip("link lost")

    def _on_state(self, state: RobotState) -> None:
        if state.force_n <= self.limits.force_limit_n:
            return
        if not self._trip(
            f"contact force {state.force_n:.1f} N over the {self.limits.force_limit_n:g} N limit"
        ):
            return
        # Retract along the probe's own axis, away from the patient, from where it is now.
        target = retract_target(state.base_from_probe, self.limits.retract_mm)
        target, notes = self._clamp_workspace(target)
        try:
            sent = self.inner.command(target)
        except Exception as exc:  # the reader thread must carry on; an e-stop is the fallback
            log.error("%s: retract failed (%s); e-stopping", self.name, exc)
            self.inner.estop("retract after force limit failed")
            return
        self.retract_commands.append(sent)
        log.warning(
            "%s: retracted %.1f mm along -z_E%s",
            self.name,
            self.limits.retract_mm,
            f" ({'; '.join(notes)})" if notes else "",
        )
        with self._lock:
            self._motion = _Motion(pose=sent.base_from_probe.copy(), t_s=time.monotonic())

    def _emit(self, kind: EventKind, message: str) -> None:
        self._event_listeners.notify(RobotEvent(kind=kind, message=message))

    # ------------------------------------------------------------------------------------------ commands
    def command(self, base_from_probe: Array) -> SentCommand:
        requested = frames.as_transform(base_from_probe, name="base_from_probe")
        with self._lock:
            if self._fault is not None:
                raise SafetyStopError(
                    f"{self.name}: stopped ({self._fault}); commands are refused until clear_fault()"
                )
            current = self.inner.state()  # raises RobotLostError when lost
            if current.estopped:
                raise EStopError(f"{self.name}: the e-stop is latched; reset it before commanding")
            now = time.monotonic()
            if self._motion is None:
                self._motion = _Motion(pose=current.base_from_probe.copy(), t_s=now)
            clamps: list[str] = []
            target, notes = self._clamp_workspace(requested)
            if notes:
                clamps.append("workspace")
                self._clamp_log.log("workspace", "; ".join(notes))
            else:
                self._clamp_log.reset("workspace")
            target, kinds = self._limit_motion(target, now)
            for kind, msg in kinds:
                clamps.append(kind)
                self._clamp_log.log(kind, msg)
            if kinds:
                # The workspace is the hard limit: a step timed later than planned must not overshoot it.
                target, over = self._clamp_workspace(target)
                if over and "workspace" not in clamps:
                    clamps.append("workspace")
                    self._clamp_log.log("workspace", "; ".join(over))
            for kind in ("velocity", "acceleration", "angular velocity", "angular acceleration"):
                if kind not in clamps:
                    self._clamp_log.reset(kind)
            sent = self.inner.command(target)  # IK inside: UnreachablePoseError leaves the motion state alone
            self._commit(sent.base_from_probe, now)
        return SentCommand(
            t_s=now,  # the time the limits were computed for
            requested_base_from_probe=requested,
            base_from_probe=sent.base_from_probe,
            motor_angles_rad=sent.motor_angles_rad,
            seq=sent.seq,
            clamps=tuple(clamps),
        )

    def _clamp_workspace(self, base_from_probe: Array) -> tuple[Array, list[str]]:
        lim = self.limits
        home = self.inner.home_base_from_probe
        offset = frames.invert(home) @ base_from_probe
        t = offset[:3, 3].copy()
        notes: list[str] = []
        for i, (axis, (lo, hi)) in enumerate(zip("xyz", (lim.x_mm, lim.y_mm, lim.z_mm), strict=True)):
            if not lo <= t[i] <= hi:
                c = min(max(t[i], lo), hi)
                notes.append(f"workspace {axis} {t[i]:+.2f} mm -> {c:+.2f} mm")
                t[i] = c
        rv = frames.rotvec_from_rotation(offset[:3, :3])
        rv_c = np.clip(rv, -lim.tilt_rad, lim.tilt_rad)
        if np.any(rv_c != rv):
            for i, axis in enumerate("xyz"):
                if rv_c[i] != rv[i]:
                    notes.append(
                        f"workspace tilt {axis} {math.degrees(rv[i]):+.2f}° -> {math.degrees(rv_c[i]):+.2f}°"
                    )
        if not notes:
            return base_from_probe, notes
        out = home @ frames.transform(frames.rotation_from_rotvec(rv_c), t)
        return out, notes

    def _limit_motion(self, target: Array, now: float) -> tuple[Array, list[tuple[str, str]]]:
        lim = self.limits
        m = self._motion
        assert m is not None
        dt = min(max(now - m.t_s, 1e-3), lim.max_dt_s)
        notes: list[tuple[str, str]] = []
        d = target[:3, 3] - m.pose[:3, 3]
        v, tnotes = _limit_vector(d, m.v_mm_s, dt, lim.max_speed_mm_s, lim.max_accel_mm_s2, label="", unit="mm")
        notes += tnotes
        # Rotation: rotation vector (in B) of the step from the last sent orientation.
        dr = frames.rotvec_from_rotation(target[:3, :3] @ m.pose[:3, :3].T)
        w, rnotes = _limit_vector(
            dr,
            m.w_rad_s,
            dt,
            lim.max_angular_speed_rad_s,
            lim.max_angular_accel_rad_s2,
            label="angular ",
            unit="rad",
        )
        notes += rnotes
        if not notes:
            return target, notes
        out = np.eye(4)
        out[:3, 3] = m.pose[:3, 3] + v * dt
        out[:3, :3] = frames.rotation_from_rotvec(w * dt) @ m.pose[:3, :3]
        return out, notes

    def _commit(self, sent_pose: Array, now: float) -> None:
        m = self._motion
        assert m is not None
        dt = min(max(now - m.t_s, 1e-3), self.limits.max_dt_s)
        m.v_mm_s = (sent_pose[:3, 3] - m.pose[:3, 3]) / dt
        m.w_rad_s = frames.rotvec_from_rotation(sent_pose[:3, :3] @ m.pose[:3, :3].T) / dt
        m.pose = sent_pose.copy()
        m.t_s = now


_STREAM_LOOKAHEAD_S = 0.05


def _limit_vector(
    delta: Array, v_prev: Array, dt: float, v_max: float, a_max: float, *, label: str, unit: str
) -> tuple[Array, list[tuple[str, str]]]:
    """Velocity for this step toward ``delta`` under speed and acceleration limits.

    The braking curve is the discrete one: at speed ``s`` the probe covers ``s·dt`` before it can start to
    slow down and then ``s²/(2·a_max)``, so ``s = a_max·(sqrt(dt² + 2·d/a_max) - dt)`` stops at the target.
    Controllers stream setpoints a step apart, so each one is not a place to stop at: the distance to brake
    over is the step plus the ground covered in ``_STREAM_LOOKAHEAD_S`` at the current speed (a far target
    still brakes in time, overshooting it by at most that lookahead's half).
    """
    dist = float(np.linalg.norm(delta))
    brake_dist = dist + 0.5 * float(np.linalg.norm(v_prev)) * _STREAM_LOOKAHEAD_S
    notes: list[tuple[str, str]] = []
    if dist < 1e-12:  # arrived (mm or rad): no limit to speak of
        v_des = np.zeros(3)
        want = 0.0
    else:
        want = dist / dt
        brake = 2.0 * brake_dist / (math.sqrt(dt * dt + 2.0 * brake_dist / a_max) + dt)  # exact as d -> 0
        speed = min(want, v_max, brake)
        if speed < want * (1 - 1e-9):
            what = "speed" if speed == v_max else "braking"
            notes.append((f"{label}velocity", f"{label}{what}: {want:.3g} {unit}/s -> {speed:.3g} {unit}/s"))
        v_des = delta * (speed / dist)
    dv = v_des - v_prev
    dv_n = float(np.linalg.norm(dv))
    if dv_n > a_max * dt * (1 + 1e-9):
        v = v_prev + dv * (a_max * dt / dv_n)
        notes.append(
            (f"{label}acceleration", f"{label}acceleration: {dv_n / dt:.3g} {unit}/s² -> {a_max:.3g} {unit}/s²")
        )
    else:
        v = v_des
    return v, notes
