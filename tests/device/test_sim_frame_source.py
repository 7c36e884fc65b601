"""The simulated device with the real simulated neck: contact force and B-mode frames at the true pose."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import numpy as np
import pytest

from device import frames
from device.base import DeviceError, Frame, StaleFrameError
from device.safety import SafeRobot
from device.serial import SerialRobot
from device.sim.frame_source import SimFrameSource, SimFrameSourceConfig
from device.sim.robot import SimRobot, SimRobotConfig
from device.timesync import PoseBuffer


@pytest.fixture(scope="module")
def neck_sim() -> Iterator[SimRobot]:
    with SimRobot(SimRobotConfig(subject=3)) as s:
        assert s.neck is not None
        s.neck.render(s.true_base_from_probe(), 0.0)  # the first render warms up caches (~0.3 s)
        yield s


# A loaded host can starve the in-process link reader past its watchdog: the link drops and comes back.
@pytest.mark.expect_log(r"lost: no telemetry", r"telemetry back", r"HELLO_NEEDED")
def test_force_comes_from_the_neck_at_the_true_pose(neck_sim: SimRobot) -> None:
    with SerialRobot(neck_sim.serial_config()) as robot:
        s = robot.wait_state()
        assert 3.0 < s.force_n < 12.0  # normal contact at 5 mm indentation
        lifted = robot.home_base_from_probe @ frames.translation(0.0, 0.0, -8.0)
        robot.command(lifted)
        time.sleep(0.3)
        assert robot.wait_state().force_n < 0.5  # off the skin
        robot.command(robot.home_base_from_probe)
        time.sleep(0.3)
        assert robot.wait_state().force_n > 3.0


def test_frames_render_at_the_true_pose_with_truth(neck_sim: SimRobot) -> None:
    assert neck_sim.neck is not None
    with SimFrameSource(neck_sim, SimFrameSourceConfig(fps=20.0)) as src:
        f0 = src.read(timeout_s=2.0)
        f1 = src.read(timeout_s=2.0)
        assert f1.index == f0.index + 1 and f1.t_s > f0.t_s
        assert f0.image.shape == neck_sim.neck.image_shape and f0.image.dtype == np.uint8
        assert f0.mm_per_row == neck_sim.neck.mm_per_row
        assert f0.truth is not None and f0.truth.visible
        assert f0.true_base_from_probe is not None
        assert frames.pose_error(f0.true_base_from_probe, neck_sim.true_base_from_probe())[0] < 1e-6
        assert neck_sim.firmware is not None and f0.device_t_s is not None
        assert abs(f0.t_s - (neck_sim.firmware.start_monotonic_s + f0.device_t_s)) < 1e-9
        src.latest(max_age_ms=2000)
        with pytest.raises(StaleFrameError):
            src.latest(max_age_ms=0.001)


def test_demo_loop_pairs_frames_with_interpolated_poses(neck_sim: SimRobot) -> None:
    """The live data flow: robot telemetry into a PoseBuffer, frames paired with the pose at their time."""
    robot_cfg = neck_sim.serial_config(watchdog_s=0.3)  # tolerant of a loaded machine (see conftest.robot)
    with SafeRobot(SerialRobot(robot_cfg)) as robot, SimFrameSource(neck_sim) as src:
        buf = PoseBuffer()
        stop = buf.attach(robot)
        target = robot.home_base_from_probe @ frames.translation(0.0, 4.0, 0.0)
        # Pair for at least 0.6 s and until 5 frames are paired (a loaded machine renders its first frames late:
        # CI once paired none in a fixed 0.6 s), 10 s at most.
        t0 = time.monotonic()
        paired: list[tuple[Frame, np.ndarray]] = []
        while time.monotonic() - t0 < 10.0 and (time.monotonic() - t0 < 0.6 or len(paired) < 5):
            robot.command(target)
            try:
                f = src.latest(max_age_ms=500)
            except StaleFrameError:
                f = None
            if f is not None and (not paired or paired[-1][0].index != f.index):
                with contextlib.suppress(DeviceError):
                    paired.append((f, buf.pose_for_frame(f, src.time_offset_s)))
            time.sleep(0.01)
        stop()
    assert paired
    for f, pose in paired:
        assert f.true_base_from_probe is not None
        assert frames.pose_error(pose, f.true_base_from_probe)[0] < 0.3  # estimate vs truth, while moving


def test_needs_a_neck() -> None:
    with SimRobot(SimRobotConfig(subject=None)) as sim, pytest.raises(DeviceError, match="neck"):
        SimFrameSource(sim).connect()


def test_frame_rate_can_be_lowered_and_restored(neck_sim: SimRobot) -> None:
    src = SimFrameSource(neck_sim, SimFrameSourceConfig(fps=20.0))
    src.set_frame_rate(5.0)  # before connecting: nothing to change yet, and no error
    with pytest.raises(ValueError, match="frame rate"):
        src.set_frame_rate(0.0)
    with src:
        src.read(timeout_s=2.0)
        src.set_frame_rate(4.0)
        src.read(timeout_s=2.0)  # the frame already scheduled at the old rate
        t = [src.read(timeout_s=2.0).t_s for _ in range(3)]
        assert np.min(np.diff(t)) > 0.2  # 4 frames/s: 0.25 s apart
        src.set_frame_rate(None)
        src.read(timeout_s=2.0)
        t = [src.read(timeout_s=2.0).t_s for _ in range(3)]
        assert np.max(np.diff(t)) < 0.2  # back to 20 frames/s (rendering permitting)
