"""The probe pose at a frame's time: interpolation between robot samples, with a per-source time offset.

Translation is interpolated linearly and rotation by SLERP between the two samples around the requested time.
A frame's pose-clock time is ``frame.t_s + time_offset_s`` (the source's temporal calibration: positive when
the source stamps its frames earlier than the moment they show).
"""

from __future__ import annotations

import bisect
import logging
import threading
from collections import deque
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from device.base import Frame, PoseTimeError, Robot, RobotState
from device.frames import Array, interpolate_pose

__all__ = ["ClockSync", "PoseBuffer", "interpolate_pose", "pose_at"]  # interpolate_pose: device.frames

log = logging.getLogger(__name__)


def pose_at(times_s: ArrayLike, poses: ArrayLike, t_s: float, *, max_gap_s: float = np.inf) -> Array:
    """Pose at ``t_s`` from samples ``poses`` (N, 4, 4) at increasing ``times_s`` (N,).

    Raises ``PoseTimeError`` when ``t_s`` is outside the samples or falls in a gap longer than ``max_gap_s``.
    """
    t = np.asarray(times_s, dtype=np.float64)
    P = np.asarray(poses, dtype=np.float64)
    if t.ndim != 1 or P.shape != (t.size, 4, 4):
        raise ValueError(f"need times (N,) and poses (N, 4, 4), got {t.shape} and {P.shape}")
    if t.size == 0:
        raise PoseTimeError("no pose samples yet")
    if not t[0] <= t_s <= t[-1]:
        raise PoseTimeError(
            f"no pose at t = {t_s:.4f} s: samples cover {t[0]:.4f} .. {t[-1]:.4f} s"
            " (is the robot streaming, and is the source's time_offset_s right?)"
        )
    i = int(np.searchsorted(t, t_s, side="right"))
    if i >= t.size:
        return P[-1].copy()
    t0, t1 = t[i - 1], t[i]
    if t1 - t0 > max_gap_s:
        raise PoseTimeError(
            f"no pose at t = {t_s:.4f} s: it falls in a {t1 - t0:.3f} s gap in the pose samples (link lost?)"
        )
    u = 0.0 if t1 == t0 else (t_s - t0) / (t1 - t0)
    return interpolate_pose(P[i - 1], P[i], u)


class ClockSync:
    """Maps a device's clock onto the host's monotonic clock.

    Every sample gives ``host arrival - device stamp`` = clock offset + transport delay (>= 0, jittery: the
    reader thread may be late). The smallest value over the last ``window_s`` is the best estimate of the
    offset alone; the window lets the estimate follow a slow drift between the two crystals. A device clock
    that goes backwards (the device restarted) resets the estimate.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        if not window_s > 0:
            raise ValueError(f"ClockSync window_s must be > 0 s, got {window_s}")
        self.window_s = window_s
        self._mins: deque[tuple[float, float]] = deque()  # (host time, offset), offsets increasing
        self._last_device_t: float | None = None

    @property
    def offset_s(self) -> float:
        """Host time minus device time (s); raises ``PoseTimeError`` before the first sample."""
        if not self._mins:
            raise PoseTimeError("no device time samples yet")
        return self._mins[0][1]

    def update(self, host_t_s: float, device_t_s: float) -> float:
        """Add one (arrival, stamp) pair; returns the stamp in host time."""
        if self._last_device_t is not None and device_t_s < self._last_device_t:
            log.info("device clock went backwards (%.6f -> %.6f s): device restarted?", self._last_device_t,
                     device_t_s)
            self._mins.clear()
        self._last_device_t = device_t_s
        off = host_t_s - device_t_s
        while self._mins and self._mins[-1][1] >= off:
            self._mins.pop()
        self._mins.append((host_t_s, off))
        while self._mins[0][0] < host_t_s - self.window_s:
            self._mins.popleft()
        return device_t_s + self._mins[0][1]

    def to_host(self, device_t_s: float) -> float:
        return device_t_s + self.offset_s


class PoseBuffer:
    """A thread-safe ring of (time, ``base_from_probe``) samples that answers ``pose_at(t)``.

    ``attach(robot)`` fills it from the robot's telemetry. With ``use_device_clock`` (default) a sample's time
    is its device timestamp mapped onto the host clock by ``ClockSync``, which removes the jitter of the
    host's arrival times; otherwise the arrival time itself. Either way it is the frames' clock
    (host monotonic).
    """

    def __init__(self, capacity: int = 2048, *, max_gap_s: float = 0.1, use_device_clock: bool = True) -> None:
        if capacity < 2:
            raise ValueError(f"PoseBuffer capacity must be >= 2, got {capacity}")
        if not max_gap_s > 0:
            raise ValueError(f"PoseBuffer max_gap_s must be > 0 s, got {max_gap_s}")
        self.max_gap_s = max_gap_s
        self.clock: ClockSync | None = ClockSync() if use_device_clock else None
        self._t: deque[float] = deque(maxlen=capacity)
        self._poses: deque[Array] = deque(maxlen=capacity)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._t)

    def append(self, t_s: float, base_from_probe: ArrayLike) -> None:
        """Add a sample; one not after the last is ignored (and logged at DEBUG)."""
        T = np.array(base_from_probe, dtype=np.float64)
        with self._lock:
            if self._t and t_s <= self._t[-1]:
                log.debug("pose sample at %.6f s not after the last (%.6f s): ignored", t_s, self._t[-1])
                return
            self._t.append(float(t_s))
            self._poses.append(T)

    def add_state(self, state: RobotState) -> None:
        t = state.t_s if self.clock is None else self.clock.update(state.t_s, state.device_t_s)
        self.append(t, state.base_from_probe)

    def attach(self, robot: Robot) -> Callable[[], None]:
        """Record every telemetry sample of ``robot``; returns the function that stops it."""
        return robot.add_state_listener(self.add_state)

    @property
    def span_s(self) -> tuple[float, float]:
        with self._lock:
            if not self._t:
                raise PoseTimeError("no pose samples yet")
            return self._t[0], self._t[-1]

    def pose_at(self, t_s: float) -> Array:
        """``base_from_probe`` at host time ``t_s``; ``PoseTimeError`` outside the samples or over a gap."""
        with self._lock:
            n = len(self._t)
            if n == 0:
                raise PoseTimeError("no pose samples yet: is the robot connected and streaming?")
            times = self._t
            if not times[0] <= t_s <= times[-1]:
                raise PoseTimeError(
                    f"no pose at t = {t_s:.4f} s: samples cover {times[0]:.4f} .. {times[-1]:.4f} s"
                    " (wait for newer telemetry, or check the source's time_offset_s)"
                )
            i = bisect.bisect_right(times, t_s)
            if i >= n:
                return self._poses[-1].copy()
            t0, t1 = times[i - 1], times[i]
            P0, P1 = self._poses[i - 1], self._poses[i]
        if t1 - t0 > self.max_gap_s:
            raise PoseTimeError(
                f"no pose at t = {t_s:.4f} s: it falls in a {t1 - t0:.3f} s gap in the telemetry (link lost?)"
            )
        return interpolate_pose(P0, P1, (t_s - t0) / (t1 - t0))

    def pose_for_frame(self, frame: Frame, time_offset_s: float | None = None) -> Array:
        """The pose at ``frame.t_s + time_offset_s`` (default: 0; pass the source's ``time_offset_s``)."""
        return self.pose_at(frame.t_s + (0.0 if time_offset_s is None else time_offset_s))
