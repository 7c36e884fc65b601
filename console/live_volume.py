"""The live view's progressive 3-D volume: bright B-mode voxels, max-compounded in the robot base frame.

A viewing aid only (the analysis reconstructs its own volume from the recorded frames, ``pipeline``): each frame
is shrunk to the voxel size, its pixels at or above a threshold are placed in the base frame B by the frame's
pose (``device.frames.lateral_mm``: the image's pixel-to-probe mapping) and merged into a sparse grid keeping
the brightest value per voxel. ``add`` is called per frame on the logging thread; ``merge`` folds the pending
frames in (every ``every_n_frames`` frames, and before the grid is read).

>>> vol = LiveVolume(voxel_size_mm=0.5, threshold=70)
>>> vol.add(image, base_from_probe, mm_per_row=0.08, mm_per_col=0.08)
>>> keys, values = vol.grid()        # (N, 3) int32 voxel indices, (N,) uint8
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from device.frames import lateral_mm

_OFFSET = 1 << 20  # voxel indices are shifted positive before packing (+-1e6 voxels of room)
_MASK = (1 << 21) - 1


class LiveVolume:
    """A sparse, max-compounded voxel grid of the bright pixels of posed B-mode frames (see the module)."""

    def __init__(self, *, voxel_size_mm: float, threshold: int, every_n_frames: int = 10) -> None:
        if not voxel_size_mm > 0:
            raise ValueError(f"voxel_size_mm must be > 0, got {voxel_size_mm}")
        if every_n_frames < 1:
            raise ValueError(f"every_n_frames must be >= 1, got {every_n_frames}")
        self.voxel_size_mm = float(voxel_size_mm)
        self.threshold = int(threshold)
        self.every_n_frames = int(every_n_frames)
        self.frames = 0
        self._codes = np.zeros(0, dtype=np.int64)  # voxel indices packed 21 bits each, sorted
        self._values = np.zeros(0, dtype=np.uint8)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._lock = threading.Lock()

    def __len__(self) -> int:
        """Voxels merged so far."""
        return int(self._codes.size)

    def add(self, image: np.ndarray, base_from_probe: np.ndarray, *, mm_per_row: float, mm_per_col: float) -> bool:
        """Add one frame; True when ``every_n_frames`` frames have been added since the last merge (time to
        ``merge`` and show the grid). A frame without pixel spacing or a finite pose adds nothing."""
        if not (mm_per_row and mm_per_col) or not np.all(np.isfinite(base_from_probe)):
            return False
        vs = self.voxel_size_mm
        step_r = max(round(vs / mm_per_row), 1)
        step_c = max(round(vs / mm_per_col), 1)
        # Whole blocks of step_r x step_c pixels (the centres below assume them): the mean of each, and OpenCV's
        # fast path for an integer ratio (the uncropped image's ratio of 6.02 took 0.58 ms a frame, this 0.09).
        h, w = image.shape[0] // step_r, image.shape[1] // step_c
        if h == 0 or w == 0:
            return False
        small = cv2.resize(np.ascontiguousarray(image[:h * step_r, :w * step_c]), (w, h), interpolation=cv2.INTER_AREA)
        rows, cols = np.nonzero(small >= self.threshold)
        if rows.size:
            # Each shrunk pixel's centre in full-resolution pixels, then in E, then in B.
            xe = lateral_mm((cols + 0.5) * step_c - 0.5, image.shape[1], mm_per_col)
            ze = ((rows + 0.5) * step_r - 0.5) * mm_per_row
            pts = base_from_probe[:3, :3] @ np.stack([xe, np.zeros_like(xe), ze]) + base_from_probe[:3, 3:4]
            idx = np.floor(pts.T / vs).astype(np.int64) + _OFFSET
            codes = (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]
            with self._lock:  # merged (max-compounded) at the next merge, not per voxel here
                self._pending.append((codes, small[rows, cols].astype(np.uint8)))
        self.frames += 1
        return self.frames % self.every_n_frames == 0

    def merge(self) -> None:
        """Fold the frames added since the last merge into the grid (the brightest value per voxel)."""
        with self._lock:
            pending, self._pending = self._pending, []
        if not pending:
            return
        codes = np.concatenate([self._codes, *[c for c, _ in pending]])
        values = np.concatenate([self._values, *[v for _, v in pending]])
        self._codes, inverse = np.unique(codes, return_inverse=True)
        self._values = np.zeros(self._codes.size, dtype=np.uint8)
        np.maximum.at(self._values, inverse, values)

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The merged grid: voxel indices (N, 3) int32 (voxel ``k`` spans ``k * voxel_size_mm`` in B) and values
        (N,) uint8. Call ``merge`` first to include the latest frames."""
        c = self._codes
        keys = (np.stack([c >> 42, (c >> 21) & _MASK, c & _MASK], -1) - _OFFSET).astype(np.int32)
        return keys.reshape(-1, 3), self._values.copy()
