"""SerialRobot against the simulated firmware on a pty, and against scripted fake devices."""

from __future__ import annotations

import contextlib
import errno
import os
import threading
import time
import tty
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import serial

from device import frames, protocol
from device.base import (
    DeviceError,
    DeviceNotFoundError,
    DevicePermissionError,
    EStopError,
    EventKind,
    NoPoseError,
    ProtocolError,
    RobotEvent,
    RobotLostError,
    StatusFlags,
    UnreachablePoseError,
)
from device.kinematics import Kinematics
from device.serial import SerialRobot, SerialRobotConfig
from device.sim.firmware import FirmwareConfig
from device.sim.robot import SimRobot, SimRobotConfig

Wait = Callable[..., bool]


class ScriptedDevice:
    """A minimal fake device on a pty: answers HELLO with ``major``, streams home telemetry, records bytes."""

    def __init__(self, *, major: int = protocol.PROTOCOL_MAJOR, telemetry: bool = True, answer: bool = True,
                 minor: int = 7) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.major, self.telemetry, self.answer, self.minor = major, telemetry, answer, minor
        self.received = bytearray()
        self.decoder = protocol.StreamDecoder()
        self.packets: list[protocol.Packet] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._angles = tuple(float(a) for a in Kinematics().home_motor_angles_rad)
        self._seq = 0
        self.ack_result: int | None = None
        """Answer PING and SETPOINT with an ACK of this raw result code (None: no answer)."""
        self.extra_packets: list[bytes] = []
        """Raw packet bodies (type, seq, payload; CRC added here) to send after the next packet received."""

    def _send_raw(self, body: bytes) -> None:
        frame = protocol.cobs_encode(body + protocol.crc16_ccitt_false(body).to_bytes(2, "little"))
        with contextlib.suppress(OSError):
            os.write(self.master, b"\x00" + frame + b"\x00")

    def __enter__(self) -> ScriptedDevice:
        os.set_blocking(self.master, False)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        os.close(self.master)
        os.close(self.slave)

    def _send(self, msg: protocol.Message) -> None:
        with contextlib.suppress(OSError):  # nobody reading (yet, or any more): drop it, as a UART would
            os.write(self.master, protocol.encode_packet(msg, self._seq))
        self._seq += 1

    def _run(self) -> None:
        next_tel = time.monotonic()
        while not self._stop.is_set():
            try:
                data = os.read(self.master, 4096)
            except (BlockingIOError, OSError):
                data = b""
            if data:
                self.received += data
                for p in self.decoder.feed(data):
                    self.packets.append(p)
                    if isinstance(p.message, protocol.Hello) and self.answer:
                        self._send(protocol.HelloReply(major=self.major, minor=self.minor, telemetry_hz=250,
                                                       firmware="fake"))
                    elif isinstance(p.message, protocol.Ping | protocol.Setpoint) and self.ack_result is not None:
                        self._send(protocol.Ack(acked_type=int(p.message.TYPE), acked_seq=p.seq,
                                                result=self.ack_result))
                    for extra in self.extra_packets:
                        self._send_raw(extra)
                    self.extra_packets = []
            if self.telemetry and time.monotonic() >= next_tel:
                next_tel += 0.004
                self._send(
                    protocol.Telemetry(
                        device_time_us=int(time.monotonic() * 1e6),
                        motor_angles_rad=self._angles,
                        imu_quat_xyzw=(0.0, 0.0, 0.0, 1.0),
                        force_n=1.0,
                    )
                )
            time.sleep(0.001)


@pytest.fixture
def events(robot: SerialRobot) -> Iterator[list[RobotEvent]]:
    got: list[RobotEvent] = []
    remove = robot.add_event_listener(got.append)
    yield got
    remove()


def test_connects_streams_telemetry_and_reports_pose(robot: SerialRobot, sim: SimRobot) -> None:
    assert robot.is_connected and robot.firmware.startswith("carotid-sim")
    s = robot.wait_state()
    assert s.motor_angles_rad.shape == (6,) and s.imu_quat_xyzw.shape == (4,)
    assert frames.pose_error(s.base_from_probe, robot.home_base_from_probe)[0] < 0.05
    assert 6.0 < s.force_n < 10.0  # the flat skin at 5 mm indentation
    assert s.fk_condition < 20
    t0 = time.monotonic()
    n0 = robot.stats.telemetry
    time.sleep(0.5)
    rate = (robot.stats.telemetry - n0) / (time.monotonic() - t0)
    assert rate >= 200.0, f"telemetry at {rate:.0f} Hz"
    assert robot.telemetry_hz() >= 200.0
    assert robot.stats.decoder.frames_bad == 0


def test_heartbeats_flow_both_ways(robot: SerialRobot, sim: SimRobot) -> None:
    """H5 and C17: heartbeats flow both ways."""
    assert sim.firmware is not None
    fw_in0, hb0 = sim.firmware.stats.packets_in, robot.stats.heartbeats
    time.sleep(0.3)
    assert sim.firmware.stats.packets_in - fw_in0 >= 8  # host heartbeat every 20 ms, nothing else sent
    assert robot.stats.heartbeats - hb0 >= 3  # device heartbeat every 50 ms
    assert robot.device_clock_us > 0


def test_command_moves_the_robot_and_returns_what_was_sent(robot: SerialRobot, sim: SimRobot, wait_until: Wait) -> None:
    target = robot.home_base_from_probe @ frames.pose_from_vector([3.0, 10.0, -2.0, 0.05, -0.03, 0.08])
    sent = robot.command(target)
    assert np.allclose(sent.base_from_probe, target) and not sent.clamped
    assert np.allclose(sent.motor_angles_rad, robot.kinematics.inverse_probe(target), atol=1e-6)
    assert wait_until(lambda: frames.pose_error(sim.true_base_from_probe(), target)[0] < 1e-3, 2.0)
    time.sleep(0.05)
    s = robot.wait_state()
    dt, dr = frames.pose_error(s.base_from_probe, target)
    assert dt < 0.05 and dr < 1e-3  # encoder quantisation only
    assert s.acked_setpoint_seq == sent.seq


def test_unreachable_pose_is_refused_and_nothing_sent(robot: SerialRobot, sim: SimRobot) -> None:
    assert sim.firmware is not None
    n = sim.firmware.stats.setpoints
    with pytest.raises(UnreachablePoseError, match="leg"):
        robot.command(robot.home_base_from_probe @ frames.translation(0, 0, 300))
    time.sleep(0.05)
    assert sim.firmware.stats.setpoints == n


def test_round_trip_is_fast(robot: SerialRobot) -> None:
    rtts = [robot.ping() for _ in range(50)]
    assert float(np.median(rtts)) < 0.02


@pytest.mark.expect_log(r"lost: no telemetry", r"telemetry back", r"HELLO_NEEDED")
def test_lost_link_refuses_commands_and_recovers(strict_robot: SerialRobot, sim: SimRobot, wait_until: Wait) -> None:
    """H2: 100 ms without telemetry: lost, commands refused, listeners told; telemetry back: recovered."""
    robot = strict_robot
    assert robot.config.watchdog_s == 0.1  # the default
    events: list[RobotEvent] = []
    robot.add_event_listener(events.append)
    assert sim.firmware is not None
    sim.firmware.set_link(False)
    t0 = time.monotonic()
    assert wait_until(lambda: robot.lost, 1.0)
    detected = time.monotonic() - t0
    assert 0.08 <= detected < 0.4, detected
    with pytest.raises(RobotLostError, match="lost"):
        robot.command(robot.home_base_from_probe)
    with pytest.raises(RobotLostError):
        robot.state()
    assert any(e.kind == EventKind.LOST for e in events)
    sim.firmware.set_link(True)
    assert wait_until(lambda: not robot.lost, 1.0)
    assert any(e.kind == EventKind.RECOVERED for e in events)
    robot.command(robot.home_base_from_probe)
    assert robot.stats.lost_events >= 1


@pytest.mark.expect_log(r"lost: no telemetry", r"port error", r"telemetry back", r"HELLO_NEEDED")
def test_unplug_and_replug_reconnects(
    robot: SerialRobot, sim: SimRobot, events: list[RobotEvent], wait_until: Wait
) -> None:
    sim.unplug()
    assert wait_until(lambda: robot.lost, 1.0)
    assert any(e.kind == EventKind.RECONNECTING for e in events)
    with pytest.raises(RobotLostError):
        robot.command(robot.home_base_from_probe)
    time.sleep(0.3)
    sim.replug()
    assert wait_until(lambda: not robot.lost, 3.0)
    assert robot.stats.reconnects >= 1
    target = robot.home_base_from_probe @ frames.translation(0, 5, 0)
    robot.command(target)
    assert wait_until(lambda: frames.pose_error(sim.true_base_from_probe(), target)[0] < 1e-3, 2.0)


def test_line_noise_is_counted_and_telemetry_carries_on(robot: SerialRobot, sim: SimRobot) -> None:
    assert sim.firmware is not None
    rng = np.random.default_rng(3)
    for _ in range(20):
        sim.firmware.inject_bytes(rng.integers(1, 256, 40, dtype=np.uint8).tobytes())
        time.sleep(0.005)
    time.sleep(0.05)
    assert robot.stats.decoder.frames_bad >= 10
    assert not robot.lost
    robot.wait_state()


@pytest.mark.expect_log(r"e-stop \(test\)")
def test_host_estop_refuses_setpoints_until_reset(
    robot: SerialRobot, events: list[RobotEvent], wait_until: Wait
) -> None:
    robot.estop("test")
    with pytest.raises(EStopError, match="reset_estop"):
        robot.command(robot.home_base_from_probe)
    assert wait_until(lambda: robot.wait_state().status & StatusFlags.ESTOP_HOST, 1.0)
    robot.reset_estop()
    robot.command(robot.home_base_from_probe)
    kinds = [e.kind for e in events]
    assert EventKind.ESTOP in kinds and EventKind.ESTOP_CLEARED in kinds


@pytest.mark.expect_log(r"e-stop", r"lost: no telemetry", r"telemetry back", r"HELLO_NEEDED")
def test_estop_while_the_link_is_down_reaches_the_device_when_it_is_back(
    robot: SerialRobot, sim: SimRobot, wait_until: Wait
) -> None:
    """H7: an e-stop latched on the host is sent again until the device shows it."""
    assert sim.firmware is not None
    sim.firmware.set_link(False)
    robot.estop("pressed while the cable was out")  # cannot arrive
    time.sleep(0.05)
    assert not sim.firmware.status & StatusFlags.ESTOP
    sim.firmware.set_link(True)
    assert wait_until(lambda: bool(sim.firmware and sim.firmware.status & StatusFlags.ESTOP_HOST), 1.0)
    robot.reset_estop()
    time.sleep(0.2)
    assert not sim.firmware.status & StatusFlags.ESTOP  # and the reset is not undone
    robot.command(robot.home_base_from_probe)


@pytest.mark.expect_log(r"e-stop")
def test_firmware_local_estop_is_reported_and_refused(robot: SerialRobot, sim: SimRobot, wait_until: Wait) -> None:
    assert sim.firmware is not None
    sim.firmware.press_estop()
    assert wait_until(lambda: robot.wait_state().estopped, 1.0)
    assert robot.state().status & StatusFlags.ESTOP_LOCAL
    with pytest.raises(EStopError):
        robot.command(robot.home_base_from_probe)
    # Even a raw setpoint that reaches the device is refused there.
    with pytest.raises(EStopError):
        robot.command_motor_angles(robot.kinematics.home_motor_angles_rad, wait_ack=True)
    robot.reset_estop()
    robot.command(robot.home_base_from_probe)


def test_firmware_holds_when_the_host_goes_silent(skin: object, wait_until: Wait) -> None:
    slow = FirmwareConfig(host_timeout_s=0.1, motor_max_speed_rad_s=0.3)
    with SimRobot(SimRobotConfig(subject=None, firmware=slow)) as sim:
        assert sim.firmware is not None
        robot = SerialRobot(sim.serial_config())
        robot.connect()
        target_y = robot.home_base_from_probe[1, 3] + 20.0
        robot.command(robot.home_base_from_probe @ frames.translation(0, 20, 0))
        robot.disconnect()  # mid-move: heartbeats stop
        assert wait_until(lambda: bool(sim.firmware and sim.firmware.status & StatusFlags.HOST_LOST), 1.0)
        y = sim.true_base_from_probe()[1, 3]
        time.sleep(0.1)
        assert sim.true_base_from_probe()[1, 3] == pytest.approx(y, abs=1e-6)
        assert y < target_y - 5.0
        # The host comes back: the flag clears and setpoints are taken again.
        with SerialRobot(sim.serial_config()) as again:
            assert wait_until(lambda: not again.wait_state().status & StatusFlags.HOST_LOST, 1.0)


def test_missing_port_says_what_to_check(tmp_path: object) -> None:
    robot = SerialRobot(SerialRobotConfig(port="/dev/ttyDOESNOTEXIST0"))
    with pytest.raises(DeviceNotFoundError, match="plugged in"):
        robot.connect()
    assert not robot.is_connected


def test_permission_problem_mentions_dialout(monkeypatch: pytest.MonkeyPatch) -> None:
    def deny(self: serial.Serial) -> None:
        raise serial.SerialException(errno.EACCES, f"could not open port {self.port}: [Errno 13] Permission denied")

    monkeypatch.setattr(serial.Serial, "open", deny)
    with ScriptedDevice() as dev, pytest.raises(DevicePermissionError, match="dialout"):
        SerialRobot(SerialRobotConfig(port=dev.port)).connect()


def test_port_busy_is_explained() -> None:
    with ScriptedDevice() as dev:
        holder = serial.Serial(dev.port, exclusive=True)
        try:
            with pytest.raises(DeviceError, match="busy"):
                SerialRobot(SerialRobotConfig(port=dev.port)).connect()
        finally:
            holder.close()


def test_silent_device_fails_the_handshake_clearly() -> None:
    with ScriptedDevice(answer=False, telemetry=False) as dev:
        robot = SerialRobot(SerialRobotConfig(port=dev.port, handshake_timeout_s=0.2))
        with pytest.raises(ProtocolError, match="handshake"):
            robot.connect()
        assert not robot.is_connected


def test_protocol_version_mismatch_is_refused() -> None:
    """H1: a device that speaks another major version is refused with one clear message."""
    with ScriptedDevice(major=protocol.PROTOCOL_MAJOR + 1) as dev, pytest.raises(ProtocolError, match="protocol v2"):
        SerialRobot(SerialRobotConfig(port=dev.port, handshake_timeout_s=0.5)).connect()


def test_setpoint_bytes_on_the_wire_are_exact() -> None:
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        hello = [p for p in dev.packets if isinstance(p.message, protocol.Hello)]
        assert hello and isinstance(hello[0].message, protocol.Hello)
        assert hello[0].message.major == protocol.PROTOCOL_MAJOR
        angles = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
        seq = robot.command_motor_angles(angles)
        time.sleep(0.05)
        expected = protocol.encode_packet(protocol.Setpoint(motor_angles_rad=tuple(angles)), seq)
        assert expected in bytes(dev.received)
        assert dev.decoder.stats.frames_bad == 0
        assert sum(isinstance(p.message, protocol.Heartbeat) for p in dev.packets) >= 1


def test_not_connected_and_double_connect(sim: SimRobot) -> None:
    robot = SerialRobot(sim.serial_config())
    with pytest.raises(DeviceError, match="not connected"):
        robot.command(robot.home_base_from_probe)
    with robot, pytest.raises(DeviceError, match="already connected"):
        robot.connect()
    assert not robot.is_connected


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"port": ""}, "port is empty"),
        ({"port": "/dev/x", "watchdog_s": 0.0}, "watchdog_s"),
        ({"port": "/dev/x", "heartbeat_period_s": 0.2}, "shorter than watchdog_s"),
        ({"port": "/dev/x", "baudrate": 0}, "baudrate"),
    ],
)
def test_bad_serial_config_raises(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SerialRobotConfig(**kwargs)  # type: ignore[arg-type]


_NO_POSE = (1.39, -1.39, 1.39, -1.39, 1.39, -1.39)


@pytest.mark.expect_log(r"telemetry without a pose", r"have no platform pose")
def test_telemetry_without_a_pose_is_named_at_connect() -> None:
    """H3: telemetry arrives but its angles have no platform pose: connect says so, not 'no telemetry'."""
    with ScriptedDevice() as dev:
        dev._angles = _NO_POSE
        robot = SerialRobot(SerialRobotConfig(port=dev.port, handshake_timeout_s=0.5))
        with pytest.raises(NoPoseError, match="no platform pose: check calibration") as info:
            robot.connect()
        assert "no telemetry" not in str(info.value)
        assert not robot.is_connected and robot.stats.telemetry > 0


@pytest.mark.expect_log(r"telemetry without a pose", r"have no platform pose", r"telemetry back")
def test_telemetry_without_a_pose_faults_the_robot_until_it_has_one(wait_until: Wait) -> None:
    """H3: a connected robot whose telemetry loses its pose is faulted at once (commands refused, LOST
    told) and recovers with the next telemetry that has one."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port, watchdog_s=0.5)) as robot:
        events: list[RobotEvent] = []
        robot.add_event_listener(events.append)
        dev._angles = _NO_POSE
        assert wait_until(lambda: robot.lost, 1.0)
        with pytest.raises(NoPoseError, match="no platform pose"):
            robot.command_motor_angles(np.zeros(6))
        assert any(e.kind == EventKind.LOST and "no platform pose" in e.message for e in events)
        dev._angles = tuple(float(a) for a in Kinematics().home_motor_angles_rad)
        assert wait_until(lambda: not robot.lost, 1.0)
        robot.command_motor_angles(Kinematics().home_motor_angles_rad)


@pytest.mark.expect_log(r"ACK result code \d+")
def test_an_ack_with_an_unknown_result_is_not_ok_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    """H4: a newer device's ACK result code reaches the host, which treats it as not OK and says so once."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        dev.ack_result = 9
        with caplog.at_level("WARNING", logger="device.serial"):
            for _ in range(2):
                with pytest.raises(DeviceError, match="unknown result 9"):
                    robot.ping()
            with pytest.raises(DeviceError, match="unknown result 9"):
                robot.command_motor_angles(Kinematics().home_motor_angles_rad, wait_ack=True)
        said = [r for r in caplog.records if "result code 9" in r.getMessage()]
        assert len(said) == 1, [r.getMessage() for r in caplog.records]


def test_unknown_types_and_longer_payloads_from_the_device_are_ignored(wait_until: Wait) -> None:
    """H4: packets of an unknown type are ignored; a longer TELEMETRY is read to its known 56 bytes."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port, watchdog_s=0.5)) as robot:
        home = protocol.Telemetry(device_time_us=1, motor_angles_rad=dev._angles, imu_quat_xyzw=(0, 0, 0, 1),
                                  force_n=4.25)
        forces: list[float] = []
        robot.add_state_listener(lambda st: forces.append(st.force_n))
        # Sent after the next packet the device receives (the host's heartbeats come every 20 ms).
        dev.extra_packets = [b"\x7e\x00\x00\x01\x02\x03",
                             b"\x20\x01\x00" + home.pack() + b"\x99" * 8]
        assert wait_until(lambda: robot.stats.decoder.unknown_types == 1 and robot.stats.decoder.extended == 1, 1.0)
        assert wait_until(lambda: 4.25 in forces, 1.0)
        assert robot.stats.decoder.frames_bad == 0
        assert not robot.lost


@pytest.mark.expect_log(r"lost: no telemetry", r"telemetry back", r"HELLO_NEEDED")
def test_the_host_says_hello_again_when_the_device_ended_the_session(robot: SerialRobot, sim: SimRobot,
                                                                     wait_until: Wait) -> None:
    """H8: after the device lost the host for over 0.5 s it needs a new HELLO (HELLO_NEEDED); the host sees
    the bit and handshakes again, so commands are taken once the link is back."""
    assert sim.firmware is not None
    sim.firmware.set_link(False)
    assert wait_until(lambda: bool(sim.firmware and sim.firmware.status & StatusFlags.HOST_LOST), 2.0)
    sim.firmware.set_link(True)
    assert wait_until(lambda: not robot.lost, 2.0)
    assert wait_until(lambda: not sim.firmware.status & StatusFlags.HELLO_NEEDED, 2.0)
    home = Kinematics().home_motor_angles_rad
    assert robot.command_motor_angles(home, wait_ack=True) >= 0


def _stall_reader_once(robot: SerialRobot, seconds: float) -> threading.Event:
    """The link's reader thread sleeps ``seconds`` the next time it reaches its watchdog check, as a reader
    kept off the CPU (or the interpreter lock) would: the device goes on sending meanwhile. Set when done."""
    done = threading.Event()
    original = robot._watchdog
    armed = {"on": True}

    def late(now: float) -> None:
        if armed["on"] and threading.current_thread() is robot._thread:
            armed["on"] = False
            time.sleep(seconds)
            original(time.monotonic())
            done.set()
            return
        original(now)

    robot._watchdog = late  # type: ignore[method-assign]
    return done


def test_a_reader_late_by_200_ms_while_the_device_kept_sending_is_not_a_lost_link(wait_until: Wait) -> None:
    """H9: the watchdog judges the link by whether telemetry waited in the port when the reader ran, not by
    the reader's own gap: a reader 200 ms late with the device streaming declares nothing."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        events: list[RobotEvent] = []
        robot.add_event_listener(events.append)
        time.sleep(0.2)
        done = _stall_reader_once(robot, 0.2)
        assert done.wait(2.0)
        time.sleep(0.1)
        assert not robot.lost and robot.stats.lost_events == 0 and not [e for e in events if e.kind == EventKind.LOST]
        assert robot.stats.late_reads >= 1 and robot.stats.late_read_max_s >= 0.19
        robot.command_motor_angles(Kinematics().home_motor_angles_rad)  # commands taken throughout


@pytest.mark.expect_log(r"lost: no telemetry")
def test_a_device_that_stopped_is_lost_at_once_when_a_late_reader_runs(wait_until: Wait) -> None:
    """H9, the safe side: when the device really went silent, a late reader declares the robot lost as soon
    as it runs (nothing waits in the port), not a watchdog period later."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        time.sleep(0.2)
        dev.telemetry = False
        done = _stall_reader_once(robot, 0.2)
        assert done.wait(2.0)
        assert robot.lost and robot.stats.lost_events == 1  # declared in the very check after the stall
        with pytest.raises(RobotLostError):
            robot.command_motor_angles(Kinematics().home_motor_angles_rad)


@pytest.mark.expect_log(r"lost: no telemetry")
def test_a_device_that_stopped_is_lost_within_the_watchdog_of_a_reader_on_time(wait_until: Wait) -> None:
    """H2: a silent device is declared lost 100 ms after its last telemetry (plus one 5 ms read)."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        time.sleep(0.2)
        dev.telemetry = False
        t_stop = time.monotonic()
        assert wait_until(lambda: robot.lost, 1.0, period_s=0.001)
        assert time.monotonic() - t_stop < 0.1 + 0.06  # a loaded 2-core machine: a little slack on top


@pytest.mark.expect_log(r"lost: no telemetry")
def test_bytes_that_are_not_telemetry_do_not_keep_a_silent_device_alive(wait_until: Wait) -> None:
    """H9: only telemetry with a pose shows the link alive. A device whose telemetry stopped while it floods
    the line with heartbeats (always something waiting in the port) is still lost within the watchdog."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        time.sleep(0.2)
        stop = threading.Event()
        beat = protocol.encode_packet(protocol.Heartbeat(time_us=1), 0)

        def flood() -> None:
            seq = 1
            while not stop.is_set():
                with contextlib.suppress(OSError):
                    os.write(dev.master, protocol.encode_packet(protocol.Heartbeat(time_us=seq), seq & 0xFFFF))
                seq += 1

        assert beat
        t = threading.Thread(target=flood, daemon=True)
        dev.telemetry = False
        t_stop = time.monotonic()
        t.start()
        try:
            assert wait_until(lambda: robot.lost, 1.0, period_s=0.001)
            assert time.monotonic() - t_stop < 0.1 + 0.1
            assert robot.stats.heartbeats > 10  # the flood did arrive
        finally:
            stop.set()
            t.join(2.0)


def test_a_writer_late_after_its_bytes_went_out_is_not_a_write_timeout(monkeypatch: pytest.MonkeyPatch) -> None:
    """H9: a thread kept off the CPU (or the interpreter lock) for 300 ms just after writing every byte of a
    setpoint did not time out: pyserial's write checked the wall clock after the write and raised "the device
    did not accept data for 200 ms" on a loaded host. Only time spent waiting for a full port counts."""
    import device.serial as link

    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        real_write = os.write
        main = threading.current_thread()
        late = {"left": 1}

        def write_then_stall(fd: int, data: bytes) -> int:
            n = real_write(fd, data)
            if threading.current_thread() is main and late["left"]:
                late["left"] -= 1
                time.sleep(0.3)  # all written; the thread gets the CPU back 300 ms later
            return n

        monkeypatch.setattr(link.os, "write", write_then_stall)
        robot.command_motor_angles(Kinematics().home_motor_angles_rad)
        assert late["left"] == 0 and robot.stats.write_errors == 0


@pytest.mark.expect_log(r"lost: no telemetry")
def test_a_device_that_takes_no_bytes_still_times_the_write_out() -> None:
    """The safe side of H9: a port that stays full (the device stopped reading) fails the write after the
    write timeout (``RobotLostError``), it does not block the control loop."""
    with ScriptedDevice() as dev, SerialRobot(SerialRobotConfig(port=dev.port, write_timeout_s=0.1)) as robot:
        dev._stop.set()  # the device stops reading (and sending)
        dev._thread.join(2.0)
        home = Kinematics().home_motor_angles_rad
        t0 = time.monotonic()
        with pytest.raises(RobotLostError):
            while time.monotonic() - t0 < 10.0:
                robot.command_motor_angles(home)
        assert robot.stats.write_errors >= 1


def test_the_1_1_host_works_with_a_1_0_device(wait_until: Wait) -> None:
    """Section 8, *Versions*: the host says HELLO(1, 1); a device that answers 1.0 and never sets the bits 1.1
    added (NO_SETPOINT, HELLO_NEEDED) is connected and commanded, and the host does not ask for HELLO again
    (H8 has nothing to see)."""
    with ScriptedDevice(minor=0) as dev, SerialRobot(SerialRobotConfig(port=dev.port)) as robot:
        hellos = [p.message for p in dev.packets if isinstance(p.message, protocol.Hello)]
        assert hellos and (hellos[0].major, hellos[0].minor) == (1, 1)
        assert robot._hello is not None and robot._hello.minor == 0
        home = Kinematics().home_motor_angles_rad
        dev.ack_result = int(protocol.AckResult.OK)
        robot.command_motor_angles(home, wait_ack=True)
        time.sleep(0.3)
        assert not robot.lost
        assert len([p for p in dev.packets if isinstance(p.message, protocol.Hello)]) == len(hellos)
