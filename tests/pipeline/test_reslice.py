"""The longitudinal reslice: column following the lumen centroid, box merging, ROI smoothing, overlay."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.reconstruct import StackVolume
from pipeline.reslice import (
    LABEL_INTIMA_MEDIA,
    LABEL_LUMEN,
    ResliceConfig,
    centre_columns,
    longitudinal_view,
    merge_boxes,
    reslice_columns,
    smooth_in_boxes,
)


def _volumes(n: int = 40, rows: int = 60, cols: int = 50) -> tuple[StackVolume, StackVolume, np.ndarray]:
    """A lumen whose centre column moves along the scan, a far-wall IM band under it, and a B-mode volume
    whose voxels encode their own column (so the reslice's column can be read back)."""
    centre = 20 + 10 * np.sin(np.linspace(0, np.pi, n))
    data = np.zeros((rows, n, cols), np.uint8)
    labels = np.zeros((rows, n, cols), np.uint8)
    rr, cc = np.mgrid[0:rows, 0:cols]
    for k in range(n):
        data[:, k, :] = (cc * 4).astype(np.uint8)
        lumen = (rr - 30) ** 2 + (cc - centre[k]) ** 2 < 64
        band = ((rr - 30) ** 2 + (cc - centre[k]) ** 2 < 121) & ~lumen & (rr > 33)
        labels[:, k, :][lumen] = LABEL_LUMEN
        labels[:, k, :][band] = LABEL_INTIMA_MEDIA
    geo = {"spacing_mm": (0.1, 0.2, 0.1), "base_from_volume": np.eye(4), "filled": np.ones(n, bool)}
    return StackVolume(data=data, **geo), StackVolume(data=labels, **geo), centre  # type: ignore[arg-type]


def test_centre_columns_follow_the_lumen() -> None:
    _, labels, centre = _volumes()
    cols = centre_columns(labels.data, slice_mm=0.2, smoothing_mm=0.0)
    assert np.allclose(cols, centre, atol=0.5)
    labels.data[:, 5, :] = 0  # a slice without lumen takes its neighbours' value
    cols = centre_columns(labels.data, slice_mm=0.2, smoothing_mm=0.0)
    assert cols[5] == pytest.approx((cols[4] + cols[6]) / 2, abs=1e-6)
    assert np.isnan(centre_columns(np.zeros((4, 3, 5), np.uint8), slice_mm=0.2)).all()


def test_reslice_reads_the_requested_column() -> None:
    data = np.zeros((4, 3, 10), np.uint8)
    data[:, :, :] = np.arange(10, dtype=np.uint8) * 10
    out = reslice_columns(data, np.array([2.0, 2.5, 9.0]))
    assert out.shape == (4, 3) and out[0].tolist() == [20, 25, 90]
    assert reslice_columns(data, np.array([2.4, 2.6, 0.0]), order=0)[0].tolist() == [20, 30, 0]
    with pytest.raises(ValueError, match="one column per slice"):
        reslice_columns(data, np.zeros(2))


def test_merge_boxes_by_distance() -> None:
    boxes = [(0, 10, 5, 14), (7, 11, 12, 15), (40, 10, 45, 14), (8, 40, 12, 44)]
    assert merge_boxes(boxes, 3) == [(0, 10, 12, 15), (8, 40, 12, 44), (40, 10, 45, 14)]
    assert merge_boxes(boxes, 100) == [(0, 10, 45, 44)]
    assert merge_boxes([], 3) == []


def test_smoothing_stays_inside_the_boxes() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (30, 40), dtype=np.uint8)
    out = smooth_in_boxes(img, [(5, 5, 25, 15)], 2.0)
    assert np.array_equal(out[:5], img[:5]) and np.array_equal(out[:, 25:], img[:, 25:])
    assert np.abs(np.diff(out[5:15, 5:25].astype(float), axis=1)).mean() < np.abs(
        np.diff(img[5:15, 5:25].astype(float), axis=1)).mean() / 2


def test_longitudinal_view() -> None:
    vol, labels, centre = _volumes()
    view = longitudinal_view(vol, labels, ResliceConfig(centre_smoothing_mm=0.0))
    # Square pixels of the row spacing: 40 slices x 0.2 mm -> 80 columns of 0.1 mm; 60 rows.
    assert view.image.shape == (60, 80) and view.mm_per_px == pytest.approx(0.1)
    # Each column of the view comes from the lumen centre's column (the voxels encode their column * 4).
    assert np.abs(view.image[10, ::2].astype(float) / 4 - centre).max() < 1.0
    assert view.lumen_mask[30].all() and view.im_mask.any() and not (view.im_mask & view.lumen_mask).any()
    assert len(view.boxes) == 1  # one continuous band, one ROI
    assert view.overlay.shape == (60, 80, 3)
    assert view.imt_mm == pytest.approx(0.3, abs=0.05)  # band from row 34 to 40 under the centre


def test_shape_mismatch_raises() -> None:
    vol, labels, _ = _volumes()
    labels.data = labels.data[:, :-1]
    with pytest.raises(ValueError, match="differ in shape"):
        longitudinal_view(vol, labels)
    with pytest.raises(ValueError, match="mm_per_px"):
        ResliceConfig(mm_per_px=0.0)
