"""The classical stand-in detector answers what the learned one does, and loads without torch."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from console.standin import ClassicalDetector
from pipeline.detect import Detection as LearnedDetection
from pipeline.detection import Detection


def test_it_returns_the_learned_detectors_detection_type() -> None:
    assert LearnedDetection is Detection
    yy, xx = np.mgrid[:320, :320]
    d = np.hypot(yy - 180, xx - 150)
    img = np.full((320, 320), 90, np.uint8)
    img[d <= 60] = 190  # bright rim
    img[d <= 44] = 15  # dark lumen, 3.5 mm at 0.08 mm/px
    det = ClassicalDetector(0.08)(img)
    assert isinstance(det, Detection)
    assert abs(det.centre[0] - 150) < 6 and abs(det.centre[1] - 180) < 6
    assert ClassicalDetector(0.08)(np.full((320, 320), 90, np.uint8)) is None


def test_it_imports_without_torch() -> None:
    code = ("import sys; import console.standin, pipeline.detection; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
