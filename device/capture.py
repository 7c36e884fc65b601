"""Frames from a capture card (or a webcam, or a video file) through ``cv2.VideoCapture``.

A video file plays like a live source: paced at its own frame rate (``realtime``), looped if asked, each frame
stamped with the host monotonic time at which it was read. Capture cards usually show the scanner's whole
screen: ``crop`` cuts out the B-mode image, and ``mm_per_row`` / ``mm_per_col`` carry its pixel spacing
(from the scanner's depth setting) so downstream code gets calibrated frames.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass

import cv2
import numpy as np

from device.base import DeviceError, DeviceNotFoundError, DevicePermissionError, Frame, ThreadedFrameSource

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class CaptureConfig:
    """Which capture device or file, and how to turn its images into frames."""

    device: int | str
    """Camera index (0), a device path (``/dev/video0``) or a video file path."""
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    """Requested rate for a device; for a file, overrides the file's own rate when pacing."""
    grayscale: bool = True
    crop: tuple[int, int, int, int] | None = None
    """(x, y, width, height) of the region holding the B-mode image, in captured pixels."""
    loop: bool = False
    """Files: start again at the end instead of ending the stream."""
    realtime: bool = True
    """Files: pace frames at the file's rate (a slow reader then misses frames, as with a live source);
    ``False`` hands over every frame, in order, as fast as the reader takes them."""
    time_offset_s: float = 0.0
    mm_per_row: float | None = None
    mm_per_col: float | None = None
    read_failures_allowed: int = 10
    """Consecutive failed reads from a device before the source reports it lost."""

    def __post_init__(self) -> None:
        if isinstance(self.device, str) and not self.device:
            raise ValueError(
                "CaptureConfig.device is empty: give a camera index, /dev/videoN or a video file"
            )
        if isinstance(self.device, int) and self.device < 0:
            raise ValueError(f"CaptureConfig.device index must be >= 0, got {self.device}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ValueError(f"CaptureConfig.{name} must be > 0 pixels, got {v}")
        if self.fps is not None and not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"CaptureConfig.fps must be > 0, got {self.fps}")
        if self.crop is not None and (
            len(self.crop) != 4 or self.crop[2] <= 0 or self.crop[3] <= 0 or min(self.crop) < 0
        ):
            raise ValueError(
                f"CaptureConfig.crop must be (x >= 0, y >= 0, width > 0, height > 0), got {self.crop}"
            )
        for name in ("mm_per_row", "mm_per_col"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"CaptureConfig.{name} must be > 0 mm, got {v}")
        if not math.isfinite(self.time_offset_s):
            raise ValueError("CaptureConfig.time_offset_s must be finite")

    @property
    def is_file(self) -> bool:
        return (
            isinstance(self.device, str) and not self.device.startswith("/dev/") and "://" not in self.device
        )


class CaptureFrameSource(ThreadedFrameSource):
    """``FrameSource`` over ``cv2.VideoCapture``. No I/O until ``connect()``."""

    def __init__(self, config: CaptureConfig) -> None:
        super().__init__()
        self.config = config
        self.name = f"capture {config.device}"
        self.time_offset_s = config.time_offset_s
        self._cap: cv2.VideoCapture | None = None
        self._index = 0
        self._t_start = 0.0
        self._file_fps = 0.0
        self._played = 0  # frames since the (re)start of the pacing clock

    def _open(self) -> None:
        cfg = self.config
        dev = cfg.device
        if isinstance(dev, str) and (cfg.is_file or dev.startswith("/dev/")):
            if not os.path.exists(dev):
                what = "video file" if cfg.is_file else "capture device"
                hint = (
                    "check the path"
                    if cfg.is_file
                    else "is the capture card plugged in? list them with `ls /dev/video*`"
                )
                raise DeviceNotFoundError(f"{what} {dev} not found: {hint}")
            if not os.access(dev, os.R_OK):
                raise DevicePermissionError(
                    f"permission denied reading {dev}: add your user to the video group "
                    "(`sudo usermod -aG video $USER`, then log in again)"
                    if dev.startswith("/dev/")
                    else f"permission denied reading {dev}: check the file's permissions"
                )
        cap = cv2.VideoCapture(dev)
        if not cap.isOpened():
            cap.release()
            if cfg.is_file:
                raise DeviceError(f"could not decode video file {dev}: is it a video OpenCV can read?")
            raise DeviceNotFoundError(
                f"could not open capture device {dev}: is it plugged in and not used by another program?"
            )
        if not cfg.is_file:
            if cfg.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            if cfg.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
            if cfg.fps:
                cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        file_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._file_fps = cfg.fps or (file_fps if file_fps > 0 else 30.0)
        self._cap = cap
        # Offline replay hands over every frame, in order; a live source (or a paced file) drops stale ones.
        self._backpressure = cfg.is_file and not cfg.realtime
        self._index = 0
        self._played = 0
        self._t_start = time.monotonic()

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None

    def _grab(self) -> Frame | None:
        cfg = self.config
        cap = self._cap
        assert cap is not None
        failures = 0
        while not self._stop.is_set():
            if cfg.is_file and cfg.realtime:
                due = self._t_start + self._played / self._file_fps
                delay = due - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                    if self._stop.is_set():
                        return None
            ok, img = cap.read()
            t = time.monotonic()
            if ok and img is not None:
                self._played += 1
                return self._frame(img, t)
            if cfg.is_file:
                if cfg.loop and self._index > 0:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    self._t_start = time.monotonic()
                    self._played = 0
                    continue
                return None
            failures += 1
            if failures > cfg.read_failures_allowed:
                raise DeviceError(
                    f"{self.name}: {failures} reads failed in a row; the capture card stopped delivering"
                    " frames"
                    " (unplugged, or the scanner's video output switched off?)"
                )
            time.sleep(0.01)
        return None

    def _frame(self, img: np.ndarray, t_s: float) -> Frame:
        cfg = self.config
        if cfg.crop is not None:
            x, y, w, h = cfg.crop
            if y + h > img.shape[0] or x + w > img.shape[1]:
                raise DeviceError(
                    f"{self.name}: crop {cfg.crop} does not fit the {img.shape[1]}x{img.shape[0]}"
                    " captured image"
                )
            img = img[y : y + h, x : x + w]
        if cfg.grayscale and img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.dtype != np.uint8:
            raise DeviceError(f"{self.name}: captured images are {img.dtype}, expected 8-bit")
        frame = Frame(
            image=np.ascontiguousarray(img),
            t_s=t_s,
            index=self._index,
            source=self.name,
            mm_per_row=cfg.mm_per_row,
            mm_per_col=cfg.mm_per_col,
        )
        self._index += 1
        return frame
