"""Pose at a frame's time: lerp + SLERP between samples, gaps, ranges, per-source time offsets."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from device import frames
from device.base import Frame, PoseTimeError
from device.safety import SafeRobot
from device.serial import SerialRobot
from device.sim.robot import SimRobot
from device.timesync import ClockSync, PoseBuffer, interpolate_pose, pose_at


def _pose(t: float) -> np.ndarray:
    """A smooth test trajectory: 20 mm/s along y, rotating 0.2 rad/s about z."""
    return frames.transform(frames.rotation_from_rotvec([0, 0, 0.2 * t]), [1.0, 20.0 * t, 160.0])


def test_interpolation_endpoints_and_midpoint() -> None:
    A = frames.transform(frames.rotation_from_rotvec([0, 0, 0.0]), [0, 0, 0])
    B = frames.transform(frames.rotation_from_rotvec([0, 0, 0.8]), [10, -4, 2])
    assert np.allclose(interpolate_pose(A, B, 0.0), A, atol=1e-12)
    assert np.allclose(interpolate_pose(A, B, 1.0), B, atol=1e-12)
    M = interpolate_pose(A, B, 0.25)
    assert np.allclose(M[:3, 3], [2.5, -1.0, 0.5])
    assert np.allclose(frames.rotvec_from_rotation(M[:3, :3]), [0, 0, 0.2], atol=1e-12)


def test_pose_at_matches_a_constant_rate_trajectory() -> None:
    t = np.linspace(0.0, 1.0, 201)
    poses = np.stack([_pose(x) for x in t])
    for q in (0.0, 0.0123, 0.5, 0.7777, 1.0):
        dt, dr = frames.pose_error(pose_at(t, poses, q), _pose(q))
        assert dt < 1e-9 and dr < 1e-9


def test_pose_at_refuses_outside_and_across_gaps() -> None:
    t = np.array([0.0, 0.01, 0.5, 0.51])
    poses = np.stack([_pose(x) for x in t])
    with pytest.raises(PoseTimeError, match="samples cover"):
        pose_at(t, poses, -0.001)
    with pytest.raises(PoseTimeError, match="samples cover"):
        pose_at(t, poses, 0.6)
    with pytest.raises(PoseTimeError, match="gap"):
        pose_at(t, poses, 0.2, max_gap_s=0.1)
    pose_at(t, poses, 0.2)  # no gap limit: interpolates


def test_buffer_ignores_out_of_order_samples_and_uses_the_offset() -> None:
    buf = PoseBuffer(capacity=100, max_gap_s=0.05)
    with pytest.raises(PoseTimeError, match="no pose samples"):
        buf.pose_at(0.0)
    for i in range(50):
        buf.append(10.0 + i * 0.004, _pose(i * 0.004))
    buf.append(10.0, _pose(5.0))  # older than the last: ignored
    assert len(buf) == 50
    frame = Frame(image=np.zeros((4, 4), np.uint8), t_s=10.1, index=0, source="test")
    # The source stamps 30 ms late: its offset -0.03 s brings the frame back onto the pose clock.
    got = buf.pose_for_frame(frame, time_offset_s=-0.03)
    assert frames.pose_error(got, _pose(0.07))[0] < 1e-9
    assert buf.span_s == pytest.approx((10.0, 10.196))


def test_buffer_is_bounded() -> None:
    buf = PoseBuffer(capacity=10)
    for i in range(100):
        buf.append(float(i), np.eye(4))
    assert len(buf) == 10 and buf.span_s == (90.0, 99.0)


def test_buffer_from_a_live_robot_agrees_with_the_true_pose(robot: SerialRobot, sim: SimRobot) -> None:
    """A 30 mm/s move through the safety envelope; poses looked up at the firmware's true tick times."""
    assert sim.firmware is not None
    buf = PoseBuffer()
    stop = buf.attach(robot)
    with SafeRobot(robot) as safe:
        target = safe.home_base_from_probe @ frames.translation(0.0, 12.0, 0.0)
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            safe.command(target)
            time.sleep(0.01)
    stop()
    start = sim.firmware.start_monotonic_s
    # The device clock mapped onto the host's: off by the least transport delay only (well under 5 ms).
    assert buf.clock is not None and 0.0 <= buf.clock.offset_s - start < 0.005
    errors = []
    for h in sim.firmware.history():
        with contextlib.suppress(PoseTimeError):
            errors.append(frames.pose_error(buf.pose_at(start + h.t_s), h.base_from_probe)[0])
    # ~150 ticks in the 0.6 s move; a loaded 2-core machine starves the in-process firmware of some (97 seen
    # with two test suites running side by side), which costs samples, not accuracy.
    assert len(errors) > 60
    # Whatever the host's arrival jitter: at 30 mm/s, a 1 ms residual offset is 0.03 mm, quantisation ~2 µm.
    assert max(errors) < 0.08
    assert float(np.median(errors)) < 0.03


def test_clock_sync_takes_the_least_delayed_sample_and_follows_restarts() -> None:
    cs = ClockSync(window_s=1.0)
    rng = np.random.default_rng(0)
    for i in range(500):
        dev = i * 0.004
        host = 100.0 + dev + 0.0002 + float(rng.exponential(0.003))  # transport + scheduling delay
        cs.update(host, dev)
    assert cs.offset_s == pytest.approx(100.0002, abs=2e-4)
    assert cs.to_host(1.0) == pytest.approx(101.0002, abs=2e-4)
    cs.update(200.0, 0.0)  # the device restarted: its clock went back to 0
    assert cs.offset_s == pytest.approx(200.0)
    with pytest.raises(PoseTimeError):
        _ = ClockSync().offset_s


def test_bad_buffer_settings() -> None:
    with pytest.raises(ValueError, match="capacity"):
        PoseBuffer(capacity=1)
    with pytest.raises(ValueError, match="max_gap_s"):
        PoseBuffer(max_gap_s=0.0)
