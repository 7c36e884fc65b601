"""CCA detector: the wrapper's contract (any size, grey or colour, None when absent), weights files, metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.detect import Detection, Detector
from pipeline.metrics_detect import average_precision, box_iou, map50_95
from pipeline.models.nets import DetectorNet
from pipeline.models.weights import default_path, load_weights, save_weights


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "det.pt"
    save_weights(path, kind="detector", arch={"width": 8, "size": 96}, state=DetectorNet(8).state_dict(),
                 info={"version": "test"})
    return path


@pytest.fixture(scope="module")
def shipped() -> Detector:
    return Detector.load()


@pytest.fixture(scope="module")
def frames() -> tuple:
    """A held-out simulated subject with the CCA in view, and with the probe 35 mm beside it."""
    from device.sim.neck import SimNeck

    neck = SimNeck(2001)
    pose = neck.home_pose(5.0)
    away = pose.copy()
    away[0, 3] += 35.0
    return neck.render(pose, 0.3), neck.render(away, 0.3)


def test_detection_centre_and_size() -> None:
    d = Detection(10.0, 20.0, 30.0, 60.0, 0.9)
    assert d.centre == (20.0, 40.0) and d.width == 20.0 and d.height == 40.0 and d.box() == (10, 20, 30, 60)


@pytest.mark.parametrize("shape", [(475, 500), (749, 709), (64, 300), (300, 64), (480, 640, 3), (100, 120, 1)])
def test_any_size_grey_or_colour(random_weights: Path, shape: tuple[int, ...]) -> None:
    det = Detector.load(random_weights, threshold=0.01)
    img = np.random.default_rng(0).integers(0, 255, size=shape, dtype=np.uint8)
    (d,) = det.raw([img])
    h, w = shape[:2]
    assert 0 <= d.x0 <= d.x1 <= w and 0 <= d.y0 <= d.y1 <= h and 0 <= d.score <= 1


def test_colour_gives_the_grey_result(shipped: Detector, frames: tuple) -> None:
    frame = frames[0]
    grey = shipped.raw([frame.image])[0]
    rgb = shipped.raw([np.repeat(frame.image[..., None], 3, axis=2)])[0]
    assert grey == pytest.approx(rgb)


def test_shipped_detector_finds_the_cca_and_nothing_on_black(shipped: Detector, frames: tuple) -> None:
    frame, away = frames
    d = shipped(frame.image)
    assert d is not None and box_iou(d.box(), frame.truth.box) > 0.8
    assert shipped(np.zeros((475, 500), np.uint8)) is None
    assert shipped.detect_batch([np.zeros((200, 200), np.uint8), frame.image])[0] is None
    assert not away.truth.visible and shipped(away.image) is None


def test_info_names_the_training(shipped: Detector) -> None:
    assert shipped.info["version"].startswith("detector-") and len(shipped.info["checksum"]) == 64
    payload = torch.load(default_path("detector"), weights_only=True)
    assert payload["kind"] == "detector"


@pytest.mark.parametrize(("image", "message"), [
    (np.zeros((100, 100), np.float32), "uint8"),
    (np.zeros(100, np.uint8), "shape"),
    (np.zeros((4, 100), np.uint8), "at least 8"),
])
def test_bad_images_are_refused(random_weights: Path, image: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Detector.load(random_weights)(image)


def test_damaged_or_wrong_weights_are_refused(random_weights: Path, tmp_path: Path) -> None:
    payload = torch.load(random_weights, weights_only=True)
    key = next(iter(payload["state_dict"]))
    payload["state_dict"][key] += 1.0
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="damaged"):
        Detector.load(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not 'segmenter'"):
        load_weights(random_weights, "segmenter")
    with pytest.raises(FileNotFoundError, match="check the path"):
        Detector.load(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="threshold"):
        Detector.load(random_weights, threshold=1.5)


def test_average_precision_by_hand() -> None:
    t = [(0, 0, 10, 10), (0, 0, 10, 10), None]
    perfect = [(0.9, (0.0, 0.0, 10.0, 10.0)), (0.8, (0.0, 0.0, 10.0, 10.0)), None]
    assert average_precision(perfect, t) == 1.0 and map50_95(perfect, t) == 1.0
    # A false positive on the empty image ranked first: precision 1/2 at recall 0.5, 2/3 at recall 1.
    fp_first = [*perfect[:2], (0.95, (0.0, 0.0, 5.0, 5.0))]
    assert average_precision(fp_first, t) == pytest.approx(2 / 3)
    # A box of IoU 0.64 counts at thresholds 0.50..0.60 only: 3 of 10 COCO thresholds for that image.
    shifted = [(0.9, (0.0, 0.0, 10.0, 10.0)), (0.8, (0.0, 0.0, 8.0, 8.0)), None]
    assert box_iou((0, 0, 8, 8), (0, 0, 10, 10)) == pytest.approx(0.64)
    assert average_precision(shifted, t, 0.7) == pytest.approx(51 / 101)
    assert map50_95(shifted, t) == pytest.approx((3 * 1.0 + 7 * 51 / 101) / 10)
    with pytest.raises(ValueError, match="one prediction slot per image"):
        average_precision(perfect[:1], t)
