"""The safety envelope holding each limit against the simulated robot."""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from device import frames
from device.base import EStopError, EventKind, RobotEvent, RobotLostError, SafetyStopError, UnreachablePoseError
from device.safety import SafeRobot, SafetyLimits
from device.serial import SerialRobot
from device.sim.robot import SimRobot

Wait = Callable[..., bool]


@pytest.fixture
def safe(robot: SerialRobot) -> Iterator[SafeRobot]:
    with SafeRobot(robot) as s:
        yield s


def _offset(safe: SafeRobot, *v: float) -> np.ndarray:
    return safe.home_base_from_probe @ frames.pose_from_vector(np.array(v, dtype=float))


def _stream(safe: SafeRobot, target: np.ndarray, duration_s: float, period_s: float = 0.01) -> list:
    sent = []
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        sent.append(safe.command(target))
        time.sleep(period_s)
    return sent


def test_in_envelope_command_goes_out_unchanged(safe: SafeRobot) -> None:
    target = safe.state().base_from_probe
    sent = safe.command(target)
    assert not sent.clamped
    assert np.allclose(sent.base_from_probe, target)


@pytest.mark.expect_log(r"safety clamp")
def test_workspace_clamp_holds_and_is_logged(
    safe: SafeRobot, sim: SimRobot, caplog: pytest.LogCaptureFixture, wait_until: Wait
) -> None:
    target = _offset(safe, 0.0, 40.0, 0.0, 0.0, 0.0, math.radians(20))
    with caplog.at_level(logging.WARNING, logger="device.safety"):
        sent = _stream(safe, target, 2.2)
    assert all("workspace" in s.clamps for s in sent)
    home_y = safe.home_base_from_probe[1, 3]
    ys = [s.base_from_probe[1, 3] - home_y for s in sent]
    assert max(ys) <= 25.0 + 1e-9
    assert ys[-1] == pytest.approx(25.0, abs=1e-6)
    rz = frames.rotvec_from_rotation(sent[-1].base_from_probe[:3, :3])[2]
    assert rz == pytest.approx(math.radians(10), abs=1e-9)
    assert wait_until(lambda: sim.true_base_from_probe()[1, 3] - home_y > 24.99, 1.0)
    assert sim.true_base_from_probe()[1, 3] - home_y <= 25.0 + 1e-3
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("workspace y +40.00 mm -> +25.00 mm" in m for m in messages)
    assert any("tilt z" in m for m in messages)
    assert 1 <= sum("workspace" in m for m in messages) <= 5  # a streak is summarised, not logged per command


def test_velocity_and_acceleration_limits_hold(safe: SafeRobot, sim: SimRobot) -> None:
    lim = safe.limits
    assert sim.firmware is not None
    target = _offset(safe, 0.0, 20.0, 0.0, 0.0, 0.0, 0.0)
    sent = _stream(safe, target, 1.4)
    assert any("velocity" in s.clamps for s in sent) and any("acceleration" in s.clamps for s in sent)
    t = np.array([s.t_s for s in sent])
    p = np.array([s.base_from_probe[:3, 3] for s in sent])
    dt = np.clip(np.diff(t), 1e-3, lim.max_dt_s)
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    assert v.max() <= lim.max_speed_mm_s * (1 + 1e-9)
    vel = np.diff(p, axis=0) / dt[:, None]
    acc = np.linalg.norm(np.diff(vel, axis=0), axis=1) / dt[1:]
    assert acc.max() <= lim.max_accel_mm_s2 * (1 + 1e-6)
    # It gets there, without overshooting by more than a_max·dt².
    assert frames.pose_error(sent[-1].base_from_probe, target)[0] < 1e-6
    assert (p[:, 1] - safe.home_base_from_probe[1, 3]).max() <= 20.0 + lim.max_accel_mm_s2 * lim.max_dt_s**2
    # And the robot itself: it never gets ahead of what was sent, and moves no faster than the limit over
    # windows of 25 ticks (100 ms); within one setpoint interval the motors' step response is faster than the
    # ramp. Windows where the simulator's thread stalled (a loaded machine) are skipped: after a stall the
    # simulated motors catch up with setpoints a real-time firmware would have followed as they came.
    hist = sim.firmware.history()
    ht = np.array([h.t_s for h in hist]) + sim.firmware.start_monotonic_s
    hy = np.array([h.base_from_probe[1, 3] for h in hist])
    last_sent = np.searchsorted(t, ht, side="right") - 1  # the newest setpoint sent by each tick
    sent_y = np.where(last_sent >= 0, p[np.clip(last_sent, 0, None), 1], p[0, 1])
    assert np.all(hy <= np.maximum.accumulate(sent_y) + 0.01)
    hp = np.array([h.base_from_probe[:3, 3] for h in hist])
    hv = np.linalg.norm(hp[25:] - hp[:-25], axis=1) / (ht[25:] - ht[:-25])
    gaps = np.diff(ht)
    stalled = np.array([gaps[i : i + 25].max() > 0.012 for i in range(len(hv))])
    assert (~stalled).sum() > 50
    assert hv[~stalled].max() <= lim.max_speed_mm_s * 1.2


def test_angular_velocity_limit_holds(safe: SafeRobot) -> None:
    lim = safe.limits
    target = _offset(safe, 0.0, 0.0, 0.0, 0.0, math.radians(9), 0.0)
    sent = _stream(safe, target, 0.8)
    assert any("angular velocity" in s.clamps for s in sent)
    t = np.array([s.t_s for s in sent])
    ang = [
        frames.rotation_angle(b.base_from_probe[:3, :3] @ a.base_from_probe[:3, :3].T)
        for a, b in itertools.pairwise(sent)
    ]
    w = np.array(ang) / np.clip(np.diff(t), 1e-3, lim.max_dt_s)
    assert w.max() <= lim.max_angular_speed_rad_s * (1 + 1e-9)
    assert frames.pose_error(sent[-1].base_from_probe, target)[1] < 1e-6


@pytest.mark.expect_log(r"SAFETY STOP: contact force", r"retracted", r"cleared by the operator")
def test_force_spike_stops_and_retracts(
    safe: SafeRobot, sim: SimRobot, caplog: pytest.LogCaptureFixture, wait_until: Wait
) -> None:
    assert sim.firmware is not None
    events: list[RobotEvent] = []
    safe.add_event_listener(events.append)
    z0 = sim.true_base_from_probe()[2, 3]
    with caplog.at_level(logging.WARNING, logger="device.safety"):
        sim.firmware.add_force_disturbance(15.0, 0.6)  # ~8 N contact + 15 N: the patient pushes back
        assert wait_until(lambda: safe.fault is not None, 0.5)
    assert "contact force" in (safe.fault or "")
    assert any(e.kind == EventKind.SAFETY_STOP for e in events)
    assert wait_until(lambda: bool(safe.retract_commands), 0.5)  # sent by the reader thread just after the stop
    assert safe.retract_commands[0].base_from_probe[2, 3] == pytest.approx(z0 - 5.0, abs=0.05)  # along -z_E
    assert wait_until(lambda: sim.true_base_from_probe()[2, 3] < z0 - 4.9, 1.0)  # lifted 5 mm off
    with pytest.raises(SafetyStopError, match="clear_fault"):
        safe.command(safe.state().base_from_probe)
    assert any("SAFETY STOP" in r.getMessage() for r in caplog.records)
    # While the push lasts (15 N even lifted off the skin), the stop cannot be cleared; after it, it can.
    with pytest.raises(SafetyStopError, match="still"):
        safe.clear_fault()
    assert wait_until(lambda: safe.state().force_n < 1.0, 1.5)
    safe.clear_fault()
    assert safe.fault is None
    safe.command(safe.state().base_from_probe)


@pytest.mark.expect_log(r"SAFETY STOP: contact force", r"retracted")
def test_pushing_into_the_skin_trips_the_force_limit(safe: SafeRobot, sim: SimRobot, wait_until: Wait) -> None:
    """Descending along z_E: the flat skin's force rises past 12 N and the envelope backs off."""
    target = _offset(safe, 0.0, 0.0, 8.0, 0.0, 0.0, 0.0)
    with pytest.raises(SafetyStopError, match="contact force"):
        _stream(safe, target, 3.0)
    assert wait_until(lambda: bool(safe.retract_commands), 0.5)
    tripped_z = safe.retract_commands[0].base_from_probe[2, 3] + safe.limits.retract_mm
    assert tripped_z < safe.home_base_from_probe[2, 3] + 8.0  # stopped before reaching the target
    assert wait_until(lambda: safe.state().force_n < 2.0, 1.0)  # 5 mm back from ~12 N: nearly lifted off


@pytest.mark.expect_log(r"lost: no telemetry", r"SAFETY STOP: link lost", r"cleared by the operator",
                        r"telemetry back", r"HELLO_NEEDED")
def test_lost_link_is_a_safety_stop(safe: SafeRobot, sim: SimRobot, wait_until: Wait) -> None:
    assert sim.firmware is not None
    sim.firmware.set_link(False)
    assert wait_until(lambda: safe.fault == "link lost", 1.0)
    with pytest.raises((RobotLostError, SafetyStopError)):
        safe.command(safe.home_base_from_probe)
    with pytest.raises(RobotLostError):
        safe.clear_fault()
    sim.firmware.set_link(True)
    assert wait_until(lambda: not safe.lost, 1.0)
    with pytest.raises(SafetyStopError, match="link lost"):
        safe.command(safe.home_base_from_probe)
    safe.clear_fault()
    safe.command(safe.state().base_from_probe)


@pytest.mark.expect_log(r"e-stop")
def test_estop_refuses_until_reset(safe: SafeRobot, wait_until: Wait) -> None:
    safe.estop("operator pressed the key")
    with pytest.raises(EStopError):
        safe.command(safe.home_base_from_probe)
    safe.reset_estop()
    sent = safe.command(safe.state().base_from_probe)
    assert not sent.clamped


def test_unreachable_in_a_wide_envelope_sends_nothing(robot: SerialRobot, sim: SimRobot) -> None:
    assert sim.firmware is not None
    wide = SafetyLimits(z_mm=(-100.0, 100.0), max_speed_mm_s=1e6, max_accel_mm_s2=1e9)
    with SafeRobot(robot, wide) as safe:
        n = sim.firmware.stats.setpoints
        with pytest.raises(UnreachablePoseError):
            safe.command(_offset(safe, 0.0, 0.0, -60.0, 0.0, 0.0, 0.0))
        time.sleep(0.03)
        assert sim.firmware.stats.setpoints == n


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"y_mm": (5.0, 25.0)}, "low <= 0 <= high"),
        ({"force_limit_n": 0.0}, "force_limit_n"),
        ({"max_speed_mm_s": -1.0}, "max_speed_mm_s"),
        ({"retract_mm": -1.0}, "retract_mm"),
        ({"tilt_rad": 1.0}, "tilt"),
    ],
)
def test_bad_limits_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SafetyLimits(**kwargs)  # type: ignore[arg-type]
