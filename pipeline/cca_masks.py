"""Where a sweep's CCA lumen masks come from, the input of the whole analysis (``docs/analysis.md``, "CCA
masks"): the segmenter (``"model"``: ``pipeline.segment.Segmenter``, with a guard against a mask that jumped to
another structure), the sweep's ground truth (``"truth"``), masks logged in a recording (``"recorded"``), a
folder of PNG masks, or any bool array. :func:`cca_masks_for` chooses; the analysis takes what it returns.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.compensate import mask_centroids
from pipeline.masks import MaskStack, mask_areas, to_stack
from pipeline.sweep import Sweep

log = logging.getLogger(__name__)

ProgressFn = Callable[[str, int, int], None]
"""``progress(stage, done, total)``: called while long stages run (here "segment"; the analysis and its outputs
report theirs through the same type)."""


def segment_cca(frames: np.ndarray, *, progress: ProgressFn | None = None, batch: int = 24) -> MaskStack:
    """CCA lumen masks (N, rows, cols; a :class:`pipeline.masks.MaskStack`) from the segmenter
    (``pipeline.segment``); a frame whose mask jumped to another structure is re-segmented where the frames
    around it have the CCA (:func:`guard_sweep_masks`).

    The sweep goes in runs of ``batch`` consecutive frames (:meth:`pipeline.segment.Segmenter.predict_sequence`:
    the whole-frame pass on every 12th frame only, the zoomed pass on each frame in a window tracked between).

    Raises ``ValueError`` telling the user what to pass instead when the segmenter or its weights are missing.
    """
    try:
        from pipeline.segment import Segmenter
    except ImportError as exc:
        raise ValueError(f"the CCA segmenter is not available in this build ({exc}); pass --masks truth "
                         "(simulated sweeps) or --masks DIR (your own masks)") from exc
    try:
        seg = Segmenter.load()
    except Exception as exc:  # missing or unreadable weights: any failure here means "no model"
        raise ValueError(f"the CCA segmenter has no usable weights ({type(exc).__name__}: {exc}); pass --masks "
                         "truth (simulated sweeps) or --masks DIR (your own masks)") from exc
    out = MaskStack(len(frames), (frames.shape[1], frames.shape[2]))
    starts = list(range(0, len(frames), batch))
    done = 0

    def one(a: int) -> int:
        for k, m in enumerate(seg.predict_sequence(list(frames[a:a + batch]))):
            out[a + k] = m
        return min(batch, len(frames) - a)

    import torch

    threads = torch.get_num_threads()
    if threads < 2 or len(starts) < 2:
        for a in starts:
            done += one(a)
            if progress is not None:
                progress("segment", done, len(frames))
        guard_sweep_masks(frames, out, seg)
        return out
    # Batches side by side on single-threaded operations: the wrapper's own work (resizing, the largest
    # region, the zoomed second pass) then runs in parallel too. 1.35x faster than 2-thread operations here.
    from concurrent.futures import ThreadPoolExecutor

    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(threads, thread_name_prefix="segment") as pool:
            for n in pool.map(one, starts):
                done += n
                if progress is not None:
                    progress("segment", done, len(frames))
    finally:
        torch.set_num_threads(threads)
    guard_sweep_masks(frames, out, seg)
    return out


GUARD_WINDOW = 10
"""Frames either side whose median centroid is where a frame's CCA is expected (a sweep moves it slowly)."""
GUARD_DISTANCE = 0.75
"""A mask whose centroid lies farther than this many lumen diameters from the expected place is another dark
structure (a jugular vein, a gap between muscles) that the segmenter found larger than the CCA."""


def guard_sweep_masks(frames: np.ndarray, masks: np.ndarray | MaskStack, seg: Any) -> list[int]:
    """Re-segment frames whose mask jumped away from where its neighbours put the CCA, keeping the region in a
    box around the expected place (:meth:`pipeline.segment.Segmenter.predict_batch` with ``boxes``); ``masks``
    is updated in place. Returns the indices of the frames re-segmented."""
    cen = mask_centroids(masks)
    areas = mask_areas(masks).astype(float)
    found = areas > 0
    if found.sum() < 3:
        return []
    diameter = float(2.0 * np.sqrt(np.median(areas[found]) / np.pi))
    todo, boxes = [], []
    for i in (int(k) for k in np.flatnonzero(found)):
        lo, hi = max(i - GUARD_WINDOW, 0), min(i + GUARD_WINDOW + 1, len(masks))
        near = [k for k in range(lo, hi) if k != i and found[k]]
        if len(near) < 2:
            continue
        ref = np.median(cen[near], axis=0)
        if float(np.hypot(*(cen[i] - ref))) > GUARD_DISTANCE * diameter:
            r, c = ref
            todo.append(i)
            boxes.append((c - diameter / 2, r - diameter / 2, c + diameter / 2, r + diameter / 2))
    if todo:
        for i, m in zip(todo, seg.predict_batch([frames[i] for i in todo], boxes), strict=True):
            masks[i] = m
        log.info("segmentation: %d frame(s) whose mask was another structure, away from the CCA of the frames "
                 "around them, re-segmented in the CCA's place (frames %s)", len(todo),
                 ", ".join(str(i) for i in todo[:10]) + (" ..." if len(todo) > 10 else ""))
    return todo


def read_mask_folder(folder: str | Path, n: int, shape: tuple[int, int]) -> MaskStack:
    """Given masks: ``folder/NNNNNN.png`` (frame index, six digits, as the sweep's frames), 0/255, bool out."""
    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"mask folder {root} does not exist; --masks takes model, truth, recorded or a folder")
    out = MaskStack(n, shape)
    missing = []
    for i in range(n):
        p = root / f"{i:06d}.png"
        if not p.is_file():
            missing.append(p.name)
            continue
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{p} is not a readable image")
        if img.shape != shape:
            raise ValueError(f"{p} is {img.shape[0]}x{img.shape[1]}, the frames {shape[0]}x{shape[1]}")
        out[i] = img > 127
    if missing:
        shown = ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else "")
        raise ValueError(f"{root} lacks {len(missing)} of {n} masks ({shown}); one PNG per frame, named like the "
                         "frames (000000.png ...)")
    return out


def cca_masks_for(sweep: Sweep, source: str | Path | np.ndarray, *, input_path: str | Path | None = None,
                  progress: ProgressFn | None = None) -> tuple[MaskStack, str]:
    """The CCA masks of a sweep from ``source``: ("model" | "truth" | "recorded" | folder | bool array or
    :class:`pipeline.masks.MaskStack`), as a ``MaskStack``."""
    if isinstance(source, np.ndarray | MaskStack):
        m = source if isinstance(source, MaskStack) else np.asarray(source, dtype=bool)
        if tuple(m.shape) != sweep.frames.shape:
            raise ValueError(f"given masks {tuple(m.shape)} differ from the frames {sweep.frames.shape}")
        return to_stack(m), "given"
    name = str(source)
    if name == "truth":
        if sweep.lumen_masks is None:
            raise ValueError("the input has no truth masks (truth/lumen): it is not a simulated sweep; pass "
                             "--masks model or --masks DIR")
        return to_stack(sweep.lumen_masks), "truth"
    if name == "model":
        return segment_cca(sweep.frames, progress=progress), "model"
    if name == "recorded":
        from pipeline.recording import LUMEN, read_recorded_masks

        if input_path is None or Path(input_path).suffix.lower() != ".rrd":
            raise ValueError("--masks recorded needs an .rrd recording as input")
        masks = read_recorded_masks(input_path, frame_numbers=sweep.meta.get("frame_numbers"))
        if masks is None:
            raise ValueError(f"{input_path} has no '{LUMEN}' masks; pass --masks model, truth or DIR")
        return to_stack(masks), "recorded"
    return read_mask_folder(name, len(sweep), sweep.shape), str(Path(name))
