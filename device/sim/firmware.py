"""Simulated robot firmware: speaks ``device.protocol`` on a file descriptor (the master side of a pty).

It is the device a real robot's firmware would be: it answers HELLO, takes motor setpoints, streams telemetry
at ``telemetry_hz`` and heartbeats, keeps its own e-stop, and holds position when the host goes silent. Its
physics, per step of ``physics_dt_s``:

* motors: first-order lag toward the setpoint (``motor_time_constant_s``) under a velocity limit;
* encoders: the reported angles are quantised to ``encoder_counts_per_rev``;
* IMU: the true platform orientation times a constant bias rotation and white noise;
* force sensor: the contact model's force at the TRUE probe pose (forward kinematics of the true, not the
  quantised, motor angles) at simulation time, plus noise and any injected disturbance.

Simulation time ``t_s`` is ``time.monotonic()`` minus the firmware's start: the clock of the neck's
physiology.
The whole state is reachable for tests and the simulated frame source: ``true_base_from_probe()``,
``sim_time_s()``, and fault injection (``press_estop``, ``set_link``, ``add_force_disturbance``,
``inject_bytes``).
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from device import frames, protocol
from device.base import ForwardKinematicsError, StatusFlags, UnreachablePoseError
from device.kinematics import Geometry, Kinematics
from device.priority import raise_thread_priority
from device.protocol import AckResult
from device.sim.kernels import motor_steps

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
FIRMWARE_ID = "carotid-sim/1.1"


class ContactModel(Protocol):
    """What the firmware needs from the simulated patient: the contact force along z_E."""

    def force_n(self, base_from_probe: np.ndarray, t_s: float) -> float: ...


@dataclass(frozen=True, kw_only=True)
class FirmwareConfig:
    """Behaviour of the simulated firmware and its sensors. Units in the names."""

    telemetry_hz: float = 250.0
    physics_dt_s: float = 0.001
    heartbeat_period_s: float = 0.05
    motor_time_constant_s: float = 0.015
    motor_max_speed_rad_s: float = 8.0
    encoder_counts_per_rev: int = 16384
    imu_noise_rad: float = 0.002
    """Standard deviation per axis of the IMU's orientation noise."""
    imu_bias_rad: tuple[float, float, float] = (0.004, -0.003, 0.002)
    """Constant misalignment of the IMU (rotation vector)."""
    force_noise_n: float = 0.03
    force_limit_n: float = 30.0
    """The device's own overload limit: above it the firmware latches a local e-stop (FORCE_OVERLOAD)."""
    host_timeout_s: float = 0.5
    """No host heartbeat (or any packet) for this long: HOST_LOST, motors hold where they are."""
    seed: int = 0
    protocol_minor: int = protocol.PROTOCOL_MINOR
    """The minor version it says in HELLO_REPLY. 0: a 1.0 device, which sends the status bits that 1.1 added
    (NO_SETPOINT, HELLO_NEEDED) as 0, as 1.0 reserved them (docs/protocol.md section 8, *Versions*); it still
    refuses motion before a HELLO, which 1.0 allowed but did not ask for."""
    violations: tuple[str, ...] = ()
    """Deliberate breaches of the contract (names in ``VIOLATIONS``), to see ``carotid device-check`` fail
    the clause each one breaks. Never for a device that moves a real mechanism."""

    def __post_init__(self) -> None:
        positive = (
            "telemetry_hz",
            "physics_dt_s",
            "heartbeat_period_s",
            "motor_time_constant_s",
            "motor_max_speed_rad_s",
            "force_limit_n",
            "host_timeout_s",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FirmwareConfig.{name} must be > 0, got {v!r}")
        if self.telemetry_hz > 2000:
            raise ValueError(f"FirmwareConfig.telemetry_hz must be <= 2000 Hz, got {self.telemetry_hz}")
        if self.physics_dt_s > 1.0 / self.telemetry_hz:
            raise ValueError("FirmwareConfig.physics_dt_s must not exceed the telemetry period")
        if self.encoder_counts_per_rev < 16:
            raise ValueError(
                f"FirmwareConfig.encoder_counts_per_rev must be >= 16, got {self.encoder_counts_per_rev}"
            )
        for name in ("imu_noise_rad", "force_noise_n"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"FirmwareConfig.{name} must be >= 0")
        if len(self.imu_bias_rad) != 3:
            raise ValueError("FirmwareConfig.imu_bias_rad must be a rotation vector (3 values, rad)")
        if self.protocol_minor not in (0, protocol.PROTOCOL_MINOR):
            raise ValueError(f"FirmwareConfig.protocol_minor must be 0 or {protocol.PROTOCOL_MINOR}, got "
                             f"{self.protocol_minor!r}")
        unknown = [v for v in self.violations if v not in VIOLATIONS]
        if unknown:
            raise ValueError(
                f"FirmwareConfig.violations: unknown {', '.join(unknown)}; known: {', '.join(VIOLATIONS)}"
            )


VIOLATIONS: dict[str, str] = {
    "moves-after-bad-version": "takes setpoints after answering BAD_VERSION (clause C3)",
    "no-hello-needed": "takes setpoints before any HELLO (C4)",
    "bad-crc": "sends every 50th packet with a wrong CRC (C1)",
    "no-clip": "moves to angles beyond the motor range without clipping them (C8)",
    "no-joint-limits": "takes angle sets that no platform pose has (C10)",
    "never-host-lost": "never sets HOST_LOST and keeps moving when the host goes silent (C13)",
    "estop-not-held": "acknowledges ESTOP but keeps taking setpoints (C14)",
    "answers-device-types": "answers a device-to-host type sent to it with ACK (C19)",
}
"""The contract breaches a simulated device can be told to make (``FirmwareConfig.violations``)."""


@dataclass
class FirmwareStats:
    packets_in: int = 0
    packets_out: int = 0
    telemetry_sent: int = 0
    setpoints: int = 0
    duplicates: int = 0
    """Host packets dropped for repeating the previous one's seq (C20)."""
    bytes_dropped_out: int = 0
    """Bytes the firmware could not write (nobody reading the port)."""
    decoder: protocol.DecoderStats = field(default_factory=protocol.DecoderStats)


@dataclass(frozen=True, kw_only=True, eq=False)
class TrueState:
    t_s: float
    motor_angles_rad: Array
    base_from_platform: Array
    base_from_probe: Array
    force_n: float


class SimFirmware:
    """The simulated device. ``start()`` runs it in a thread; ``attach(fd)`` connects it to a wire."""

    def __init__(
        self,
        config: FirmwareConfig | None = None,
        *,
        geometry: Geometry | None = None,
        contact: ContactModel | None = None,
    ) -> None:
        self.config = config or FirmwareConfig()
        self.kinematics = Kinematics(geometry)
        # The motors' compiled steps loaded now (0.2 s from numba's cache, 0.8 s to compile), not in the first tick.
        motor_steps(np.zeros(6), np.zeros(6), 1.0, 1.0, 0.0, 1)
        g = self.kinematics.geometry
        # The setpoint check's own solver (its seed is not the physics'), with the motor range widened by a
        # hair so that a setpoint clipped exactly to a limit is not refused for the solver's rounding.
        self._check_kin = Kinematics(replace(g, motor_min_rad=g.motor_min_rad - 1e-6,
                                             motor_max_rad=g.motor_max_rad + 1e-6))
        self.contact = contact
        self._rng = np.random.default_rng(self.config.seed)
        self._imu_bias = frames.rotation_from_rotvec(self.config.imu_bias_rad)
        self._q = 2.0 * math.pi / self.config.encoder_counts_per_rev
        self._lock = threading.RLock()
        self._fd: int | None = None
        self._link_up = True
        self._decoder = protocol.StreamDecoder()
        self._seq = 0
        self._thread: threading.Thread | None = None
        self.realtime = False
        """Run the firmware loop at a real-time (else raised) priority, best effort (``device.priority``), as
        a robot's microcontroller keeps its own time. Set by ``device.sim.process``, where the firmware has a
        process of its own."""
        self._stop = threading.Event()
        self.stats = FirmwareStats(decoder=self._decoder.stats)
        self._t0 = time.monotonic()
        home = self.kinematics.home_motor_angles_rad
        self._theta = home.copy()
        self._target = home.copy()
        self._true_T = self.kinematics.home_base_from_platform.copy()
        self._true_theta_for_T = home.copy()
        self._force = 0.0
        self._estop_flags = StatusFlags.NONE
        self._last_setpoint_seq = 0
        self._no_setpoint = True
        """No SETPOINT accepted since boot or the last HELLO (status NO_SETPOINT; last_setpoint_seq is 0)."""
        self._last_host_t: float | None = None
        self._flags = StatusFlags.HOST_LOST  # no host yet: docs/protocol.md, state BOOT
        self._last_host_seq: int | None = None
        self._version_ok = False
        """A HELLO with a major version this device speaks was received, and neither a later HELLO with
        another nor HOST_LOST has ended that session: until then every command that could move a motor
        (SETPOINT, ESTOP_RESET) is refused with BAD_VERSION and the motors hold (status HELLO_NEEDED). ESTOP,
        PING and HEARTBEAT are always honoured: stopping is never refused."""
        self._violations = frozenset(self.config.violations)
        self._disturbances: deque[tuple[float, float, float]] = deque()  # (start, end, force)
        self._history: deque[TrueState] = deque(maxlen=512)

    # ------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._thread is not None:
            return
        self._t0 = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim firmware", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def attach(self, fd: int) -> None:
        """Use ``fd`` (made non-blocking) as the wire; replaces any previous one."""
        os.set_blocking(fd, False)
        with self._lock:
            self._fd = fd
            self._decoder = protocol.StreamDecoder()
            self.stats.decoder = self._decoder.stats

    def detach(self) -> None:
        with self._lock:
            self._fd = None

    # ------------------------------------------------------------------------------------------ test hooks
    def sim_time_s(self) -> float:
        """Simulation time: seconds since the firmware started."""
        return time.monotonic() - self._t0

    @property
    def start_monotonic_s(self) -> float:
        """``time.monotonic()`` at simulation time 0."""
        return self._t0

    def true_state(self) -> TrueState:
        with self._lock:
            return TrueState(
                t_s=self.sim_time_s(),
                motor_angles_rad=self._theta.copy(),
                base_from_platform=self._true_T.copy(),
                base_from_probe=self._true_T @ self.kinematics.platform_from_probe,
                force_n=self._force,
            )

    def true_base_from_probe(self) -> Array:
        with self._lock:
            return self._true_T @ self.kinematics.platform_from_probe

    @property
    def status(self) -> StatusFlags:
        """The status flags the next telemetry will carry."""
        with self._lock:
            return self._status()

    def _status(self) -> StatusFlags:
        extra = StatusFlags.NO_SETPOINT if self._no_setpoint else StatusFlags.NONE
        if not self._version_ok:
            extra |= StatusFlags.HELLO_NEEDED
        if self.config.protocol_minor < 1:  # a 1.0 device: bits 9 and 10 were reserved, sent as 0
            extra = StatusFlags.NONE
        return self._flags | self._estop_flags | extra

    def history(self) -> list[TrueState]:
        """The last ~2 s of true states (one per telemetry tick), oldest first."""
        with self._lock:
            return list(self._history)

    def press_estop(self) -> None:
        """The device's own e-stop button: latch ESTOP_LOCAL."""
        with self._lock:
            self._latch_estop(StatusFlags.ESTOP_LOCAL)
        log.warning("sim firmware: local e-stop pressed")

    def set_link(self, up: bool) -> None:
        """Simulate a cut (``False``) or restored (``True``) cable: nothing is sent or received while down."""
        with self._lock:
            self._link_up = up
        log.info("sim firmware: link %s", "up" if up else "down")

    def add_force_disturbance(self, force_n: float, duration_s: float, *, delay_s: float = 0.0) -> None:
        """Add ``force_n`` to the force sensor for ``duration_s`` (e.g. the patient swallowing or pushing)."""
        start = self.sim_time_s() + delay_s
        with self._lock:
            self._disturbances.append((start, start + duration_s, force_n))

    def inject_bytes(self, data: bytes) -> None:
        """Write raw bytes onto the wire (line noise, for tests of the host's decoder)."""
        with self._lock:
            self._write(data)

    # ------------------------------------------------------------------------------------------ main loop
    def _run(self) -> None:
        if self.realtime:
            raise_thread_priority("the simulated firmware", fifo_priority=30)
        cfg = self.config
        period = 1.0 / cfg.telemetry_hz
        next_tick = time.monotonic()
        next_hb = next_tick
        last_physics = next_tick
        while not self._stop.is_set():
            now = time.monotonic()
            wait = max(0.0, min(next_tick, next_hb) - now)
            self._poll_input(wait)
            now = time.monotonic()
            if now >= next_tick:
                with self._lock:
                    self._physics(now, now - last_physics)
                    last_physics = now
                    self._send_telemetry(now)
                next_tick += period
                if next_tick < now - 5 * period:  # fell far behind (debugger, overload): do not burst
                    next_tick = now + period
            if now >= next_hb:
                with self._lock:
                    self._send(protocol.Heartbeat(time_us=self._device_us(now)))
                next_hb = now + cfg.heartbeat_period_s

    def _poll_input(self, timeout_s: float) -> None:
        fd = self._fd
        if fd is None:
            time.sleep(timeout_s)
            return
        try:
            ready, _, _ = select.select([fd], [], [], timeout_s)
        except (OSError, ValueError):
            time.sleep(timeout_s)
            return
        if not ready:
            return
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            # EIO: nobody has the slave side open; EBADF: the pty was closed under us (unplugged). Both are a
            # cable that is not there, not a firmware fault.
            if exc.errno not in (errno.EIO, errno.EBADF):
                log.warning("sim firmware: read error %s", exc)
            time.sleep(timeout_s if timeout_s > 0 else 0.001)
            return
        if not data:
            time.sleep(0.001)
            return
        with self._lock:
            if not self._link_up:
                return
            for packet in self._decoder.iter_feed(data):
                self.stats.packets_in += 1
                self._handle(packet)

    # ------------------------------------------------------------------------------------------ packets
    def _handle(self, packet: protocol.Packet) -> None:
        msg = packet.message
        now = time.monotonic()
        # Any valid packet is a sign of life (docs/protocol.md, C13), a duplicate and an unknown type too.
        self._last_host_t = now
        self._flags &= ~StatusFlags.HOST_LOST
        # HELLO and ESTOP are never taken for duplicates: a new host may reuse the last seq, and a stop must not
        # be dropped (acting on a stop twice does no harm)
        duplicate = packet.seq == self._last_host_seq and not isinstance(msg, protocol.Hello | protocol.EStop)
        self._last_host_seq = packet.seq
        if duplicate:  # the same packet twice on the wire (C20): acted on once
            self.stats.duplicates += 1
            return
        violate = self._violations
        if isinstance(msg, protocol.Hello):
            if msg.major != protocol.PROTOCOL_MAJOR:
                # A host that speaks another major version may mean other things by the same bytes: it must
                # not move the motors. Hold where they are, refuse motion until a HELLO this device speaks.
                self._version_ok = "moves-after-bad-version" in violate
                self._target = self._theta.copy()
                log.warning("sim firmware: HELLO for protocol v%d refused (device speaks v%d); motion refused",
                            msg.major, protocol.PROTOCOL_MAJOR)
                self._ack(packet, AckResult.BAD_VERSION)
                return
            self._version_ok = True
            # A new session: nothing accepted from this host yet.
            self._no_setpoint = True
            self._last_setpoint_seq = 0
            self._flags &= ~StatusFlags.MOTOR_LIMIT
            self._send(
                protocol.HelloReply(
                    major=protocol.PROTOCOL_MAJOR,
                    minor=self.config.protocol_minor,
                    telemetry_hz=round(self.config.telemetry_hz),
                    firmware=FIRMWARE_ID if self.config.protocol_minor >= 1 else "carotid-sim/1.0",
                )
            )
        elif (isinstance(msg, protocol.Setpoint | protocol.EStopReset) and not self._version_ok
              and "no-hello-needed" not in violate):
            self._ack(packet, AckResult.BAD_VERSION)  # discarded: no protocol version agreed
        elif isinstance(msg, protocol.Setpoint):
            self.stats.setpoints += 1
            self._on_setpoint(packet, msg)
        elif isinstance(msg, protocol.Ping):
            self._ack(packet, AckResult.OK)
        elif isinstance(msg, protocol.EStop):
            self._latch_estop(StatusFlags.ESTOP_HOST)
            log.info("sim firmware: e-stop from host (%s)", msg.reason.name)
            self._ack(packet, AckResult.OK)
        elif isinstance(msg, protocol.EStopReset):  # MOTOR_LIMIT is the last setpoint's: it stays
            self._estop_flags = StatusFlags.NONE
            self._flags &= ~StatusFlags.FORCE_OVERLOAD
            self._target = self._theta.copy()
            log.info("sim firmware: e-stop reset")
            self._ack(packet, AckResult.OK)
        elif isinstance(msg, protocol.Heartbeat):
            pass
        elif "answers-device-types" in violate and not isinstance(msg, protocol.UnknownMessage):
            self._ack(packet, AckResult.OK)
        else:  # device-to-host types and unknown types (C19, C21): ignored, not answered
            log.debug("sim firmware: ignoring %s from host", type(msg).__name__)

    def _on_setpoint(self, packet: protocol.Packet, msg: protocol.Setpoint) -> None:
        angles = np.asarray(msg.motor_angles_rad, dtype=np.float64)
        violate = self._violations
        if self._estop_flags & StatusFlags.ESTOP and "estop-not-held" not in violate:
            self._ack(packet, AckResult.REFUSED_ESTOP)
            return
        if not np.all(np.isfinite(angles)):
            self._ack(packet, AckResult.BAD_REQUEST)
            return
        g = self.kinematics.geometry
        clipped = angles if "no-clip" in violate else np.clip(angles, g.motor_min_rad, g.motor_max_rad)
        # The setpoint the motors already go to: its path was checked when it was taken, and the motors keep to
        # that straight line (``_physics``), so what is left of it needs no second check (a host holding a
        # pose repeats its setpoint every tick).
        same = np.array_equal(clipped, self._target)
        why = None if "no-joint-limits" in violate or same else self.unassemblable(clipped)
        if why is not None:
            # No platform pose has these angles (or the way there leaves the joint limits): a mechanism
            # driven there would jam or break a joint. Discarded, the motors keep their last setpoint.
            log.warning("sim firmware: setpoint %d refused: %s", packet.seq, why)
            self._ack(packet, AckResult.BAD_REQUEST)
            return
        self._target = clipped
        self._last_setpoint_seq = packet.seq
        self._no_setpoint = False
        if np.any(clipped != angles):
            self._flags |= StatusFlags.MOTOR_LIMIT
            self._ack(packet, AckResult.CLIPPED)
        else:
            self._flags &= ~StatusFlags.MOTOR_LIMIT
            self._ack(packet, AckResult.OK)

    PATH_STEP_RAD = 0.05
    """The straight line from the present motor angles to a setpoint is checked at this spacing."""

    def unassemblable(self, target_rad: np.ndarray) -> str | None:
        """Why the motors cannot go to ``target_rad`` (within their range), or None when they can.

        The motors move along the straight line in joint space from where they are (``_physics``); every
        point of it, sampled every ``PATH_STEP_RAD``, must have a platform pose (forward kinematics, tracked
        from the present pose so the assembly mode cannot flip) that inverse kinematics gives back on the
        same branch and within the joint limits (crank-rod transmission angle, universal-joint deflection).
        """
        start = self._theta
        span = float(np.max(np.abs(target_rad - start)))
        n = max(1, min(64, math.ceil(span / self.PATH_STEP_RAD)))
        T = self._true_T
        for k in range(1, n + 1):
            th = start + (target_rad - start) * (k / n)
            try:
                fk = self._check_kin.forward(th, seed_base_from_platform=T)
                back = self._check_kin.inverse(fk.base_from_platform)
            except (ForwardKinematicsError, UnreachablePoseError) as exc:
                where = "the setpoint" if k == n else f"{k / n:.0%} of the way to the setpoint"
                return f"no platform pose at {where}: {exc}"
            if float(np.max(np.abs(back - th))) > 1e-6:
                return "the angles belong to another assembly of the mechanism than the present one"
            T = fk.base_from_platform
        return None

    def _ack(self, packet: protocol.Packet, result: AckResult) -> None:
        self._send(protocol.Ack(acked_type=int(packet.message.TYPE), acked_seq=packet.seq, result=result))

    def _latch_estop(self, cause: StatusFlags) -> None:
        self._estop_flags |= StatusFlags.ESTOP | cause
        self._target = self._theta.copy()  # hold where it is

    # ------------------------------------------------------------------------------------------ physics
    def _physics(self, now: float, elapsed_s: float) -> None:
        """Advance the simulation to host time ``now`` (the telemetry about to be sent carries it)."""
        cfg = self.config
        if (self._last_host_t is not None and now - self._last_host_t > cfg.host_timeout_s
                and "never-host-lost" not in self._violations):
            if not self._flags & StatusFlags.HOST_LOST:
                log.info("sim firmware: host heartbeat lost; holding position")  # the HOST_LOST flag tells the host
                self._target = self._theta.copy()
                # The session ends with the host: whoever speaks next must say HELLO again (HELLO_NEEDED).
                self._version_ok = "moves-after-bad-version" in self._violations and self._version_ok
            self._flags |= StatusFlags.HOST_LOST
        n = max(1, min(round(elapsed_s / cfg.physics_dt_s), 200))
        dt = elapsed_s / n if elapsed_s > 0 else 0.0
        vmax = cfg.motor_max_speed_rad_s
        tau = cfg.motor_time_constant_s
        target = self._target
        theta = motor_steps(np.ascontiguousarray(self._theta, dtype=np.float64),
                            np.ascontiguousarray(target, dtype=np.float64), float(tau), float(vmax), float(dt), n)
        self._theta = theta
        moving = bool(np.max(np.abs(target - theta)) > 1e-3)
        self._flags = (self._flags | StatusFlags.MOVING) if moving else (self._flags & ~StatusFlags.MOVING)
        if not np.array_equal(theta, self._true_theta_for_T):
            try:
                fk = self.kinematics.forward(theta, seed_base_from_platform=self._true_T)
                self._true_T = fk.base_from_platform
                self._true_theta_for_T = theta.copy()
            except ForwardKinematicsError as exc:  # cannot happen for angles reached by IK, but never crash
                log.error("sim firmware: true pose unavailable: %s", exc)
        t_sim = now - self._t0
        base_from_probe = self._true_T @ self.kinematics.platform_from_probe
        force = 0.0
        if self.contact is not None:
            force = float(self.contact.force_n(base_from_probe, t_sim))
        while self._disturbances and self._disturbances[0][1] < t_sim:
            self._disturbances.popleft()
        force += sum(f for (a, b, f) in self._disturbances if a <= t_sim <= b)
        self._force = max(0.0, force)
        if self._force > cfg.force_limit_n and not self._flags & StatusFlags.FORCE_OVERLOAD:
            self._flags |= StatusFlags.FORCE_OVERLOAD
            self._latch_estop(StatusFlags.ESTOP_LOCAL)
            log.warning(
                "sim firmware: force %.1f N over the device limit %.1f N: e-stop", force, cfg.force_limit_n
            )
        self._history.append(
            TrueState(
                t_s=t_sim,
                motor_angles_rad=theta.copy(),
                base_from_platform=self._true_T.copy(),
                base_from_probe=base_from_probe,
                force_n=self._force,
            )
        )

    def _send_telemetry(self, now: float) -> None:
        cfg = self.config
        measured = np.round(self._theta / self._q) * self._q
        noise = frames.rotation_from_rotvec(self._rng.normal(0.0, cfg.imu_noise_rad, 3))
        R_imu = self._imu_bias @ noise @ self._true_T[:3, :3]
        q = frames.quat_from_rotation(R_imu)
        force = max(0.0, self._force + float(self._rng.normal(0.0, cfg.force_noise_n)))
        msg = protocol.Telemetry(
            device_time_us=self._device_us(now),
            motor_angles_rad=tuple(float(x) for x in measured),
            imu_quat_xyzw=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            force_n=force,
            status=self._status(),
            last_setpoint_seq=self._last_setpoint_seq,
        )
        if self._send(msg):
            self.stats.telemetry_sent += 1

    # ------------------------------------------------------------------------------------------ output
    def _device_us(self, now: float) -> int:
        return int((now - self._t0) * 1e6)

    def _send(self, msg: protocol.Message) -> bool:
        data = protocol.encode_packet(msg, self._seq)
        if "bad-crc" in self._violations and self._seq % 50 == 49:
            data = data[:-2] + bytes([(data[-2] ^ 0x01) or 0x03]) + data[-1:]  # one bit off near the CRC
        self._seq = (self._seq + 1) & 0xFFFF
        if self._write(data):
            self.stats.packets_out += 1
            return True
        return False

    def _write(self, data: bytes) -> bool:
        fd = self._fd
        if fd is None or not self._link_up:
            return False
        try:
            n = os.write(fd, data)
        except (BlockingIOError, OSError):
            # Nobody draining the port (host gone or unplugged): a UART would drop these bytes too.
            self.stats.bytes_dropped_out += len(data)
            return False
        if n < len(data):
            self.stats.bytes_dropped_out += len(data) - n
        return True
