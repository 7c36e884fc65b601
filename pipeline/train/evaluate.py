"""Accuracy of a detector and a segmenter on frames at their own size, through the inference wrappers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.metrics_detect import average_precision, box_iou, dice, iou, map50_95

Box = tuple[float, float, float, float]


@dataclass
class EvalSet:
    """Frames with truth: ``boxes[i]`` is None where no CCA is expected (not visible)."""

    name: str
    images: list[np.ndarray]
    masks: list[np.ndarray]
    boxes: list[Box | None]
    whole: list[bool] = field(default_factory=list)
    """Per frame: the whole lumen cross-section is in view (not cut by the image edge or by lost contact).
    Empty: every frame with a box counts as whole."""
    names: list[str] = field(default_factory=list)
    """Per frame, its file name (real sets: the momot slice, for the scan order); empty for simulated sets."""
    recordings: list[str] = field(default_factory=list)
    """Per frame, the recording it comes from (real sets); empty for simulated sets."""

    def __len__(self) -> int:
        return len(self.images)


def _batched(fn: Callable[[list[np.ndarray]], list], images: Sequence[np.ndarray], batch: int) -> list:
    out: list = []
    for i in range(0, len(images), batch):
        out.extend(fn(list(images[i:i + batch])))
    return out


def detection_metrics(raw: Sequence[tuple[float, Box]], truths: Sequence[Box | None], threshold: float
                      ) -> dict[str, float]:
    """AP50, mAP50:95 (every image's best box, ranked by score, as COCO evaluates), mean IoU of the best box on
    images with a CCA, and the operating point at ``threshold``: recall and false positives on empty images."""
    preds = list(raw)
    pos = [i for i, t in enumerate(truths) if t is not None]
    neg = [i for i, t in enumerate(truths) if t is None]
    ious = [box_iou(preds[i][1], truths[i]) for i in pos]  # type: ignore[arg-type]
    return {
        "n": float(len(truths)), "n_with_cca": float(len(pos)),
        "ap50": average_precision(preds, truths, 0.5), "map50_95": map50_95(preds, truths),
        "mean_box_iou": float(np.mean(ious)) if ious else float("nan"),
        "recall_at_threshold": float(np.mean([preds[i][0] >= threshold and ious[k] >= 0.5
                                              for k, i in enumerate(pos)])) if pos else float("nan"),
        "false_positive_rate": float(np.mean([preds[i][0] >= threshold for i in neg])) if neg else float("nan"),
    }


def detect_all(detector: object, data: EvalSet, *, batch: int = 8) -> list:
    """Every frame's best detection (:meth:`pipeline.detect.Detector.raw`: also those under the threshold)."""
    return _batched(detector.raw, data.images, batch)  # type: ignore[attr-defined]


def evaluate_detector(detector: object, data: EvalSet, *, batch: int = 8, dets: list | None = None
                      ) -> dict[str, float]:
    """Detection metrics of a :class:`pipeline.detect.Detector` on a set (``dets``: its :func:`detect_all`,
    when already made)."""
    dets = detect_all(detector, data, batch=batch) if dets is None else dets
    raw = [(d.score, d.box()) for d in dets]
    return detection_metrics(raw, data.boxes, float(detector.threshold))  # type: ignore[attr-defined]


def segmentation_metrics(preds: Sequence[np.ndarray], truths: Sequence[np.ndarray], with_cca: Sequence[bool],
                         whole: Sequence[bool] | None = None) -> dict[str, float]:
    """Mean Dice and IoU over frames with a CCA, and over those with the whole lumen in view; the share of
    frames without any lumen that get an empty mask."""
    whole = list(with_cca) if not whole else list(whole)
    d = [dice(p, t) for p, t, v in zip(preds, truths, with_cca, strict=True) if v]
    j = [iou(p, t) for p, t, v in zip(preds, truths, with_cca, strict=True) if v]
    jw = [iou(p, t) for p, t, v in zip(preds, truths, whole, strict=True) if v]
    dw = [dice(p, t) for p, t, v in zip(preds, truths, whole, strict=True) if v]
    empty = [not p.any() for p, t, v in zip(preds, truths, with_cca, strict=True) if not v and not t.any()]

    def mean(x: Sequence[float]) -> float:
        return float(np.mean(x)) if x else float("nan")

    return {
        "n_with_cca": float(len(d)), "n_whole": float(len(jw)),
        "dice": mean(d), "iou": mean(j), "dice_whole": mean(dw), "iou_whole": mean(jw),
        "dice_min": float(np.min(d)) if d else float("nan"), "empty_correct": mean(empty),
    }


def segment_all(segmenter: object, data: EvalSet, *, batch: int = 4,
                boxes: Sequence[Box | None] | None = None) -> list[np.ndarray]:
    """Every frame's mask from a :class:`pipeline.segment.Segmenter`: without ``boxes`` both passes
    (:meth:`~pipeline.segment.Segmenter.predict_batch`); with a detector's boxes (None where it found nothing: an
    empty mask) the zoomed pass in them (:meth:`~pipeline.segment.Segmenter.predict_in_boxes`), as ``carotid
    segment`` runs it."""
    if boxes is None:
        return _batched(segmenter.predict_batch, data.images, batch)  # type: ignore[attr-defined]
    preds: list[np.ndarray] = []
    for i in range(0, len(data.images), batch):
        preds.extend(segmenter.predict_in_boxes(list(data.images[i:i + batch]),  # type: ignore[attr-defined]
                                                list(boxes[i:i + batch])))
    return preds


def evaluate_segmenter(segmenter: object, data: EvalSet, *, batch: int = 4,
                       boxes: Sequence[Box | None] | None = None, preds: list[np.ndarray] | None = None
                       ) -> dict[str, float]:
    """Segmentation metrics of a :class:`pipeline.segment.Segmenter` on a set (frames with a CCA: box given),
    its masks made as :func:`segment_all` makes them (``preds``: those masks, when already made)."""
    preds = segment_all(segmenter, data, batch=batch, boxes=boxes) if preds is None else preds
    return segmentation_metrics(preds, data.masks, [b is not None for b in data.boxes], data.whole)


def frame_blocks(groups: Sequence[Sequence[int]], size: int) -> list[list[int]]:
    """Runs of up to ``size`` consecutive frames within each group (a recording's frames in scan order): the
    units :func:`block_bootstrap` resamples, since neighbouring frames of one sweep are not independent."""
    if size < 1:
        raise ValueError(f"block size must be >= 1, got {size}")
    return [list(g[k:k + size]) for g in groups for k in range(0, len(g), size)]


def block_bootstrap(stat: Callable[[np.ndarray], float], blocks: Sequence[Sequence[int]], *, reps: int = 2000,
                    level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """The central ``level`` interval of ``stat`` (a function of frame indices, repeats allowed) over ``reps``
    resamples, each as many blocks as there are, drawn with replacement (:func:`frame_blocks`). It says how far
    a figure could move on another draw of sweeps like these; it cannot say how other sessions or scanners
    differ (with frames of one session, the interval is narrower than that)."""
    if not blocks:
        raise ValueError("no blocks to resample")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be within 0..1, got {level}")
    rng = np.random.default_rng(seed)
    arrays = [np.asarray(b, dtype=int) for b in blocks]
    values = np.array([stat(np.concatenate([arrays[j] for j in rng.integers(0, len(arrays), len(arrays))]))
                       for _ in range(reps)])
    tail = 50.0 * (1.0 - level)
    lo, hi = np.nanpercentile(values, [tail, 100.0 - tail])
    return float(lo), float(hi)


def real_intervals(dets: Sequence[tuple[float, Box]], preds: Sequence[np.ndarray], data: EvalSet,
                   blocks: Sequence[Sequence[int]], *, reps: int = 2000,
                   baseline: tuple[Sequence[tuple[float, Box]], Sequence[np.ndarray]] | None = None
                   ) -> dict[str, tuple[float, float]]:
    """95 % block-bootstrap intervals of mAP50:95 and mean Dice on a set whose frames all show a CCA (the real
    sets), and with ``baseline`` (another model pair's boxes and masks on the same frames) of the paired
    differences, these minus the baseline's: the frames resampled are the same for both."""
    truths = data.boxes
    d_new = np.array([dice(p, t) for p, t in zip(preds, data.masks, strict=True)])

    def m_ap(raw: Sequence[tuple[float, Box]], idx: np.ndarray) -> float:
        return map50_95([raw[i] for i in idx], [truths[i] for i in idx])

    out = {"map50_95": block_bootstrap(lambda i: m_ap(dets, i), blocks, reps=reps),
           "dice": block_bootstrap(lambda i: float(d_new[i].mean()), blocks, reps=reps)}
    if baseline is not None:
        b_dets, b_preds = baseline
        d_old = np.array([dice(p, t) for p, t in zip(b_preds, data.masks, strict=True)])
        out["map50_95_difference"] = block_bootstrap(lambda i: m_ap(dets, i) - m_ap(b_dets, i), blocks, reps=reps)
        out["dice_difference"] = block_bootstrap(lambda i: float((d_new[i] - d_old[i]).mean()), blocks, reps=reps)
    return out


def real_eval_set(momot_dir: object, split: str = "val") -> EvalSet:
    """The momot frames of a split (``pipeline.train.realdata.VAL_RECORDINGS`` for "val") at full size."""
    from pathlib import Path

    from pipeline.train.realdata import load_momot

    f = load_momot(Path(str(momot_dir)), split=split)
    boxes: list[Box | None] = [(float(a), float(b), float(c), float(d)) for a, b, c, d in f.boxes()]
    return EvalSet(f"real {split} ({len(set(f.recordings))} recordings)", f.images, f.masks, boxes,
                   names=list(f.names), recordings=list(f.recordings))


def sim_eval_set(seeds: Sequence[int], frames_per_subject: int, *, default_scanner: bool, name: str,
                 progress: Callable[[int, int], None] | None = None) -> EvalSet:
    """Simulated frames at full size (rendered once and cached); a box is expected where truth.visible."""
    from pipeline.train.simdata import sim_frames

    f = sim_frames(seeds, frames_per_subject, default_scanner=default_scanner, progress=progress)
    boxes: list[Box | None] = [(float(b[0]), float(b[1]), float(b[2]), float(b[3])) if vis else None
                               for b, vis in zip(f.boxes, f.visible, strict=True)]
    whole = [bool(vis and m.sum() >= 0.95 * a and not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()))
             for m, a, vis in zip(f.masks, f.full_area_px, f.visible, strict=True)]
    return EvalSet(name, f.images, f.masks, boxes, whole)
