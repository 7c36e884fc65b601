"""``device.sim.faults``: the faulty wire between the simulated firmware and its pty, and its SPEC."""

from __future__ import annotations

import random
import time
from collections.abc import Callable

import numpy as np
import pytest

from device import protocol
from device.base import DeviceError, EventKind, RobotEvent, StatusFlags
from device.serial import SerialRobot
from device.sim.faults import DirectionFaults, FaultSpec, _Direction
from device.sim.firmware import FirmwareConfig
from device.sim.robot import SimRobot, SimRobotConfig

Wait = Callable[..., bool]


def test_the_spec_reads_rates_directions_delays_pulls_and_seed() -> None:
    spec = FaultSpec.parse("drop=1%, h2d.corrupt=0.02, d2h.dup=0.5%, delay=1%:30ms, pull=5s+300ms, pull=9+1s, seed=7")
    assert spec.h2d == DirectionFaults(drop=0.01, corrupt=0.02, delay=0.01, delay_s=0.03)
    assert spec.d2h == DirectionFaults(drop=0.01, dup=0.005, delay=0.01, delay_s=0.03)
    assert spec.pulls == ((5.0, 0.3), (9.0, 1.0)) and spec.seed == 7
    assert "pull at 5 s for 300 ms" in spec.describe() and "h2d: drop 1.0%, corrupt 2.0%" in spec.describe()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("drop=2", "between 0 and 1"),
        ("lose=1%", "unknown fault 'lose'"),
        ("pull=5s", "START\\+DURATION"),
        ("up.drop=1%", "not h2d or d2h"),
        ("drop=lots", "not a rate"),
        ("corrupt=1%:3ms", "only delay"),
        ("delay=1%:soon", "not a duration"),
        ("seed=x", "integer"),
        ("drop", "NAME=VALUE"),
        ("drop=60%,corrupt=50%", "exceed 100 %"),
    ],
)
def test_a_bad_spec_says_which_part(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FaultSpec.parse(text)


def _stream(n: int) -> bytes:
    return b"".join(protocol.encode_packet(protocol.Ping(token=i), i) for i in range(n))


def _through(faults: DirectionFaults, n: int = 2000) -> tuple[_Direction, protocol.StreamDecoder, list[int]]:
    d = _Direction("d2h", faults, random.Random(1))
    data = _stream(n)
    for k in range(0, len(data), 97):  # arbitrary chunks: packets cut across reads
        d.feed(data[k : k + 97], now=0.0, pulled=False)
    out = b"".join(frame for _, frame in d.queue)
    dec = protocol.StreamDecoder()
    return d, dec, [p.seq for p in dec.feed(out)]


def test_drop_corrupt_and_dup_act_on_whole_packets_at_their_rates() -> None:
    d, dec, seqs = _through(DirectionFaults(drop=0.05, corrupt=0.05, dup=0.05))
    s = d.stats
    assert s.packets == 2000 and 60 <= s.dropped <= 140 and 60 <= s.corrupted <= 140 and 60 <= s.duplicated <= 140
    # A corrupted packet is lost (CRC or COBS), its neighbours never: every other packet arrives.
    assert dec.stats.frames_bad >= s.corrupted * 0.9
    assert len(set(seqs)) == 2000 - s.dropped - s.corrupted
    tracker = protocol.SequenceTracker()
    for q in seqs:
        tracker.update(q)
    assert tracker.duplicates == s.duplicated and tracker.restarts == 0


def test_a_delayed_packet_holds_the_line_and_keeps_the_order() -> None:
    d = _Direction("h2d", DirectionFaults(delay=0.5, delay_s=0.2), random.Random(2))
    d.feed(_stream(20), now=10.0, pulled=False)
    releases = [t for t, _ in d.queue]
    assert releases == sorted(releases) and releases[-1] == pytest.approx(10.2) and d.stats.delayed > 0
    dec = protocol.StreamDecoder()
    assert [p.seq for p in dec.feed(b"".join(f for _, f in d.queue))] == list(range(20))


def test_nothing_passes_while_the_cable_is_out() -> None:
    d = _Direction("d2h", DirectionFaults(), random.Random(3))
    d.feed(_stream(10), now=0.0, pulled=True)
    assert not d.queue and d.stats.pulled == 10


def test_the_console_link_survives_a_lossy_wire(wait_until: Wait) -> None:
    """5 % of the packets dropped and 5 % corrupted each way: telemetry keeps coming, the losses are counted,
    commands are taken, nothing is lost for long."""
    spec = FaultSpec.parse("drop=5%,corrupt=5%,seed=4")
    with SimRobot(SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=4), faults=spec)) as sim:
        # Generous timeouts: the machines these tests run on are small and shared (see conftest.robot).
        config = sim.serial_config(watchdog_s=0.5, handshake_timeout_s=3.0, ack_timeout_s=1.0)
        with SerialRobot(config) as robot:
            time.sleep(1.0)
            assert robot.stats.packets_missing > 0 and robot.stats.decoder.frames_bad > 0
            assert robot.telemetry_hz() > 150
            home = robot.kinematics.home_motor_angles_rad
            taken = 0
            for _ in range(40):
                try:
                    robot.command_motor_angles(home, wait_ack=True)
                    taken += 1
                except DeviceError:  # the setpoint or its ACK lost on the way (~19 %): the host says so
                    pass
            assert taken >= 20, taken  # ~32 expected
        assert sim.wire is not None and sim.wire.d2h.stats.dropped > 0 and sim.wire.h2d.stats.corrupted > 0
        assert sim.firmware is not None and sim.firmware.stats.decoder.frames_bad > 0  # the firmware saw them
        assert "d2h" in sim.fault_summary()


@pytest.mark.expect_log(r"lost: no telemetry", r"telemetry back", r"HELLO_NEEDED")
def test_a_pulled_cable_stops_the_link_and_the_session_recovers(wait_until: Wait) -> None:
    """A 0.8 s pull: the host declares the robot lost, the device holds and ends the session (HOST_LOST),
    and when the cable is back the host handshakes again and its commands are taken (H2, C13, H8)."""
    spec = FaultSpec(pulls=((1.0, 0.8),))
    with SimRobot(SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=5), faults=spec)) as sim:
        assert sim.firmware is not None and sim.wire is not None
        events: list[RobotEvent] = []
        with SerialRobot(sim.serial_config(watchdog_s=0.3)) as robot:
            robot.add_event_listener(events.append)
            assert wait_until(lambda: robot.lost, 3.0)
            assert wait_until(lambda: bool(sim.firmware and sim.firmware.status & StatusFlags.HOST_LOST), 2.0)
            assert wait_until(lambda: not robot.lost, 3.0)
            assert wait_until(lambda: not sim.firmware.status & StatusFlags.HELLO_NEEDED, 2.0)
            robot.command_motor_angles(np.asarray(robot.kinematics.home_motor_angles_rad), wait_ack=True)
        kinds = [e.kind for e in events]
        assert EventKind.LOST in kinds and EventKind.RECOVERED in kinds
        assert sim.wire.d2h.stats.pulled > 50


@pytest.mark.expect_log(r"lost: no telemetry", r"telemetry back", r"HELLO_NEEDED")
def test_the_faulty_cable_of_a_separate_firmware_process_runs_there_and_is_pulled_on_demand(
        wait_until: Wait) -> None:
    """With the firmware in its own process (the demo), the faulty wire runs in that process, not in the
    console's: a console that holds its interpreter lock for 100 ms must not starve the cable. Its counts, a
    pull asked for now and the times the cable was really out all come back from there."""
    import sys

    from device.sim.faults import RemoteWire

    spec = FaultSpec(seed=2)  # no random faults: only the pull below
    with SimRobot(SimRobotConfig(subject=None, separate_process=True, firmware=FirmwareConfig(seed=5),
                                 faults=spec)) as sim:
        assert isinstance(sim.wire, RemoteWire)
        with SerialRobot(sim.serial_config()) as robot:
            # The console's interpreter is held (a switch interval of 0.3 s and a busy thread): in-process the
            # relay thread would stop too and the host would see a silent device; in its own process it runs.
            old = sys.getswitchinterval()
            sys.setswitchinterval(0.3)
            try:
                t0 = time.monotonic()
                while time.monotonic() - t0 < 0.3:
                    pass
            finally:
                sys.setswitchinterval(old)
            time.sleep(0.3)
            assert not robot.lost and robot.stats.lost_events == 0, robot.stats
            sim.wire.pull_now(0.3)
            assert wait_until(lambda: robot.lost, 2.0)
            assert wait_until(lambda: not robot.lost, 2.0)
            robot.command_motor_angles(np.asarray(robot.kinematics.home_motor_angles_rad), wait_ack=True)
        (out, back), = sim.wire.pull_log
        assert 0.28 < back - out < 0.4, back - out
        assert sim.wire.d2h.stats.pulled > 40 and sim.wire.h2d.stats.pulled > 5
        assert "lost to pulls" in sim.fault_summary()
