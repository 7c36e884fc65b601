"""The robot over a serial port (pyserial): the real device, or the simulated firmware on a pty.

One background thread owns the link: it reads and decodes bytes, turns telemetry into ``RobotState`` (forward
kinematics seeded by the last pose, the IMU as a prior), sends the host heartbeat, runs the watchdog (no
telemetry for ``watchdog_s``: the robot is LOST, commands are refused, listeners are told) and reopens the
port when it went away (``reconnect``). Commands are written from the caller's thread under a lock.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import serial

from device import frames, protocol
from device.base import (
    DeviceError,
    DeviceNotFoundError,
    DevicePermissionError,
    EStopError,
    EventKind,
    EventListener,
    ForwardKinematicsError,
    Listeners,
    NoPoseError,
    ProtocolError,
    Robot,
    RobotEvent,
    RobotLostError,
    RobotState,
    SentCommand,
    StateListener,
    StatusFlags,
)
from device.frames import Array
from device.kinematics import FKConfig, Geometry, Kinematics
from device.priority import raise_thread_priority
from device.protocol import AckResult, EStopReason, MsgType

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SerialRobotConfig:
    """How to reach the robot and how strict to be about it."""

    port: str
    """Serial device, e.g. ``/dev/ttyUSB0``, ``/dev/serial/by-id/...`` or a simulated robot's ``port``."""
    baudrate: int = 921_600
    """Telemetry at 250 Hz needs ~140 kbit/s; a USB CDC device ignores the rate."""
    geometry: Geometry = field(default_factory=Geometry)
    fk: FKConfig = field(default_factory=FKConfig)
    watchdog_s: float = 0.1
    """No telemetry for this long: the robot is lost."""
    heartbeat_period_s: float = 0.02
    handshake_timeout_s: float = 1.0
    ack_timeout_s: float = 0.25
    write_timeout_s: float = 0.2
    """A write the device has not taken after this long fails (the command raises ``RobotLostError``)."""
    reconnect: bool = True
    reconnect_period_s: float = 0.2
    reader_priority: bool = True
    """Ask for a real-time (else raised) priority for the link's reader thread, best effort
    (``device.priority``): telemetry keeps its 250 Hz and the watchdog its meaning on a loaded host."""

    def __post_init__(self) -> None:
        if not self.port:
            raise ValueError(
                "SerialRobotConfig.port is empty: give the robot's serial device, e.g. /dev/ttyUSB0"
            )
        if self.baudrate <= 0:
            raise ValueError(f"SerialRobotConfig.baudrate must be > 0, got {self.baudrate}")
        for name in (
            "watchdog_s",
            "heartbeat_period_s",
            "handshake_timeout_s",
            "ack_timeout_s",
            "reconnect_period_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SerialRobotConfig.{name} must be > 0 s, got {v!r}")
        if self.heartbeat_period_s >= self.watchdog_s:
            raise ValueError("SerialRobotConfig.heartbeat_period_s must be shorter than watchdog_s")


@dataclass
class LinkStats:
    telemetry: int = 0
    packets_missing: int = 0
    """Packets skipped in the device's sequence numbers (lost or corrupted on the way)."""
    acks: int = 0
    duplicates: int = 0
    """Device packets dropped for repeating the previous one's seq."""
    heartbeats: int = 0
    """Device heartbeats received."""
    fk_failures: int = 0
    lost_events: int = 0
    late_reads: int = 0
    """Watchdog checks that found telemetry overdue but waiting in the port: the host was late, not the link
    (H9)."""
    late_read_max_s: float = 0.0
    """The longest the reader was late (time since the previous telemetry) where telemetry was waiting."""
    device_gaps: int = 0
    """Telemetry whose device clock ran more than the watchdog past the previous one's: the device (or the
    line) was silent that long, seen after the fact by a late reader (logged; the link is up again)."""
    reconnects: int = 0
    write_errors: int = 0
    decoder: protocol.DecoderStats = field(default_factory=protocol.DecoderStats)


@dataclass
class _Pending:
    seq: int = -1
    event: threading.Event = field(default_factory=threading.Event)
    result: AckResult | int | None = None
    """The device's answer: an ``AckResult``, or the raw code of one this console does not know."""
    t_sent: float = 0.0
    t_acked: float = 0.0


class SerialRobot(Robot):
    """``Robot`` over pyserial. No I/O in ``__init__``; ``connect()`` opens, handshakes, awaits telemetry."""

    def __init__(self, config: SerialRobotConfig) -> None:
        self.config = config
        self.name = f"robot on {config.port}"
        self._kin = Kinematics(config.geometry, config.fk)
        self._ser: serial.Serial | None = None
        self._write_lock = threading.Lock()
        self._state_lock = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._connected = False
        self._seq = 0
        self._pending: dict[int, _Pending] = {}
        self._pending_lock = threading.Lock()
        self._decoder = protocol.StreamDecoder()
        self._rx_seq = protocol.SequenceTracker()
        self.stats = LinkStats(decoder=self._decoder.stats)
        self._state: RobotState | None = None
        self._returned_seq = -1
        self._state_count = 0
        self._last_telemetry_t = 0.0
        self._lost = False
        self._no_pose: str | None = None
        """Why the last telemetry had no platform pose (None: it had one)."""
        self._port_ok = False
        self._hello: protocol.HelloReply | None = None
        self._hello_event = threading.Event()
        self.device_clock_us = 0
        """The device clock (µs) of its last heartbeat."""
        self._hello_error: str | None = None
        self._unknown_results: set[int] = set()
        self._unknown_types: set[int] = set()
        self._host_estop = False
        self._estop_sent_t = 0.0
        self._rehello_t = 0.0
        self._reader_pass_t = 0.0
        """When the link thread last finished a pass (read, dispatch, watchdog): for the watchdog's log line."""
        self._last_pose = self._kin.home_base_from_platform.copy()
        self._arrivals: deque[float] = deque(maxlen=512)
        self._state_listeners = Listeners(f"{self.name} state")
        self._event_listeners = Listeners(f"{self.name} event")

    # ------------------------------------------------------------------------------------------ Robot API
    @property
    def kinematics(self) -> Kinematics:
        return self._kin

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def lost(self) -> bool:
        return self._lost

    @property
    def firmware(self) -> str:
        """Firmware identity from the handshake ('' before connecting)."""
        return self._hello.firmware if self._hello else ""

    def _connect(self) -> None:
        self._open_port()
        self._stop.clear()
        self._lost = False
        self._no_pose = None
        self._state = None
        self._returned_seq = -1
        self._thread = threading.Thread(target=self._run, name=f"{self.name} link", daemon=True)
        self._thread.start()
        try:
            self._handshake()
            self._wait_first_telemetry()
        except BaseException:
            self._teardown()
            raise
        self._connected = True
        self._emit(EventKind.CONNECTED, f"{self.name}: connected to firmware {self.firmware!r}")

    def _disconnect(self) -> None:
        self._connected = False
        self._teardown()
        self._emit(EventKind.DISCONNECTED, f"{self.name}: disconnected")

    def _teardown(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        self._close_port()

    def state(self) -> RobotState:
        self._require_link()
        with self._state_lock:
            s = self._state
        if s is None:  # pragma: no cover - connect() waits for the first sample
            raise RobotLostError(f"{self.name}: no telemetry yet")
        return s

    def wait_state(self, timeout_s: float = 0.5) -> RobotState:
        deadline = time.monotonic() + timeout_s
        with self._state_lock:
            while True:
                self._require_link()
                s = self._state
                if s is not None and self._state_count > self._returned_seq:
                    self._returned_seq = self._state_count
                    return s
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotLostError(f"{self.name}: no telemetry within {timeout_s:.3f} s")
                self._state_lock.wait(min(left, self.config.watchdog_s))

    def command(self, base_from_probe: Array) -> SentCommand:
        """IK for the probe pose, then a SETPOINT. Raises ``UnreachablePoseError`` (nothing sent),
        ``RobotLostError`` or ``EStopError`` (refused)."""
        T = frames.as_transform(base_from_probe, name="base_from_probe")
        angles = self._kin.inverse_probe(T)
        seq = self._send_setpoint(angles)
        return SentCommand(
            t_s=time.monotonic(),
            requested_base_from_probe=T.copy(),
            base_from_probe=T.copy(),
            motor_angles_rad=np.asarray(protocol.f32(angles)),
            seq=seq,
        )

    def command_motor_angles(self, motor_angles_rad: Array, *, wait_ack: bool = False) -> int:
        """Send raw motor-angle setpoints (rad); returns the packet's sequence number."""
        angles = np.asarray(motor_angles_rad, dtype=np.float64)
        if angles.shape != (6,):
            raise ValueError(f"need 6 motor angles, got shape {angles.shape}")
        return self._send_setpoint(angles, wait_ack=wait_ack)

    def estop(self, reason: str = "", *, code: EStopReason = EStopReason.OPERATOR) -> None:
        """Latch the e-stop on the host at once and tell the device (best effort even when lost)."""
        self._host_estop = True
        self._estop_sent_t = time.monotonic()
        log.warning("%s: e-stop%s", self.name, f" ({reason})" if reason else "")
        try:
            self._send(protocol.EStop(reason=code))
        except DeviceError as exc:
            log.error("%s: could not send ESTOP to the device: %s", self.name, exc)
        self._emit(EventKind.ESTOP, f"{self.name}: e-stop{': ' + reason if reason else ''}")

    def reset_estop(self) -> None:
        self._require_link()
        was = self._host_estop
        self._host_estop = False  # else the telemetry showing the release would make us latch it again
        try:
            pending = self._send_with_ack(protocol.EStopReset())
        except BaseException:
            self._host_estop = was
            raise
        if pending.result != AckResult.OK:
            self._host_estop = was
            raise EStopError(
                f"{self.name}: the device refused to reset its e-stop ({_result_text(pending.result)})"
            )
        # Wait for telemetry that shows the device released it, so the next command is not refused.
        deadline = time.monotonic() + 5 * self.config.watchdog_s
        while time.monotonic() < deadline:
            if not self.wait_state(self.config.watchdog_s).estopped:
                break
        else:
            raise EStopError(f"{self.name}: the device still reports its e-stop latched after the reset")
        self._emit(EventKind.ESTOP_CLEARED, f"{self.name}: e-stop reset")

    def ping(self, timeout_s: float | None = None) -> float:
        """Round trip (s) of a PING to its ACK over the link."""
        self._require_link()
        p = self._send_with_ack(protocol.Ping(token=self._seq), timeout_s=timeout_s)
        if p.result != AckResult.OK:
            raise DeviceError(f"{self.name}: the device answered PING with {_result_text(p.result)}")
        return p.t_acked - p.t_sent

    def telemetry_hz(self) -> float:
        """Telemetry rate over the last ~0.5 s of arrivals (0 when none)."""
        now = time.monotonic()
        with self._state_lock:
            times = [t for t in self._arrivals if now - t <= 0.5]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def add_state_listener(self, listener: StateListener) -> Callable[[], None]:
        return self._state_listeners.add(listener)

    def add_event_listener(self, listener: EventListener) -> Callable[[], None]:
        return self._event_listeners.add(listener)

    # ------------------------------------------------------------------------------------------ port
    def _open_port(self) -> None:
        port = self.config.port
        try:
            ser = serial.Serial()
            ser.port = port
            ser.baudrate = self.config.baudrate
            ser.timeout = 0.005
            ser.write_timeout = self.config.write_timeout_s
            ser.exclusive = True
            ser.open()
        except serial.SerialException as exc:
            raise _port_error(port, exc) from exc
        except OSError as exc:  # pragma: no cover - pyserial wraps these, but be safe
            raise _port_error(port, exc) from exc
        self._ser = ser
        self._port_ok = True
        self._decoder = protocol.StreamDecoder()
        self.stats.decoder = self._decoder.stats
        try:
            ser.reset_input_buffer()
            ser.write(b"\x00")  # flush whatever half frame the device's decoder holds
        except (serial.SerialException, OSError) as exc:
            self._close_port()
            raise DeviceError(f"{self.name}: the port opened but does not accept data: {exc}") from exc

    def _close_port(self) -> None:
        self._port_ok = False
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                ser.close()

    def _handshake(self) -> None:
        self._hello_event.clear()
        self._hello_error = None
        # HELLO is idempotent: said again every 0.2 s (H1), so one lost on a noisy line costs 0.2 s, not the
        # whole handshake.
        deadline = time.monotonic() + self.config.handshake_timeout_s
        answered = False
        while not answered and (left := deadline - time.monotonic()) > 0:
            self._send(protocol.Hello())
            answered = self._hello_event.wait(min(0.2, left))
        if not answered:
            raise ProtocolError(
                f"{self.name}: no answer to the protocol handshake within "
                f"{self.config.handshake_timeout_s:g} s. "
                "Is the robot powered and running firmware that speaks protocol "
                f"v{protocol.PROTOCOL_MAJOR} (docs/protocol.md)? Check the port and the baud rate "
                f"({self.config.baudrate})."
            )
        if self._hello_error:
            raise ProtocolError(self._hello_error)

    def _wait_first_telemetry(self) -> None:
        deadline = time.monotonic() + self.config.handshake_timeout_s
        with self._state_lock:
            while self._state is None:
                left = deadline - time.monotonic()
                if left <= 0 and self._no_pose is not None:
                    raise NoPoseError(self._no_pose_message())
                if left <= 0:
                    raise RobotLostError(
                        f"{self.name}: handshake done but no telemetry within "
                        f"{self.config.handshake_timeout_s:g} s; check the firmware's telemetry settings"
                    )
                self._state_lock.wait(left)

    # ------------------------------------------------------------------------------------------ sending
    def _require_link(self) -> None:
        if not self._connected and self._thread is None:
            raise DeviceError(f"{self.name} is not connected; call connect() first")
        if self._lost and self._no_pose is not None:
            raise NoPoseError(self._no_pose_message() + " Commands are refused until telemetry has a pose.")
        if self._lost:
            age_ms = (time.monotonic() - self._last_telemetry_t) * 1e3
            raise RobotLostError(
                f"{self.name} is lost: no telemetry for {age_ms:.0f} ms (limit "
                f"{self.config.watchdog_s * 1e3:.0f} ms). Commands are refused until it recovers: check the "
                "cable, the power and that nothing else uses the port."
            )

    def _send(self, msg: protocol.Message, *, pending: _Pending | None = None) -> int:
        with self._write_lock:
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
            data = protocol.encode_packet(msg, seq)
            ser = self._ser
            if ser is None or not self._port_ok:
                raise RobotLostError(f"{self.name}: the port is not open (unplugged?); waiting to reconnect")
            if pending is not None:  # registered before writing: the reply may beat write() returning
                pending.seq = seq
                pending.t_sent = time.monotonic()
                with self._pending_lock:
                    self._pending[seq] = pending
            try:
                self._write_all(ser, data)
            except serial.SerialTimeoutException as exc:
                # The port is there but the device does not take bytes: a stalled device, not a lost port.
                self.stats.write_errors += 1
                raise RobotLostError(
                    f"{self.name}: the device did not accept data for {self.config.write_timeout_s * 1e3:.0f} ms;"
                    " is it stalled or is flow control wrongly set?"
                ) from exc
            except (serial.SerialException, OSError) as exc:
                self.stats.write_errors += 1
                self._port_ok = False  # the link thread closes and reopens it
                raise RobotLostError(
                    f"{self.name}: writing to the port failed ({exc}); is it unplugged?"
                ) from exc
        return seq

    def _write_all(self, ser: serial.Serial, data: bytes) -> None:
        """Write every byte, waiting (``write_timeout_s`` in all) only while the port takes none.

        Not ``ser.write``: pyserial checks its write timeout against the wall clock after each write, so a
        thread kept off the CPU (or the interpreter lock) for 200 ms after writing *every* byte raised a write
        timeout ("the device did not accept data") on a loaded host, with nothing wrong with the link. Here
        only time spent waiting for a full port to take bytes counts (H9)."""
        fd = getattr(ser, "fd", None)
        if not isinstance(fd, int):  # not a POSIX port: pyserial's own write
            ser.write(data)
            return
        view = memoryview(data)
        waited = 0.0
        while view:
            try:
                n = os.write(fd, view)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                raise serial.SerialException(f"write failed: {exc}") from exc
            view = view[n:]
            if not view:
                return
            left = self.config.write_timeout_s - waited
            if left <= 0:
                raise serial.SerialTimeoutException("Write timeout")
            t0 = time.monotonic()
            try:
                select.select([], [fd], [], left)
            except (OSError, ValueError) as exc:
                raise serial.SerialException(f"write failed (select): {exc}") from exc
            waited += time.monotonic() - t0

    def _send_with_ack(self, msg: protocol.Message, *, timeout_s: float | None = None) -> _Pending:
        pending = _Pending()
        try:
            self._send(msg, pending=pending)
            t = self.config.ack_timeout_s if timeout_s is None else timeout_s
            if not pending.event.wait(t):
                raise DeviceError(
                    f"{self.name}: no acknowledgement of {type(msg).__name__} within {t * 1e3:.0f} ms"
                )
        finally:
            with self._pending_lock:
                self._pending.pop(pending.seq, None)
        return pending

    def _send_setpoint(self, angles: Array, *, wait_ack: bool = False) -> int:
        self._require_link()
        if self._host_estop or (self._state is not None and self._state.estopped):
            raise EStopError(
                f"{self.name}: e-stop is active; setpoints are refused. Make the situation safe, then call "
                "reset_estop()."
            )
        msg = protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in angles))
        if not wait_ack:
            return self._send(msg)
        p = self._send_with_ack(msg)
        if p.result == AckResult.REFUSED_ESTOP:
            raise EStopError(f"{self.name}: the device refused the setpoint: its e-stop is latched")
        if p.result == AckResult.BAD_REQUEST:
            raise DeviceError(
                f"{self.name}: the device rejected the setpoint (not finite, or no platform pose has those "
                "angles: docs/protocol.md, joint limits)"
            )
        if p.result == AckResult.BAD_VERSION:
            raise ProtocolError(f"{self.name}: the device refused the setpoint: no protocol version agreed")
        if p.result not in (AckResult.OK, AckResult.CLIPPED):
            raise DeviceError(f"{self.name}: the device did not take the setpoint ({_result_text(p.result)})")
        return p.seq

    # ------------------------------------------------------------------------------------------ link thread
    def _run(self) -> None:
        if self.config.reader_priority:
            raise_thread_priority("the serial link reader", fifo_priority=15)
        next_hb = 0.0
        next_reopen = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if not self._port_ok:
                if self._ser is not None:  # a write failed on another thread: close it here, where it is read
                    self._close_port()
                    self._emit(EventKind.RECONNECTING, f"{self.name}: port write failed; reconnecting")
                if not self.config.reconnect:
                    self._watchdog(now)
                    time.sleep(0.01)
                    continue
                if now >= next_reopen:
                    next_reopen = now + self.config.reconnect_period_s
                    self._try_reopen()
                self._watchdog(now)
                time.sleep(0.005)
                continue
            if now >= next_hb:
                next_hb = now + self.config.heartbeat_period_s
                with contextlib.suppress(DeviceError):  # the read below notices a dead port
                    self._send(protocol.Heartbeat(time_us=int(now * 1e6)))
            ser = self._ser
            try:
                assert ser is not None
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if self._stop.is_set():
                    break
                log.warning("%s: port error (%s); will try to reconnect", self.name, exc)
                self._close_port()
                self._emit(EventKind.RECONNECTING, f"{self.name}: port went away ({exc}); reconnecting")
                continue
            if data:
                for packet in self._decoder.iter_feed(data):
                    self._dispatch(packet)
            self._watchdog(time.monotonic())
            self._reader_pass_t = time.monotonic()

    def _try_reopen(self) -> None:
        if not os.path.exists(self.config.port):
            return
        try:
            self._open_port()
        except DeviceError as exc:
            log.debug("%s: reopen failed: %s", self.name, exc)
            return
        self.stats.reconnects += 1
        log.info("%s: port reopened; handshaking", self.name)
        try:
            self._send(protocol.Hello())
        except DeviceError:
            self._close_port()

    def _watchdog(self, now: float) -> None:
        """H2 and H9: the robot is lost when no telemetry with a pose has come for ``watchdog_s`` *and* none
        is waiting in the port. A reader that was late (the interpreter lock held by an extension, the CPU
        busy) first takes what waits: telemetry among it shows the device kept sending, so the link is alive
        and nothing is declared; bytes that are not telemetry (heartbeats, noise) do not count. A device that
        really went silent is declared lost at once when a late reader runs, and within one read (5 ms) of
        the watchdog when the reader is on time."""
        if self._lost or self._state is None:
            return
        if now - self._last_telemetry_t > self.config.watchdog_s:
            before, last = self._state_count, self._last_telemetry_t
            self._drain()
            if self._state_count != before:  # telemetry with a pose was waiting: the host was late, not the link
                self.stats.late_reads += 1
                self.stats.late_read_max_s = max(self.stats.late_read_max_s, now - last)
                if self.stats.late_reads in (1, 10, 100) or self.stats.late_reads % 1000 == 0:
                    log.info("%s: the link reader was %.0f ms late; the telemetry waiting in the port shows the "
                             "link alive (%d late reads so far)", self.name, (now - last) * 1e3,
                             self.stats.late_reads)
                return
            if self._lost or self._no_pose is not None:  # (the drain found telemetry without a pose: H3 said it)
                return
            log.info("%s: watchdog: last telemetry %.0f ms ago, the reader's previous pass %.0f ms ago, nothing "
                     "waiting in the port", self.name, (now - last) * 1e3, (now - self._reader_pass_t) * 1e3)
            self._lost = True
            self.stats.lost_events += 1
            msg = (
                f"{self.name} lost: no telemetry for {self.config.watchdog_s * 1e3:.0f} ms; commands refused "
                "until it recovers (check cable and power)"
            )
            log.error(msg)
            with self._state_lock:
                self._state_lock.notify_all()
            self._emit(EventKind.LOST, msg)

    def _drain(self, limit_bytes: int = 1 << 16) -> None:
        """Read and dispatch, without waiting, what the port holds now (at most ``limit_bytes``: a device
        streaming faster than it is read cannot hold the watchdog off). The link thread's own."""
        ser = self._ser
        taken = 0
        while taken < limit_bytes:
            try:
                n = int(ser.in_waiting) if ser is not None and self._port_ok else 0
                data = ser.read(min(n, limit_bytes - taken)) if n > 0 and ser is not None else b""
            except (serial.SerialException, OSError, TypeError, AttributeError):
                return  # the next read in the loop notices a dead port
            if not data:
                return
            taken += len(data)
            for packet in self._decoder.iter_feed(data):
                self._dispatch(packet)

    def _dispatch(self, packet: protocol.Packet) -> None:
        msg = packet.message
        gap = self._rx_seq.update(packet.seq)
        if gap < 0:  # the previous packet again (a duplicate on the wire): acted on once
            self.stats.duplicates += 1
            return
        self.stats.packets_missing += gap
        if isinstance(msg, protocol.Telemetry):
            self._on_telemetry(packet.seq, msg)
        elif isinstance(msg, protocol.Ack):
            self.stats.acks += 1
            if not msg.known_result and int(msg.result) not in self._unknown_results:
                self._unknown_results.add(int(msg.result))  # logged once per code; always "not OK"
                log.warning(
                    "%s: the device answered %s with ACK result code %d, which this console (protocol v%d.%d) "
                    "does not know; treated as not OK", self.name, _type_name(msg.acked_type),
                    int(msg.result), protocol.PROTOCOL_MAJOR, protocol.PROTOCOL_MINOR,
                )
            if msg.acked_type == MsgType.HELLO and msg.result == AckResult.BAD_VERSION:
                self._hello_error = (
                    f"{self.name}: the firmware does not speak protocol v{protocol.PROTOCOL_MAJOR}; "
                    "update the firmware or the console so that their protocol versions match"
                )
                self._hello_event.set()
            with self._pending_lock:
                p = self._pending.get(msg.acked_seq)
            if p is not None:
                p.result = msg.result
                p.t_acked = time.monotonic()
                p.event.set()
            if msg.result == AckResult.CLIPPED:
                log.warning(
                    "%s: the device clipped setpoint %d to its motor limits", self.name, msg.acked_seq
                )
        elif isinstance(msg, protocol.HelloReply):
            if msg.major != protocol.PROTOCOL_MAJOR:
                if self._connected:  # a different firmware answered after a reconnect
                    log.error("%s: after reconnecting, firmware %r speaks protocol v%d; not v%d", self.name,
                              msg.firmware, msg.major, protocol.PROTOCOL_MAJOR)
                self._hello_error = (
                    f"{self.name}: firmware {msg.firmware!r} speaks protocol v{msg.major}.{msg.minor}, this "
                    f"console v{protocol.PROTOCOL_MAJOR}.{protocol.PROTOCOL_MINOR}; update one of them"
                )
            elif msg.minor != protocol.PROTOCOL_MINOR:
                log.info(
                    "%s: firmware protocol minor version %d (console %d)",
                    self.name,
                    msg.minor,
                    protocol.PROTOCOL_MINOR,
                )
            self._hello = msg
            self._hello_event.set()
        elif isinstance(msg, protocol.Heartbeat):
            self.stats.heartbeats += 1  # telemetry is the liveness signal; this one shows the device's clock
            self.device_clock_us = msg.time_us
        elif isinstance(msg, protocol.UnknownMessage):
            if msg.type_code not in self._unknown_types:  # a newer minor version's addition: ignored
                self._unknown_types.add(msg.type_code)
                log.info("%s: ignoring packets of unknown type 0x%02x from the device", self.name, msg.type_code)
        else:
            log.debug("%s: ignoring %s from the device", self.name, type(msg).__name__)

    def _on_telemetry(self, seq: int, msg: protocol.Telemetry) -> None:
        now = time.monotonic()
        self.stats.telemetry += 1
        angles = np.asarray(msg.motor_angles_rad, dtype=np.float64)
        quat = np.asarray(msg.imu_quat_xyzw, dtype=np.float64)
        imu: np.ndarray | None = quat
        if not (np.all(np.isfinite(quat)) and 0.5 < float(np.linalg.norm(quat)) < 1.5) or (
            msg.status & StatusFlags.IMU_FAULT
        ):
            imu = None
        try:
            fk = self._kin.forward(angles, imu_quat_xyzw=imu, seed_base_from_platform=self._last_pose)
        except ForwardKinematicsError as exc:
            self._on_no_pose(exc)
            return
        self._last_pose = fk.base_from_platform
        state = RobotState(
            t_s=now,
            device_t_s=msg.device_time_us * 1e-6,
            seq=seq,
            motor_angles_rad=angles,
            imu_quat_xyzw=quat,
            force_n=float(msg.force_n),
            status=StatusFlags(msg.status),
            base_from_platform=fk.base_from_platform,
            base_from_probe=fk.base_from_probe,
            fk_condition=fk.condition,
            acked_setpoint_seq=msg.last_setpoint_seq,
        )
        if (msg.status & StatusFlags.HELLO_NEEDED and self._hello is not None and not self._hello_error
                and now - self._rehello_t > 0.1):
            # The device ended the session (it lost us for 0.5 s, or restarted) and refuses motion until a
            # HELLO: say it again (H8). Telemetry after its HELLO_REPLY has the bit clear.
            self._rehello_t = now
            log.warning("%s: the device asks for a new handshake (HELLO_NEEDED); sending HELLO", self.name)
            with contextlib.suppress(DeviceError):
                self._send(protocol.Hello())
        if self._host_estop and not msg.status & StatusFlags.ESTOP and now - self._estop_sent_t > 0.1:
            # The host latched an e-stop the device does not show (sent while the link was down, or lost):
            # assert it again until the device reports it.
            self._estop_sent_t = now
            with contextlib.suppress(DeviceError):
                self._send(protocol.EStop(reason=EStopReason.OPERATOR))
        prev = self._state
        if (prev is not None and not self._lost
                and state.device_t_s - prev.device_t_s > self.config.watchdog_s):
            self.stats.device_gaps += 1  # the device's own clock: it (or the line) was silent that long
            say = log.info if self.stats.device_gaps in (1, 10, 100) else log.debug  # (counted: not an alarm)
            say("%s: the device's telemetry had a %.0f ms gap (device clock) that the host did not see as it "
                "happened (its reader was late); the link is up again", self.name,
                (state.device_t_s - prev.device_t_s) * 1e3)
        recovered = False
        with self._state_lock:
            self._state = state
            self._state_count += 1
            self._last_telemetry_t = now
            self._arrivals.append(now)
            if self._lost:
                self._lost = False
                recovered = True
            self._no_pose = None
            self._state_lock.notify_all()
        if recovered:
            log.warning("%s: telemetry back; the link has recovered", self.name)
            self._emit(EventKind.RECOVERED, f"{self.name}: telemetry back; link recovered")
        self._state_listeners.notify(state)  # (a listener's bug is logged, never stops telemetry)

    def _on_no_pose(self, exc: ForwardKinematicsError) -> None:
        """Telemetry whose motor angles no platform pose has: the probe's place is unknown. The robot is
        faulted at once (as lost: commands refused, listeners told) until telemetry with a pose arrives."""
        self.stats.fk_failures += 1
        first = self._no_pose is None
        self._no_pose = str(exc)
        if self.stats.fk_failures in (1, 10, 100) or self.stats.fk_failures % 1000 == 0:
            log.error("%s: telemetry without a pose (%d so far): %s", self.name, self.stats.fk_failures, exc)
        if first and self._state is not None and not self._lost:
            with self._state_lock:
                self._lost = True
                self.stats.lost_events += 1
                self._state_lock.notify_all()
            msg = self._no_pose_message()
            log.error(msg)
            self._emit(EventKind.LOST, msg)

    def _no_pose_message(self) -> str:
        return (
            f"{self.name}: telemetry arrives ({self.stats.telemetry} packets) but its motor angles have no "
            "platform pose: check calibration (motor order, zero and sign: docs/protocol.md) and the encoders "
            f"[{self._no_pose}]."
        )

    def _emit(self, kind: EventKind, message: str) -> None:
        self._event_listeners.notify(RobotEvent(kind=kind, message=message))


def _result_text(result: AckResult | int | None) -> str:
    return "no answer" if result is None else protocol.result_name(result)


def _type_name(code: int) -> str:
    try:
        return MsgType(code).name
    except ValueError:
        return f"type 0x{code:02x}"


def _port_error(port: str, exc: BaseException) -> DeviceError:
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO) or not os.path.exists(port):
        return DeviceNotFoundError(
            f"serial port {port} not found: is the robot plugged in and powered? List the ports with "
            "`python -m serial.tools.list_ports`, and prefer a stable /dev/serial/by-id/ path."
        )
    if code in (errno.EACCES, errno.EPERM):
        return DevicePermissionError(
            f"permission denied opening {port}: add your user to the dialout group "
            "(`sudo usermod -aG dialout $USER`, then log out and in again), or check the device's udev rule."
        )
    if code in (errno.EBUSY, errno.EAGAIN) or "lock" in text.lower():
        return DeviceError(
            f"serial port {port} is busy: another program (a second console, a serial monitor, ModemManager) "
            "has it open; close that program and retry."
        )
    return DeviceError(f"could not open serial port {port}: {text}")
