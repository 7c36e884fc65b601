"""The longitudinal view resliced from a stacked volume (seed §II.D.4).

The paper: with ``c_i = (x_i, y_i)`` the CCA mask's centroid in frame i, column i of the resampled image is
the image column at ``x_i`` of frame i, so the longitudinal view follows the artery's course. Here the
frames are the volume's slices (compensated, so the centroid moves smoothly), the column is read at the
sub-voxel lateral position of the slice's lumen centroid (linear interpolation; labels: nearest), and the
image is resampled to square pixels for display (``mm_per_px``, default the row spacing).

The intima-media mask has gone through the same flow, stacking and reslice. Its contours give bounding
boxes; boxes whose horizontal gap is at most ``merge_gap_mm`` (and that overlap vertically within
``merge_gap_mm``) are merged into the intima-media ROIs; the image is smoothed by a horizontal Gaussian
(``smooth_sigma_mm``, along the artery) inside them, which gives the intima-media its continuous appearance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage as ndi

from pipeline.reconstruct import StackVolume

log = logging.getLogger(__name__)

LABEL_LUMEN = 1
LABEL_INTIMA_MEDIA = 2

Box = tuple[int, int, int, int]


@dataclass(frozen=True, kw_only=True)
class ResliceConfig:
    """Parameters of :func:`longitudinal_view`."""

    mm_per_px: float | None = None
    """Output pixel size (square), mm; default the volume's row spacing."""
    merge_gap_mm: float = 2.0
    smooth_sigma_mm: float = 1.0
    roi_margin_mm: float = 0.2
    centre_smoothing_mm: float = 1.0
    """Gaussian smoothing of the lumen centroid's lateral position along the scan."""

    def __post_init__(self) -> None:
        if self.mm_per_px is not None and self.mm_per_px <= 0:
            raise ValueError(f"mm_per_px must be > 0 mm, got {self.mm_per_px}")
        if self.merge_gap_mm < 0 or self.smooth_sigma_mm < 0 or self.roi_margin_mm < 0:
            raise ValueError("merge_gap_mm, smooth_sigma_mm and roi_margin_mm must be >= 0 mm")
        if self.centre_smoothing_mm < 0:
            raise ValueError("centre_smoothing_mm must be >= 0 mm")


@dataclass
class LongitudinalView:
    """A longitudinal image of the CCA: rows are depth, columns the position along the scan.

    Attributes
    ----------
    image : uint8 (rows, cols) resliced B-mode, square pixels of ``mm_per_px``.
    image_smoothed : uint8 (rows, cols) ``image`` with the horizontal smoothing inside the ROIs.
    lumen_mask, im_mask : bool (rows, cols) resliced CCA lumen and intima-media labels.
    boxes : merged intima-media ROIs (x0, y0, x1, y1), pixel edges.
    overlay : uint8 (rows, cols, 3) BGR: ``image_smoothed`` with the intima-media and lumen outlined.
    centre_cols : float (slices,) lateral grid column of the lumen centroid used for each slice.
    imt_mm : median far-wall thickness of the resliced intima-media mask over its columns, mm (NaN if none).
    """

    image: np.ndarray
    image_smoothed: np.ndarray
    lumen_mask: np.ndarray
    im_mask: np.ndarray
    boxes: list[Box]
    overlay: np.ndarray
    mm_per_px: float
    centre_cols: np.ndarray
    imt_mm: float = float("nan")
    column_imt_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))


def centre_columns(labels: np.ndarray, *, slice_mm: float, smoothing_mm: float = 1.0) -> np.ndarray:
    """Lateral column of the lumen centroid per slice, float (slices,); from a label volume (rows, slices, cols).

    Slices without lumen take the nearest values (linear interpolation); all NaN if the volume has no lumen.
    """
    n = labels.shape[1]
    cols = np.arange(labels.shape[2], dtype=np.float64)
    counts = np.zeros(n, dtype=np.float64)
    sums = np.zeros(n, dtype=np.float64)
    for k in range(n):  # a slice at a time: no bool copy of the whole volume
        per_col = (labels[:, k, :] == LABEL_LUMEN).sum(axis=0)
        counts[k] = float(per_col.sum())
        sums[k] = (per_col * cols).sum()
    out = np.full(n, np.nan)
    ok = counts > 0
    if not ok.any():
        return out
    out[ok] = sums[ok] / counts[ok]
    out = np.interp(np.arange(len(out)), np.flatnonzero(ok), out[ok])
    if smoothing_mm > 0 and len(out) > 1:
        out = ndi.gaussian_filter1d(out, smoothing_mm / slice_mm, mode="nearest")
    return out


def reslice_columns(data: np.ndarray, cols: np.ndarray, *, order: int = 1) -> np.ndarray:
    """Column ``cols[k]`` (sub-voxel) of every slice k of ``data`` (rows, slices, cols): (rows, slices)."""
    _, n, width = data.shape
    if cols.shape != (n,):
        raise ValueError(f"need one column per slice ({n}), got {cols.shape}")
    c = np.clip(np.nan_to_num(cols, nan=(width - 1) / 2.0), 0, width - 1)
    if order == 0:
        ci = np.rint(c).astype(np.intp)
        return data[:, np.arange(n), ci]
    c0 = np.floor(c).astype(np.intp)
    c1 = np.minimum(c0 + 1, width - 1)
    w = (c - c0).astype(np.float32)
    k = np.arange(n)
    a = data[:, k, c0].astype(np.float32)
    b = data[:, k, c1].astype(np.float32)
    return np.clip(np.rint(a + w[None, :] * (b - a)), 0, 255).astype(np.uint8)


def merge_boxes(boxes: list[Box], gap_px: float) -> list[Box]:
    """Merge boxes (x0, y0, x1, y1) whose horizontal and vertical gaps are both at most ``gap_px``."""
    out = [tuple(int(v) for v in b) for b in boxes]
    merged = True
    while merged and len(out) > 1:
        merged = False
        for a in range(len(out)):
            for b in range(a + 1, len(out)):
                ax0, ay0, ax1, ay1 = out[a]
                bx0, by0, bx1, by1 = out[b]
                gx = max(bx0 - ax1, ax0 - bx1, 0)
                gy = max(by0 - ay1, ay0 - by1, 0)
                if gx <= gap_px and gy <= gap_px:
                    out[a] = (min(ax0, bx0), min(ay0, by0), max(ax1, bx1), max(ay1, by1))
                    del out[b]
                    merged = True
                    break
            if merged:
                break
    return sorted(out)  # type: ignore[arg-type]


def smooth_in_boxes(image: np.ndarray, boxes: list[Box], sigma_px: float) -> np.ndarray:
    """A horizontal Gaussian (sigma px) applied inside each box only; uint8 in, uint8 out."""
    out = image.copy()
    if sigma_px <= 0:
        return out
    for x0, y0, x1, y1 in boxes:
        if x1 - x0 < 2 or y1 - y0 < 1:
            continue
        patch = image[y0:y1, x0:x1].astype(np.float32)
        out[y0:y1, x0:x1] = np.clip(np.rint(ndi.gaussian_filter1d(patch, sigma_px, axis=1, mode="nearest")), 0, 255)
    return out


def _draw_overlay(image: np.ndarray, lumen: np.ndarray, im_mask: np.ndarray, boxes: list[Box]) -> np.ndarray:
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    tint = bgr.copy()
    tint[im_mask] = (0.45 * tint[im_mask] + 0.55 * np.array([60, 220, 60])).astype(np.uint8)
    cnt, _ = cv2.findContours(im_mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(tint, cnt, -1, (40, 255, 40), 1)
    cnt, _ = cv2.findContours(lumen.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(tint, cnt, -1, (255, 160, 40), 1)
    for x0, y0, x1, y1 in boxes:
        cv2.rectangle(tint, (x0, y0), (x1 - 1, y1 - 1), (40, 200, 255), 1)
    return tint


def longitudinal_view(volume: StackVolume, labels: StackVolume,
                      config: ResliceConfig | None = None) -> LongitudinalView:
    """Reslice the longitudinal view from a B-mode volume and its label volume (1 lumen, 2 intima-media)."""
    cfg = config or ResliceConfig()
    if volume.data.shape != labels.data.shape:
        raise ValueError(f"volume {volume.data.shape} and labels {labels.data.shape} differ in shape")
    _, sy, sz = volume.spacing_mm
    cols = centre_columns(labels.data, slice_mm=sy, smoothing_mm=cfg.centre_smoothing_mm)
    if not np.isfinite(cols).any():
        log.warning("the label volume has no lumen: reslicing through the volume's centre column")
        cols = np.full(volume.data.shape[1], (volume.data.shape[2] - 1) / 2.0)
    img = reslice_columns(volume.data, cols, order=1)
    lab = reslice_columns(labels.data, cols, order=0)
    mm = cfg.mm_per_px or sz
    out_size = (max(round(img.shape[1] * sy / mm), 1), max(round(img.shape[0] * sz / mm), 1))
    img = cv2.resize(img, out_size, interpolation=cv2.INTER_LINEAR)
    lab = cv2.resize(lab, out_size, interpolation=cv2.INTER_NEAREST)
    lumen = lab == LABEL_LUMEN
    im_mask = lab == LABEL_INTIMA_MEDIA
    cnt, _ = cv2.findContours(im_mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    margin = round(cfg.roi_margin_mm / mm)
    raw = []
    for c in cnt:
        x, y, w, h = cv2.boundingRect(c)
        raw.append((max(x - margin, 0), max(y - margin, 0), min(x + w + margin, img.shape[1]),
                    min(y + h + margin, img.shape[0])))
    boxes = merge_boxes(raw, cfg.merge_gap_mm / mm)
    smoothed = smooth_in_boxes(img, boxes, cfg.smooth_sigma_mm / mm)
    column_imt = im_mask.sum(axis=0).astype(np.float64) * mm
    has = column_imt > 0
    imt = float(np.median(column_imt[has])) if has.any() else float("nan")
    return LongitudinalView(image=img, image_smoothed=smoothed, lumen_mask=lumen, im_mask=im_mask, boxes=boxes,
                            overlay=_draw_overlay(smoothed, lumen, im_mask, boxes), mm_per_px=mm, centre_cols=cols,
                            imt_mm=imt, column_imt_mm=np.where(has, column_imt, np.nan))
