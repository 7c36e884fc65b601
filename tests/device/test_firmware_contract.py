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
from device.sim.robot import SimRobot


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
