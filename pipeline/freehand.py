"""Pose-based freehand volume reconstruction, as PLUS's ``vtkPlusVolumeReconstructor`` does it.

This is the general case of the seed's stacking (§II.D): every frame is pasted into a voxel grid at its own
pose, whatever the poses are. The algorithm follows PLUS (``vtkPlusPasteSliceIntoVolume``,
``vtkPlusFillHolesInVolume``, ``SetOutputExtentFromFrameList``) step by step, including its integer and
fixed-point arithmetic, so that the same input and settings give the same voxels:

1. **Output grid.** For every frame with a valid transform, the four corners of the (clipped) frame,
   ``(x0, y0), (x0, y1), (x1, y0), (x1, y1)`` with ``x0 = max(0, clipX)``, ``x1 = min(cols-1, clipX + clipW)``
   (PLUS's inclusive bound), are mapped by ImageToReference; the origin is the minimum over them (not
   rounded). Along each axis the last voxel index is ``e = R((max - min) / spacing)``, so the grid has
   ``e + 1`` voxels, axes the reference frame's. Which ``R`` depends on the PLUS that made the reference
   (``ReconstructionConfig.extent_rule``, see :data:`EXTENT_RULES`): ``nearest`` (round half up: the grid ends
   at the voxel nearest the farthest corner; PLUS's reference volumes of its VolumeReconstructionOnly
   regression tests), ``truncate`` (``int()``, PLUS's original vtkVolumeReconstructor, whose references the
   older ReconstructionOnly/Nwire test configurations match) or ``ceil`` (the current PlusLib source, one voxel
   more wherever the ratio is not an integer).
2. **Pasting (pixel-driven splatting).** Each pixel ``(u, v)`` of the clip rectangle (and fan, and above the
   pixel-rejection threshold) is mapped into voxel coordinates ``p = VolumeFromReference @ ImageToReference @
   (u, v, 0, 1)``. With ``Optimization = FULL`` this is done in PLUS's 18.14 fixed-point arithmetic (each
   matrix entry rounded to 1/16384, positions accumulated exactly); otherwise in double precision, with
   PLUS's rounding helpers (which add 1.5 * 2^36 and truncate).

   * ``NEAREST_NEIGHBOR``: the pixel goes to the voxel ``round(p)``.
   * ``LINEAR``: the pixel is spread over the 8 voxels around ``p`` with trilinear weights (products of
     fixed-point factors, each rounded, for FULL).
3. **Compounding** where several pixels reach one voxel, in PLUS's order (frames, then rows, then columns,
   then the 8 corners from the last to the first):

   * ``MEAN``: a running weighted mean with an accumulation buffer (uint16, 256 per unit weight); for
     nearest-neighbour in integers, ``out = (256 * in + out * acc) // (acc + 256)`` (truncating, as PLUS does:
     the result drifts below the exact mean), and after 255 insertions
     ``out = trunc(0.99609375 * in + 0.00390625 * out)``; for linear
     ``out = round((w * in + (acc/256) * out) / (w + acc/256))``, ``acc = round(256 * (w + acc/256))``.
   * ``MAXIMUM``: the largest value; with linear interpolation only corners with weight >= 1/8 take part.
   * ``LATEST``: the last value; with linear interpolation only corners with weight >= 1/8.
4. **Hole filling** (``FillHoles = ON``): voxels no pixel reached (accumulation 0) are filled from filled
   voxels by the configured elements, tried in order until one succeeds: ``STICK`` (13 line directions; along
   each, the nearest filled voxel forward and backward within the length limit; the shortest sticks' linear
   interpolations are averaged), ``GAUSSIAN``, ``GAUSSIAN_ACCUMULATION``, ``DISTANCE_WEIGHT_INVERSE`` and
   ``NEAREST_NEIGHBOR`` kernels with a minimum ratio of known voxels.

LINEAR MEAN, the costly case (8 insertions per pixel, each rounding the voxel's running mean, so in PLUS's
order one by one: 84 M and 188 M insertions in PLUS's two slowest test configurations), runs PLUS's insertion
loop compiled with numba (:mod:`pipeline.freehand_mean`). The other modes are vectorised with numpy: per
frame, the k-th insertion into every voxel at once (k = 0, 1, ...), which keeps PLUS's order exactly.

The modules, in the order of the steps: :mod:`pipeline.freehand_config` (the settings),
:mod:`pipeline.freehand_grid` (1), :mod:`pipeline.freehand_arith` (PLUS's fixed point and rounding),
:mod:`pipeline.freehand_paste` (2: which pixels, their voxels and weights), :mod:`pipeline.freehand_compound`
(3) and :mod:`pipeline.freehand_mean` (2 and 3 for LINEAR MEAN, compiled), :mod:`pipeline.freehand_holes` (4);
this module runs them (:func:`reconstruct`) and re-exports the public names.

Not reproduced: ``IMPORTANCE_MASK`` compounding and automatic fan-angle detection (both raise
``ValueError``), PLUS's multi-threaded insertion (order-dependent, not deterministic in PLUS either), and the
recursive accumulation-overflow filtering for components beyond the first.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.freehand_compound import Compounder
from pipeline.freehand_config import (
    COMPOUNDINGS,
    EXTENT_RULES,
    HOLE_FILLING_TYPES,
    INTERPOLATIONS,
    OPTIMIZATIONS,
    HoleFillingElement,
    ReconstructionConfig,
)
from pipeline.freehand_grid import clip_bounds, extent_from_span, image_to_reference_from_sweep, output_geometry
from pipeline.freehand_holes import fill_holes
from pipeline.freehand_paste import Paster
from pipeline.volumes import Volume

__all__ = [
    "COMPOUNDINGS", "EXTENT_RULES", "HOLE_FILLING_TYPES", "INTERPOLATIONS", "OPTIMIZATIONS", "HoleFillingElement",
    "ReconstructionConfig", "ReconstructionResult", "clip_bounds", "extent_from_span", "fill_holes",
    "image_to_reference_from_sweep", "output_geometry", "reconstruct", "reconstruct_sweep",
]

log = logging.getLogger(__name__)


@dataclass
class ReconstructionResult:
    """A reconstructed volume.

    Attributes
    ----------
    volume : uint8 voxels (k, j, i) = (z, y, x) in the reference frame (identity direction), hole-filled
        when the configuration asks.
    accumulation : uint16 (z, y, x), PLUS's accumulation buffer (0 where no pixel arrived).
    frames_inserted : frames pasted.
    frames_skipped : frames left out (invalid transform, or not on the skip interval).
    holes_filled : voxels that hole filling gave a value.
    seconds : wall time per stage.
    """

    volume: Volume
    accumulation: np.ndarray
    frames_inserted: int
    frames_skipped: int
    holes_filled: int = 0
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def dimensions(self) -> tuple[int, int, int]:
        """Voxel counts (x, y, z), as PLUS's ``DimSize``."""
        return tuple(self.volume.size)  # type: ignore[return-value]


def reconstruct(frames: np.ndarray, image_to_reference: np.ndarray, config: ReconstructionConfig, *,
                valid: np.ndarray | None = None, insert: np.ndarray | None = None,
                progress: Callable[[int, int], None] | None = None) -> ReconstructionResult:
    """Reconstruct a volume from tracked frames exactly as PLUS's VolumeReconstructor does.

    Parameters
    ----------
    frames : uint8 (N, rows, cols), pixel (u, v) = (column, row).
    image_to_reference : (N, 4, 4) float: pixel (u, v, 0, 1) to reference mm, per frame.
    config : reconstruction settings (see :class:`ReconstructionConfig`).
    valid : bool (N,), frames with a valid transform (default: all finite ones). Only these define the grid.
    insert : bool (N,), frames to paste (default: ``valid``; PLUS's SkipInterval picks every k-th).
    progress : called as ``progress(done, total)`` after each pasted frame.

    Returns
    -------
    ReconstructionResult (volume in reference coordinates, spacing ``OutputSpacing``, origin as PLUS).

    Raises
    ------
    ValueError
        Bad shapes or dtypes, no valid frame, or a grid too large for memory.
    """
    t0 = time.perf_counter()
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (N, rows, cols), got {frames.dtype} {frames.shape}")
    m = np.asarray(image_to_reference, dtype=np.float64)
    if m.shape != (len(frames), 4, 4):
        raise ValueError(f"{len(frames)} frames but image_to_reference of shape {m.shape}")
    finite = np.all(np.isfinite(m), axis=(1, 2))
    valid = finite if valid is None else (np.asarray(valid, dtype=bool) & finite)
    if not np.any(valid):
        raise ValueError("no frame has a valid ImageToReference transform")
    insert = valid if insert is None else (np.asarray(insert, dtype=bool) & valid)
    rows, cols = frames.shape[1:]
    origin, dims = output_geometry(m[valid], (rows, cols), config)
    n_vox = dims[0] * dims[1] * dims[2]
    log.info("output grid %dx%dx%d voxels of %s mm, origin %s mm", *dims, config.output_spacing_mm,
             np.array2string(origin, precision=3))
    paster = Paster((rows, cols), origin, dims, config)
    comp = Compounder(n_vox, config)
    t_setup = time.perf_counter()
    todo = np.flatnonzero(insert)
    compiled = config.interpolation == "LINEAR" and config.compounding == "MEAN"
    inserted = 0
    for done, i in enumerate(todo, start=1):
        if compiled:
            inserted += paster.paste_linear_mean(frames[i], m[i], comp.out, comp.acc)
        else:
            comp.add(paster.events(frames[i], m[i]))
        if progress is not None:
            progress(done, len(todo))
    t_paste = time.perf_counter()
    vol = comp.out.reshape(dims[2], dims[1], dims[0])
    acc = comp.acc.reshape(dims[2], dims[1], dims[0])
    filled_count = 0
    if config.fill_holes:
        vol, filled_count = fill_holes(vol, acc, config.hole_filling)
    t_fill = time.perf_counter()
    volume = Volume(data=vol, spacing_mm=np.asarray(config.output_spacing_mm, dtype=np.float64), origin_mm=origin,
                    direction=np.eye(3), meta={"AnatomicalOrientation": "RAI"})
    log.debug("pasted %d frames in %.2f s (%d mean rounds, %d compiled insertions), hole filling %.2f s",
              len(todo), t_paste - t_setup, comp.rounds, inserted, t_fill - t_paste)
    return ReconstructionResult(
        volume=volume, accumulation=acc, frames_inserted=len(todo), frames_skipped=len(frames) - len(todo),
        holes_filled=filled_count,
        seconds={"setup": t_setup - t0, "paste": t_paste - t_setup, "fill_holes": t_fill - t_paste,
                 "total": t_fill - t0})


def reconstruct_sweep(sweep: Any, config: ReconstructionConfig, *,
                      progress: Callable[[int, int], None] | None = None) -> ReconstructionResult:
    """:func:`reconstruct` for a :class:`~pipeline.sweep.Sweep` (PLUS transforms from ``meta`` when present).

    ``SkipInterval`` counts frames of the original PLUS file (``meta["plus_frame_index"]``) when known, as PLUS
    steps through its frame list including frames with invalid transforms.
    """
    m = image_to_reference_from_sweep(sweep)
    index = sweep.meta.get("plus_frame_index") if isinstance(sweep.meta, dict) else None
    index = np.arange(len(sweep)) if index is None else np.asarray(index)
    insert = (index % config.skip_interval) == 0
    return reconstruct(sweep.frames, m, config, insert=insert, progress=progress)
