"""The conformance check of a device against ``docs/protocol.md``: one verdict per numbered clause.

``DeviceCheck(port).run()`` opens the port raw, speaks the protocol with its own minimal host (``RawLink``:
nothing of ``device.serial``), walks the device through every state of section 6 and returns a ``Verdict``
per clause C1..C21, PASS or FAIL with what was seen. ``carotid device-check --port PATH`` prints them. It moves
the motors by up to 1.3 rad (to the motor range's end): run it on a mechanism that touches nothing.

The check knows the mechanism (``device.kinematics``), so it picks setpoints it knows are inside or outside
the joint limits. Every limit it applies is the clause's, except that host-side latencies (answers within
50 ms) are multiplied by ``CheckLimits.latency_slack`` for a loaded host.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import itertools
import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np
import serial

from device import protocol
from device.base import ForwardKinematicsError, StatusFlags, UnreachablePoseError
from device.kinematics import Geometry, Kinematics
from device.protocol import AckResult, MsgType

CLAUSES: dict[str, str] = {
    "C1": "framing and CRC",
    "C2": "sequence numbers",
    "C3": "BAD_VERSION holds the motors",
    "C4": "HELLO required (HELLO_NEEDED)",
    "C5": "HELLO_REPLY",
    "C6": "telemetry rate and content",
    "C7": "setpoint accepted and reached",
    "C8": "clipping to the motor range, MOTOR_LIMIT",
    "C9": "non-finite setpoint refused",
    "C10": "joint limits",
    "C11": "velocity limit, straight line",
    "C12": "NO_SETPOINT and last_setpoint_seq",
    "C13": "HOST_LOST watchdog",
    "C14": "ESTOP",
    "C15": "ESTOP_RESET",
    "C16": "PING",
    "C17": "device heartbeat",
    "C18": "malformed frames dropped",
    "C19": "device-to-host types ignored",
    "C20": "duplicates acted on once",
    "C21": "forward compatibility",
}
"""The device clauses of docs/protocol.md section 11 (short titles; the document has the full text)."""

RESERVED_BITS = 0xF800
V1_1_CLAUSES = ("C4", "C12")
"""Clauses that only protocol 1.1 asks for (the status bits HELLO_NEEDED and NO_SETPOINT); C13's end of the
session (HELLO_NEEDED) is checked only of a 1.1 device too."""
D2H_TYPES = (MsgType.HELLO_REPLY, MsgType.TELEMETRY, MsgType.HEARTBEAT, MsgType.ACK)


@dataclass(frozen=True, kw_only=True)
class CheckLimits:
    """The clauses' numbers (docs/protocol.md sections 7 and 11)."""

    answer_s: float = 0.05
    min_telemetry_hz: float = 200.0
    rate_tolerance: float = 0.05
    max_gap_s: float = 0.05
    clock_tolerance: float = 0.02
    heartbeat_s: float = 0.1
    host_timeout_s: float = 0.5
    host_timeout_max_s: float = 0.6
    max_speed_rad_s: float = 8.0
    reach_s: float = 1.0
    reach_rad: float = 0.002
    latency_slack: float = 1.0
    """Multiplies every host-side latency limit (answers, HOST_LOST's upper bound): for a loaded host."""

    def __post_init__(self) -> None:
        if not self.latency_slack >= 1.0:
            raise ValueError(f"CheckLimits.latency_slack must be >= 1, got {self.latency_slack}")


@dataclass
class Verdict:
    clause: str
    passed: bool | None = None
    """True PASS, False FAIL, None not checked."""
    seen: str = ""

    @property
    def word(self) -> str:
        return {True: "PASS", False: "FAIL", None: "SKIP"}[self.passed]

    def line(self) -> str:
        return f"{self.clause:<4} {self.word}  {CLAUSES[self.clause]}: {self.seen}"


@dataclass(frozen=True)
class Received:
    t: float
    """Host monotonic time of arrival."""
    packet: protocol.Packet
    n: int = 0
    """Position in the stream (packets read in one go share their arrival time, not their order)."""


class PortOpenError(OSError):
    """The port could not be opened: nothing was checked (the message names the port and what to do)."""


def port_problem(port: str, exc: BaseException) -> str:
    """One line: the port could not be opened, why, and what to do."""
    code = getattr(exc, "errno", None)
    text = str(exc).lower()
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO) or not os.path.exists(port):
        return (f"cannot open {port}: no such port. Is the board plugged in and powered? List the ports with "
                "`python -m serial.tools.list_ports`, or start the simulated device with `carotid sim-device` "
                "and give the path it prints")
    if code in (errno.EACCES, errno.EPERM) or "permission" in text:
        return (f"cannot open {port}: permission denied. Add your user to the dialout group "
                "(`sudo usermod -aG dialout $USER`, then log in again) or check the device's udev rule")
    if code in (errno.EBUSY, errno.EAGAIN) or "busy" in text or "lock" in text:
        return (f"cannot open {port}: it is busy. Close the program that has it open (a console, a serial "
                "monitor, ModemManager) and retry")
    if code == errno.ENOTTY or "inappropriate ioctl" in text:
        return f"cannot open {port}: it is not a serial port (a tty). Give the board's port, e.g. /dev/ttyACM0"
    return f"cannot open {port}: {exc}. Check that it is a serial port (a tty) and that the device is powered"


class RawLink:
    """A minimal host on a serial port: raw mode, a reader thread that records every packet with its arrival
    time, optional heartbeats every 20 ms. Nothing of ``device.serial``."""

    def __init__(self, port: str, *, baudrate: int = 921_600) -> None:
        try:
            self._ser = serial.Serial(port=port, baudrate=baudrate, timeout=0.005, write_timeout=0.5)
        except (serial.SerialException, OSError) as exc:
            raise PortOpenError(port_problem(port, exc)) from exc
        with contextlib.suppress(serial.SerialException, OSError):
            self._ser.reset_input_buffer()
        self._synced = False
        """Bytes before the first delimiter after opening are the tail of a packet sent before: skipped."""
        self.decoder = protocol.StreamDecoder()
        self.records: list[Received] = []
        self.seq = 0
        self.last_sent_t = 0.0
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._keepalive = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="device-check reader", daemon=True)
        self._beater = threading.Thread(target=self._beat_loop, name="device-check heartbeat", daemon=True)
        self._reader.start()
        self._beater.start()

    def close(self) -> None:
        self._stop.set()
        self._reader.join(1.0)
        self._beater.join(1.0)
        with contextlib.suppress(serial.SerialException, OSError):
            self._ser.close()

    # ------------------------------------------------------------------------------------------ sending
    def write(self, data: bytes) -> None:
        with self._write_lock:
            self._ser.write(data)
            self.last_sent_t = time.monotonic()

    def send(self, msg: protocol.Message) -> int:
        with self._write_lock:
            seq = self.seq
            self.seq = (self.seq + 1) & 0xFFFF
            self._ser.write(protocol.encode_packet(msg, seq))
            self.last_sent_t = time.monotonic()
        return seq

    def packet_bytes(self, type_code: int, payload: bytes, *, seq: int | None = None) -> tuple[int, bytes]:
        """A framed packet of any type and payload (for malformed or future packets); takes a seq."""
        with self._write_lock:
            if seq is None:
                seq = self.seq
                self.seq = (self.seq + 1) & 0xFFFF
        return seq, protocol.encode_raw(type_code, seq, payload)

    def keepalive(self, on: bool) -> None:
        """Send a HEARTBEAT every 20 ms (on) or nothing unasked (off)."""
        if on:
            self._keepalive.set()
        else:
            self._keepalive.clear()

    def _beat_loop(self) -> None:
        while not self._stop.is_set():
            if self._keepalive.wait(0.05) and not self._stop.is_set():
                with contextlib.suppress(serial.SerialException, OSError):
                    self.send(protocol.Heartbeat(time_us=int(time.monotonic() * 1e6)))
                time.sleep(0.02)

    # ------------------------------------------------------------------------------------------ receiving
    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._ser.read(max(1, self._ser.in_waiting))
            except (serial.SerialException, OSError, TypeError):
                time.sleep(0.01)
                continue
            if data and not self._synced:
                cut = data.find(b"\x00")
                data = b"" if cut < 0 else data[cut:]
                self._synced = cut >= 0
            if data:
                now = time.monotonic()
                got = self.decoder.feed(data)
                with self._lock:
                    n = len(self.records)
                    self.records.extend(Received(now, p, n + i) for i, p in enumerate(got))

    def since(self, t: float) -> list[Received]:
        with self._lock:
            return [r for r in self.records if r.t >= t]

    def wait_for(self, match: Callable[[Received], bool], *, after: float | Received,
                 timeout_s: float) -> Received | None:
        """The first packet that arrived at or after the time ``after`` (or later in the stream than the packet
        ``after``) and matches, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        i = after.n + 1 if isinstance(after, Received) else 0
        t_after = -math.inf if isinstance(after, Received) else after
        while True:
            with self._lock:
                new = self.records[i:]
                i = len(self.records)
            for r in new:
                if r.t >= t_after and match(r):
                    return r
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.002)

    def ack(self, seq: int, *, after: float, timeout_s: float) -> Received | None:
        return self.wait_for(lambda r: isinstance(r.packet.message, protocol.Ack)
                             and r.packet.message.acked_seq == seq, after=after, timeout_s=timeout_s)

    def telemetry_rec(self, *, after: float | Received, timeout_s: float = 0.5,
                      match: Callable[[protocol.Telemetry], bool] | None = None) -> Received | None:
        return self.wait_for(lambda r: isinstance(r.packet.message, protocol.Telemetry)
                             and (match is None or match(r.packet.message)), after=after, timeout_s=timeout_s)

    def telemetry(self, *, after: float | Received, timeout_s: float = 0.5,
                  match: Callable[[protocol.Telemetry], bool] | None = None) -> protocol.Telemetry | None:
        r = self.telemetry_rec(after=after, timeout_s=timeout_s, match=match)
        return None if r is None else r.packet.message  # type: ignore[return-value]


def _ack_result(r: Received | None) -> str:
    if r is None:
        return "no ACK"
    m = r.packet.message
    assert isinstance(m, protocol.Ack)
    return protocol.result_name(m.result)


def _flags(status: int) -> str:
    names = [f.name for f in StatusFlags if f.value and status & f.value and f.name]
    return "|".join(names) if names else "none"


class DeviceCheck:
    """Run the conformance clauses against the device on ``port``. ``only``: a subset of clause names (the
    steps they need run; the rest are skipped)."""

    def __init__(self, port: str, *, baudrate: int = 921_600, geometry: Geometry | None = None,
                 limits: CheckLimits | None = None, only: Iterable[str] | None = None,
                 progress: Callable[[str], None] | None = None) -> None:
        self.port = port
        self.baudrate = baudrate
        self.limits = limits or CheckLimits()
        g = geometry or Geometry()
        self.geometry = g
        # The check's model of the joint limits, a hair wider than the device's (setpoints it calls valid
        # are comfortably inside; the invalid ones are far outside).
        self._kin = Kinematics(replace(g, motor_min_rad=g.motor_min_rad - 1e-6, motor_max_rad=g.motor_max_rad + 1e-6))
        self.only = None if only is None else set(only)
        unknown = [c for c in (self.only or ()) if c not in CLAUSES]
        if unknown:
            raise ValueError(f"unknown clause {', '.join(unknown)}; clauses are C1..C{len(CLAUSES)}")
        self.verdicts = {c: Verdict(c) for c in CLAUSES}
        self._progress = progress or (lambda s: None)
        self.link: RawLink | None = None
        self.hello: protocol.HelloReply | None = None
        self._home: np.ndarray | None = None

    # ------------------------------------------------------------------------------------------ verdicts
    def ok(self, clause: str, seen: str) -> None:
        v = self.verdicts[clause]
        if v.passed is None:
            v.passed, v.seen = True, seen
        elif v.passed:
            v.seen = f"{v.seen}; {seen}" if seen else v.seen

    def fail(self, clause: str, seen: str) -> None:
        v = self.verdicts[clause]
        if v.passed is not False:
            v.passed, v.seen = False, seen

    def check(self, clause: str, cond: bool, ok: str, bad: str) -> bool:
        (self.ok if cond else self.fail)(clause, ok if cond else bad)
        return cond

    def wanted(self, *clauses: str) -> bool:
        return self.only is None or bool(self.only & set(clauses))

    # ------------------------------------------------------------------------------------------ helpers
    @property
    def _l(self) -> RawLink:
        assert self.link is not None
        return self.link

    def _answer_s(self) -> float:
        return self.limits.answer_s * self.limits.latency_slack

    def _angles(self) -> np.ndarray | None:
        tel = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
        return None if tel is None else np.asarray(tel.motor_angles_rad, dtype=np.float64)

    def _request(self, msg: protocol.Message, timeout_s: float = 0.5) -> tuple[int, Received | None, float]:
        t0 = time.monotonic()
        seq = self._l.send(msg)
        r = self._l.ack(seq, after=t0, timeout_s=timeout_s)
        return seq, r, (r.t - t0) if r is not None else math.inf

    def _setpoint(self, angles: np.ndarray | Iterable[float]) -> tuple[int, Received | None, float]:
        return self._request(protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in angles)))

    def _still(self, ref: np.ndarray, duration_s: float = 0.2) -> float:
        """Largest motor excursion (rad) from ``ref`` over ``duration_s`` of telemetry."""
        t0 = time.monotonic()
        time.sleep(duration_s)
        worst = 0.0
        for r in self._l.since(t0):
            m = r.packet.message
            if isinstance(m, protocol.Telemetry):
                worst = max(worst, float(np.max(np.abs(np.asarray(m.motor_angles_rad) - ref))))
        return worst

    def _reach(self, target: np.ndarray) -> tuple[bool, float]:
        """Wait until telemetry shows every motor within reach_rad of ``target``; (reached, seconds)."""
        t0 = time.monotonic()
        tel = self._l.telemetry(after=t0, timeout_s=self.limits.reach_s * self.limits.latency_slack,
                                match=lambda m: float(np.max(np.abs(np.asarray(m.motor_angles_rad) - target)))
                                <= self.limits.reach_rad)
        return tel is not None, time.monotonic() - t0

    def assemblable(self, start: np.ndarray, target: np.ndarray) -> bool:
        """The check's own model: a pose along the straight line from ``start`` to ``target`` (0.05 rad)."""
        n = max(1, min(64, math.ceil(float(np.max(np.abs(target - start))) / 0.05)))
        T = self._kin.forward(start).base_from_platform if self._pose_ok(start) else None
        if T is None:
            return False
        for k in range(1, n + 1):
            th = start + (target - start) * (k / n)
            try:
                fk = self._kin.forward(th, seed_base_from_platform=T)
                back = self._kin.inverse(fk.base_from_platform)
            except (ForwardKinematicsError, UnreachablePoseError):
                return False
            if float(np.max(np.abs(back - th))) > 1e-6:
                return False
            T = fk.base_from_platform
        return True

    def _pose_ok(self, th: np.ndarray) -> bool:
        try:
            fk = self._kin.forward(th)
            self._kin.inverse(fk.base_from_platform)
        except (ForwardKinematicsError, UnreachablePoseError):
            return False
        return True

    # ------------------------------------------------------------------------------------------ run
    def open(self) -> None:
        """Open the port (``run`` does it too). Raises ``PortOpenError`` with one line naming the port and
        what to do: a port that does not open is not a device that fails every clause."""
        if self.link is None:
            self.link = RawLink(self.port, baudrate=self.baudrate)

    def run(self) -> list[Verdict]:
        """Every clause's verdict; where the port does not open, every clause fails with the reason (the
        command calls ``open()`` first and prints that one line instead)."""
        # The clauses time the device: a full garbage collection here (tens of ms once numba and numpy are
        # loaded) would be counted as the device's latency. What exists now is out of the collector's sight.
        gc.freeze()
        try:
            self.open()
        except OSError as exc:
            for v in self.verdicts.values():
                v.passed, v.seen = False, f"not checked: {exc}"
            return self.result()
        steps: list[tuple[tuple[str, ...], Callable[[], None]]] = [
            (("C4", "C13"), self._step_boot),
            (("*",), self._step_hello),
            (("C6", "C17", "C1", "C2"), self._step_stream),
            (("C16",), self._step_ping),
            (("C7", "C12"), self._step_setpoint),
            (("C11",), self._step_velocity),
            (("C8",), self._step_clip),
            (("C9",), self._step_nonfinite),
            (("C10",), self._step_joint_limits),
            (("C14", "C15"), self._step_estop),
            (("C18",), self._step_malformed),
            (("C19",), self._step_device_types),
            (("C20",), self._step_duplicates),
            (("C21",), self._step_forward),
            (("C3",), self._step_bad_version),
            (("C13", "C4"), self._step_host_lost),
        ]
        try:
            self._l.write(b"\x00")
            for clauses, step in steps:
                if clauses == ("*",) or self.wanted(*clauses) or step == self._step_boot:
                    self._progress(step.__name__.removeprefix("_step_").replace("_", " "))
                    try:
                        step()
                    except _AbortError as exc:
                        for c in clauses:
                            if c != "*":
                                self.fail(c, f"not checked: {exc}")
                    except (serial.SerialException, OSError) as exc:
                        for v in self.verdicts.values():
                            if v.passed is None:
                                v.passed, v.seen = False, f"not checked: the port failed ({exc})"
                        break
            self._step_whole_run()
            self._finish()
        finally:
            self._l.close()
        self._older_minor()
        return self.result()

    def _device_minor(self) -> int:
        """The minor version the device said in HELLO_REPLY (this check's own before it has answered)."""
        return self.hello.minor if self.hello is not None else protocol.PROTOCOL_MINOR

    def _older_minor(self) -> None:
        """A v1.0 device is not held to what v1.1 added (docs/protocol.md section 8, *Versions*): its C4 and
        C12, which check the bits HELLO_NEEDED and NO_SETPOINT, are not required of it (SKIP, saying what was
        seen), whatever they found."""
        if self.hello is None or self.hello.minor >= 1 or self.hello.major != protocol.PROTOCOL_MAJOR:
            return
        for clause in V1_1_CLAUSES:
            v = self.verdicts[clause]
            if v.passed is not None:
                v.seen = f"not required of a v1.{self.hello.minor} device (added in v1.1); seen: {v.seen}"
                v.passed = None

    def result(self) -> list[Verdict]:
        out = [self.verdicts[c] for c in CLAUSES if self.only is None or c in self.only]
        for v in out:
            if v.passed is None:
                v.seen = v.seen or "not checked"
        return out

    # ------------------------------------------------------------------------------------------ steps
    def _step_boot(self) -> None:
        """Listen without a word for 0.8 s: whatever the device did before, it must now have lost its host
        (C13) and need a HELLO (C4); then a SETPOINT and an ESTOP_RESET must be refused with BAD_VERSION."""
        link = self._l
        t0 = time.monotonic()
        time.sleep(self.limits.host_timeout_max_s + 0.2 * self.limits.latency_slack)
        tel = [r.packet.message for r in link.since(t0) if isinstance(r.packet.message, protocol.Telemetry)]
        if not tel:
            raise _AbortError("no telemetry while listening (is it the device's port, at the right baud rate?)")
        last = tel[-1]
        quiet = time.monotonic() - t0
        self.check("C13", bool(last.status & StatusFlags.HOST_LOST), f"HOST_LOST after {quiet:.1f} s of silence",
                   f"no HOST_LOST after {quiet:.1f} s without a host packet (status {_flags(last.status)})")
        self.check("C4", bool(last.status & StatusFlags.HELLO_NEEDED), "HELLO_NEEDED with no host",
                   f"HELLO_NEEDED not set before any HELLO (status {_flags(last.status)})")
        start = np.asarray(last.motor_angles_rad, dtype=np.float64)
        self._home = start.copy()
        target = self._small_move(start)
        _, r, _ = self._setpoint(target)
        res = _ack_result(r)
        moved = self._still(start, 0.25)
        self.check("C4", res == "BAD_VERSION" and moved < self.limits.reach_rad,
                   "SETPOINT before HELLO: BAD_VERSION, no motion",
                   f"SETPOINT before HELLO answered {res}, motors moved {moved * 1e3:.1f} mrad")
        _, r, _ = self._request(protocol.EStopReset())
        res = _ack_result(r)
        self.check("C4", res == "BAD_VERSION", "ESTOP_RESET before HELLO: BAD_VERSION",
                   f"ESTOP_RESET before HELLO answered {res}")

    def _small_move(self, start: np.ndarray, delta: float = 0.05) -> np.ndarray:
        for d in (delta, -delta, delta / 2, -delta / 2):
            target = start + d
            if self.assemblable(start, target):
                return target
        return start.copy()

    def _step_hello(self) -> None:
        t0 = time.monotonic()
        self._l.send(protocol.Hello())
        r = self._l.wait_for(lambda r: isinstance(r.packet.message, protocol.HelloReply), after=t0,
                             timeout_s=1.0)
        if r is None:
            self.fail("C5", "no HELLO_REPLY within 1 s")
            raise _AbortError("no HELLO_REPLY")
        self._l.keepalive(True)
        msg = r.packet.message
        assert isinstance(msg, protocol.HelloReply)
        self.hello = msg
        dt = r.t - t0
        printable = bool(msg.firmware) and all(32 <= ord(c) < 127 for c in msg.firmware)
        problems = []
        if msg.major != protocol.PROTOCOL_MAJOR:
            problems.append(f"major {msg.major}")
        if msg.telemetry_hz < self.limits.min_telemetry_hz:
            problems.append(f"telemetry_hz {msg.telemetry_hz} < {self.limits.min_telemetry_hz:g}")
        if not printable:
            problems.append(f"firmware {msg.firmware!r} not printable ASCII")
        if dt > self._answer_s():
            problems.append(f"answered after {dt * 1e3:.0f} ms")
        self.check("C5", not problems,
                   f"v{msg.major}.{msg.minor}, {msg.telemetry_hz} Hz, firmware {msg.firmware!r}, {dt * 1e3:.1f} ms",
                   "HELLO_REPLY " + ", ".join(problems))
        tel = self._l.telemetry(after=r, timeout_s=0.5)
        if tel is None:
            raise _AbortError("no telemetry after HELLO_REPLY")
        self.check("C4", not tel.status & StatusFlags.HELLO_NEEDED, "HELLO_NEEDED clear after HELLO",
                   f"HELLO_NEEDED still set after HELLO_REPLY (status {_flags(tel.status)})")
        self.check("C12", bool(tel.status & StatusFlags.NO_SETPOINT) and tel.last_setpoint_seq == 0,
                   "NO_SETPOINT and last_setpoint_seq 0 after HELLO",
                   f"after HELLO: status {_flags(tel.status)}, last_setpoint_seq {tel.last_setpoint_seq}")

    def _step_stream(self) -> None:
        """2 s of telemetry and heartbeats with the host quiet but for its heartbeats."""
        t0 = time.monotonic()
        time.sleep(2.0)
        recs = self._l.since(t0)
        tel = [(r.t, r.packet.message) for r in recs if isinstance(r.packet.message, protocol.Telemetry)]
        declared = float(self.hello.telemetry_hz) if self.hello else self.limits.min_telemetry_hz
        if len(tel) < 3:
            self.fail("C6", f"{len(tel)} telemetry packets in 2 s")
            return
        dev_t = np.array([m.device_time_us for _, m in tel], dtype=np.float64) * 1e-6
        host_t = np.array([t for t, _ in tel])
        span = dev_t[-1] - dev_t[0]
        rate = (len(tel) - 1) / span if span > 0 else math.inf
        gaps = np.diff(dev_t)
        clock = span / (host_t[-1] - host_t[0]) if host_t[-1] > host_t[0] else math.inf
        problems = []
        if not (rate >= self.limits.min_telemetry_hz and abs(rate - declared) <= self.limits.rate_tolerance * declared):
            problems.append(f"rate {rate:.1f} Hz (declared {declared:g}, at least {self.limits.min_telemetry_hz:g})")
        if np.any(gaps <= 0):
            problems.append("device_time_us not increasing")
        elif gaps.max() > self.limits.max_gap_s:
            problems.append(f"gap of {gaps.max() * 1e3:.0f} ms between packets")
        if abs(clock - 1.0) > self.limits.clock_tolerance:
            problems.append(f"device clock runs {clock:.3f}x the host's")
        for _, m in tel:
            assert isinstance(m, protocol.Telemetry)
            q = np.asarray(m.imu_quat_xyzw)
            if not m.status & StatusFlags.IMU_FAULT and not abs(float(np.linalg.norm(q)) - 1.0) <= 0.01:
                problems.append(f"quaternion norm {float(np.linalg.norm(q)):.3f} without IMU_FAULT")
                break
            if not (math.isfinite(m.force_n) and m.force_n >= 0):
                problems.append(f"force_n {m.force_n}")
                break
            if m.status & RESERVED_BITS:
                problems.append(f"reserved status bits 0x{m.status & RESERVED_BITS:04x} set")
                break
        self.check("C6", not problems,
                   f"{rate:.1f} Hz (declared {declared:g}), largest gap {gaps.max() * 1e3:.1f} ms, device clock "
                   f"{clock:.4f}x host, {len(tel)} packets", "; ".join(problems))
        hb = [r.packet.message for r in recs if isinstance(r.packet.message, protocol.Heartbeat)]
        if len(hb) < 2:
            self.fail("C17", f"{len(hb)} heartbeats in 2 s")
        else:
            hb_gap = float(np.max(np.diff([m.time_us for m in hb]))) * 1e-6
            self.check("C17", hb_gap <= self.limits.heartbeat_s,
                       f"{len(hb)} heartbeats in 2 s, largest interval {hb_gap * 1e3:.0f} ms",
                       f"heartbeat interval up to {hb_gap * 1e3:.0f} ms (limit {self.limits.heartbeat_s * 1e3:.0f})")

    def _step_ping(self) -> None:
        rtts, bad = [], []
        for k in range(20):
            seq, r, dt = self._request(protocol.Ping(token=0xC0FFEE00 + k))
            m = r.packet.message if r is not None else None
            if not isinstance(m, protocol.Ack) or m.result != AckResult.OK or m.acked_type != MsgType.PING:
                bad.append(f"PING seq {seq}: {_ack_result(r) if m is None or isinstance(m, protocol.Ack) else m}"
                           + (f" acked_type 0x{m.acked_type:02x}" if isinstance(m, protocol.Ack) else ""))
            else:
                rtts.append(dt)
        if bad:
            self.fail("C16", "; ".join(bad[:3]))
            return
        med = float(np.median(rtts))
        self.check("C16", med <= self._answer_s(), f"20 ACK OK, round trip median {med * 1e3:.1f} ms, max "
                   f"{max(rtts) * 1e3:.1f} ms", f"round trip median {med * 1e3:.0f} ms")

    def _need_home(self) -> np.ndarray:
        angles = self._angles()
        if angles is None:
            raise _AbortError("no telemetry")
        return angles

    def _step_setpoint(self) -> None:
        start = self._need_home()
        target = self._small_move(start, 0.1)
        seq, r, dt = self._setpoint(target)
        m = r.packet.message if r is not None else None
        if not isinstance(m, protocol.Ack) or m.result != AckResult.OK:
            self.fail("C7", f"valid SETPOINT answered {_ack_result(r)}")
            return
        problems = []
        if m.acked_type != MsgType.SETPOINT:
            problems.append(f"acked_type 0x{m.acked_type:02x}")
        if dt > self._answer_s():
            problems.append(f"ACK after {dt * 1e3:.0f} ms")
        tel = self._l.telemetry(after=r if r else time.monotonic(), timeout_s=0.3)
        if tel is None or tel.last_setpoint_seq != seq:
            problems.append(f"last_setpoint_seq {tel.last_setpoint_seq if tel else None}, sent {seq}")
        reached, t_reach = self._reach(target)
        if not reached:
            problems.append(f"not within {self.limits.reach_rad * 1e3:g} mrad of the setpoint after "
                            f"{self.limits.reach_s:g} s")
        self.check("C7", not problems, f"ACK OK in {dt * 1e3:.1f} ms, reached in {t_reach:.2f} s",
                   "; ".join(problems))
        if tel is not None:
            self.check("C12", not tel.status & StatusFlags.NO_SETPOINT, "cleared by the first accepted setpoint",
                       "NO_SETPOINT still set after an accepted setpoint")
        self._setpoint(start)
        self._reach(start)

    def _step_velocity(self) -> None:
        start = self._need_home()
        step = np.array([0.3, 0.15, 0.3, 0.15, 0.3, 0.15])
        target = start + step
        if not self.assemblable(start, target):
            target = start + 0.3
        t0 = time.monotonic()
        _, r, _ = self._setpoint(target)
        if _ack_result(r) != "OK":
            self.fail("C11", f"a 0.3 rad step answered {_ack_result(r)}")
            return
        self._reach(target)
        tel = [r.packet.message for r in self._l.since(t0) if isinstance(r.packet.message, protocol.Telemetry)]
        th = np.array([m.motor_angles_rad for m in tel])
        t = np.array([m.device_time_us for m in tel], dtype=np.float64) * 1e-6
        if len(t) < 3:
            self.fail("C11", "too little telemetry during the move")
            return
        speed = np.abs(np.diff(th, axis=0)) / np.maximum(np.diff(t), 1e-6)[:, None]
        vmax = float(speed.max())
        frac = (th - start) / (target - start)
        mid = (frac[:, 0] > 0.05) & (frac[:, 0] < 0.95)
        off_line = float(np.max(np.abs(frac[mid] - frac[mid, :1]))) if mid.any() else 0.0
        self.check("C11", vmax <= self.limits.max_speed_rad_s * 1.1 and off_line <= 0.05,
                   f"fastest motor {vmax:.2f} rad/s, {int(mid.sum())} samples on the way, within "
                   f"{off_line:.3f} of the straight line",
                   f"fastest motor {vmax:.2f} rad/s (limit {self.limits.max_speed_rad_s:g}), off the straight "
                   f"line by {off_line:.3f} of the step")
        self._setpoint(start)
        self._reach(start)

    def _clip_case(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        hi = self.geometry.motor_max_rad
        for base in (1.35, 1.3, 1.2, 1.0):
            for over in (1.5, 1.45):
                sent = np.full(6, base)
                sent[0] = over
                clipped = np.clip(sent, self.geometry.motor_min_rad, hi)
                if self.assemblable(start, clipped):
                    return sent, clipped
        return None

    def _step_clip(self) -> None:
        start = self._need_home()
        case = self._clip_case(start)
        if case is None:
            self.fail("C8", "not checked: the check found no clipped setpoint inside the joint limits")
            return
        sent, clipped = case
        seq, r, _ = self._setpoint(sent)
        res = _ack_result(r)
        if res != "CLIPPED":
            self.fail("C8", f"angle {sent[0]:.2f} rad (range ±{math.degrees(self.geometry.motor_max_rad):.0f}°) "
                            f"answered {res}")
            self._setpoint(start)
            self._reach(start)
            return
        reached, _ = self._reach(clipped)
        tel = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
        problems = []
        if not reached:
            problems.append("did not reach the clipped angles")
        if tel is None or not tel.status & StatusFlags.MOTOR_LIMIT:
            problems.append("MOTOR_LIMIT not set")
        if tel is not None and tel.last_setpoint_seq != seq:
            problems.append(f"last_setpoint_seq {tel.last_setpoint_seq}, the clipped one was {seq}")
        self._request(protocol.EStop())
        self._request(protocol.EStopReset())
        tel = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
        if tel is None or not tel.status & StatusFlags.MOTOR_LIMIT:
            problems.append("MOTOR_LIMIT cleared by ESTOP_RESET")
        self._setpoint(start)
        reached, _ = self._reach(start)
        tel = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
        if tel is None or tel.status & StatusFlags.MOTOR_LIMIT:
            problems.append("MOTOR_LIMIT still set after an unclipped setpoint")
        self.check("C8", not problems, f"{sent[0]:.2f} rad clipped to {clipped[0]:.4f}: CLIPPED, MOTOR_LIMIT "
                   "until the next unclipped setpoint, kept through ESTOP_RESET", "; ".join(problems))

    def _step_nonfinite(self) -> None:
        start = self._need_home()
        for bad in (math.nan, math.inf):
            angles = start.copy()
            angles[2] = bad
            _, r, _ = self._setpoint(angles)
            moved = self._still(start, 0.1)
            self.check("C9", _ack_result(r) == "BAD_REQUEST" and moved < self.limits.reach_rad,
                       f"{bad} refused", f"an angle {bad} answered {_ack_result(r)}, moved {moved * 1e3:.1f} mrad")

    def _step_joint_limits(self) -> None:
        start = self._need_home()
        tel0 = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
        before_seq = tel0.last_setpoint_seq if tel0 else None
        cases = {"alternating ±1.39 rad": np.array([1.39, -1.39] * 3), "all at -1.2 rad": np.full(6, -1.2)}
        for name, angles in cases.items():
            if self.assemblable(start, angles):  # pragma: no cover - the default geometry's cases
                continue
            _, r, _ = self._setpoint(angles)
            moved = self._still(start, 0.15)
            tel = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
            kept = tel is not None and tel.last_setpoint_seq == before_seq
            self.check("C10", _ack_result(r) == "BAD_REQUEST" and moved < self.limits.reach_rad and kept,
                       f"{name}: BAD_REQUEST, no motion",
                       f"{name} (no platform pose) answered {_ack_result(r)}, moved {moved * 1e3:.1f} mrad"
                       + ("" if kept else ", last_setpoint_seq changed"))
            if moved >= self.limits.reach_rad:
                self._setpoint(start)
                self._reach(start)

    def _step_estop(self) -> None:
        start = self._need_home()
        self._setpoint(start + 0.3 if self.assemblable(start, start + 0.3) else self._small_move(start, 0.1))
        time.sleep(0.01)
        t0 = time.monotonic()
        _, r, dt = self._request(protocol.EStop())
        tel = self._l.telemetry(after=(r if r else t0), timeout_s=0.3)
        problems = []
        if _ack_result(r) != "OK":
            problems.append(f"ESTOP answered {_ack_result(r)}")
        if tel is None or not (tel.status & StatusFlags.ESTOP and tel.status & StatusFlags.ESTOP_HOST):
            problems.append(f"next telemetry status {_flags(tel.status) if tel else None}")
        time.sleep(0.05)
        held = self._angles()
        if held is None:
            raise _AbortError("no telemetry")
        moved = self._still(held, 0.2)
        if moved >= self.limits.reach_rad:
            problems.append(f"motors moved {moved * 1e3:.1f} mrad while e-stopped")
        _, r2, _ = self._setpoint(self._small_move(held, 0.05))
        moved = self._still(held, 0.15)
        if _ack_result(r2) != "REFUSED_ESTOP" or moved >= self.limits.reach_rad:
            problems.append(f"SETPOINT while e-stopped answered {_ack_result(r2)}, moved {moved * 1e3:.1f} mrad")
        self.check("C14", not problems, f"ACK OK in {dt * 1e3:.1f} ms, ESTOP|ESTOP_HOST, held, REFUSED_ESTOP",
                   "; ".join(problems))
        _, r, _ = self._request(protocol.EStopReset())
        tel = self._l.telemetry(after=(r if r else time.monotonic()), timeout_s=0.3)
        problems = []
        if _ack_result(r) != "OK":
            problems.append(f"ESTOP_RESET answered {_ack_result(r)}")
        mask = StatusFlags.ESTOP | StatusFlags.ESTOP_HOST | StatusFlags.ESTOP_LOCAL | StatusFlags.FORCE_OVERLOAD
        if tel is None or tel.status & mask:
            problems.append(f"after the reset status {_flags(tel.status) if tel else None}")
        moved = self._still(held, 0.2)
        if moved >= self.limits.reach_rad:
            problems.append(f"motors moved {moved * 1e3:.1f} mrad after the reset (toward the old setpoint?)")
        _, r, _ = self._setpoint(start)
        if _ack_result(r) != "OK":
            problems.append(f"SETPOINT after the reset answered {_ack_result(r)}")
        self.check("C15", not problems, "ACK OK, e-stop bits clear, motors held, setpoints taken again",
                   "; ".join(problems))
        self._reach(start)

    def _silent(self, seqs: list[int], start: np.ndarray, t0: float, what: str, clause: str) -> None:
        time.sleep(0.15)
        answered = [r for r in self._l.since(t0) if isinstance(r.packet.message, protocol.Ack)
                    and r.packet.message.acked_seq in seqs]
        moved = self._still(start, 0.05)
        self.check(clause, not answered and moved < self.limits.reach_rad, f"{what}: no answer, no effect",
                   f"{what} answered ({_ack_result(answered[0])})" if answered
                   else f"{what} moved the motors {moved * 1e3:.1f} mrad")

    def _step_malformed(self) -> None:
        start = self._need_home()
        link = self._l
        move = protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in self._small_move(start, 0.1)))
        seq, good = link.packet_bytes(MsgType.SETPOINT, move.pack())
        cases: dict[str, tuple[int, bytes]] = {
            "bad CRC": (seq, good[:-3] + bytes([(good[-3] ^ 0x10) or 0x20]) + good[-2:]),
        }
        seq, frame = link.packet_bytes(MsgType.SETPOINT, move.pack())
        cases["bad COBS"] = (seq, b"\x00" + bytes([0x30]) + frame[2:12] + b"\x00")
        cases["overlong frame"] = (-1, b"\x00" + b"\x55" * 300 + b"\x00")
        cases["short frame"] = (-1, b"\x00\x02\x10\x00")
        seq, frame = link.packet_bytes(MsgType.PING, b"\x01\x02")
        cases["short PING payload"] = (seq, frame)
        for name, (seq, data) in cases.items():
            t0 = time.monotonic()
            link.write(data)
            self._silent([seq] if seq >= 0 else [], start, t0, name, "C18")
            _, r, _ = self._request(protocol.Ping(token=1))
            self.check("C18", _ack_result(r) == "OK", "", f"after a {name}, the next PING answered {_ack_result(r)}")

    def _step_device_types(self) -> None:
        start = self._need_home()
        t0 = time.monotonic()
        seqs = [self._l.send(protocol.HelloReply(telemetry_hz=250, firmware="a host")),
                self._l.send(protocol.Ack(acked_type=0x10, acked_seq=1)),
                self._l.send(protocol.Telemetry(device_time_us=1, motor_angles_rad=tuple(float(a) for a in start + 0.1),
                                                imu_quat_xyzw=(0.0, 0.0, 0.0, 1.0), force_n=0.0))]
        self._silent(seqs, start, t0, "HELLO_REPLY, ACK and TELEMETRY sent to the device", "C19")

    def _step_duplicates(self) -> None:
        start = self._need_home()
        target = self._small_move(start, 0.05)
        seq, frame = self._l.packet_bytes(MsgType.SETPOINT,
                                          protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in target)).pack())
        t0 = time.monotonic()
        self._l.write(frame + frame)
        time.sleep(0.15 * self.limits.latency_slack)
        acks = [r for r in self._l.since(t0) if isinstance(r.packet.message, protocol.Ack)
                and r.packet.message.acked_seq == seq]
        self.check("C20", len(acks) == 1, "a SETPOINT sent twice: one ACK",
                   f"a SETPOINT sent twice with seq {seq}: {len(acks)} ACKs")
        self._setpoint(start)
        self._reach(start)

    def _step_forward(self) -> None:
        start = self._need_home()
        seq, frame = self._l.packet_bytes(0x7E, b"\x01\x02\x03")
        t0 = time.monotonic()
        self._l.write(frame)
        self._silent([seq], start, t0, "an unknown type 0x7e", "C21")
        target = self._small_move(start, 0.05)
        body = protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in target)).pack() + b"\x11" * 6
        seq, frame = self._l.packet_bytes(MsgType.SETPOINT, body)
        t0 = time.monotonic()
        self._l.write(frame)
        r = self._l.ack(seq, after=t0, timeout_s=0.5)
        self.check("C21", _ack_result(r) == "OK", "a SETPOINT with 6 appended bytes: ACK OK",
                   f"a SETPOINT with 6 appended bytes answered {_ack_result(r)}")
        self._setpoint(start)
        self._reach(start)

    def _step_bad_version(self) -> None:
        start = self._need_home()
        t0 = time.monotonic()
        seq = self._l.send(protocol.Hello(major=protocol.PROTOCOL_MAJOR + 1, minor=0))
        r = self._l.ack(seq, after=t0, timeout_s=0.5)
        m = r.packet.message if r is not None else None
        if not (isinstance(m, protocol.Ack) and m.result == AckResult.BAD_VERSION and m.acked_type == MsgType.HELLO):
            self.fail("C3", f"HELLO v{protocol.PROTOCOL_MAJOR + 1} answered {_ack_result(r)}")
        problems = []
        for k in range(3):
            _, r, _ = self._setpoint(self._small_move(start, 0.1 + 0.05 * k))
            if _ack_result(r) != "BAD_VERSION":
                problems.append(f"SETPOINT answered {_ack_result(r)}")
                break
        moved = self._still(start, 0.2)
        if moved >= self.limits.reach_rad:
            problems.append(f"motors moved {moved * 1e3:.0f} mrad")
        _, r, _ = self._request(protocol.Ping(token=2))
        if _ack_result(r) != "OK":
            problems.append(f"PING answered {_ack_result(r)}")
        _, r, _ = self._request(protocol.EStop())
        tel = self._l.telemetry(after=time.monotonic(), timeout_s=0.3)
        if _ack_result(r) != "OK" or tel is None or not tel.status & StatusFlags.ESTOP:
            problems.append(f"ESTOP answered {_ack_result(r)}, status {_flags(tel.status) if tel else None}")
        _, r, _ = self._request(protocol.EStopReset())
        if _ack_result(r) != "BAD_VERSION":
            problems.append(f"ESTOP_RESET answered {_ack_result(r)}")
        t0 = time.monotonic()
        self._l.send(protocol.Hello())
        reply = self._l.wait_for(lambda r: isinstance(r.packet.message, protocol.HelloReply), after=t0,
                                 timeout_s=0.5)
        if reply is None:
            problems.append("no HELLO_REPLY to a HELLO v1 afterwards")
        _, r, _ = self._request(protocol.EStopReset())
        if _ack_result(r) != "OK":
            problems.append(f"ESTOP_RESET after HELLO v1 answered {_ack_result(r)}")
        self.check("C3", not problems, "BAD_VERSION, then SETPOINT and ESTOP_RESET refused without motion, PING "
                   "and ESTOP honoured, HELLO v1 ends it", "after BAD_VERSION: " + "; ".join(problems))
        if moved >= self.limits.reach_rad:
            self._setpoint(start)
            self._reach(start)

    def _step_host_lost(self) -> None:
        self._need_home()
        link = self._l
        link.keepalive(False)
        time.sleep(0.03)  # a heartbeat in flight
        t_last = link.last_sent_t
        limit = self.limits.host_timeout_max_s * self.limits.latency_slack
        rec = link.telemetry_rec(after=t_last, timeout_s=limit + 0.5,
                                 match=lambda m: bool(m.status & StatusFlags.HOST_LOST))
        if rec is None:
            self.fail("C13", f"no HOST_LOST within {limit + 0.5:.1f} s of host silence")
            link.keepalive(True)
            return
        tel = rec.packet.message
        assert isinstance(tel, protocol.Telemetry)
        after = rec.t - t_last
        held = np.asarray(tel.motor_angles_rad, dtype=np.float64)
        moved = self._still(held, 0.2)
        problems = []
        if not (self.limits.host_timeout_s - 0.05 <= after <= limit):
            problems.append(f"HOST_LOST {after:.2f} s after the last host packet (0.5 to "
                            f"{self.limits.host_timeout_max_s:g} s)")
        if moved >= self.limits.reach_rad:
            problems.append(f"motors moved {moved * 1e3:.1f} mrad while HOST_LOST")
        if not tel.status & StatusFlags.HELLO_NEEDED and self._device_minor() >= 1:  # (1.1; a 1.0 device has no bit)
            problems.append("the session did not end (HELLO_NEEDED not set)")
        link.keepalive(True)
        t0 = time.monotonic()
        tel2 = link.telemetry(after=t0, timeout_s=0.5, match=lambda m: not m.status & StatusFlags.HOST_LOST)
        if tel2 is None:
            problems.append("HOST_LOST not cleared by the host's next packets")
        self.check("C13", not problems, f"HOST_LOST {after:.2f} s after the last host packet, motors held, "
                   "cleared by the next packet", "; ".join(problems))
        _, r, _ = self._setpoint(held)
        self.check("C4", _ack_result(r) == "BAD_VERSION", "after HOST_LOST: BAD_VERSION until HELLO",
                   f"a SETPOINT after HOST_LOST without a new HELLO answered {_ack_result(r)}")
        self._step_hello_quiet()

    def _step_hello_quiet(self) -> None:
        t0 = time.monotonic()
        self._l.send(protocol.Hello())
        self._l.wait_for(lambda r: isinstance(r.packet.message, protocol.HelloReply), after=t0, timeout_s=0.5)

    def _step_whole_run(self) -> None:
        """C1, C2 over every packet of the run."""
        link = self._l
        recs = link.since(0.0)
        stats = link.decoder.stats
        minor = self.hello.minor if self.hello else 0
        wrong = [r.packet for r in recs if isinstance(r.packet.message, protocol.UnknownMessage)
                 or r.packet.message.TYPE not in D2H_TYPES or r.packet.extra_bytes]
        wrong_known = [p for p in wrong if not isinstance(p.message, protocol.UnknownMessage)
                       and p.message.TYPE not in D2H_TYPES]
        problems = []
        if stats.frames_bad:
            kinds = ", ".join(f"{k} {n}" for k, n in stats.errors.items() if n)
            problems.append(f"{stats.frames_bad} bad frames ({kinds})")
        if wrong_known:
            problems.append(f"sent host-to-device type 0x{int(wrong_known[0].message.TYPE):02x}")
        if minor == protocol.PROTOCOL_MINOR and len(wrong) > len(wrong_known):
            problems.append(f"{len(wrong) - len(wrong_known)} packets of unknown type or length from a v1."
                            f"{minor} device")
        self.check("C1", not problems and bool(recs), f"{len(recs)} packets, no bad frame",
                   "; ".join(problems) or "no packets")
        jumps = []
        for a, b in itertools.pairwise(recs):
            d = (b.packet.seq - a.packet.seq) & 0xFFFF
            if d != 1:
                jumps.append(f"{a.packet.seq} -> {b.packet.seq}")
        self.check("C2", not jumps and bool(recs), f"{len(recs)} packets in sequence",
                   f"{len(jumps)} breaks, first {jumps[0]}" if jumps else "no packets")

    def _finish(self) -> None:
        """Leave the motors where they were found, the e-stop released."""
        if self._home is None:
            return
        with contextlib.suppress(serial.SerialException, OSError):
            self._step_hello_quiet()
            self._request(protocol.EStopReset())
            self._setpoint(self._home)
            self._reach(self._home)


class _AbortError(Exception):
    """A step cannot go on (no telemetry, no answer): its clauses fail with this message."""
