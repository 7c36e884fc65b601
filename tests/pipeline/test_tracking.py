"""pipeline.tracking: the full detector on a fraction of the frames, the box followed between."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.detection import Detection
from pipeline.tracking import TrackingDetector

RADIUS = 40


def scene(cx: float, cy: float, seed: int = 0, shape: tuple[int, int] = (400, 380)) -> np.ndarray:
    """Speckle-like texture that moves with the dark disk (a CCA) centred at (cx, cy)."""
    rng = np.random.default_rng(seed)
    big = rng.uniform(60, 200, (shape[0] + 400, shape[1] + 400)).astype(np.float32)
    import cv2

    big = cv2.GaussianBlur(big, (0, 0), 2.0)
    ox, oy = int(round(cx)) - shape[1] // 2, int(round(cy)) - shape[0] // 2
    img = big[200 - oy:200 - oy + shape[0], 200 - ox:200 - ox + shape[1]].copy()
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    img[(xx - cx) ** 2 + (yy - cy) ** 2 < RADIUS**2] = 10
    return np.clip(img, 0, 255).astype(np.uint8)


class CountingDetector:
    """Finds the dark disk exactly (its pixels' bounding box); counts its calls."""

    name = "counting"

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, image: np.ndarray) -> Detection | None:
        self.calls += 1
        grey = image if image.ndim == 2 else image[..., 0]
        ys, xs = np.nonzero(grey < 20)
        if xs.size < 50:
            return None
        return Detection(float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1), 0.9)


def test_full_detector_on_one_frame_in_every_and_the_box_follows_the_motion() -> None:
    full = CountingDetector()
    tracker = TrackingDetector(full, every=3)
    errors = []
    for i in range(12):
        cx, cy = 180.0 + 2.0 * i, 200.0 + 1.0 * i  # 2 px a frame across, 1 px down
        det = tracker(scene(cx, cy))
        assert det is not None
        errors.append(max(abs(det.centre[0] - cx), abs(det.centre[1] - cy)))
    assert full.calls == 4  # frames 0, 3, 6, 9
    assert tracker.tracked == 8
    assert max(errors) < 1.5, errors
    assert tracker.name == "counting, full on 1 frame in 3"


def test_every_1_is_the_detector_alone() -> None:
    full = CountingDetector()
    tracker = TrackingDetector(full, every=1)
    for i in range(5):
        tracker(scene(190.0 + i, 200.0))
    assert full.calls == 5 and tracker.tracked == 0
    assert tracker.name == "counting"


def test_a_lost_track_runs_the_detector_at_once() -> None:
    full = CountingDetector()
    tracker = TrackingDetector(full, every=5)
    assert tracker(scene(190.0, 200.0)) is not None
    # The CCA jumps far beyond the search window: the match fails, so the detector runs on this frame.
    det = tracker(scene(300.0, 120.0, seed=1))
    assert full.calls == 2
    assert det is not None and abs(det.centre[0] - 300.0) < 1.5 and abs(det.centre[1] - 120.0) < 1.5


def test_no_cca_answers_none_until_the_next_full_detection() -> None:
    full = CountingDetector()
    tracker = TrackingDetector(full, every=3)
    blank = np.full((400, 380), 120, np.uint8)
    assert [tracker(blank) for _ in range(6)] == [None] * 6
    assert full.calls == 2  # frames 0 and 3: a CCA coming into view is found within `every` frames


def test_rgb_frames_and_bad_settings() -> None:
    tracker = TrackingDetector(CountingDetector(), every=2)
    rgb = np.repeat(scene(190.0, 200.0)[..., None], 3, axis=2)
    assert tracker(rgb) is not None and tracker(rgb) is not None
    with pytest.raises(ValueError, match="every"):
        TrackingDetector(CountingDetector(), every=0)
    with pytest.raises(ValueError, match="min_ncc"):
        TrackingDetector(CountingDetector(), min_ncc=2.0)
