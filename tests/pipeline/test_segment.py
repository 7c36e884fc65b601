"""CCA segmenter: masks the size of the input, grey or colour, empty on an empty image; Dice and IoU."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.metrics_detect import dice, iou
from pipeline.models.nets import UNet, fuse_conv_bn
from pipeline.models.weights import save_weights
from pipeline.segment import Segmenter, largest_region


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "seg.pt"
    save_weights(path, kind="segmenter", arch={"base": 4, "size": 64}, state=UNet(4).state_dict(), info={})
    return path


@pytest.fixture(scope="module")
def shipped() -> Segmenter:
    return Segmenter.load()


@pytest.mark.parametrize("shape", [(475, 500), (749, 709), (64, 300), (333, 91, 3), (50, 60, 1)])
def test_mask_has_the_input_size(random_weights: Path, shape: tuple[int, ...]) -> None:
    seg = Segmenter.load(random_weights)
    img = np.random.default_rng(1).integers(0, 255, size=shape, dtype=np.uint8)
    mask = seg(img)
    assert mask.shape == shape[:2] and mask.dtype == bool
    assert [m.shape for m in seg.predict_batch([img, img[:40, :50]])] == [shape[:2], (40, 50)]


@pytest.mark.parametrize(("base", "shape"), [(4, (1, 1, 64, 64)), (8, (2, 1, 96, 128)), (12, (1, 1, 40, 48))])
def test_unet_shapes_and_fusion(base: int, shape: tuple[int, ...]) -> None:
    net = UNet(base).eval()
    x = torch.rand(shape)
    with torch.no_grad():
        y = net(x)
        assert y.shape == (shape[0], 1, *shape[2:])
        assert torch.allclose(fuse_conv_bn(net)(x), y, atol=1e-4)
    with pytest.raises(ValueError, match="UNet base"):
        UNet(2)


def test_shipped_segmenter_on_a_held_out_simulated_subject(shipped: Segmenter) -> None:
    from device.sim.neck import SimNeck

    neck = SimNeck(2003)
    frame = neck.render(neck.home_pose(5.0), 0.7)
    mask = shipped(frame.image)
    assert iou(mask, frame.truth.lumen_mask) > 0.85
    assert shipped(np.repeat(frame.image[..., None], 3, axis=2)).sum() == mask.sum()
    assert not shipped(np.zeros((475, 500), np.uint8)).any()
    assert shipped.info["version"].startswith("segmenter-")


def test_largest_region_and_overlap_measures() -> None:
    m = np.zeros((20, 20), bool)
    m[2:4, 2:4] = True
    m[10:16, 10:16] = True
    big = largest_region(m)
    assert big.sum() == 36 and not big[2, 2]
    assert not largest_region(m, min_area_px=50).any() and not largest_region(np.zeros((5, 5), bool)).any()
    # a detector's box picks the region it holds, not the largest; nothing when no region reaches into it
    small = largest_region(m, box=(1.5, 1.5, 5.0, 5.0))
    assert small.sum() == 4 and small[2, 2]
    assert largest_region(m, box=(8.0, 0.0, 20.0, 20.0)).sum() == 36
    assert not largest_region(m, box=(17.0, 0.0, 20.0, 5.0)).any()
    a = np.zeros((10, 10), bool)
    a[:, :5] = True
    b = np.zeros((10, 10), bool)
    b[:, 2:7] = True
    assert dice(a, b) == pytest.approx(0.6) and iou(a, b) == pytest.approx(30 / 70)
    assert dice(a & False, b & False) == 1.0
    with pytest.raises(ValueError, match="same shape"):
        dice(a, b[:5])


def test_detector_box_selects_the_cca_among_dark_regions(shipped: Segmenter) -> None:
    """Two simulated lumens side by side (one copied over the jugular's side): the box says which is meant."""
    from device.sim.neck import SimNeck

    neck = SimNeck(2003)
    frame = neck.render(neck.home_pose(5.0), 0.7)
    truth = frame.truth.lumen_mask
    x0, y0, x1, y1 = frame.truth.box
    img = frame.image.copy()
    shift = -(x1 - x0) - 40 if x0 > img.shape[1] / 2 else (x1 - x0) + 40  # a copy of the lumen, 40 px aside
    pad = 12
    src = img[y0 - pad:y1 + pad, x0 - pad:x1 + pad]
    img[y0 - pad:y1 + pad, x0 - pad + shift:x1 + pad + shift] = src
    mask = shipped(img, box=(float(x0), float(y0), float(x1), float(y1)))
    assert iou(mask, truth) > 0.8
    other = shipped(img, box=(float(x0 + shift), float(y0), float(x1 + shift), float(y1)))
    assert other.any() and iou(other, np.roll(truth, shift, axis=1)) > 0.8
    with pytest.raises(ValueError, match="boxes"):
        shipped.predict_batch([img, img], [None])


def test_a_sequence_tracked_between_whole_frame_passes_matches_frame_by_frame(shipped: Segmenter) -> None:
    """predict_sequence runs the whole-frame pass on every sixth frame only: on a short simulated sweep its
    masks are those of predict_batch on those frames and within a few per cent (Dice) on the others."""
    from device.sim.neck import SimNeck

    neck = SimNeck(2001)
    frames = []
    for k in range(14):
        pose = neck.home_pose(5.0)
        pose[:3, 3] += neck.base_from_patient[:3, :3] @ np.array([0.0, 0.15 * k, 0.0])
        frames.append(neck.render(pose, k / 30.0).image)
    each = shipped.predict_batch(frames)
    seq = shipped.predict_sequence(frames, every=6)
    assert len(seq) == len(frames) and all(m.shape == frames[0].shape for m in seq)
    for k in (0, 6, 12, 13):  # whole-frame passes: the same masks
        assert np.array_equal(seq[k], each[k])
    assert min(dice(a, b) for a, b in zip(seq, each, strict=True)) > 0.95
    assert shipped.predict_sequence([]) == []


def test_the_zoomed_pass_alone_in_a_detectors_box(shipped: Segmenter) -> None:
    """predict_in_boxes (carotid segment's path): the zoomed pass in the given box, as good as both passes; an
    empty mask where no box is given; the second pass sees a 128 px window of the 192 px network."""
    from device.sim.neck import SimNeck

    neck = SimNeck(2003)
    frame = neck.render(neck.home_pose(5.0), 0.7)
    box = tuple(float(v) for v in frame.truth.box)
    inside, none = shipped.predict_in_boxes([frame.image, frame.image], [box, None])  # type: ignore[list-item]
    assert iou(inside, frame.truth.lumen_mask) > 0.85
    assert dice(inside, shipped.predict_batch([frame.image])[0]) > 0.97
    assert not none.any() and none.shape == frame.image.shape
    assert np.array_equal(shipped(frame.image, box=box), inside)  # type: ignore[arg-type]
    assert shipped.size == 192 and shipped.refine_size == 128
    with pytest.raises(ValueError, match="boxes"):
        shipped.predict_in_boxes([frame.image], [])


def test_the_region_found_in_a_window_is_the_one_found_on_the_whole_frame() -> None:
    """The zoomed pass keeps its region within its window only: with everything outside the window empty, the
    same region (and the same choice among equal ones, and by a box) as on the whole frame."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        h, w = int(rng.integers(60, 120)), int(rng.integers(60, 120))
        y0, x0 = int(rng.integers(0, h // 2)), int(rng.integers(0, w // 2))
        y1, x1 = int(rng.integers(y0 + 5, h + 1)), int(rng.integers(x0 + 5, w + 1))
        window = rng.random((y1 - y0, x1 - x0)) > 0.55
        full = np.zeros((h, w), bool)
        full[y0:y1, x0:x1] = window
        bx0, by0 = float(rng.uniform(0, w)), float(rng.uniform(0, h))
        box = (bx0, by0, bx0 + float(rng.uniform(2, 30)), by0 + float(rng.uniform(2, 30)))
        for b in (None, box):
            local = None if b is None else (b[0] - x0, b[1] - y0, b[2] - x0, b[3] - y0)
            placed = np.zeros((h, w), bool)
            placed[y0:y1, x0:x1] = largest_region(window, 3.0, local)
            assert np.array_equal(placed, largest_region(full, 3.0, b))


def test_evaluate_segmenter_in_a_detectors_boxes(shipped: Segmenter) -> None:
    """carotid evaluate-models' "Dice box" column: the zoomed pass in the boxes given; a missed box is an empty
    mask, which costs the frame its Dice."""
    from device.sim.neck import SimNeck
    from pipeline.train.evaluate import EvalSet, evaluate_segmenter

    neck = SimNeck(2003)
    frame = neck.render(neck.home_pose(5.0), 0.7)
    box = tuple(float(v) for v in frame.truth.box)
    data = EvalSet("one", [frame.image, frame.image], [frame.truth.lumen_mask] * 2, [box, box])  # type: ignore[list-item]
    both = evaluate_segmenter(shipped, data)
    found = evaluate_segmenter(shipped, data, boxes=[box, box])  # type: ignore[list-item]
    missed = evaluate_segmenter(shipped, data, boxes=[box, None])  # type: ignore[list-item]
    assert found["dice"] > 0.9 and abs(found["dice"] - both["dice"]) < 0.03
    assert missed["dice"] == pytest.approx(found["dice"] / 2)


def test_normalise_grey_undoes_a_hazier_or_flatter_display_and_does_not_stretch_an_empty_frame() -> None:
    from pipeline.segment import GREY_GAIN, GREY_REFERENCE, normalise_grey

    rng = np.random.default_rng(4)
    g = np.clip(rng.gamma(1.2, 40.0, (200, 180)), 0, 255).astype(np.uint8)
    ref = normalise_grey(g).astype(float)
    for change in (lambda x: x + 30.0 * (1.0 - x / 255.0), lambda x: 128.0 + 0.8 * (x - 128.0)):  # both affine
        shown = np.clip(np.rint(change(g.astype(float))), 0, 255).astype(np.uint8)
        assert np.mean(np.abs(normalise_grey(shown) - ref)) < 1.5
    cdf = np.cumsum(np.bincount(ref.astype(np.uint8).ravel(), minlength=256)) / ref.size
    assert abs(float(np.searchsorted(cdf, 0.995)) - GREY_REFERENCE[1]) <= 2
    # lost contact: a near-black frame of faint noise keeps its gain within GREY_GAIN, not stretched into texture
    faint = rng.integers(0, 4, (100, 100)).astype(np.uint8)
    assert int(normalise_grey(faint).max()) <= GREY_REFERENCE[0] + 4 * GREY_GAIN[1]
    with pytest.raises(ValueError, match="uint8"):
        normalise_grey(g.astype(np.float32))


def test_segmenter_with_grey_normalisation_keeps_its_real_dice_under_a_hazier_display(momot_dir: Path) -> None:
    """The held-out real frames with a haze of +30 grey lifted into their dark end (a higher gain or a lower
    dynamic range): Dice 0.950 as shown; 0.929 as the shipped segmenter runs (normalise off), 0.950 with the grey
    normalisation on (docs/models.md, "The display a frame is shown with")."""
    from pipeline.train.realdata import load_momot

    seg = Segmenter.load()
    assert not seg.normalise  # the shipped default: the weights were trained on frames as given
    seg.normalise = True
    f = load_momot(momot_dir, split="val")
    hazy = [np.clip(np.rint(im + 30.0 * (1.0 - im / 255.0)), 0, 255).astype(np.uint8) for im in f.images]
    d = [dice(p, np.asarray(t, dtype=bool)) for p, t in zip(seg.predict_batch(hazy), f.masks, strict=True)]
    assert float(np.mean(d)) >= 0.945
