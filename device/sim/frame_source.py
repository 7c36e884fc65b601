"""Frames of the simulated neck, rendered at the probe's true pose and the simulation's time.

The pose is the firmware's TRUE pose (not the host's estimate from quantised encoders and a noisy IMU), so
``frame.true_base_from_probe`` and ``frame.truth`` are exact ground truth for everything downstream. A frame
is stamped with the host monotonic time of the scene it shows plus ``latency_s`` (a real capture chain
delivers and stamps frames late; ``time_offset_s = -latency_s`` is then the right calibration).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

from device.base import DeviceError, Frame, ThreadedFrameSource
from device.sim.robot import SimRobot
from device.sim.scanner import ScannerProcess

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SimFrameSourceConfig:
    fps: float | None = None
    """Frame rate; default the simulated scanner's (``ImageConfig.frame_rate_hz``); rendering caps it."""
    latency_s: float = 0.0
    """Delay between the scene and the frame's timestamp."""
    time_offset_s: float = 0.0
    separate_process: bool = False
    """Render in a child process (``device.sim.scanner``); needs a SimRobot whose firmware runs in its own
    process. Frames then carry the true pose and no ``truth`` object (the masks stay in the child)."""

    def __post_init__(self) -> None:
        if self.fps is not None and not (math.isfinite(self.fps) and 0 < self.fps <= 200):
            raise ValueError(f"SimFrameSourceConfig.fps must be within 0..200 Hz, got {self.fps}")
        if not (math.isfinite(self.latency_s) and 0 <= self.latency_s <= 1.0):
            raise ValueError(f"SimFrameSourceConfig.latency_s must be within 0..1 s, got {self.latency_s}")


class SimFrameSource(ThreadedFrameSource):
    """``FrameSource`` over a started ``SimRobot``'s neck. No rendering until ``connect()``."""

    def __init__(self, sim: SimRobot, config: SimFrameSourceConfig | None = None) -> None:
        super().__init__()
        self.sim = sim
        self.config = config or SimFrameSourceConfig()
        self.name = "simulated B-mode"
        self.time_offset_s = self.config.time_offset_s
        self._period = 0.0
        self._fps = 0.0
        self._next = 0.0
        self._index = 0

    def _open(self) -> None:
        if self.sim.firmware is None or self.sim.neck is None:
            raise DeviceError(
                "simulated frame source needs a started SimRobot with a neck (SimRobotConfig.subject set)"
            )
        fps = self.config.fps or self.sim.neck.config.image.frame_rate_hz
        self._fps = float(fps)
        self._period = 1.0 / fps
        self._next = time.monotonic()
        self._index = 0
        self._scanner: ScannerProcess | None = None
        if self.config.separate_process:
            fw = self.sim.firmware
            if not hasattr(fw, "pose_shm_name"):
                raise DeviceError("a separate scanner process needs SimRobotConfig(separate_process=True)")
            neck = self.sim.neck
            self._scanner = ScannerProcess(
                neck_args={"subject": neck.subject.subject, "config": neck.config,
                           "base_from_patient": neck.base_from_patient},
                pose_shm=fw.pose_shm_name, start_monotonic_s=fw.start_monotonic_s, fps=fps,
                shape=neck.image_shape,
            )
            self._scanner.start()

    def _close(self) -> None:
        scanner = getattr(self, "_scanner", None)
        if scanner is not None:
            scanner.stop()
            self._scanner = None

    def set_frame_rate(self, fps: float | None) -> None:
        """Render at ``fps`` (capped by rendering) from now on; None: the configured rate. The console slows
        the simulated scanner while it analyses a scan: a real scanner costs the host nothing to render."""
        if fps is not None and not (math.isfinite(fps) and 0 < fps <= 200):
            raise ValueError(f"frame rate must be within 0..200 Hz, got {fps}")
        scanner = getattr(self, "_scanner", None)
        if scanner is not None:
            scanner.set_fps(fps)
        elif self._fps > 0:  # connected (before that, connect() sets the configured rate)
            self._period = 1.0 / (fps if fps is not None else self._fps)

    def _grab_from_process(self) -> Frame | None:
        assert self.sim.neck is not None and self.sim.firmware is not None and self._scanner is not None
        while not self._stop.is_set():
            got = self._scanner.newest(0.5, stop=self._stop)  # (the frame carries no truth here)
            if got is None:
                continue
            _, t_sim, pose, image = got
            frame = Frame(
                image=image,
                t_s=self.sim.firmware.start_monotonic_s + t_sim + self.config.latency_s,
                index=self._index,
                source=self.name,
                mm_per_row=self.sim.neck.mm_per_row,
                mm_per_col=self.sim.neck.mm_per_col,
                device_t_s=t_sim,
                true_base_from_probe=pose,
            )
            self._index += 1
            return frame
        return None

    def _grab(self) -> Frame | None:
        if getattr(self, "_scanner", None) is not None:
            return self._grab_from_process()
        fw, neck = self.sim.firmware, self.sim.neck
        if fw is None or neck is None:
            return None  # the simulation was stopped under us: end of stream
        delay = self._next - time.monotonic()
        if delay > 0 and self._stop.wait(delay):
            return None
        t_sim = fw.sim_time_s()
        pose = fw.true_base_from_probe()
        rendered = neck.render(pose, t_sim)
        now = time.monotonic()
        # Keep the cadence, but never queue up frames when rendering is slower than the frame rate.
        self._next = max(self._next + self._period, now)
        frame = Frame(
            image=rendered.image,
            t_s=fw.start_monotonic_s + t_sim + self.config.latency_s,
            index=self._index,
            source=self.name,
            mm_per_row=neck.mm_per_row,
            mm_per_col=neck.mm_per_col,
            device_t_s=t_sim,
            truth=rendered.truth,
            true_base_from_probe=pose,
        )
        self._index += 1
        return frame
