"""Detection and segmentation accuracy: IoU of boxes, AP at an IoU threshold, COCO mAP@[.5:.95], Dice, IoU.

Single class, at most one object and one prediction per image (a transverse image shows one CCA). Boxes are
(x0, y0, x1, y1) in pixel edges. AP follows COCO: predictions ranked by score, precision made monotone, then
averaged at 101 recall points; an image without a true box makes any prediction on it a false positive.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Box = tuple[float, float, float, float]
COCO_THRESHOLDS = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two boxes (x0, y0, x1, y1); 0 when either is empty."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _check(preds: Sequence[tuple[float, Box] | None], truths: Sequence[Box | None]) -> None:
    if len(preds) != len(truths):
        raise ValueError(f"need one prediction slot per image: {len(preds)} predictions, {len(truths)} truths")


def average_precision(preds: Sequence[tuple[float, Box] | None], truths: Sequence[Box | None],
                      iou_threshold: float = 0.5) -> float:
    """COCO-style AP at one IoU threshold.

    Parameters
    ----------
    preds : per image, (score, box) or None for no prediction.
    truths : per image, the true box or None when there is no object.
    """
    _check(preds, truths)
    if not 0.0 < iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must be within 0..1, got {iou_threshold}")
    n_true = sum(t is not None for t in truths)
    if n_true == 0:
        return float("nan")
    scored = [(p[0], i) for i, p in enumerate(preds) if p is not None]
    if not scored:
        return 0.0
    scored.sort(key=lambda si: -si[0])
    tp = np.zeros(len(scored))
    for k, (_, i) in enumerate(scored):
        t, p = truths[i], preds[i]
        if t is not None and p is not None and box_iou(p[1], t) >= iou_threshold:
            tp[k] = 1.0
    ctp = np.cumsum(tp)
    recall = ctp / n_true
    precision = ctp / np.arange(1, len(scored) + 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # monotone envelope
    points = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(recall, points, side="left")
    return float(np.mean([precision[j] if j < len(precision) else 0.0 for j in idx]))


def map50_95(preds: Sequence[tuple[float, Box] | None], truths: Sequence[Box | None]) -> float:
    """Mean of AP at IoU 0.50, 0.55, ..., 0.95 (COCO's mAP; one class here)."""
    return float(np.mean([average_precision(preds, truths, t) for t in COCO_THRESHOLDS]))


def dice(pred: np.ndarray, truth: np.ndarray) -> float:
    """Dice coefficient 2|A∩B| / (|A| + |B|) of two bool masks; 1 when both are empty.

    The project's one Dice. Both empty is a perfect answer (no CCA, none found), the usual convention in
    segmentation evaluation (MONAI's ``ignore_empty=False``); a caller that wants only frames with a CCA
    selects them first, as every evaluation here does (docs/analysis.md, "Dice and IoU").
    """
    p, t = _masks(pred, truth)
    s = int(p.sum()) + int(t.sum())
    return 1.0 if s == 0 else 2.0 * int((p & t).sum()) / s


def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    """Jaccard index |A∩B| / |A∪B| of two bool masks; 1 when both are empty (the rule of :func:`dice`)."""
    p, t = _masks(pred, truth)
    u = int((p | t).sum())
    return 1.0 if u == 0 else int((p & t).sum()) / u


def _masks(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, t = np.asarray(pred), np.asarray(truth)
    if p.shape != t.shape:
        raise ValueError(f"masks must have the same shape: prediction {p.shape}, truth {t.shape}")
    return p.astype(bool), t.astype(bool)
