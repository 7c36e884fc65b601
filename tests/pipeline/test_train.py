"""Training: augmentation keeps boxes and masks exact, a tiny run writes checkpoint, curves and loadable
weights and resumes, the real data splits by recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.train.augment import NO_AUGMENT, AugmentConfig, augment
from pipeline.train.frames import STORE_SHAPE


def _frame() -> tuple[np.ndarray, np.ndarray]:
    rows, cols = STORE_SHAPE
    img = np.full((rows, cols), 40, np.uint8)
    mask = np.zeros((rows, cols), bool)
    mask[100:200, 46:138] = True
    img[mask] = 2
    return img, mask


def test_unaugmented_box_is_the_scaled_mask_box() -> None:
    img, mask = _frame()
    s = augment(img, mask, float(mask.sum()), 192, np.random.default_rng(0), NO_AUGMENT)
    rows, cols = STORE_SHAPE
    want = (46 * 192 / cols, 100 * 192 / rows, 138 * 192 / cols, 200 * 192 / rows)
    assert s.visible and s.box == pytest.approx(want, abs=0.5)
    assert s.image.shape == (192, 192) and s.image.dtype == np.float32 and 0 <= s.image.min() <= s.image.max() <= 1


def test_flip_mirrors_and_negative_crops_drop_the_box() -> None:
    img, mask = _frame()
    flip = AugmentConfig(zoom=(1.0, 1.0), aspect=(1.0, 1.0), top_anchor_p=1.0, rotate_p=0.0, flip_p=1.0, gain=0.0,
                         tgc=0.0, gamma=0.0, speckle=0.0, blur_p=0.0, sharpen_p=0.0, noise=0.0, side_dropout_p=0.0,
                         offset=(0.0, 0.0))
    a = augment(img, mask, float(mask.sum()), 96, np.random.default_rng(0), NO_AUGMENT)
    b = augment(img, mask, float(mask.sum()), 96, np.random.default_rng(0), flip)
    assert np.array_equal(b.mask, a.mask[:, ::-1])
    assert a.box is not None and b.box == pytest.approx((96 - a.box[2], a.box[1], 96 - a.box[0], a.box[3]))
    neg = AugmentConfig(negative_crop_p=1.0)
    for seed in range(5):
        s = augment(img, mask, float(mask.sum()), 96, np.random.default_rng(seed), neg)
        assert not s.visible and s.box is None
    with pytest.raises(ValueError, match="probability"):
        AugmentConfig(flip_p=2.0)


def test_haze_lifts_the_dark_end_and_leaves_the_mask() -> None:
    """``haze`` greys the lumen as a higher gain or lower dynamic range does (beyond ``offset``'s +6), lifting
    dark pixels more than bright ones; the truth does not move, and haze 0 (the shipped training) draws nothing."""
    img, mask = _frame()
    plain = AugmentConfig(**{**NO_AUGMENT.__dict__})
    hazy = AugmentConfig(**{**NO_AUGMENT.__dict__, "haze": 35.0})
    a = augment(img, mask, float(mask.sum()), 96, np.random.default_rng(3), plain)
    lifts = []
    for seed in range(8):
        b = augment(img, mask, float(mask.sum()), 96, np.random.default_rng(seed), hazy)
        assert np.array_equal(b.mask, a.mask) and b.box == a.box
        lumen, tissue = 255 * (b.image[a.mask] - a.image[a.mask]), 255 * (b.image[~a.mask] - a.image[~a.mask])
        assert 0 <= np.median(tissue) <= np.median(lumen) <= 35.5
        lifts.append(float(np.median(lumen)))
    assert max(lifts) > 20 and min(lifts) < 15  # drawn over 0..haze, not a fixed lift
    same = augment(img, mask, float(mask.sum()), 96, np.random.default_rng(3), AugmentConfig(haze=0.0))
    assert np.array_equal(same.image, augment(img, mask, float(mask.sum()), 96, np.random.default_rng(3),
                                              AugmentConfig()).image)


def test_tiny_training_run_writes_checkpoint_curves_and_weights(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    from pipeline.detect import Detector
    from pipeline.segment import Segmenter
    from pipeline.train.loop import TrainConfig, train

    monkeypatch.setenv("CAROTID_TRAIN_CACHE", str(tmp_path / "cache"))
    common = dict(iterations=3, batch=2, size=64, sim_subjects=1, sim_frames_per_subject=2, val_sim_subjects=1,
                  eval_every=2, checkpoint_every=2, warmup=1)
    det_cfg = TrainConfig(task="detector", width=4, **common)  # type: ignore[arg-type]
    res = train(det_cfg, tmp_path / "det", momot_dir=None)
    assert (tmp_path / "det" / "checkpoint.pt").is_file() and (tmp_path / "det" / "curves.png").is_file()
    det = Detector.load(res["weights"])
    assert det.size == 64 and det.info["data"]["real"] is None and det.info["version"].startswith("detector-t")
    (d,) = det.raw([np.zeros((50, 70), np.uint8)])
    assert 0.0 <= d.score <= 1.0 and 0.0 <= d.x0 <= d.x1 <= 70.0
    assert torch.load(tmp_path / "det" / "checkpoint.pt", weights_only=True)["iteration"] == 3
    # trained channels-last, shipped as plain contiguous (NCHW) tensors
    state = torch.load(res["weights"], weights_only=True)["state_dict"]
    assert all(t.is_contiguous() for t in state.values())
    # resuming a finished run trains no more and gives the same weights
    again = train(det_cfg, tmp_path / "det", momot_dir=None, weights_path=tmp_path / "again.pt")
    assert again["info"]["checksum"] == res["info"]["checksum"]
    with pytest.raises(ValueError, match="different configuration"):
        train(TrainConfig(task="detector", width=4, seed=1, **common), tmp_path / "det", momot_dir=None)  # type: ignore[arg-type]
    seg_cfg = TrainConfig(task="segmenter", width=4, crop=48, augment={"focus_p": 0.5}, **common)  # type: ignore[arg-type]
    res = train(seg_cfg, tmp_path / "seg", momot_dir=None)
    seg = Segmenter.load(res["weights"])
    assert seg.refine and seg(np.zeros((80, 90), np.uint8)).shape == (80, 90)


def test_bad_training_configs_are_refused() -> None:
    from pipeline.train.loop import TrainConfig

    for kwargs, message in ((dict(task="classifier"), "task"), (dict(task="detector", size=100), "multiple of 32"),
                            (dict(task="detector", crop=64), "segmenter only"),
                            (dict(task="segmenter", real_fraction=2.0), "real_fraction"),
                            (dict(task="segmenter", augment={"focus_p": 2.0}), "focus_p"),
                            (dict(task="segmenter", augment={"zoom_p": 0.5}), "unknown augmentation")):
        with pytest.raises(ValueError, match=message):
            TrainConfig(**kwargs)


@pytest.mark.needs_data
def test_momot_splits_by_recording(momot_dir: Path) -> None:
    from pipeline.train.realdata import VAL_RECORDINGS, load_momot, recording_id

    val = load_momot(momot_dir, split="val")
    assert len(val) > 0 and set(val.recordings) == set(VAL_RECORDINGS)
    names = sorted(p.name for p in (momot_dir / "images").glob("*.png"))
    train = [n for n in names if recording_id(n) not in VAL_RECORDINGS]
    assert len(train) + len(val) == len(names)
    assert val.images[0].shape == val.masks[0].shape and val.masks[0].dtype == bool
    x0, y0, x1, y1 = val.boxes()[0]
    assert val.masks[0][y0:y1, x0:x1].sum() == val.masks[0].sum()
    with pytest.raises(ValueError, match="momot file name"):
        recording_id("image_7.png")


@pytest.mark.parametrize("task", ["detector", "segmenter"])
def test_train_command_defaults_are_the_shipped_weights_configuration(task: str) -> None:
    """`carotid train TASK` with no options trains exactly the configuration stored in the shipped weights, so
    the documented command reproduces them."""
    from dataclasses import asdict

    from console.cli import _build_parser
    from console.commands.train import build_config
    from pipeline.models.weights import load_weights
    from pipeline.train.loop import TrainConfig

    cfg = asdict(build_config(_build_parser().parse_args(["train", task])))
    shipped = load_weights(None, task)["info"]["config"]
    # Settings added since the shipped training are at their defaults, which train as before.
    later = {k: v for k, v in cfg.items() if k not in shipped}
    assert later == {k: v for k, v in asdict(TrainConfig(task=task)).items() if k in later}
    assert {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items() if k in shipped} == \
        {k: (list(v) if isinstance(v, tuple) else v) for k, v in shipped.items()}


def test_train_takes_a_haze_and_thinner_walls_for_the_retraining() -> None:
    """`carotid train segmenter --augment haze=35 --imt-mm 0.25 1.3`: the retraining docs/models.md plans (the
    fine-tuned candidate of 2026-12-18 was measured with both). Bad values are refused before any data loads;
    the walls are drawn per subject, reproducibly, within the range, and cached apart from the subjects' own."""
    from console.cli import _build_parser
    from console.commands.train import build_config
    from pipeline.train import simdata

    parse = _build_parser().parse_args
    cfg = build_config(parse(["train", "segmenter", "--augment", "haze=35", "--imt-mm", "0.25", "1.3"]))
    assert cfg.augment == {"focus_p": 0.5, "haze": 35.0} and cfg.sim_imt_mm == (0.25, 1.3)
    with pytest.raises(ValueError, match="NAME=VALUE"):
        build_config(parse(["train", "segmenter", "--augment", "haze"]))
    with pytest.raises(ValueError, match="unknown augmentation"):
        build_config(parse(["train", "segmenter", "--augment", "hase=3"]))
    with pytest.raises(ValueError, match="sim_imt_mm"):
        build_config(parse(["train", "segmenter", "--imt-mm", "1.0", "0.5"]))
    with pytest.raises(ValueError, match="haze must be within"):
        build_config(parse(["train", "segmenter", "--augment", "haze=-5"]))
    walls = [simdata.wall_mm(s, (0.25, 1.3)) for s in range(200)]
    assert 0.25 <= min(walls) < 0.3 and 1.25 < max(walls) <= 1.3 and simdata.wall_mm(7, (0.25, 1.3)) == walls[7]
    assert simdata._neck(3, True, 1, (0.25, 1.3)).subject.imt_mm == walls[3]
    assert simdata._subject_path(3, 20, False, (0.25, 1.3)).parent != simdata._subject_path(3, 20, False).parent


def test_the_presets_training_draws_the_presets_ranges() -> None:
    """scripts/experiments/train_on_presets.py (the 2026-12-18 retraining, docs/analysis.md): every subject's
    scanner is a valid ``ImageConfig`` whose pulse, resolution, frequency and pixel size lie inside the ranges of
    ``random_scanner``, the presets the evaluations measure on, and the draws do not depend on the process."""
    import importlib.util

    from device.sim.bmode import ImageConfig

    path = Path(__file__).resolve().parents[2] / "scripts" / "experiments" / "train_on_presets.py"
    spec = importlib.util.spec_from_file_location("train_on_presets", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    draws = [mod.preset_scanner_settings(s) for s in range(220)]
    for d in draws[:20]:
        ImageConfig(**d)
    for key, lo, hi in (("axial_fwhm_mm", 0.25, 0.5), ("lateral_fwhm_mm", 0.5, 1.1), ("frequency_mhz", 6.0, 12.0),
                        ("mm_per_row", 0.055, 0.09)):
        v = np.array([d[key] for d in draws])
        assert lo <= v.min() and v.max() <= hi and v.max() - v.min() > 0.8 * (hi - lo), key
    assert mod.preset_scanner_settings(7) == draws[7]


def test_the_thin_wall_finetune_draws_walls_over_the_range(monkeypatch: pytest.MonkeyPatch) -> None:
    """scripts/experiments/segmenter_limits.py finetune --imt-mm (docs/models.md, the 2026-12-18 thin-wall
    fine-tune): every training subject gets a wall drawn in the range, reproducibly, on frames of their own."""
    import importlib.util

    import pipeline.train.simdata as simdata

    monkeypatch.setattr(simdata, "CACHE_VERSION", simdata.CACHE_VERSION)
    monkeypatch.setattr(simdata, "_neck", simdata._neck)
    path = Path(__file__).resolve().parents[2] / "scripts" / "experiments" / "segmenter_limits.py"
    spec = importlib.util.spec_from_file_location("segmenter_limits", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.thin_wall_subjects(0.25, 1.3)
    assert simdata.CACHE_VERSION == 3
    walls = [simdata._neck(s, True, 1).subject.imt_mm for s in range(12)]
    assert min(walls) >= 0.25 and max(walls) <= 1.3 and min(walls) < 0.4
    assert simdata._neck(3, True, 1).subject.imt_mm == walls[3]


def test_frame_blocks_keep_each_recordings_neighbours_together() -> None:
    from pipeline.train.evaluate import frame_blocks

    assert frame_blocks([[3, 1, 2, 0, 4], [7, 6]], 2) == [[3, 1], [2, 0], [4], [7, 6]]
    with pytest.raises(ValueError, match="block size"):
        frame_blocks([[0]], 0)


def test_block_bootstrap_intervals_cover_the_figure_and_pair_the_frames() -> None:
    """carotid evaluate-models' real-set intervals: the interval holds the figure on all frames; identical
    models differ by exactly nothing on every resample; a model better on every frame is shown better."""
    from pipeline.train.evaluate import EvalSet, block_bootstrap, frame_blocks, real_intervals

    rng = np.random.default_rng(0)
    x = rng.normal(0.95, 0.02, 60)
    blocks = frame_blocks([list(range(30)), list(range(30, 60))], 5)
    lo, hi = block_bootstrap(lambda i: float(x[i].mean()), blocks, reps=500)
    assert lo < x.mean() < hi and hi - lo < 0.02
    assert block_bootstrap(lambda i: 1.0, blocks, reps=50) == (1.0, 1.0)
    with pytest.raises(ValueError, match="no blocks"):
        block_bootstrap(lambda i: 0.0, [])

    truth = np.zeros((40, 40), bool)
    truth[10:30, 10:30] = True
    masks, boxes, good, worse, dets, shifted = [], [], [], [], [], []
    for k in range(20):
        masks.append(truth)
        boxes.append((10.0, 10.0, 30.0, 30.0))
        good.append(truth)
        m = truth.copy()
        m[10:12 + k % 3] = False  # a few rows short
        worse.append(m)
        dets.append((0.9, (10.0, 10.0, 30.0, 30.0)))
        shifted.append((0.9, (12.0 + k % 2, 10.0, 32.0 + k % 2, 30.0)))
    data = EvalSet("toy", [np.zeros((40, 40), np.uint8)] * 20, masks, boxes)  # type: ignore[arg-type]
    blocks = frame_blocks([list(range(20))], 5)
    same = real_intervals(dets, good, data, blocks, reps=100, baseline=(dets, good))
    assert same["map50_95"] == (1.0, 1.0) and same["dice_difference"] == (0.0, 0.0)
    assert same["map50_95_difference"] == (0.0, 0.0)
    better = real_intervals(dets, good, data, blocks, reps=100, baseline=(shifted, worse))
    assert better["dice_difference"][0] > 0 and better["map50_95_difference"][0] > 0
