"""The simulated firmware against the contract in docs/protocol.md, driven by a raw host (bytes only).

These tests speak the wire protocol directly, as a third party's host would, so they check the device's
behaviour and not ``SerialRobot``'s.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
import tty
from collections.abc import Iterator

import numpy as np
import pytest

from device import protocol
from device.protocol import AckResult
from device.sim.firmware import FirmwareConfig
from device.sim.robot import SimRobot, SimRobotConfig


class RawHost:
    """A host that writes packets and reads what the device sends, with nothing of ``SerialRobot``."""

    def __init__(self, port: str) -> None:
        self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = protocol.StreamDecoder()
        self.seq = 0
        self.packets: list[protocol.Packet] = []
        os.write(self.fd, b"\x00")

    def close(self) -> None:
        os.close(self.fd)

    def send(self, msg: protocol.Message) -> int:
        seq = self.seq
        os.write(self.fd, protocol.encode_packet(msg, seq))
        self.seq = (self.seq + 1) & 0xFFFF
        return seq

    def pump(self, duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.fd], [], [], left)
            if ready:
                with contextlib.suppress(BlockingIOError):
                    self.packets.extend(self.decoder.feed(os.read(self.fd, 4096)))

    def ack_for(self, seq: int, timeout_s: float = 1.0) -> protocol.Ack:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for p in self.packets:
                if isinstance(p.message, protocol.Ack) and p.message.acked_seq == seq:
                    return p.message
            self.pump(0.01)
        raise AssertionError(f"no ACK for seq {seq} within {timeout_s} s")

    def heartbeat(self) -> None:
        self.send(protocol.Heartbeat(time_us=int(time.monotonic() * 1e6)))


@pytest.fixture
def host(sim: SimRobot) -> Iterator[RawHost]:
    h = RawHost(sim.port)
    yield h
    h.close()


def _motors(sim: SimRobot) -> np.ndarray:
    assert sim.firmware is not None
    return sim.firmware.true_state().motor_angles_rad


def _moved_setpoint(sim: SimRobot, delta_rad: float = 0.2) -> protocol.Setpoint:
    angles = _motors(sim) + np.array([delta_rad, -delta_rad, delta_rad, -delta_rad, delta_rad, -delta_rad])
    return protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in angles))


@pytest.mark.expect_log(r"HELLO for protocol v\d+ refused")
def test_rejected_version_never_moves_the_motors(sim: SimRobot, host: RawHost) -> None:
    """C3: after a HELLO with another major version the device ignores the host's setpoints."""
    seq = host.send(protocol.Hello(major=protocol.PROTOCOL_MAJOR + 1, minor=0))
    assert host.ack_for(seq).result == AckResult.BAD_VERSION
    before = _motors(sim)
    for _ in range(5):
        seq = host.send(_moved_setpoint(sim))
        assert host.ack_for(seq).result == AckResult.BAD_VERSION
        host.heartbeat()
        host.pump(0.05)
    seq = host.send(protocol.EStopReset())
    assert host.ack_for(seq).result == AckResult.BAD_VERSION
    host.pump(0.1)
    assert np.max(np.abs(_motors(sim) - before)) < 1e-6, "a setpoint moved the motors after BAD_VERSION"


@pytest.mark.expect_log(r"HELLO for protocol v\d+ refused", r"e-stop")
def test_rejected_version_still_honours_estop_and_ping(sim: SimRobot, host: RawHost) -> None:
    """C3: stopping is never refused, whatever the version state."""
    host.ack_for(host.send(protocol.Hello(major=protocol.PROTOCOL_MAJOR + 1, minor=0)))
    assert host.ack_for(host.send(protocol.Ping(token=7))).result == AckResult.OK
    assert host.ack_for(host.send(protocol.EStop(reason=protocol.EStopReason.OPERATOR))).result == AckResult.OK
    assert sim.firmware is not None and sim.firmware.status & protocol.StatusFlags.ESTOP


@pytest.mark.expect_log(r"HELLO for protocol v\d+ refused")
def test_a_supported_hello_after_a_rejected_one_allows_motion(sim: SimRobot, host: RawHost) -> None:
    """C3: a HELLO with the device's major ends VERSION_REJECTED."""
    host.ack_for(host.send(protocol.Hello(major=protocol.PROTOCOL_MAJOR + 1, minor=0)))
    host.send(protocol.Hello(major=protocol.PROTOCOL_MAJOR, minor=protocol.PROTOCOL_MINOR))
    host.pump(0.05)
    assert any(isinstance(p.message, protocol.HelloReply) for p in host.packets)
    before = _motors(sim)
    seq = host.send(_moved_setpoint(sim, 0.05))
    assert host.ack_for(seq).result == AckResult.OK
    host.pump(0.1)
    assert np.max(np.abs(_motors(sim) - before)) > 0.01


# --------------------------------------------------------------------------------------------- joint limits
def _hello(host: RawHost) -> None:
    host.send(protocol.Hello())
    host.pump(0.05)


def _latest_telemetry(host: RawHost) -> protocol.Telemetry:
    host.pump(0.05)
    tel = [p.message for p in host.packets if isinstance(p.message, protocol.Telemetry)]
    assert tel, "no telemetry"
    return tel[-1]


@pytest.mark.expect_log(r"setpoint \d+ refused: no platform pose")
def test_angles_without_a_platform_pose_are_refused_and_never_moved_to(sim: SimRobot, host: RawHost) -> None:
    """C10: six angles inside the motor range that no platform pose has (alternating +-1.39 rad) are refused
    with BAD_REQUEST and discarded: the motors hold and last_setpoint_seq does not take the refused seq."""
    _hello(host)
    before = _motors(sim)
    seq = host.send(protocol.Setpoint(motor_angles_rad=(1.39, -1.39, 1.39, -1.39, 1.39, -1.39)))
    assert host.ack_for(seq).result == AckResult.BAD_REQUEST
    host.heartbeat()
    tel = _latest_telemetry(host)
    assert tel.last_setpoint_seq != seq
    assert np.max(np.abs(_motors(sim) - before)) < 1e-9


@pytest.mark.expect_log(r"setpoint \d+ refused: no platform pose")
def test_a_pose_beyond_the_joint_limits_is_refused(sim: SimRobot, host: RawHost) -> None:
    """C10: all six motors at -1.2 rad closes the legs but with crank and rod within 9 degrees of aligned
    (limit 15): refused like an unassemblable set."""
    _hello(host)
    seq = host.send(protocol.Setpoint(motor_angles_rad=(-1.2,) * 6))
    assert host.ack_for(seq).result == AckResult.BAD_REQUEST


@pytest.fixture
def free_sim() -> Iterator[SimRobot]:
    """A simulated robot touching nothing (the platform may rise far)."""
    with SimRobot(SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=1))) as s:
        yield s


def test_out_of_range_angles_are_clipped_and_counted_as_accepted(free_sim: SimRobot) -> None:
    """C8: angles beyond the motor range are clipped to it (ACK CLIPPED, MOTOR_LIMIT set, the seq is the
    last accepted); MOTOR_LIMIT clears with the next setpoint that needed no clipping."""
    sim = free_sim
    host = RawHost(sim.port)
    _hello(host)
    seq = host.send(protocol.Setpoint(motor_angles_rad=(1.5,) * 6))
    assert host.ack_for(seq).result == AckResult.CLIPPED
    tel = _latest_telemetry(host)
    assert tel.status & protocol.StatusFlags.MOTOR_LIMIT and tel.last_setpoint_seq == seq
    deadline = time.monotonic() + 2.0
    while np.max(np.abs(_motors(sim) - np.radians(80.0))) > 1e-3 and time.monotonic() < deadline:
        host.heartbeat()
        host.pump(0.02)
    assert np.max(np.abs(_motors(sim) - np.radians(80.0))) <= 1e-3
    seq = host.send(protocol.Setpoint(motor_angles_rad=(1.0,) * 6))
    assert host.ack_for(seq).result == AckResult.OK
    tel = _latest_telemetry(host)
    assert not tel.status & protocol.StatusFlags.MOTOR_LIMIT and tel.last_setpoint_seq == seq
    host.close()


def test_motors_keep_to_the_straight_line_in_joint_space(sim: SimRobot, host: RawHost) -> None:
    """C11: a large step moves every motor along the straight line to the setpoint (they arrive together)
    and no motor turns faster than the velocity limit."""
    assert sim.firmware is not None
    _hello(host)
    start = _motors(sim)
    target = start + np.array([0.4, 0.1, 0.0, -0.2, 0.3, 0.05])
    host.ack_for(host.send(protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in target))))
    t_sent = sim.firmware.sim_time_s()
    deadline = time.monotonic() + 3.0
    while np.max(np.abs(_motors(sim) - target)) > 1e-3 and time.monotonic() < deadline:
        host.heartbeat()
        host.pump(0.02)
    hist = [h for h in sim.firmware.history() if h.t_s >= t_sent]
    moving = np.abs(target - start) > 0
    fracs = np.array([(h.motor_angles_rad - start)[moving] / (target - start)[moving] for h in hist])
    on_the_way = (fracs[:, 0] > 0.01) & (fracs[:, 0] < 0.99)
    assert on_the_way.sum() >= 3, fracs[:, 0]
    assert np.allclose(fracs[on_the_way], fracs[on_the_way, :1], atol=1e-6)
    t = np.array([h.t_s for h in hist])
    th = np.array([h.motor_angles_rad for h in hist])
    speed = np.abs(np.diff(th, axis=0)) / np.maximum(np.diff(t), 1e-9)[:, None]
    assert speed.max() <= sim.firmware.config.motor_max_speed_rad_s * 1.001


# --------------------------------------------------------------------------------------------- forward compatibility
def _raw(host: RawHost, body: bytes) -> int:
    """Send a packet given as type + payload (this host's seq and the CRC are added); returns its seq."""
    seq = host.seq
    full = body[:1] + seq.to_bytes(2, "little") + body[1:]
    frame = protocol.cobs_encode(full + protocol.crc16_ccitt_false(full).to_bytes(2, "little"))
    os.write(host.fd, b"\x00" + frame + b"\x00")
    host.seq = (host.seq + 1) & 0xFFFF
    return seq


def test_the_device_ignores_unknown_types_and_reads_longer_payloads(sim: SimRobot, host: RawHost) -> None:
    """C21: a packet of a type the device does not know is ignored (no answer); a SETPOINT with fields
    appended by a newer minor version is read to its 24 known bytes and acted on."""
    _hello(host)
    seq = _raw(host, b"\x7e\x01\x02\x03")
    host.pump(0.1)
    assert not any(isinstance(p.message, protocol.Ack) and p.message.acked_seq == seq for p in host.packets)
    target = _motors(sim) + 0.05
    setpoint = protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in target))
    seq = _raw(host, bytes([protocol.MsgType.SETPOINT]) + setpoint.pack() + b"\x11" * 6)
    assert host.ack_for(seq).result == AckResult.OK
    assert sim.firmware is not None and sim.firmware.stats.decoder.frames_bad == 0


# --------------------------------------------------------------------------------------------- states
def test_setpoints_before_any_hello_are_refused(sim: SimRobot, host: RawHost) -> None:
    """C4: HELLO is required: in BOOT a SETPOINT and an ESTOP_RESET are answered BAD_VERSION, nothing moves,
    and telemetry shows HELLO_NEEDED."""
    assert _latest_telemetry(host).status & protocol.StatusFlags.HELLO_NEEDED
    before = _motors(sim)
    seq = host.send(_moved_setpoint(sim))
    assert host.ack_for(seq).result == AckResult.BAD_VERSION
    assert host.ack_for(host.send(protocol.EStopReset())).result == AckResult.BAD_VERSION
    host.pump(0.1)
    assert np.max(np.abs(_motors(sim) - before)) < 1e-9
    assert host.ack_for(host.send(protocol.Ping(token=1))).result == AckResult.OK


def test_host_lost_from_boot_and_after_silence_holds_and_clears() -> None:
    """C13: HOST_LOST is set from power-on until the first host packet, and again 0.5 s after the last one;
    the motors hold (the setpoint in progress is not finished) and the next packet clears it. HOST_LOST ends
    the session (HELLO_NEEDED): setpoints are refused with BAD_VERSION until a new HELLO."""
    slow = FirmwareConfig(seed=1, motor_max_speed_rad_s=0.4)
    with SimRobot(SimRobotConfig(subject=None, firmware=slow)) as sim:
        assert sim.firmware is not None
        host = RawHost(sim.port)
        try:
            host.pump(0.05)
            assert _latest_telemetry(host).status & protocol.StatusFlags.HOST_LOST  # nothing sent yet
            _hello(host)
            assert not _latest_telemetry(host).status & protocol.StatusFlags.HOST_LOST
            target = _motors(sim) + 0.6  # 1.5 s at 0.4 rad/s
            seq = host.send(protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in target)))
            t_last = time.monotonic()
            assert host.ack_for(seq).result == AckResult.OK
            deadline = t_last + 1.5
            while not sim.firmware.status & protocol.StatusFlags.HOST_LOST and time.monotonic() < deadline:
                time.sleep(0.005)
            lost_after = time.monotonic() - t_last
            assert 0.45 <= lost_after <= 1.0, lost_after  # 0.5 s by the clause; slack for a loaded machine
            held = _motors(sim)
            assert np.all(held < target - 0.1)
            time.sleep(0.1)
            assert np.max(np.abs(_motors(sim) - held)) < 0.01
            assert sim.firmware.status & protocol.StatusFlags.HELLO_NEEDED
            host.heartbeat()
            host.pump(0.05)
            assert not sim.firmware.status & protocol.StatusFlags.HOST_LOST
            seq = host.send(_moved_setpoint(sim, 0.02))
            assert host.ack_for(seq).result == AckResult.BAD_VERSION
            _hello(host)
            assert not sim.firmware.status & protocol.StatusFlags.HELLO_NEEDED
            seq = host.send(_moved_setpoint(sim, 0.02))
            assert host.ack_for(seq).result == AckResult.OK
        finally:
            host.close()


@pytest.mark.expect_log(r"setpoint \d+ refused: no platform pose")
def test_no_setpoint_until_one_is_accepted_in_the_session(free_sim: SimRobot) -> None:
    """C12: NO_SETPOINT (and last_setpoint_seq 0) from boot and after every HELLO until a setpoint is
    accepted; a refused one does not clear it, a clipped one does."""
    sim = free_sim
    host = RawHost(sim.port)
    try:
        _hello(host)
        tel = _latest_telemetry(host)
        assert tel.status & protocol.StatusFlags.NO_SETPOINT and tel.last_setpoint_seq == 0
        # Refused (no platform pose on the way): NO_SETPOINT stays.
        seq = host.send(protocol.Setpoint(motor_angles_rad=(1.39, -1.39) * 3))
        assert host.ack_for(seq).result == AckResult.BAD_REQUEST
        assert _latest_telemetry(host).status & protocol.StatusFlags.NO_SETPOINT
        # Clipped (beyond the motor range, assemblable once clipped): accepted, NO_SETPOINT clears.
        seq = host.send(protocol.Setpoint(motor_angles_rad=(1.5,) * 6))
        assert host.ack_for(seq).result == AckResult.CLIPPED
        tel = _latest_telemetry(host)
        assert not tel.status & protocol.StatusFlags.NO_SETPOINT and tel.last_setpoint_seq == seq
        _hello(host)
        tel = _latest_telemetry(host)
        assert tel.status & protocol.StatusFlags.NO_SETPOINT and tel.last_setpoint_seq == 0
    finally:
        host.close()


def test_motor_limit_survives_an_estop_reset(free_sim: SimRobot) -> None:
    """C8, C15: MOTOR_LIMIT describes the last accepted setpoint: an e-stop and its reset leave it set."""
    host = RawHost(free_sim.port)
    try:
        _hello(host)
        assert host.ack_for(host.send(protocol.Setpoint(motor_angles_rad=(1.5,) * 6))).result == AckResult.CLIPPED
        assert host.ack_for(host.send(protocol.EStop())).result == AckResult.OK
        tel = _latest_telemetry(host)
        assert tel.status & protocol.StatusFlags.ESTOP and tel.status & protocol.StatusFlags.ESTOP_HOST
        assert host.ack_for(host.send(protocol.Setpoint(motor_angles_rad=(0.2,) * 6))).result == AckResult.REFUSED_ESTOP
        held = _motors(free_sim)
        assert host.ack_for(host.send(protocol.EStopReset())).result == AckResult.OK
        tel = _latest_telemetry(host)
        assert not tel.status & protocol.StatusFlags.ESTOP and tel.status & protocol.StatusFlags.MOTOR_LIMIT
        host.pump(0.1)
        assert np.max(np.abs(_motors(free_sim) - held)) < 0.05  # holds where it stopped, no jump to 80 deg
    finally:
        host.close()


def test_ping_is_answered_by_its_seq_and_device_types_are_ignored(sim: SimRobot, host: RawHost) -> None:
    """C16: the ACK of a PING names the PING's type and seq (the token is not echoed). C19: device-to-host
    types sent to the device are not answered."""
    _hello(host)
    seq = host.send(protocol.Ping(token=0xDEADBEEF))
    ack = host.ack_for(seq)
    assert ack.acked_type == protocol.MsgType.PING and ack.result == AckResult.OK
    seqs = [host.send(protocol.HelloReply(telemetry_hz=250, firmware="x")),
            host.send(protocol.Ack(acked_type=0x10, acked_seq=1)),
            host.send(protocol.Telemetry(device_time_us=0, motor_angles_rad=(0.0,) * 6,
                                         imu_quat_xyzw=(0.0, 0.0, 0.0, 1.0), force_n=0.0))]
    host.pump(0.1)
    assert not [p for p in host.packets if isinstance(p.message, protocol.Ack) and p.message.acked_seq in seqs]


def test_a_duplicate_packet_is_acted_on_once(sim: SimRobot, host: RawHost) -> None:
    """C20: the same packet twice in a row (same seq) gets one ACK; HELLO is never a duplicate."""
    _hello(host)
    data = protocol.encode_packet(_moved_setpoint(sim, 0.01), host.seq)
    os.write(host.fd, data + data)
    seq = host.seq
    host.seq += 1
    host.ack_for(seq)
    host.pump(0.1)
    acks = [p for p in host.packets if isinstance(p.message, protocol.Ack) and p.message.acked_seq == seq]
    assert len(acks) == 1
    hello = protocol.encode_packet(protocol.Hello(), host.seq)
    os.write(host.fd, hello + hello)
    host.seq += 1
    host.pump(0.1)
    assert sum(isinstance(p.message, protocol.HelloReply) for p in host.packets) == 3


def test_a_repeated_setpoint_is_not_checked_again(monkeypatch: pytest.MonkeyPatch) -> None:
    """The path check (forward and inverse kinematics along the way) runs once per new setpoint: a host
    holding a pose repeats it every tick, and the motors are already on the line that was checked."""
    from device.sim.firmware import SimFirmware

    fw = SimFirmware()
    fw._version_ok = True  # as after a HELLO
    checked: list[np.ndarray] = []
    real = fw.unassemblable
    monkeypatch.setattr(fw, "unassemblable", lambda t: checked.append(t) or real(t))
    target = fw.kinematics.home_motor_angles_rad + 0.02

    def send(seq: int, angles: np.ndarray) -> None:
        msg = protocol.Setpoint(motor_angles_rad=tuple(float(a) for a in angles))
        fw._on_setpoint(protocol.Packet(seq=seq, message=msg), msg)

    for seq in (1, 2, 3):
        send(seq, target)
    assert len(checked) == 1 and fw._last_setpoint_seq == 3
    far = target + 5.0  # out of range: clipped, so a new target, checked again
    send(4, far)
    assert len(checked) == 2


def test_an_estop_that_reuses_the_last_seq_is_never_dropped(sim: SimRobot, host: RawHost) -> None:
    """C20's exception: a stop with the same seq as the packet before it (a host restarted without HELLO, or
    a resend) still latches the e-stop; dropping it as a duplicate would lose a stop."""
    _hello(host)
    seq = host.send(protocol.Heartbeat(time_us=1))
    host.pump(0.05)
    os.write(host.fd, protocol.encode_packet(protocol.EStop(reason=protocol.EStopReason.OPERATOR), seq))
    host.ack_for(seq)
    assert sim.firmware is not None and sim.firmware.status & protocol.StatusFlags.ESTOP


# --------------------------------------------------------------------------------------------- versions
def test_a_1_0_host_works_with_the_1_1_device(sim: SimRobot, host: RawHost) -> None:
    """Section 8, *Versions*: a host that says HELLO(1, 0) is answered HELLO_REPLY(1, 1) and moves the
    motors; the 1.1 status bits it does not know are only bits to it."""
    assert protocol.PROTOCOL_MINOR == 1
    host.send(protocol.Hello(major=1, minor=0))
    host.pump(0.05)
    reply = [p.message for p in host.packets if isinstance(p.message, protocol.HelloReply)]
    assert reply and (reply[-1].major, reply[-1].minor) == (1, 1) and reply[-1].firmware == "carotid-sim/1.1"
    before = _motors(sim)
    seq = host.send(_moved_setpoint(sim, 0.05))
    assert host.ack_for(seq).result == AckResult.OK
    host.pump(0.1)
    assert np.max(np.abs(_motors(sim) - before)) > 0.01


def test_a_1_0_device_sends_the_bits_1_1_added_as_0() -> None:
    """The simulated device as a 1.0 one (``protocol_minor=0``): HELLO_REPLY says 1.0 and bits 9 and 10
    (NO_SETPOINT, HELLO_NEEDED), reserved in 1.0, stay 0."""
    with SimRobot(SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=1, protocol_minor=0))) as old:
        h = RawHost(old.port)
        try:
            h.pump(0.1)
            before = [p.message for p in h.packets if isinstance(p.message, protocol.Telemetry)]
            h.send(protocol.Hello())
            h.pump(0.1)
            reply = [p.message for p in h.packets if isinstance(p.message, protocol.HelloReply)]
            assert reply and reply[-1].minor == 0 and reply[-1].firmware == "carotid-sim/1.0"
            tel = [p.message for p in h.packets if isinstance(p.message, protocol.Telemetry)]
            assert before and tel
            assert all(not t.status & 0x0600 for t in tel)  # neither before the HELLO nor after it
        finally:
            h.close()
    with pytest.raises(ValueError, match="protocol_minor"):
        FirmwareConfig(protocol_minor=5)


def _motor_steps_numpy(theta: np.ndarray, target: np.ndarray, tau: float, vmax: float, dt: float, n: int
                       ) -> np.ndarray:
    """The motors' physics as numpy wrote it before it was compiled (the definition the kernel must keep)."""
    for _ in range(n):
        v = (target - theta) / tau
        fastest = float(np.max(np.abs(v)))
        if fastest > vmax:
            v = v * (vmax / fastest)
        step = v * dt
        err = target - theta
        step = np.where(np.abs(step) > np.abs(err), err, step)
        theta = theta + step
    return theta


def test_the_compiled_motor_steps_are_the_numpy_definition() -> None:
    from device.sim.kernels import motor_steps as _motor_steps

    rng = np.random.default_rng(11)
    cfg = FirmwareConfig()
    for _ in range(300):
        theta = rng.uniform(-1.5, 1.5, 6)
        # Far setpoints (the velocity limit scales the vector), near ones (no overshoot), and reached ones.
        target = theta + rng.choice([1e-4, 1e-2, 0.3, 2.0]) * rng.standard_normal(6)
        if rng.random() < 0.1:
            target = theta.copy()
        n = int(rng.integers(1, 9))
        dt = float(rng.uniform(1e-4, cfg.physics_dt_s))
        want = _motor_steps_numpy(theta, target, cfg.motor_time_constant_s, cfg.motor_max_speed_rad_s, dt, n)
        got = _motor_steps(theta, target, cfg.motor_time_constant_s, cfg.motor_max_speed_rad_s, dt, n)
        assert np.array_equal(got, want)
        assert got is not theta
