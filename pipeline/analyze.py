"""The analysis after a sweep (seed §II.D), as one library call: CCA masks -> intima-media and IMT ->
compensation -> stacked volume -> longitudinal view; and the files ``carotid analyze`` writes.

>>> sweep = load_input("sweeps/s3")                 # a sweep folder or an .rrd recording
>>> result = analyze_sweep(sweep, masks="truth")    # or "model" (the segmenter), or bool (N, rows, cols)
>>> write_results(result, sweep, "out/s3")

CCA masks come from a pluggable source: the segmenter (``"model"``: ``pipeline.segment.Segmenter``), the
sweep's ground truth (``"truth"``), masks logged in a recording (``"recorded"``), or any bool array.
"""

from __future__ import annotations

import csv
import errno
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.compensate import Compensation, CompensationConfig, compensate, mask_centroids
from pipeline.intima import IntimaConfig, segment_intima_media, sweep_interfaces
from pipeline.masks import MaskStack, mask_areas, to_stack
from pipeline.metrics import cardiac_band, power_removed
from pipeline.reconstruct import StackReconstructor, StackVolume
from pipeline.reslice import LABEL_INTIMA_MEDIA, LABEL_LUMEN, LongitudinalView, ResliceConfig, longitudinal_view
from pipeline.sweep import Sweep, SweepFormatError, read_sweep

log = logging.getLogger(__name__)

ProgressFn = Callable[[str, int, int], None]
"""``progress(stage, done, total)``: called while long stages run."""

FRAME_COLUMNS = (
    "frame", "detected", "x0", "y0", "x1", "y1", "cca_area_px", "cca_area_compensated_px", "cx_px", "cy_px",
    "cx_compensated_px", "cy_compensated_px", "imt_mm", "im_identified",
)
"""Columns of ``frames.csv`` (``docs/analysis.md``)."""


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
        return float((self.labels.data == LABEL_LUMEN).sum()) * self.labels.voxel_volume_mm3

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


# --- inputs -----------------------------------------------------------------------------------------------
def load_input(path: str | Path, *, with_truth: bool = True, plus_config: str | Path | None = None,
               frame_spacing_mm: float | None = None, teleop: bool = False) -> Sweep:
    """A sweep folder, an ``.rrd`` recording, a PLUS ``.mha`` sequence (through ``pipeline.plus``, with its
    device-set XML ``plus_config`` where the calibration lives there) or a DICOM cine loop (``pipeline.dicom``:
    pose unknown, frames stacked ``frame_spacing_mm`` apart) as a :class:`Sweep`; a clear ``ValueError`` when
    it is none of them."""
    from pipeline.recording import read_sweep_rrd

    p = Path(path)
    if p.is_dir():
        return read_sweep(p, with_truth=with_truth)
    if p.is_file():
        if p.suffix.lower() == ".rrd":
            return read_sweep_rrd(p, with_truth=with_truth, teleop=teleop)
        if p.suffix.lower() in (".mha", ".mhd"):
            from pipeline.plus import read_plus_sweep  # part of this package: it cannot be missing

            sweep: Sweep = read_plus_sweep(p, plus_config)
            return sweep
        from pipeline.dicom import is_dicom, read_dicom_sweep

        if is_dicom(p):
            dicom_sweep: Sweep = read_dicom_sweep(p, frame_spacing_mm=frame_spacing_mm)
            return dicom_sweep
        raise SweepFormatError(f"{p} is neither a sweep folder nor an .rrd recording (nor a PLUS .mha sequence or "
                               "a DICOM file)")
    raise SweepFormatError(f"{p} does not exist; give a sweep folder or an .rrd recording")


def segment_cca(frames: np.ndarray, *, progress: ProgressFn | None = None, batch: int = 24) -> MaskStack:
    """CCA lumen masks (N, rows, cols; a :class:`pipeline.masks.MaskStack`) from the segmenter
    (``pipeline.segment``); a frame whose mask jumped to another structure is re-segmented where the frames
    around it have the CCA (:func:`guard_sweep_masks`).

    The sweep goes in runs of ``batch`` consecutive frames (:meth:`pipeline.segment.Segmenter.predict_sequence`:
    the whole-frame pass on every sixth frame only, the zoomed pass on each frame in a window tracked between).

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
    reasons: list[str] = []
    # Only the simulator's truth (and masks the caller passes as arrays) follow the lumen-intima interface to
    # the pixel; the segmenter's, those in a recording (the segmenter's again) and a folder's (often hand
    # drawn) do not, so for them the interface is found on the image (IntimaConfig.li_from_image).
    exact = source in ("truth", "given")
    intima_cfg = cfg.intima if exact else replace(cfg.intima, li_from_image=True)
    placed: list[tuple[bool, str, float]] = []  # how each frame's interface was placed (not the whole result)
    for i in range(n):
        r = segment_intima_media(sweep.frames[i], cca[i], mm_per_row=sweep.mm_per_row,
                                 mm_per_col=sweep.mm_per_col, config=intima_cfg)
        placed.append((r.detected, r.interface_rule, r.interface_mm))
        imt[i] = r.imt_mm
        ident[i] = r.detected
        im_masks[i] = r.im_mask
        reasons.append(r.reason)
        if progress is not None and (i % 10 == 9 or i == n - 1):
            progress("intima", i + 1, n)
    if not exact and cfg.sweep_interface_frames > 0:
        # Where the placement rule flips along the sweep, the neighbours' placement (pipeline.intima.sweep_interfaces)
        steady = sweep_interfaces(placed, window=cfg.sweep_interface_frames)
        for i in range(n):
            if np.isfinite(steady[i]) and abs(steady[i] - placed[i][2]) > 0.005:
                r = segment_intima_media(sweep.frames[i], cca[i], mm_per_row=sweep.mm_per_row,
                                         mm_per_col=sweep.mm_per_col,
                                         config=replace(intima_cfg, li_fixed_mm=float(steady[i])))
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
            lab = np.where(cca[i], LABEL_LUMEN, np.where(im_masks[i], LABEL_INTIMA_MEDIA, 0)).astype(np.uint8)
            raw.add(sweep.frames[i], sweep.base_from_probe[i], labels=lab)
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
        lab = np.where(comp.masks[i], LABEL_LUMEN, np.where(comp.im_masks[i], LABEL_INTIMA_MEDIA, 0)).astype(np.uint8)
        rec.add(comp.images[i], sweep.base_from_probe[i], labels=lab)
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


# --- outputs ----------------------------------------------------------------------------------------------
OUTPUT_FILES = ("summary.json", "frames.csv", "volume.mha", "volume_mask.mha", "volume.nrrd", "volume_mask.nrrd",
                "longitudinal.png",
                "longitudinal_overlay.png", "analysis.rrd")


def write_frames_csv(result: AnalysisResult, path: str | Path) -> Path:
    """``frames.csv``: one row per frame, ``FRAME_COLUMNS``; empty cells where a value does not exist."""
    table = result.frame_table()
    ints = {"frame", "detected", "im_identified"}
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FRAME_COLUMNS)
        for i in range(len(result)):
            row = []
            for c in FRAME_COLUMNS:
                v = float(table[c][i])
                if not math.isfinite(v):
                    row.append("")
                elif c in ints or c in ("x0", "y0", "x1", "y1", "cca_area_px", "cca_area_compensated_px"):
                    row.append(str(int(v)))
                else:
                    row.append(f"{v:.4f}")
            w.writerow(row)
    return Path(path)


def check_out_dir(out_dir: str | Path, *, overwrite: bool = False) -> Path:
    """Refuse an ``--out`` that is not a folder or already holds results (before any work is done). A folder
    left by a failed run holds none: its outputs never reached their names (``pipeline.atomic``)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.exists() and not overwrite and any((out / name).exists() for name in OUTPUT_FILES):
        raise FileExistsError(f"{out} already holds analysis results; choose another --out or pass --overwrite")
    return out


def write_results(
    result: AnalysisResult, sweep: Sweep, out_dir: str | Path, *, overwrite: bool = False, rrd: bool = True,
    recording_id: str | None = None, input_name: str | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, Path]:
    """Write the outputs of ``carotid analyze`` into ``out_dir`` (see ``docs/analysis.md``); returns the paths.

    ``summary.json``, ``frames.csv``, ``volume.mha`` and ``volume_mask.mha`` (MetaImage, mm spacing and origin
    in the base frame; the same as ``.nrrd`` for 3D Slicer), ``longitudinal.png``, ``longitudinal_overlay.png`` (and
    ``longitudinal_uncompensated.png`` when computed), and with ``rrd`` ``analysis.rrd``: the sweep and the
    results for review in the Rerun viewer.

    Written atomically (``pipeline.atomic``): into a staging folder inside ``out_dir`` first, then renamed into
    place, ``summary.json`` last; a failure (a full disk, a kill) leaves none of them under its name.
    """
    from pipeline.atomic import staged_outputs

    out = check_out_dir(out_dir, overwrite=overwrite)
    with staged_outputs(out, last=("summary.json",)) as stage:
        staged = _write_results(result, sweep, stage, rrd=rrd, recording_id=recording_id, input_name=input_name,
                                progress=progress)
        if overwrite:  # a previous run's output this run does not write again must not pass for this run's
            for name in (*OUTPUT_FILES, "longitudinal_uncompensated.png"):
                if name not in staged and (out / name).exists():
                    (out / name).unlink()
    return {name: out / name for name in staged}


def _write_results(
    result: AnalysisResult, sweep: Sweep, out: Path, *, rrd: bool, recording_id: str | None,
    input_name: str | None, progress: ProgressFn | None,
) -> dict[str, Path]:
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.recording import log_analysis, log_sweep, open_recording
    from pipeline.volumes import write_metaimage, write_nrrd

    t0 = time.perf_counter()
    paths: dict[str, Path] = {}
    paths["frames.csv"] = write_frames_csv(result, out / "frames.csv")

    def volume_files() -> dict[str, Path]:
        written: dict[str, Path] = {}
        for stem, vol in (("volume", result.volume), ("volume_mask", result.labels)):
            # The same voxels as MetaImage and NRRD, with spacing, origin and direction in the base frame.
            v = vol.as_image()
            written[f"{stem}.mha"] = write_metaimage(out / f"{stem}.mha", v)
            written[f"{stem}.nrrd"] = write_nrrd(out / f"{stem}.nrrd", v)
        return written

    # The volume files are written beside the rest: their gzip lets go of the GIL, so the second core
    # compresses them while this one logs analysis.rrd. A failure of either is raised here all the same.
    with ThreadPoolExecutor(1, thread_name_prefix="volumes") as pool:
        volumes_written = pool.submit(volume_files)
        for name, img in (("longitudinal.png", result.longitudinal.image_smoothed),
                          ("longitudinal_overlay.png", result.longitudinal.overlay)):
            if not cv2.imwrite(str(out / name), img):
                raise OSError(errno.EIO, "could not write the image", str(out / name))
            paths[name] = out / name
        if result.longitudinal_uncompensated is not None:
            p = out / "longitudinal_uncompensated.png"
            if not cv2.imwrite(str(p), result.longitudinal_uncompensated.overlay):
                raise OSError(errno.EIO, "could not write the image", str(p))
            paths[p.name] = p
        if rrd:
            rec = open_recording(out / "analysis.rrd", recording_id=recording_id)
            try:
                log_sweep(rec, sweep, progress=None if progress is None else (lambda d, t: progress("rrd", d, t)))
                log_analysis(rec, result)
                try:
                    rec.flush()
                except Exception as exc:  # Rerun's file writer stopped on a write error (a full disk)
                    raise OSError(errno.EIO, str(exc), str(out / "analysis.rrd")) from exc
            finally:
                rec.disconnect()
            paths["analysis.rrd"] = out / "analysis.rrd"
        paths.update(volumes_written.result())
    result.timings_s["write"] = time.perf_counter() - t0
    summary = result.summary()
    summary["input"] = input_name
    if isinstance(sweep.meta.get("source"), dict):  # where the frames came from (a DICOM loop's unknown pose)
        summary["source"] = sweep.meta["source"]
    summary["pose_known"] = bool(sweep.meta.get("pose_known", True))
    if isinstance(sweep.meta.get("scan"), dict):  # whether the scan finished, and how much of it there is
        summary["scan"] = sweep.meta["scan"]
    summary["outputs"] = sorted([*paths, "summary.json"])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    paths["summary.json"] = out / "summary.json"
    return paths
