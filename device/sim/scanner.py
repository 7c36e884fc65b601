"""The simulated scanner in its own process, as a real ultrasound scanner is its own device.

Rendering a frame is hundreds of numpy operations; in the console's process they queue for the interpreter
lock behind the control loop, the serial link, detection and logging, and the frame rate collapses. Here a
child process renders the neck (its own copy: same seed, same physiology clock) at the probe's true pose,
read from the simulated firmware's shared memory (``device.sim.process``), and writes each frame into a ring
of shared-memory slots; ``SimFrameSource`` copies the newest one out.

Slot layout (float64 header, then the uint8 image): ``[seq, index, t_sim, pose (16)]``, the image. ``seq`` is
odd while a slot is being written. The block's last 8 bytes hold the frame rate the parent asks for (float64; 0:
the rate the child was started with). The child renders the image alone (``SimNeck.render_image``): the console
records what a scanner shows, and the truth's masks and IMT column were a tenth of each frame's cost.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import subprocess
import sys
import time
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

_SLOTS = 4
_HEADER = 19  # seq, index, t_sim, pose (16)
_POSE_SLOTS = 18  # device.sim.process: seq, base_from_probe (16), force


def _layout(rows: int, cols: int) -> tuple[int, int]:
    header_bytes = 8 + _HEADER * 8  # a global frame counter, then the slot header
    slot = _HEADER * 8 + rows * cols
    return header_bytes, slot


def _read_pose(arr: np.ndarray) -> np.ndarray | None:
    for _ in range(100):
        c0 = arr[0]
        if c0 > 0 and c0 % 2 == 0:
            pose = arr[1:17].copy()
            if arr[0] == c0:
                return pose.reshape(4, 4)
        time.sleep(0.0002)
    return None


def _child(args: dict[str, Any]) -> None:
    from device.lifeline import die_with_parent
    from device.sim.neck import SimNeck

    die_with_parent(int(args["parent_pid"]))  # also while the neck is being built, before the loop's own check

    neck = SimNeck(**args["neck_args"])
    rows, cols = neck.image_shape
    pose_shm = SharedMemory(name=args["pose_shm"])
    frames_shm = SharedMemory(name=args["frames_shm"])
    with contextlib.suppress(Exception):  # the parent owns both blocks
        from multiprocessing import resource_tracker

        resource_tracker.unregister(pose_shm._name, "shared_memory")  # type: ignore[attr-defined]
        resource_tracker.unregister(frames_shm._name, "shared_memory")  # type: ignore[attr-defined]
    pose_arr = np.ndarray((_POSE_SLOTS,), dtype=np.float64, buffer=pose_shm.buf)
    counter = np.ndarray((1,), dtype=np.int64, buffer=frames_shm.buf)
    header_bytes, slot_bytes = _layout(rows, cols)
    wanted = np.ndarray((1,), dtype=np.float64, buffer=frames_shm.buf, offset=header_bytes + _SLOTS * slot_bytes)
    base_period = 1.0 / float(args["fps"])
    start = float(args["start_monotonic_s"])
    parent = int(args["parent_pid"])
    neck.render_image(neck.home_pose(), 0.0)  # build the lattice and tables before the first timed frame
    index = 0
    next_t = time.monotonic()
    while os.getppid() == parent:
        fps = float(wanted[0])
        period = 1.0 / fps if fps > 0 else base_period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pose = _read_pose(pose_arr)
        if pose is None:
            next_t = time.monotonic() + period
            continue
        t_sim = time.monotonic() - start
        image = neck.render_image(pose, t_sim)
        slot = index % _SLOTS
        base = 8 + slot * slot_bytes
        head = np.ndarray((_HEADER,), dtype=np.float64, buffer=frames_shm.buf, offset=base)
        plane = np.ndarray((rows, cols), dtype=np.uint8, buffer=frames_shm.buf, offset=base + _HEADER * 8)
        head[0] += 1.0  # odd: writing
        head[1] = index
        head[2] = t_sim
        head[3:19] = pose.reshape(-1)
        plane[:] = image
        head[0] += 1.0
        counter[0] = index + 1
        index += 1
        next_t = max(next_t + period, time.monotonic())


class ScannerProcess:
    """Renders the simulated neck in a child process into shared memory (see the module docstring)."""

    def __init__(self, *, neck_args: dict[str, Any], pose_shm: str, start_monotonic_s: float, fps: float,
                 shape: tuple[int, int]) -> None:
        self.neck_args = neck_args
        self.pose_shm = pose_shm
        self.start_monotonic_s = start_monotonic_s
        self.fps = fps
        self.shape = shape
        self._shm: SharedMemory | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._last = 0
        self._last_arrival: float | None = None
        self._interval = 1.0 / max(fps, 1e-3)  # between frames, as seen (an average)

    def start(self) -> None:
        rows, cols = self.shape
        header, slot = _layout(rows, cols)
        from device.lifeline import new_shared_memory

        self._shm = new_shared_memory(header + _SLOTS * slot + 8)
        np.ndarray((1,), dtype=np.int64, buffer=self._shm.buf)[0] = 0
        self._wanted_fps()[0] = 0.0
        for k in range(_SLOTS):
            np.ndarray((_HEADER,), dtype=np.float64, buffer=self._shm.buf, offset=8 + k * slot)[:] = 0.0
        args = {"neck_args": self.neck_args, "pose_shm": self.pose_shm, "frames_shm": self._shm.name,
                "start_monotonic_s": self.start_monotonic_s, "fps": self.fps, "parent_pid": os.getpid()}
        self._proc = subprocess.Popen([sys.executable, "-m", "device.sim.scanner"], stdin=subprocess.PIPE)
        assert self._proc.stdin is not None
        self._proc.stdin.write(pickle.dumps(args))
        self._proc.stdin.close()
        log.info("simulated scanner rendering in process %d", self._proc.pid)

    def stop(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
            self._proc = None
        if self._shm is not None:
            with contextlib.suppress(Exception):
                self._shm.close()
                self._shm.unlink()
            self._shm = None

    def _wanted_fps(self) -> np.ndarray:
        assert self._shm is not None
        header, slot = _layout(*self.shape)
        return np.ndarray((1,), dtype=np.float64, buffer=self._shm.buf, offset=header + _SLOTS * slot)

    def set_fps(self, fps: float | None) -> None:
        """Render at ``fps`` from now on (None: the rate it was started with)."""
        if self._shm is not None:
            self._wanted_fps()[0] = 0.0 if fps is None else float(fps)

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def newest(self, timeout_s: float, stop: Any = None) -> tuple[int, float, np.ndarray, np.ndarray] | None:
        """The newest frame not returned before: (index, t_sim, pose, image); None on timeout."""
        if self._shm is None:
            raise RuntimeError("the simulated scanner is not running")
        rows, cols = self.shape
        _, slot_bytes = _layout(rows, cols)
        counter = np.ndarray((1,), dtype=np.int64, buffer=self._shm.buf)
        deadline = time.monotonic() + timeout_s
        # The next frame is not due before about three quarters of the usual interval: sleep until then rather
        # than polling every 2 ms (each poll takes the console's interpreter lock from its other threads).
        if self._last_arrival is not None:
            wake = min(self._last_arrival + 0.75 * self._interval, deadline)
            while not (stop is not None and stop.is_set()):
                left = wake - time.monotonic()
                if left <= 0:
                    break
                time.sleep(min(left, 0.01))
        while True:
            n = int(counter[0])
            if n > self._last:
                slot = (n - 1) % _SLOTS
                base = 8 + slot * slot_bytes
                head = np.ndarray((_HEADER,), dtype=np.float64, buffer=self._shm.buf, offset=base)
                plane = np.ndarray((rows, cols), dtype=np.uint8, buffer=self._shm.buf, offset=base + _HEADER * 8)
                s0 = head[0]
                if s0 % 2 == 0:
                    h = head.copy()
                    image = plane.copy()
                    if head[0] == s0:
                        self._last = n
                        now = time.monotonic()
                        if self._last_arrival is not None:
                            self._interval += 0.2 * (min(now - self._last_arrival, 1.0) - self._interval)
                        self._last_arrival = now
                        return int(h[1]), float(h[2]), h[3:19].reshape(4, 4), image
            if time.monotonic() > deadline or (stop is not None and stop.is_set()):
                return None
            if self._proc is not None and self._proc.poll() is not None:
                raise RuntimeError(f"the simulated scanner process ended (exit code {self._proc.returncode})")
            time.sleep(0.001)


if __name__ == "__main__":  # the child: python -m device.sim.scanner, its arguments pickled on stdin
    _child(pickle.loads(sys.stdin.buffer.read()))
