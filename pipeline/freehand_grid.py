"""The output grid of :mod:`pipeline.freehand`, as PLUS's ``SetOutputExtentFromFrameList`` computes it: the clip
rectangle's corners of every frame mapped to the reference frame, the origin at their minimum, the extent by the
rule of the PLUS that made the reference (:data:`~pipeline.freehand_config.EXTENT_RULES`); and the
ImageToReference matrices of a :class:`~pipeline.sweep.Sweep`."""

from __future__ import annotations

from typing import Any

import numpy as np

from device.frames import probe_from_pixel
from pipeline.freehand_config import EXTENT_RULES, ReconstructionConfig


def clip_bounds(frame_shape: tuple[int, int], config: ReconstructionConfig) -> tuple[int, int, int, int]:
    """The clip rectangle as inclusive pixel bounds ``(x0, x1, y0, y1)``, as PLUS uses it.

    PLUS treats ``origin + size`` as the last column/row included, so a clip rectangle covers size + 1 pixels
    when it lies inside the image.
    """
    rows, cols = frame_shape
    x0, x1, y0, y1 = 0, cols - 1, 0, rows - 1
    so, ss = config.clip_rectangle_origin, config.clip_rectangle_size
    if so is not None and ss is not None and ss[0] > 0 and ss[1] > 0:
        x0, x1 = max(x0, so[0]), min(x1, so[0] + ss[0])
        y0, y1 = max(y0, so[1]), min(y1, so[1] + ss[1])
    if x0 > x1 or y0 > y1:
        raise ValueError(f"the clip rectangle {so} + {ss} does not overlap the {cols}x{rows} image")
    return x0, x1, y0, y1


def extent_from_span(span_voxels: np.ndarray, rule: str) -> np.ndarray:
    """The last voxel index along each axis for a bounding box ``span_voxels`` voxels long (see ``EXTENT_RULES``).

    ``nearest`` rounds half up (``floor(s + 0.5)``), ``truncate`` is C's ``int()`` (the spans are >= 0) and
    ``ceil`` rounds up.
    """
    s = np.asarray(span_voxels, dtype=np.float64)
    if rule == "nearest":
        e = np.floor(s + 0.5)
    elif rule == "truncate":
        e = np.floor(s)
    elif rule == "ceil":
        e = np.ceil(s)
    else:
        raise ValueError(f"extent rule {rule!r} is not one of {', '.join(EXTENT_RULES)}")
    return e.astype(np.int64)


def output_geometry(image_to_reference: np.ndarray, frame_shape: tuple[int, int],
                    config: ReconstructionConfig) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Origin (mm, x y z) and voxel counts (x, y, z) of the output grid, computed as PLUS computes them.

    Parameters
    ----------
    image_to_reference : (N, 4, 4) pixel (u, v, 0, 1) to reference mm, valid frames only.
    frame_shape : (rows, cols).
    config : spacing and clip rectangle.
    """
    m = np.asarray(image_to_reference, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (4, 4) or len(m) == 0:
        raise ValueError(f"image_to_reference must be (N, 4, 4) with N >= 1, got {m.shape}")
    x0, x1, y0, y1 = clip_bounds(frame_shape, config)
    corners = np.array([[x0, y0, 0, 1], [x0, y1, 0, 1], [x1, y0, 0, 1], [x1, y1, 0, 1]], dtype=np.float64)
    # vtkMatrix4x4::MultiplyPoint sums the four products left to right.
    pts = (((m[:, None, :3, 0] * corners[None, :, 0, None] + m[:, None, :3, 1] * corners[None, :, 1, None])
            + m[:, None, :3, 2] * corners[None, :, 2, None]) + m[:, None, :3, 3] * corners[None, :, 3, None])
    lo = pts.reshape(-1, 3).min(axis=0)
    hi = pts.reshape(-1, 3).max(axis=0)
    spacing = np.asarray(config.output_spacing_mm, dtype=np.float64)
    ext = extent_from_span((hi - lo) / spacing, config.extent_rule)
    dims = (int(ext[0]) + 1, int(ext[1]) + 1, int(ext[2]) + 1)
    if int(np.prod(dims)) > 2_000_000_000:
        raise ValueError(f"the output volume would have {dims} voxels; increase OutputSpacing")
    return lo, dims


def image_to_reference_from_sweep(sweep: Any) -> np.ndarray:
    """PLUS-style ImageToReference (pixel (u=col, v=row, 0, 1) to base mm) for a :class:`~pipeline.sweep.Sweep`.

    Uses ``sweep.meta["image_to_reference"]`` when the sweep came from a PLUS file (exact), else composes the
    Sweep convention: ``base_from_probe @ S`` with ``S`` (``device.frames.probe_from_pixel``) taking (u, v) to
    ``((u - (cols-1)/2) * mm_per_col, 0, v * mm_per_row)``.
    """
    exact = sweep.meta.get("image_to_reference") if isinstance(sweep.meta, dict) else None
    if exact is not None:
        m = np.asarray(exact, dtype=np.float64)
        if m.shape != (len(sweep), 4, 4):
            raise ValueError(f"sweep.meta['image_to_reference'] has shape {m.shape}, expected ({len(sweep)}, 4, 4)")
        return m
    _rows, cols = sweep.shape
    s = probe_from_pixel(cols, sweep.mm_per_row, sweep.mm_per_col)
    s[1, 2] = sweep.mm_per_col  # the unused image z axis: along the probe's y, so the matrix stays invertible
    return np.asarray(sweep.base_from_probe, dtype=np.float64) @ s
