"""Probe motion control: teleoperation, and the automatic scan of seed §II.C.

The automatic scan decouples the probe's motion in its own frame E (``device.frames``):

* z_e (into the tissue): admittance control on the contact force, eq. (2)
  ``z_dd = (F_target - F_measured - B z_d - K z) / M``, integrated to a position offset z;
* x_e (across the image): visual servoing on the CCA box centre, eq. (3)
  ``x_d = K_d (x_b - x_desire)``, with x_b, x_desire in image pixels (converted to mm by the pixel spacing);
* y_e (along the neck): a linear translation at a set speed over a set length.

All three are offsets from the pose at which the operator pressed "start scan"; the controller returns the
next ``base_from_probe`` setpoint, which the caller sends through the safety envelope
(``device.safety.SafeRobot``). Units: mm, s, N; M in N s^2/mm, B in N s/mm, K in N/mm, K_d in 1/s.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

import numpy as np

from device.frames import rotation_from_rotvec, translation

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class AdmittanceConfig:
    """Eq. (2). Defaults: a ~2 Hz, near-critically damped force loop on neck tissue (~1.5 N/mm)."""

    mass: float = 0.005
    damping: float = 0.12
    stiffness: float = 0.0
    max_speed_mm_s: float = 12.0
    max_offset_mm: float = 8.0
    """Largest excursion along z_e from the start pose, either way."""

    def __post_init__(self) -> None:
        if self.mass <= 0 or self.damping < 0 or self.stiffness < 0:
            raise ValueError("admittance needs mass > 0, damping >= 0 and stiffness >= 0")
        if self.max_speed_mm_s <= 0 or self.max_offset_mm <= 0:
            raise ValueError("admittance max_speed_mm_s and max_offset_mm must be > 0")


@dataclass(frozen=True, kw_only=True)
class ServoConfig:
    """Eq. (3)."""

    gain_per_s: float = 2.5
    deadband_px: float = 1.0
    max_speed_mm_s: float = 6.0
    max_offset_mm: float = 10.0

    def __post_init__(self) -> None:
        if self.gain_per_s < 0 or self.deadband_px < 0 or self.max_speed_mm_s <= 0 or self.max_offset_mm <= 0:
            raise ValueError("servo gain and deadband must be >= 0, max speed and offset > 0")


@dataclass(frozen=True, kw_only=True)
class ScanConfig:
    """The automatic scan: admittance along z_e, servo along x_e, a linear sweep along y_e."""

    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    speed_mm_s: float = 4.0
    length_mm: float = 40.0
    direction: float = 1.0
    """+1: scan towards +y_e, -1: towards -y_e."""
    lost_timeout_s: float = 0.5
    """The scan pauses when the CCA has not been detected for this long, and resumes when it is found."""
    settle_s: float = 1.0
    """Time at the start during which the probe holds y (force and servo settle)."""

    def __post_init__(self) -> None:
        if not 0 < self.speed_mm_s <= 20:
            raise ValueError(f"scan speed must be within 0..20 mm/s, got {self.speed_mm_s}")
        if not 0 < self.length_mm <= 100:
            raise ValueError(f"scan length must be within 0..100 mm, got {self.length_mm}")
        if self.direction not in (1.0, -1.0):
            raise ValueError("scan direction must be +1 or -1")
        if self.lost_timeout_s <= 0 or self.settle_s < 0:
            raise ValueError("lost_timeout_s must be > 0 and settle_s >= 0")


class ScanPhase(enum.Enum):
    SETTLING = "settling"
    SCANNING = "scanning"
    PAUSED_LOST = "paused: CCA lost"
    PAUSED = "paused"
    PAUSED_LINK = "paused: link lost"
    RESUMING = "resuming"
    DONE = "done"
    ABORTED = "aborted"


@dataclass
class ScanStep:
    """One control step's result: the setpoint and what went into it (for logging)."""

    base_from_probe: np.ndarray
    phase: ScanPhase
    offset_mm: tuple[float, float, float]
    force_error_n: float
    servo_error_px: float | None
    progress: float


class ScanController:
    """The automatic scan of seed §II.C, stepped by the caller's control loop (>= 100 Hz).

    Parameters
    ----------
    start_base_from_probe : the pose when the operator pressed "start scan" (4x4, mm).
    target_force_n : F_d, the contact force recorded then.
    x_desire_px : the box centre column recorded then.
    mm_per_col : lateral pixel spacing of the image (mm).
    """

    def __init__(
        self,
        config: ScanConfig,
        *,
        start_base_from_probe: np.ndarray,
        target_force_n: float,
        x_desire_px: float,
        mm_per_col: float,
    ) -> None:
        if not 0.5 <= target_force_n <= 15.0:
            raise ValueError(
                f"target force must be within 0.5..15 N, got {target_force_n:.2f} N: is the probe touching the skin?"
            )
        if mm_per_col <= 0:
            raise ValueError("mm_per_col must be > 0")
        self.config = config
        self.start = np.asarray(start_base_from_probe, dtype=np.float64).copy()
        self.target_force_n = float(target_force_n)
        self.x_desire_px = float(x_desire_px)
        self.mm_per_col = float(mm_per_col)
        self.x = 0.0
        self.y = 0.0
        self.z = 0.0
        self.z_speed = 0.0
        self.elapsed_s = 0.0
        self.phase = ScanPhase.SETTLING
        self._last_seen_s = 0.0
        self._paused_by_user = False
        self._held = False
        self._resume_until_s = -1.0

    # ---------------------------------------------------------------------------------------- link loss
    @property
    def held(self) -> bool:
        """Held at a lost link (``hold``) until ``resume_from``."""
        return self._held

    def offsets_of(self, base_from_probe: np.ndarray) -> tuple[float, float, float]:
        """The (x_e, y_e, z_e) offsets, mm, of a pose from the scan's start pose (in the start's probe frame)."""
        rel = np.linalg.inv(self.start) @ np.asarray(base_from_probe, dtype=np.float64)
        return float(rel[0, 3]), float(rel[1, 3]), float(rel[2, 3])

    def hold(self) -> None:
        """The link is lost: the scan keeps its progress, F_d and x_desire, and makes no step until
        ``resume_from``. (The caller sends nothing meanwhile; the device holds its last setpoint.)"""
        if not self.finished:
            self._held = True
            self.phase = ScanPhase.PAUSED_LINK

    def resume_from(self, base_from_probe: np.ndarray, *, settle_s: float = 0.5) -> tuple[float, float, float]:
        """Resume a held scan from where the robot is (``base_from_probe``, measured): the offsets become the
        measured ones, so the first setpoint is the pose the robot stopped at (the setpoints the host sent
        while the link was already down never arrived), and y_e holds for ``settle_s`` while the force and the
        servo settle again, then the sweep goes on. Returns the offsets it resumed from."""
        x, y, z = self.offsets_of(base_from_probe)
        if self._held and not self.finished:
            s, a = self.config.servo, self.config.admittance
            self.x = float(np.clip(x, -s.max_offset_mm, s.max_offset_mm))
            self.y = y
            self.z = float(np.clip(z, -a.max_offset_mm, a.max_offset_mm))
            self.z_speed = 0.0
            self._held = False
            self._last_seen_s = self.elapsed_s  # the CCA-lost timer starts again
            self._resume_until_s = self.elapsed_s + max(settle_s, 0.0)
            self.phase = ScanPhase.RESUMING
        return self.x, self.y, self.z

    # ---------------------------------------------------------------------------------------- commands
    def pause(self) -> None:
        if self.phase in (ScanPhase.SETTLING, ScanPhase.SCANNING, ScanPhase.PAUSED_LOST, ScanPhase.RESUMING):
            self._paused_by_user = True
            self.phase = ScanPhase.PAUSED

    def resume(self) -> None:
        if self.phase is ScanPhase.PAUSED:
            self._paused_by_user = False
            self.phase = ScanPhase.SCANNING

    def abort(self) -> None:
        if self.phase is not ScanPhase.DONE:
            self._held = False
            self.phase = ScanPhase.ABORTED

    @property
    def finished(self) -> bool:
        return self.phase in (ScanPhase.DONE, ScanPhase.ABORTED)

    @property
    def progress(self) -> float:
        return min(abs(self.y) / self.config.length_mm, 1.0)

    # ---------------------------------------------------------------------------------------- the loop
    def step(self, dt_s: float, *, force_n: float, box_centre_x_px: float | None) -> ScanStep:
        """Advance by ``dt_s`` with the newest force and detection (None: no CCA in the newest frame). A held
        scan (``hold``) does not move: it returns its present setpoint."""
        cfg = self.config
        if self._held:
            return ScanStep(base_from_probe=self.start @ translation(self.x, self.y, self.z), phase=self.phase,
                            offset_mm=(self.x, self.y, self.z), force_error_n=self.target_force_n - float(force_n),
                            servo_error_px=None, progress=self.progress)
        dt = float(np.clip(dt_s, 0.0, 0.05))  # a stalled loop must not integrate a huge step
        self.elapsed_s += dt
        if box_centre_x_px is not None:
            self._last_seen_s = self.elapsed_s
        force_error = self.target_force_n - float(force_n)
        servo_error: float | None = None
        if not self.finished:
            # z_e: admittance, eq. (2).
            a = cfg.admittance
            accel = (force_error - a.damping * self.z_speed - a.stiffness * self.z) / a.mass
            self.z_speed = float(np.clip(self.z_speed + accel * dt, -a.max_speed_mm_s, a.max_speed_mm_s))
            z_new = self.z + self.z_speed * dt
            if abs(z_new) >= a.max_offset_mm:
                z_new = float(np.sign(z_new) * a.max_offset_mm)
                self.z_speed = 0.0
            self.z = z_new
            # x_e: visual servo, eq. (3).
            if box_centre_x_px is not None:
                servo_error = float(box_centre_x_px) - self.x_desire_px
                s = cfg.servo
                err = servo_error if abs(servo_error) > s.deadband_px else 0.0
                vx = float(np.clip(s.gain_per_s * err * self.mm_per_col, -s.max_speed_mm_s, s.max_speed_mm_s))
                self.x = float(np.clip(self.x + vx * dt, -s.max_offset_mm, s.max_offset_mm))
            # y_e: linear translation, unless settling, paused, or the CCA is lost.
            lost = self.elapsed_s - self._last_seen_s > cfg.lost_timeout_s
            if self._paused_by_user:
                self.phase = ScanPhase.PAUSED
            elif self.elapsed_s < cfg.settle_s:
                self.phase = ScanPhase.SETTLING
            elif self.elapsed_s < self._resume_until_s:
                self.phase = ScanPhase.RESUMING
            elif lost:
                if self.phase is not ScanPhase.PAUSED_LOST:
                    log.warning("scan paused: no CCA detected for %.2f s", self.elapsed_s - self._last_seen_s)
                self.phase = ScanPhase.PAUSED_LOST
            else:
                self.phase = ScanPhase.SCANNING
                self.y += cfg.direction * cfg.speed_mm_s * dt
                if abs(self.y) >= cfg.length_mm:
                    self.y = cfg.direction * cfg.length_mm
                    self.phase = ScanPhase.DONE
        pose = self.start @ translation(self.x, self.y, self.z)
        return ScanStep(
            base_from_probe=pose,
            phase=self.phase,
            offset_mm=(self.x, self.y, self.z),
            force_error_n=force_error,
            servo_error_px=servo_error,
            progress=self.progress,
        )


@dataclass(frozen=True, kw_only=True)
class TeleopCommand:
    """Operator velocity command in the probe frame E: mm/s and rad/s."""

    vx_mm_s: float = 0.0
    vy_mm_s: float = 0.0
    vz_mm_s: float = 0.0
    wx_rad_s: float = 0.0
    wy_rad_s: float = 0.0
    wz_rad_s: float = 0.0

    @property
    def is_zero(self) -> bool:
        return not any((self.vx_mm_s, self.vy_mm_s, self.vz_mm_s, self.wx_rad_s, self.wy_rad_s, self.wz_rad_s))


class TeleopController:
    """Integrates operator velocity commands (probe frame) into pose setpoints.

    The setpoint starts at the measured pose and moves by ``command * dt`` each step; it is re-anchored to the
    measured pose after any clamp so that the operator never drives a target far outside the workspace.
    """

    def __init__(
        self,
        start_base_from_probe: np.ndarray,
        *,
        max_accel_mm_s2: float = 150.0,
        max_angular_accel_rad_s2: float = 1.5,
    ) -> None:
        self.target = np.asarray(start_base_from_probe, dtype=np.float64).copy()
        self.max_accel_mm_s2 = max_accel_mm_s2
        self.max_angular_accel_rad_s2 = max_angular_accel_rad_s2
        self._v = np.zeros(3)
        self._w = np.zeros(3)

    def reanchor(self, base_from_probe: np.ndarray, *, stop: bool = True) -> None:
        """Move the target to ``base_from_probe``; ``stop`` also zeroes the ramped velocity."""
        self.target = np.asarray(base_from_probe, dtype=np.float64).copy()
        if stop:
            self._v[:] = 0.0
            self._w[:] = 0.0

    @property
    def moving(self) -> bool:
        return bool(np.any(self._v) or np.any(self._w))

    def step(self, dt_s: float, command: TeleopCommand) -> np.ndarray:
        """Ramp the velocity towards the command (within the acceleration limits) and move the target."""
        dt = float(np.clip(dt_s, 0.0, 0.05))
        v_cmd = np.array([command.vx_mm_s, command.vy_mm_s, command.vz_mm_s])
        w_cmd = np.array([command.wx_rad_s, command.wy_rad_s, command.wz_rad_s])
        self._v += np.clip(v_cmd - self._v, -self.max_accel_mm_s2 * dt, self.max_accel_mm_s2 * dt)
        self._w += np.clip(w_cmd - self._w, -self.max_angular_accel_rad_s2 * dt, self.max_angular_accel_rad_s2 * dt)
        delta = np.eye(4)
        delta[:3, :3] = rotation_from_rotvec(self._w * dt)
        delta[:3, 3] = self._v * dt
        self.target = self.target @ delta
        return self.target.copy()
