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


def test_rejected_version_never_moves_the_motors(sim: SimRobot, host: RawHost) -> None:
    """docs/protocol.md: after a HELLO with another major version the device ignores the host's setpoints."""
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


def test_rejected_version_still_honours_estop_and_ping(sim: SimRobot, host: RawHost) -> None:
    host.ack_for(host.send(protocol.Hello(major=protocol.PROTOCOL_MAJOR + 1, minor=0)))
    assert host.ack_for(host.send(protocol.Ping(token=7))).result == AckResult.OK
    assert host.ack_for(host.send(protocol.EStop(reason=protocol.EStopReason.OPERATOR))).result == AckResult.OK
    assert sim.firmware is not None and sim.firmware.status & protocol.StatusFlags.ESTOP


def test_a_supported_hello_after_a_rejected_one_allows_motion(sim: SimRobot, host: RawHost) -> None:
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
