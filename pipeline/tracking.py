"""CCA detection at the scanner's frame rate: the full detector on a fraction of the frames, tracking between.

The learned detector (``pipeline.detect``) costs about 28 ms a frame on one core, which at 30 frames/s is most
of a core on a 2-core laptop that also renders, logs and runs the control loop. Between two frames at 30 Hz
the CCA moves by a fraction of a millimetre, so :class:`TrackingDetector` runs the detector on every
``every``-th frame and, on the frames between, follows the last detected box by normalised cross-correlation
of its patch at a quarter of the resolution (a fraction of a millisecond). Whenever the match is weak (the
correlation under ``min_ncc``, the patch at the search window's edge) it runs the detector at once, so a lost
track costs one frame, never a wrong box for ``every`` frames. With no CCA in view the detector runs every
``every``-th frame and the frames between answer None, as it would.

>>> det = TrackingDetector(Detector.load(), every=5)
>>> d = det(image)   # a Detection or None, on every frame
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from pipeline.detection import Detection

DEFAULT_EVERY = 5
"""The full detector on every fifth frame: 6 detections a second at 30 frames/s, far above the visual servo's
bandwidth (K_d = 2.5 1/s). Over 960 simulated scan frames (``scripts/experiments/tracking_cadence.py``) the
tracked box centre's horizontal error against the truth was RMS 0.078 / 0.083 / 0.087 / 0.090 mm on every 1st /
3rd / 5th / 6th frame (max 0.24 / 0.26 / 0.27 / 0.36 mm), against the scan's centring goal of 1 mm RMS; the
detector's CPU falls by two fifths from the third frame's (2026-12-18, issue 15)."""


class TrackingDetector:
    """A detector (``image -> Detection | None``) run on a fraction of the frames, with tracking between.

    Parameters
    ----------
    detector : the full detector (anything callable on an image that returns a Detection or None).
    every : run the full detector at least on every ``every``-th frame (1: on every frame, no tracking).
    scale : the tracking's downsampling factor.
    search_px : how far (full-resolution pixels) the box may move between two frames.
    min_ncc : the weakest normalised cross-correlation accepted as the same CCA.
    """

    def __init__(self, detector: Any, *, every: int = DEFAULT_EVERY, scale: int = 4, search_px: int = 24,
                 min_ncc: float = 0.6) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1 frame, got {every}")
        if scale < 1:
            raise ValueError(f"scale must be >= 1, got {scale}")
        if not -1.0 <= min_ncc <= 1.0:
            raise ValueError(f"min_ncc must be within -1..1, got {min_ncc}")
        self.detector = detector
        self.every = int(every)
        self.scale = int(scale)
        self.search_px = int(search_px)
        self.min_ncc = float(min_ncc)
        self.info = getattr(detector, "info", {})
        self.name = f"{getattr(detector, 'name', type(detector).__name__)}, full on 1 frame in {self.every}" \
            if self.every > 1 else getattr(detector, "name", type(detector).__name__)
        self.full_runs = 0
        self.tracked = 0
        self._since = self.every  # frames since the last full detection: the first frame runs it
        self._last: Detection | None = None
        self._template: np.ndarray | None = None
        self._tpos = (0, 0)  # the template's top-left corner in the small image

    def __call__(self, image: np.ndarray) -> Detection | None:
        small = self._small(image)
        if self._since + 1 >= self.every or (self._last is not None and self._template is None):
            return self._full(image, small)
        self._since += 1
        if self._last is None:
            return None  # no CCA at the last full detection: none until the next one
        tracked = self._track(small)
        return tracked if tracked is not None else self._full(image, small)

    def _small(self, image: np.ndarray) -> np.ndarray:
        grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
        h, w = grey.shape[:2]
        return cv2.resize(np.ascontiguousarray(grey), (max(w // self.scale, 1), max(h // self.scale, 1)),
                          interpolation=cv2.INTER_AREA).astype(np.float32)

    def _full(self, image: np.ndarray, small: np.ndarray) -> Detection | None:
        self.full_runs += 1
        self._since = 0
        det = self.detector(image)
        self._last = det
        self._template = None
        if det is not None:
            k = self.scale
            h, w = small.shape
            x0, y0 = int(np.clip(np.floor(det.x0 / k), 0, w - 1)), int(np.clip(np.floor(det.y0 / k), 0, h - 1))
            x1, y1 = int(np.clip(np.ceil(det.x1 / k), x0 + 1, w)), int(np.clip(np.ceil(det.y1 / k), y0 + 1, h))
            if x1 - x0 >= 4 and y1 - y0 >= 4:  # a box of a few pixels has no pattern to follow
                self._template = small[y0:y1, x0:x1].copy()
                self._tpos = (x0, y0)
        return det

    def _track(self, small: np.ndarray) -> Detection | None:
        assert self._last is not None
        if self._template is None:
            return None
        th, tw = self._template.shape
        h, w = small.shape
        r = max(self.search_px // self.scale, 1)
        x0, y0 = self._tpos
        sx0, sy0 = max(x0 - r, 0), max(y0 - r, 0)
        sx1, sy1 = min(x0 + tw + r, w), min(y0 + th + r, h)
        region = small[sy0:sy1, sx0:sx1]
        if region.shape[0] < th or region.shape[1] < tw:
            return None
        res = cv2.matchTemplate(region, self._template, cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(res)
        if not np.isfinite(best) or best < self.min_ncc:
            return None
        # A best match on the search window's inner edge may be further away: detect instead.
        if (bx == 0 and sx0 > 0) or (by == 0 and sy0 > 0) or (bx == res.shape[1] - 1 and sx1 < w) \
                or (by == res.shape[0] - 1 and sy1 < h):
            return None
        # Sub-pixel peak (parabola through the neighbours), then back to full resolution.
        fx, fy = float(bx), float(by)
        if 0 < bx < res.shape[1] - 1:
            a, b, c = res[by, bx - 1], res[by, bx], res[by, bx + 1]
            den = a - 2 * b + c
            fx += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0
        if 0 < by < res.shape[0] - 1:
            a, b, c = res[by - 1, bx], res[by, bx], res[by + 1, bx]
            den = a - 2 * b + c
            fy += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0
        dx = (sx0 + fx - x0) * self.scale
        dy = (sy0 + fy - y0) * self.scale
        d = self._last
        self.tracked += 1
        return Detection(x0=d.x0 + dx, y0=d.y0 + dy, x1=d.x1 + dx, y1=d.y1 + dy, score=d.score)
