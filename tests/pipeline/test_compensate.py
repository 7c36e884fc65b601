"""Motion and cardiac compensation (seed eq. 8-10): filters, expansion, re-threshold, flow, and whole sequences."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.compensate import (
    CompensationConfig,
    compensate,
    dense_flow,
    expand,
    lowpass,
    mask_centroids,
    probe_offsets_px,
    rethreshold,
)
from pipeline.metrics import power_removed


def disk(shape: tuple[int, int], centre: tuple[float, float], radius: float) -> np.ndarray:
    rr, cc = np.mgrid[0: shape[0], 0: shape[1]]
    return (rr - centre[0]) ** 2 + (cc - centre[1]) ** 2 < radius**2


def poses(n: int, step_mm: float = 0.2, x_mm: np.ndarray | None = None) -> np.ndarray:
    p = np.repeat(np.eye(4)[None], n, axis=0)
    p[:, 1, 3] = np.arange(n) * step_mm
    if x_mm is not None:
        p[:, 0, 3] = x_mm
    return p


def test_lowpass_keeps_slow_and_removes_cardiac() -> None:
    t = np.arange(300) / 30.0
    slow = np.sin(2 * np.pi * 0.04 * t)
    beat = 0.5 * np.sin(2 * np.pi * 1.1 * t)
    out = lowpass(slow + beat, 30.0, 0.15)
    assert np.abs(out - slow)[60:-60].max() < 0.03  # the ends carry the filter's transient
    assert power_removed(slow + beat, out, 30.0, (0.8, 2.0)) > 0.999
    x = slow.copy()
    x[50:55] = np.nan
    assert np.isfinite(lowpass(x, 30.0, 0.15)).all()
    assert np.array_equal(lowpass(np.array([1.0, 2.0]), 30.0, 0.15), [1.0, 2.0])


def test_expand_follows_eq10() -> None:
    m = np.zeros((1, 300), dtype=bool)
    m[0, :10] = True
    e = expand(m, 100.0)
    assert np.all(e[0, :10] == 1.0)
    assert e[0, 10 + 50 - 1] == pytest.approx(0.5, abs=1e-3)  # 50 px from the last foreground pixel
    assert np.all(e[0, 10 + 99:] == 0.0)
    assert np.all(np.diff(e[0, 9:110]) <= 0)
    assert not expand(np.zeros((5, 5), bool), 100.0).any()


def test_rethreshold_meets_the_target_area() -> None:
    soft = np.linspace(0, 1, 1001, dtype=np.float32)[None, :].repeat(3, axis=0)
    tau = rethreshold(soft, 600.0)
    assert abs(int((soft > tau).sum()) - 600) <= 3
    assert rethreshold(soft, 0.0) == 1.0


def test_probe_offsets_in_pixels() -> None:
    p = poses(3, x_mm=np.array([0.0, 0.8, -0.4]))
    p[2, 2, 3] = 1.6
    off = probe_offsets_px(p, 0.08, 0.1)
    assert np.allclose(off, [[0, 0], [0, 8], [20, -4]])


@pytest.mark.parametrize("method", ["dis", "deepflow"])
def test_dense_flow_recovers_a_shift(method: str) -> None:
    a = expand(disk((96, 96), (48, 44), 14), 30.0)
    b = expand(disk((96, 96), (50, 49), 14), 30.0)
    flow = dense_flow(a, b, method=method)
    assert flow.shape == (96, 96, 2)
    core = disk((96, 96), (48, 44), 20)
    assert np.median(flow[core, 0]) == pytest.approx(5.0, abs=0.6)
    assert np.median(flow[core, 1]) == pytest.approx(2.0, abs=0.6)
    with pytest.raises(ValueError, match="flow method"):
        dense_flow(a, b, method="nope")


def _pulsing_sequence(n: int = 120, shape: tuple[int, int] = (120, 120)) -> tuple[np.ndarray, ...]:
    t = np.arange(n) / 30.0
    rng = np.random.default_rng(3)
    radius = 18.0 * (1 + 0.06 * np.maximum(np.sin(2 * np.pi * 1.2 * t), 0))  # systolic distension
    cy = 60 + 1.5 * np.sin(2 * np.pi * 1.2 * t + 0.5) + rng.normal(0, 0.3, n)  # pulse and jitter
    cx = 58 + 0.02 * np.arange(n)  # slow drift of the artery across the image
    masks = np.stack([disk(shape, (y, x), r) for y, x, r in zip(cy, cx, radius, strict=True)])
    rr = np.mgrid[0: shape[0], 0: shape[1]][0]
    images = np.stack([((np.sin(rr / 3.0) * 40 + 100) * ~m + 10 * m).astype(np.uint8) for m in masks])
    im = np.stack([disk(shape, (y + r + 2, x), 2.5) & ~m for y, x, r, m in zip(cy, cx, radius, masks, strict=True)])
    return t, images, masks, im


def test_compensation_removes_the_heartbeat_and_keeps_the_volume() -> None:
    t, images, masks, im = _pulsing_sequence()
    c = compensate(images, masks, times_s=t, base_from_probe=poses(len(t)), mm_per_row=0.1, mm_per_col=0.1,
                   im_masks=im)
    assert c.valid.all() and c.masks.shape == masks.shape and c.images.dtype == np.uint8
    a0 = masks.reshape(len(t), -1).sum(axis=1)
    a1 = c.areas_compensated_px
    assert abs(a1.sum() / a0.sum() - 1) < 0.01  # eq. 9 keeps the volume
    assert power_removed(a0, a1, 30.0, (0.8, 3.0)) > 0.9
    jitter0 = np.std(np.diff(mask_centroids(masks)[:, 0]))
    jitter1 = np.std(np.diff(c.centroids_compensated_rc[:, 0]))
    assert jitter1 < 0.3 * jitter0
    assert np.nanmedian(c.flow_dice) > 0.97  # the flow realises the compensated masks
    assert c.im_masks is not None and c.im_masks.any()
    assert c.timings_s.keys() >= {"filter", "masks", "flow"}


def test_no_motion_gives_unchanged_frames() -> None:
    n = 24
    m = np.repeat(disk((80, 80), (40, 40), 12)[None], n, axis=0)
    images = np.random.default_rng(0).integers(0, 255, (n, 80, 80), dtype=np.uint8)
    c = compensate(images, m, times_s=np.arange(n) / 30.0, base_from_probe=poses(n), mm_per_row=0.1,
                   mm_per_col=0.1, im_masks=m.copy())
    assert np.array_equal(c.masks, m)
    assert np.array_equal(c.images, images)  # exactly zero flow
    assert c.im_masks is not None and np.array_equal(c.im_masks, m)


def test_missing_masks_are_filled_from_neighbours() -> None:
    t, images, masks, _ = _pulsing_sequence(60)
    masks[30] = False
    masks[31, :, :] = False
    c = compensate(images, masks, times_s=t, base_from_probe=poses(60), mm_per_row=0.1, mm_per_col=0.1)
    assert not c.valid[30] and not c.valid[31]
    assert c.masks[30].sum() > 0.8 * c.masks[29].sum()
    assert np.array_equal(c.images[30], images[30])  # no flow where there was no mask


def test_probe_motion_is_not_mistaken_for_patient_motion() -> None:
    # The probe follows the artery laterally: in the images the artery stays put, the probe moves.
    n = 60
    x_mm = np.linspace(0, 3.0, n)
    m = np.stack([disk((100, 140), (50, 70), 15) for _ in range(n)])
    images = np.full((n, 100, 140), 90, dtype=np.uint8)
    c = compensate(images, m, times_s=np.arange(n) / 30.0, base_from_probe=poses(n, x_mm=x_mm), mm_per_row=0.1,
                   mm_per_col=0.1)
    assert np.allclose(c.centroids_filtered_rc, c.centroids_rc, atol=0.05)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"cutoff_hz": 0.0}, "cutoff_hz"), ({"flow": "farneback"}, "flow must be"), ({"d_max_px": 0.0}, "d_max_px"),
     ({"window": -1}, "window"), ({"dis_preset": "slow"}, "dis_preset")],
)
def test_bad_config_raises(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CompensationConfig(**kwargs)  # type: ignore[arg-type]


def test_bad_input_raises() -> None:
    m = np.zeros((4, 10, 10), dtype=bool)
    with pytest.raises(ValueError, match="uint8"):
        compensate(np.zeros((4, 10, 10)), m, times_s=np.arange(4.0), base_from_probe=poses(4), mm_per_row=0.1,
                   mm_per_col=0.1)
    with pytest.raises(ValueError, match="differ in shape"):
        compensate(np.zeros((4, 10, 10), np.uint8), m[:, :5], times_s=np.arange(4.0), base_from_probe=poses(4),
                   mm_per_row=0.1, mm_per_col=0.1)
