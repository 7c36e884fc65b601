"""The analysis after a sweep (seed §II.D), as one library call: CCA masks -> intima-media and IMT ->
compensation -> stacked volume -> longitudinal view.

>>> sweep = load_input("sweeps/s3")                 # a sweep folder or an .rrd recording
>>> result = analyze_sweep(sweep, masks="truth")    # or "model" (the segmenter), or bool (N, rows, cols)
>>> write_results(result, sweep, "out/s3")

This module is the chain itself (:func:`analyze_sweep`, its settings and its result). What it reads and
writes lives beside it: the inputs in ``pipeline.load`` (:func:`load_input`), the CCA masks' sources in
``pipeline.cca_masks`` (:func:`cca_masks_for`: the segmenter, the truth, a recording's, a folder, an array) and
the output files in ``pipeline.outputs`` (:func:`write_results`). Their names are re-exported here, the
library's one documented entry point (``docs/analysis.md``); the project's own code imports them from their
modules.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cca_masks import GUARD_DISTANCE as GUARD_DISTANCE
from pipeline.cca_masks import GUARD_WINDOW as GUARD_WINDOW
from pipeline.cca_masks import ProgressFn as ProgressFn
from pipeline.cca_masks import cca_masks_for as cca_masks_for
from pipeline.cca_masks import guard_sweep_masks as guard_sweep_masks
from pipeline.cca_masks import read_mask_folder as read_mask_folder
from pipeline.cca_masks import segment_cca as segment_cca
from pipeline.compensate import Compensation, CompensationConfig, compensate, mask_centroids
from pipeline.intima import (
    FarWall,
    IntimaConfig,
    IntimaResult,
    measure_far_wall,
    sample_far_wall,
    sweep_interfaces,
    sweep_profiles,
)
from pipeline.load import load_input as load_input
from pipeline.masks import MaskStack, mask_areas, to_stack
from pipeline.metrics import cardiac_band, power_removed
from pipeline.outputs import FRAME_COLUMNS as FRAME_COLUMNS
from pipeline.outputs import OUTPUT_FILES as OUTPUT_FILES
from pipeline.outputs import check_out_dir as check_out_dir
from pipeline.outputs import write_frames_csv as write_frames_csv
from pipeline.outputs import write_results as write_results
from pipeline.reconstruct import StackReconstructor, StackVolume
from pipeline.reslice import LABEL_INTIMA_MEDIA, LABEL_LUMEN, LongitudinalView, ResliceConfig, longitudinal_view
from pipeline.sweep import Sweep

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class AnalysisConfig:
    """Settings of every stage; the defaults are the documented ones (``docs/analysis.md``)."""

    intima: IntimaConfig = field(default_factory=IntimaConfig)
    compensation: CompensationConfig = field(default_factory=CompensationConfig)
    reslice: ResliceConfig = field(default_factory=ResliceConfig)
    slice_mm: float | None = None
    """Voxel spacing along the scan; default the median frame step."""
    max_gap_mm: float = 1.0
    uncompensated_view: bool = True
    """Also reslice a longitudinal view from the uncompensated frames (for comparison, as the paper's Fig. 6c)."""
    imt_consistency_mm: float | None = 0.12
    """A positive frame whose IMT differs by more than this from the median of the positive frames within
    ``imt_consistency_frames`` of it becomes negative (an artery's IMT does not jump along a fraction of a
    millimetre of scan; such a frame is a speckle or segmentation outlier). None: no check."""
    imt_consistency_frames: int = 3
    profile_frames: int = 3
    """Masks that are not exact: each frame's interfaces are placed on the mean far-wall profile of it and up to
    this many frames either side within ``profile_window_mm`` of scan (``pipeline.intima.sweep_profiles``;
    0: each frame on its own profile). Measured on the simulator's tuning subjects 0-19 with scanner presets
    (60 frames over 40 mm), the segmenter's masks: recall 0.935 -> 0.996, MAE 0.077 -> 0.070 mm; default scanner
    (0-9): 0.988 -> 1.000, MAE 0.033 -> 0.025 mm, max 0.137 -> 0.089 mm; on the held-out real momot sweeps the
    segmenter's and the experts' masks give IMTs 0.045 -> 0.026 mm apart (docs/analysis.md)."""
    profile_window_mm: float = 1.5
    sweep_interface_frames: int = 0
    """Masks that are not exact: a frame whose lumen-intima interface was placed by another rule than most of
    the detected frames within this many frames, or on a merged wall echo's rise, takes their median offset
    from the mask's edge (``pipeline.intima.sweep_interfaces``; 0, the default: each frame on its own). Off by
    default: on simulated thin walls 7 raised recall (0.888 -> 0.915), but on the held-out real momot
    recordings it moved the median IMT by +0.10 mm (0.36 -> 0.47 mm) and measured 4 fewer of 69 frames, and
    with no real truth that shift cannot be called right (docs/analysis.md)."""

    def __post_init__(self) -> None:
        if self.slice_mm is not None and self.slice_mm <= 0:
            raise ValueError(f"slice_mm must be > 0 mm, got {self.slice_mm}")
        if self.max_gap_mm < 0:
            raise ValueError("max_gap_mm must be >= 0 mm")
        if self.profile_frames < 0 or not self.profile_window_mm > 0:
            raise ValueError(f"need profile_frames >= 0 and profile_window_mm > 0, got {self.profile_frames}, "
                             f"{self.profile_window_mm}")
        if self.sweep_interface_frames < 0:
            raise ValueError(f"sweep_interface_frames must be >= 0, got {self.sweep_interface_frames}")
        if self.imt_consistency_mm is not None and self.imt_consistency_mm <= 0:
            raise ValueError("imt_consistency_mm must be > 0 mm (or None for no check)")
        if self.imt_consistency_frames < 1:
            raise ValueError("imt_consistency_frames must be >= 1")


@dataclass
class AnalysisResult:
    """Everything :func:`analyze_sweep` found. N frames of (rows, cols) pixels.

    Attributes
    ----------
    frame_numbers : int (N,) the frames' numbers (a recording's ``frame`` values; else 0..N-1).
    times_s : (N,) frame times.
    mask_source : where the CCA masks came from ("model", "truth", "recorded", "given" or a folder).
    cca_masks : the CCA lumen masks used, (N, rows, cols) as a :class:`pipeline.masks.MaskStack` (each frame's
        box only; ``masks[i]`` is frame i's dense bool mask, ``np.asarray(masks)`` the dense stack).
    imt_mm : (N,) IMT per frame, NaN where the intima-media is not identified.
    im_identified : bool (N,) frames positive for the intima-media (``pipeline.intima``'s rule and the
        sweep's consistency check).
    im_identified_per_frame : bool (N,) positive by the per-frame rule alone (before the consistency check).
    im_masks : far-wall intima-media masks of the original frames (N, rows, cols), a ``MaskStack``.
    im_reasons : why each negative frame is negative ("" for positive ones).
    compensation : the compensation (compensated masks and images, centroids, areas).
    volume, labels : the stacked compensated B-mode volume and its labels (1 lumen, 2 intima-media).
    longitudinal : the longitudinal view from the compensated volume.
    longitudinal_uncompensated : the same from the uncompensated frames, or None.
    timings_s : seconds per stage.
    """

    frame_numbers: np.ndarray
    times_s: np.ndarray
    mm_per_row: float
    mm_per_col: float
    mask_source: str
    cca_masks: MaskStack
    imt_mm: np.ndarray
    im_identified: np.ndarray
    im_masks: MaskStack
    im_reasons: list[str]
    im_identified_per_frame: np.ndarray
    compensation: Compensation
    volume: StackVolume
    labels: StackVolume
    longitudinal: LongitudinalView
    longitudinal_uncompensated: LongitudinalView | None
    config: AnalysisConfig
    timings_s: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.imt_mm)

    @property
    def lumen_volume_mm3(self) -> float:
        """Volume of the compensated CCA lumen in the stacked label volume, mm^3."""
        data = self.labels.data
        # Counted a slab at a time: a comparison of the whole volume would hold a bool copy of it (0.25 MB a frame
        # of the sweep, the largest transient of writing the outputs).
        voxels = sum(int(np.count_nonzero(data[a:a + 16] == LABEL_LUMEN)) for a in range(0, data.shape[0], 16))
        return float(voxels) * self.labels.voxel_volume_mm3

    def frame_table(self) -> dict[str, np.ndarray]:
        """The per-frame table (``FRAME_COLUMNS``); NaN where a value does not exist."""
        n = len(self)
        boxes = np.full((n, 4), np.nan)
        cca = to_stack(self.cca_masks)
        for i in range(n):
            box = cca.box(i)
            if box is not None:
                boxes[i] = (box[2], box[0], box[3], box[1])  # (x0, y0, x1, y1) of (r0, r1, c0, c1)
        c0 = mask_centroids(self.cca_masks)
        c1 = self.compensation.centroids_compensated_rc
        return {
            "frame": self.frame_numbers.astype(np.float64), "detected": np.isfinite(boxes[:, 0]).astype(float),
            "x0": boxes[:, 0], "y0": boxes[:, 1], "x1": boxes[:, 2], "y1": boxes[:, 3],
            "cca_area_px": mask_areas(self.cca_masks).astype(float),
            "cca_area_compensated_px": self.compensation.areas_compensated_px,
            "cx_px": c0[:, 1], "cy_px": c0[:, 0], "cx_compensated_px": c1[:, 1], "cy_compensated_px": c1[:, 0],
            "imt_mm": np.where(self.im_identified, self.imt_mm, np.nan),
            "im_identified": self.im_identified.astype(float),
        }

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json``."""
        pos = self.im_identified & np.isfinite(self.imt_mm)
        imt = self.imt_mm[pos]
        comp = self.compensation
        rate = 1.0 / float(np.median(np.diff(self.times_s))) if len(self) > 1 else float("nan")
        band = cardiac_band(None)
        removed = power_removed(comp.areas_px, comp.areas_compensated_px, rate, band) if len(self) > 16 else None
        nan_to_none = _finite_or_none
        return {
            "frames": len(self),
            "positive_frames": int(pos.sum()),
            "imt_mm": {"mean": nan_to_none(imt.mean() if imt.size else math.nan),
                       "sd": nan_to_none(imt.std(ddof=1) if imt.size > 1 else math.nan),
                       "median": nan_to_none(np.median(imt) if imt.size else math.nan), "count": int(imt.size)},
            "imt_longitudinal_mm": nan_to_none(self.longitudinal.imt_mm),
            "mask_source": self.mask_source,
            "cca_frames": int((mask_areas(self.cca_masks) > 0).sum()),
            "compensation": {
                "flow": comp.method, "threshold": float(comp.threshold), "frames_used": int(comp.valid.sum()),
                "flow_dice_median": nan_to_none(float(np.nanmedian(comp.flow_dice))
                                                if np.isfinite(comp.flow_dice).any() else math.nan),
                "cardiac_band_hz": list(band),
                "cardiac_power_removed": nan_to_none(removed) if removed is not None else None,
            },
            "volume": {"shape_zyx": list(self.volume.data.shape), "spacing_mm_xyz": list(self.volume.spacing_mm),
                       "origin_mm": self.volume.origin_mm.tolist(), "lumen_volume_mm3": self.lumen_volume_mm3},
            "pixel_spacing_mm": {"row": self.mm_per_row, "col": self.mm_per_col},
            "timings_s": {k: round(v, 3) for k, v in self.timings_s.items()},
            "config": _jsonable(asdict(self.config)),
        }


def _finite_or_none(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# --- the analysis -----------------------------------------------------------------------------------------
_libc: Any = None


def _trim_heap() -> None:
    """Give the memory freed by a stage back to the system. glibc's malloc keeps freed blocks in its arenas
    (one per thread that allocated them: the segmenter's and the flow's workers), so without this every
    stage's temporaries stay in the resident set and add up to the peak. A no-op where there is no glibc."""
    global _libc
    if _libc is None:
        import ctypes
        import ctypes.util

        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _libc.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _libc = False
    if _libc:
        _libc.malloc_trim(0)


def frame_labels(lumen: np.ndarray, intima_media: np.ndarray) -> np.ndarray:
    """A frame's labels for the stacked volume: uint8, 1 lumen, 2 intima-media, 0 elsewhere. The intima-media
    wins where both are set: where a mask reaches past the lumen-intima interface found on the image, the band
    starts inside it (``pipeline.intima.measure_far_wall``) and the lumen ends there."""
    return np.where(intima_media, LABEL_INTIMA_MEDIA, np.where(lumen, LABEL_LUMEN, 0)).astype(np.uint8)


def analyze_sweep(
    sweep: Sweep, *, masks: str | Path | np.ndarray = "model", config: AnalysisConfig | None = None,
    progress: ProgressFn | None = None, input_path: str | Path | None = None,
) -> AnalysisResult:
    """Run the whole analysis on a sweep.

    Parameters
    ----------
    sweep : frames, poses, times and pixel spacing.
    masks : where the CCA lumen masks come from: "model" (the segmenter; the default), "truth" (the sweep's
        truth masks), "recorded" (``us/bmode/lumen`` of the .rrd at ``input_path``), a folder of PNG masks,
        or a bool array (N, rows, cols).
    config : settings of every stage.
    progress : ``progress(stage, done, total)`` for long stages ("segment", "intima", "flow", "stack").
    """
    cfg = config or AnalysisConfig()
    n = len(sweep)
    if n < 2:
        raise ValueError(f"a sweep needs at least 2 frames to analyse, got {n}")
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    cca, source = cca_masks_for(sweep, masks, input_path=input_path, progress=progress)
    _trim_heap()
    timings["masks"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    imt = np.full(n, np.nan)
    ident = np.zeros(n, dtype=bool)
    im_masks = MaskStack(n, sweep.shape)
    # Only the simulator's truth (and masks the caller passes as arrays) follow the lumen-intima interface to
    # the pixel; the segmenter's, those in a recording (the segmenter's again) and a folder's (often hand
    # drawn) do not, so for them the interface is found on the image (IntimaConfig.li_from_image).
    exact = source in ("truth", "given")
    intima_cfg = cfg.intima if exact else replace(cfg.intima, li_from_image=True)
    # Each frame's far wall sampled once (pipeline.intima.sample_far_wall), then measured: on its neighbours'
    # mean profile where the mask is not exact (AnalysisConfig.profile_frames), else on its own.
    walls: list[FarWall | None] = []
    reasons = [""] * n
    placed = [(False, "", 0.0)] * n
    for i in range(n):
        w = sample_far_wall(sweep.frames[i], cca[i], mm_per_row=sweep.mm_per_row, mm_per_col=sweep.mm_per_col,
                            config=intima_cfg)
        walls.append(w if isinstance(w, FarWall) else None)
        if isinstance(w, IntimaResult):  # failed before its interfaces: final now
            reasons[i] = w.reason
        if progress is not None and (i % 10 == 9 or i == n - 1):
            progress("intima", i + 1, n)
    profiles: list[np.ndarray | None] = [None] * n
    if not exact and cfg.profile_frames > 0:
        profiles = sweep_profiles(walls, sweep.base_from_probe[:, :3, 3], frames=cfg.profile_frames,
                                  window_mm=cfg.profile_window_mm)
    for i, w in enumerate(walls):
        if w is None:
            continue
        r = measure_far_wall(w, intima_cfg, profile=profiles[i])
        placed[i] = (r.detected, r.interface_rule, r.interface_mm)
        imt[i], ident[i], im_masks[i], reasons[i] = r.imt_mm, r.detected, r.im_mask, r.reason
    if not exact and cfg.sweep_interface_frames > 0:
        # Where the placement rule flips along the sweep, the neighbours' placement (pipeline.intima.sweep_interfaces)
        steady = sweep_interfaces(placed, window=cfg.sweep_interface_frames)
        for i in range(n):
            w = walls[i]
            if w is not None and np.isfinite(steady[i]) and abs(steady[i] - placed[i][2]) > 0.005:
                r = measure_far_wall(w, replace(intima_cfg, li_fixed_mm=float(steady[i])), profile=profiles[i])
                imt[i], ident[i], im_masks[i], reasons[i] = r.imt_mm, r.detected, r.im_mask, r.reason
    ident_per_frame = ident.copy()
    if cfg.imt_consistency_mm is not None:
        ident = _consistent(imt, ident, reasons, cfg.imt_consistency_frames, cfg.imt_consistency_mm)
    _trim_heap()
    timings["intima"] = time.perf_counter() - t0

    # The uncompensated view first, while no compensated frames or volume are held: its volume is let go
    # before theirs exist (the peak holds one pair of volumes, not two).
    t0 = time.perf_counter()
    view_raw = None
    if cfg.uncompensated_view:
        raw = StackReconstructor.for_poses(sweep.base_from_probe, image_shape=sweep.shape,
                                           mm_per_row=sweep.mm_per_row, mm_per_col=sweep.mm_per_col,
                                           slice_mm=cfg.slice_mm, max_gap_mm=cfg.max_gap_mm)
        for i in range(n):
            raw.add(sweep.frames[i], sweep.base_from_probe[i], labels=frame_labels(cca[i], im_masks[i]))
        raw_volume, raw_labels = raw.take_volumes()
        del raw
        assert raw_labels is not None
        view_raw = longitudinal_view(raw_volume, raw_labels, cfg.reslice)
        del raw_volume, raw_labels
    _trim_heap()
    t_reslice_raw = time.perf_counter() - t0

    t0 = time.perf_counter()
    comp = compensate(
        sweep.frames, cca, times_s=sweep.times_s, base_from_probe=sweep.base_from_probe,
        mm_per_row=sweep.mm_per_row, mm_per_col=sweep.mm_per_col, im_masks=im_masks, config=cfg.compensation,
        progress=None if progress is None else (lambda d, t: progress("flow", d, t)),
    )
    _trim_heap()
    timings["compensation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    rec = StackReconstructor.for_poses(sweep.base_from_probe, image_shape=sweep.shape, mm_per_row=sweep.mm_per_row,
                                       mm_per_col=sweep.mm_per_col, slice_mm=cfg.slice_mm, max_gap_mm=cfg.max_gap_mm)
    assert comp.im_masks is not None
    for i in range(n):
        rec.add(comp.images[i], sweep.base_from_probe[i], labels=frame_labels(comp.masks[i], comp.im_masks[i]))
        if progress is not None and (i % 25 == 24 or i == n - 1):
            progress("stack", i + 1, n)
    volume, labels = rec.take_volumes()
    del rec
    assert labels is not None
    _trim_heap()
    timings["reconstruction"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    view = longitudinal_view(volume, labels, cfg.reslice)
    timings["reslice"] = time.perf_counter() - t0 + t_reslice_raw
    timings["analysis_total"] = time.perf_counter() - t_all
    numbers = np.asarray(sweep.meta.get("frame_numbers", np.arange(n)), dtype=np.int64)
    if numbers.shape != (n,):
        numbers = np.arange(n, dtype=np.int64)
    log.info("analysed %d frames: %d positive, IMT %.3f mm, %.1f s", n, int(ident.sum()),
             float(np.nanmean(np.where(ident, imt, np.nan))) if ident.any() else float("nan"),
             timings["analysis_total"])
    return AnalysisResult(
        frame_numbers=numbers, times_s=sweep.times_s.copy(), mm_per_row=sweep.mm_per_row,
        mm_per_col=sweep.mm_per_col, mask_source=source, cca_masks=cca, imt_mm=imt, im_identified=ident,
        im_masks=im_masks, im_reasons=reasons, im_identified_per_frame=ident_per_frame, compensation=comp,
        volume=volume, labels=labels, longitudinal=view, longitudinal_uncompensated=view_raw, config=cfg,
        timings_s=timings,
    )


def _consistent(imt: np.ndarray, ident: np.ndarray, reasons: list[str], window: int, tol_mm: float) -> np.ndarray:
    """Positive frames whose IMT agrees (within ``tol_mm``) with the median of the positive frames within
    ``window`` frames; the others become negative, with a reason."""
    out = ident.copy()
    n = len(imt)
    for i in (int(k) for k in np.flatnonzero(ident)):
        nb = [j for j in range(max(i - window, 0), min(i + window + 1, n)) if j != i and ident[j]]
        if len(nb) < 2:
            continue
        med = float(np.median(imt[nb]))
        if abs(imt[i] - med) > tol_mm:
            out[i] = False
            reasons[i] = f"IMT {imt[i]:.2f} mm inconsistent with neighbouring frames ({med:.2f} mm)"
    return out
