"""A classical CCA detector, used only where the learned one (``pipeline.detect``) cannot be loaded.

Plainly a stand-in: it looks for the darkest roughly round blob of a carotid's size with a bright rim
(Otsu-free fixed thresholds on a smoothed image), which is good enough to servo on the simulated neck but
not what a clinic should rely on. The console says which detector it runs. It answers what the learned one
does, a ``pipeline.detection.Detection`` (torch-free, so it loads where torch does not).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.detection import Detection


class ClassicalDetector:
    """Matched filter for a dark disk with a brighter rim, over the radii of a CCA (2.5-4.5 mm)."""

    name = "classical stand-in (dark disk, bright rim)"

    def __init__(self, mm_per_px: float = 0.08, *, min_score: float = 12.0) -> None:
        self.mm_per_px = mm_per_px
        self.min_score = min_score
        self.info = {"kind": "classical", "version": 2}
        self._work_mm = 0.16
        self._kernels = []
        for r_mm in (2.5, 3.0, 3.5, 4.0, 4.5):
            r = r_mm / self._work_mm
            size = int(np.ceil(r * 1.6)) * 2 + 1
            yy, xx = np.mgrid[:size, :size] - size // 2
            d = np.hypot(yy, xx)
            disk = (d <= r * 0.8).astype(np.float32)
            ring = ((d > r * 1.05) & (d <= r * 1.5)).astype(np.float32)
            self._kernels.append((r, disk / disk.sum(), ring / ring.sum()))

    def __call__(self, image: np.ndarray) -> Detection | None:
        img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = self.mm_per_px / self._work_mm
        small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA).astype(np.float32)
        best = (-np.inf, 0, 0, 0.0)
        for r, disk, ring in self._kernels:
            inside = cv2.filter2D(small, -1, disk, borderType=cv2.BORDER_REPLICATE)
            around = cv2.filter2D(small, -1, ring, borderType=cv2.BORDER_REPLICATE)
            score = around - 1.5 * inside
            margin = int(r)
            score[:margin] = -np.inf  # a CCA is not cut by the skin line
            _, mx, _, loc = cv2.minMaxLoc(score)
            if mx > best[0]:
                best = (mx, loc[0], loc[1], r)
        value, x, y, r = best
        if value < self.min_score:
            return None
        conf = float(np.clip((value - self.min_score) / 40.0 + 0.5, 0.0, 1.0))
        return Detection((x - r) / scale, (y - r) / scale, (x + r) / scale, (y + r) / scale, conf)
