"""``console.app``'s one system builder (``assembled_system``) behind both entry points: ``hardware_system`` on a
robot's serial port and a capture source, here the simulated firmware's pseudo-terminal and a video file (the
demo's ``simulated_system`` is run by tests/console/test_session.py and the others)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from console.app import hardware_system
from console.session import State
from device.base import DeviceNotFoundError
from device.sim.robot import SimRobot, SimRobotConfig


def _video(path: Path, n: int = 20) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (64, 48))
    assert writer.isOpened()
    for i in range(n):
        img = np.full((48, 64, 3), 10 + 10 * i, np.uint8)
        img[20:28, 30:34] = 255
        writer.write(img)
    writer.release()
    return path


@pytest.mark.slow
@pytest.mark.expect_log(r"learned CCA detector unavailable", r"no pose for a frame \(telemetry late\?\)",
                        r"a frame older than the first robot telemetry was not recorded",
                        # The simulated robot runs in this test's process: on a busy host it can go silent for
                        # 100 ms, and the link is then (rightly) lost and recovers. That is tested on its own
                        # (tests/device); here it is the wiring that is checked, and it is.
                        r"lost: no telemetry for 100 ms", r"SAFETY STOP: link lost", r"FAULT: .*link lost",
                        r"FAULT: .*no telemetry for 100 ms", r"telemetry back; the link has recovered")
def test_hardware_system_runs_a_session_on_a_port_and_a_capture(tmp_path: Path) -> None:
    video = _video(tmp_path / "bmode.avi")
    out = tmp_path / "hw.rrd"
    with SimRobot(SimRobotConfig(subject=None)) as sim, hardware_system(
            port=sim.port, capture=str(video), mm_per_px=0.1, subject_id="subject-7", out=out, live=False,
            analyze=False, loop_video=True, time_offset_s=0.01) as system:
        s = system.session
        assert s.state is State.TELEOP and system.sim is None
        deadline = time.monotonic() + 10.0
        while system.streamer.stats.frames_disk < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert system.streamer.stats.frames_disk >= 5
        meta = system.streamer.meta
        geometry = {k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in dataclasses.asdict(sim.config.geometry).items()}
    assert list(meta) == ["mm_per_row", "mm_per_col", "rows", "cols", "frame_rate_hz", "subject_id",
                          "software_version", "source", "geometry", "calibration"]
    assert (meta["rows"], meta["cols"], meta["mm_per_row"], meta["mm_per_col"]) == (48, 64, 0.1, 0.1)
    assert meta["subject_id"] == "subject-7" and meta["frame_rate_hz"] == pytest.approx(30.0)
    assert meta["source"] == {"kind": "robot", "port": sim.port, "capture": str(video)}
    assert meta["geometry"] == geometry and meta["calibration"] == {"time_offset_s": 0.01}
    assert out.is_file() and out.stat().st_size > 1000
    assert not s.robot.is_connected and not system.frames.is_connected  # closed on exit


def test_hardware_system_refuses_a_missing_capture_before_any_recording(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFoundError, match="not found"), hardware_system(
            port="/nonexistent/tty", capture=str(tmp_path / "missing.avi"), mm_per_px=0.1, subject_id="s",
            out=tmp_path / "x.rrd", live=False, analyze=False):
        pytest.fail("the session started without its capture")
    assert not (tmp_path / "x.rrd").exists()
