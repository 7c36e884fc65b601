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

The sequential running means are vectorised by processing, per frame, the k-th insertion into every voxel
at once (k = 0, 1, ...), which keeps PLUS's order exactly. LINEAR MEAN, the costly case (8 insertions per
pixel), runs run by run in :mod:`pipeline.freehand_mean`: sums per run of pixels that share their first corner,
and only the insertions that can change a voxel in sequence.

Not reproduced: ``IMPORTANCE_MASK`` compounding and automatic fan-angle detection (both raise
``ValueError``), PLUS's multi-threaded insertion (order-dependent, not deterministic in PLUS either), and the
recursive accumulation-overflow filtering for components beyond the first.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from device.frames import probe_from_pixel
from pipeline.volumes import Volume

log = logging.getLogger(__name__)

INTERPOLATIONS = ("NEAREST_NEIGHBOR", "LINEAR")
OPTIMIZATIONS = ("FULL", "PARTIAL", "NONE")
COMPOUNDINGS = ("LATEST", "MEAN", "MAXIMUM")
EXTENT_RULES = ("nearest", "truncate", "ceil")
HOLE_FILLING_TYPES = ("STICK", "GAUSSIAN", "GAUSSIAN_ACCUMULATION", "DISTANCE_WEIGHT_INVERSE", "NEAREST_NEIGHBOR")

_FIX_BITS = 14  # PLUS's fixed type: 18.14
_FIX_ONE = 1 << _FIX_BITS
_FIX_HALF = 1 << (_FIX_BITS - 1)
_MAGIC = 103079215104.0  # 1.5 * 2**36: PLUS's fast floor/round add this and truncate
_ACC_UNIT = 256
_ACC_MAX = 65535
_ACC_THRESHOLD = 65279
_DENSE_FRACTION = 1.0  # LINEAR MEAN: above this share of insertions to run in sequence, the plain path (1: never)
_CHUNK = 32768  # pixels per chunk where LINEAR MEAN works pixel by pixel (its arrays then stay in the cache)
_EXACT_MARGIN = 2.0 ** -14  # LINEAR MEAN, PARTIAL/NONE: 256 w + 0.5 this near an integer takes the exact path


@dataclass(frozen=True, kw_only=True)
class HoleFillingElement:
    """One ``HoleFillingElement`` of a PLUS configuration.

    Attributes
    ----------
    type : one of ``HOLE_FILLING_TYPES``.
    size : kernel width in voxels (odd), kernels only.
    stdev : Gaussian standard deviation in voxels (GAUSSIAN, GAUSSIAN_ACCUMULATION).
    min_ratio : the fraction of known voxels in the kernel that must be exceeded (kernels only).
    stick_length_limit : STICK: the longest stick, in voxels, counting both ends and the hole.
    number_of_sticks_to_use : STICK: how many of the shortest sticks are averaged (ties all count).
    """

    type: str
    size: int = 0
    stdev: float = 0.0
    min_ratio: float = 0.0
    stick_length_limit: int = 0
    number_of_sticks_to_use: int = 1

    def __post_init__(self) -> None:
        if self.type not in HOLE_FILLING_TYPES:
            raise ValueError(f"hole filling type {self.type!r} is not one of {', '.join(HOLE_FILLING_TYPES)}")
        if self.type == "STICK":
            if self.stick_length_limit < 1 or self.number_of_sticks_to_use < 1:
                raise ValueError("STICK needs StickLengthLimit >= 1 and NumberOfSticksToUse >= 1")
        elif self.size < 1:
            raise ValueError(f"{self.type} needs Size >= 1 voxel, got {self.size}")
        if self.type.startswith("GAUSSIAN") and not self.stdev > 0:
            raise ValueError(f"{self.type} needs Stdev > 0, got {self.stdev}")


@dataclass(frozen=True, kw_only=True)
class ReconstructionConfig:
    """PLUS ``VolumeReconstruction`` settings (names as in the XML; defaults are PLUS's).

    ``clip_rectangle_*`` are in pixels (origin: column, row); ``fan_*`` in pixels and degrees; the
    reconstruction grid's origin and extent always come from the frames (as PLUS's VolumeReconstructor
    computes them), so ``OutputOrigin``/``OutputExtent`` in an XML are not used. ``extent_rule`` (not a PLUS
    attribute) picks how the last voxel index is rounded from the frames' bounding box (module docstring).
    """

    output_spacing_mm: tuple[float, float, float] = (1.0, 1.0, 1.0)
    interpolation: str = "NEAREST_NEIGHBOR"
    optimization: str = "FULL"
    compounding: str = "MEAN"
    fill_holes: bool = False
    hole_filling: tuple[HoleFillingElement, ...] = ()
    clip_rectangle_origin: tuple[int, int] | None = None
    clip_rectangle_size: tuple[int, int] | None = None
    fan_angles_deg: tuple[float, float] | None = None
    fan_origin_pixel: tuple[float, float] | None = None
    fan_radius_start_pixel: float = 0.0
    fan_radius_stop_pixel: float = 500.0
    pixel_rejection_threshold: float | None = None
    skip_interval: int = 1
    image_frame: str = "Image"
    reference_frame: str = "Reference"
    number_of_threads: int | None = None
    importance_mask_file: str | None = None
    extent_rule: str = "nearest"

    def __post_init__(self) -> None:
        if self.extent_rule not in EXTENT_RULES:
            raise ValueError(f"extent rule {self.extent_rule!r} is not one of {', '.join(EXTENT_RULES)}")
        if len(self.output_spacing_mm) != 3 or not all(s > 0 and math.isfinite(s) for s in self.output_spacing_mm):
            raise ValueError(f"OutputSpacing must be 3 positive numbers (mm), got {self.output_spacing_mm}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"Interpolation {self.interpolation!r} is not one of {', '.join(INTERPOLATIONS)}")
        if self.optimization not in OPTIMIZATIONS:
            raise ValueError(f"Optimization {self.optimization!r} is not one of {', '.join(OPTIMIZATIONS)}")
        if self.compounding == "IMPORTANCE_MASK":
            raise ValueError("CompoundingMode IMPORTANCE_MASK is not supported; use MEAN, MAXIMUM or LATEST")
        if self.compounding not in COMPOUNDINGS:
            raise ValueError(f"CompoundingMode {self.compounding!r} is not one of {', '.join(COMPOUNDINGS)}")
        if self.skip_interval < 1:
            raise ValueError(f"SkipInterval must be >= 1, got {self.skip_interval}")
        if self.fill_holes and not self.hole_filling:
            log.warning("FillHoles is ON without HoleFillingElement: holes will stay 0")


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


# ---------------------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------------------
# PLUS's rounding helpers
# ---------------------------------------------------------------------------------------------------------


def _round_d(x: np.ndarray) -> np.ndarray:
    """igsioMath::Round(double): add 1.5*2^36 + 0.5, truncate (ties and near-ties go up)."""
    return (np.floor(np.asarray(x, dtype=np.float64) + (_MAGIC + 0.5)) - _MAGIC).astype(np.int64)


def _floor_d(x: np.ndarray) -> np.ndarray:
    """igsioMath::Floor(double): add 1.5*2^36, truncate (values just below an integer go up)."""
    return (np.floor(np.asarray(x, dtype=np.float64) + _MAGIC) - _MAGIC).astype(np.int64)


def _fix(x: np.ndarray) -> np.ndarray:
    """fixed(double): round to the nearest 1/16384 (ties to even, as PLUS's 1.5*2^38 trick)."""
    return np.rint(np.asarray(x, dtype=np.float64) * _FIX_ONE).astype(np.int64)


def _fmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """fixed * fixed (PLUS's fast_multiply): ``(a*b + 2^13) >> 14``."""
    return (a * b + _FIX_HALF) >> _FIX_BITS


# ---------------------------------------------------------------------------------------------------------
# Which pixels are pasted
# ---------------------------------------------------------------------------------------------------------


def _pixel_mask(frame_shape: tuple[int, int], config: ReconstructionConfig) -> np.ndarray:
    """bool (rows, cols): pixels inside the clip rectangle and the fan, as PLUS's insertion selects them."""
    rows, cols = frame_shape
    x0, x1, y0, y1 = clip_bounds(frame_shape, config)
    mask = np.zeros((rows, cols), dtype=bool)
    angles = config.fan_angles_deg or (0.0, 0.0)
    left, right = sorted(math.tan(math.radians(a)) for a in angles)  # in-plane spacing is 1 pixel
    fan = left != 0.0 or right != 0.0
    if not fan:
        mask[y0: y1 + 1, x0: x1 + 1] = True
        return mask
    fo = config.fan_origin_pixel or (0.0, 0.0)
    r0sq = config.fan_radius_start_pixel ** 2
    r1sq = config.fan_radius_stop_pixel ** 2
    if config.optimization == "NONE":
        # The unoptimised path tests every pixel.
        uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
        x = uu - fo[0]
        y = vv - fo[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = x / y
            out = (y < 0) | (t < left) | (t > right)
        d2 = x * x + y * y
        out |= (d2 < r0sq) | (d2 > r1sq)
        mask[y0: y1 + 1, x0: x1 + 1] = ~out[y0: y1 + 1, x0: x1 + 1]
        return mask

    def fl(v: float) -> int:  # igsioMath::Floor on a Python float (same IEEE arithmetic)
        return int(math.floor(v + _MAGIC) - _MAGIC)

    for row in range(rows):
        xs, xe = 0, cols - 1
        yr = row - fo[1]
        skip: tuple[int, int] | None = None
        xs = max(xs, -fl(-(left * yr + fo[0] + 1)))
        xe = min(xe, fl(right * yr + fo[0] - 1))
        depth2 = yr * yr
        if r1sq - depth2 < 0:
            continue
        dstop = math.sqrt(r1sq - depth2)
        xs = max(xs, -fl(-(fo[0] - dstop + 1)))
        xe = min(xe, fl(fo[0] + dstop - 1))
        if r0sq - depth2 > 0:
            dstart = math.sqrt(r0sq - depth2)
            skip = (-fl(-(fo[0] - dstart + 1)), fl(fo[0] + dstart - 1))
        xs, xe = max(xs, x0), min(xe, x1)
        if xs > xe or row < y0 or row > y1:
            continue
        if skip is not None:
            s0, s1 = skip
            if s0 < xs:
                if xs < s1 + 1:
                    xs = s1 + 1
                skip = None
            elif s1 > xe:
                if xe > s0 - 1:
                    xe = s0 - 1
                skip = None
        if xs > xe:
            continue
        mask[row, xs: xe + 1] = True
        if skip is not None:
            mask[row, skip[0]: skip[1] + 1] = False
    return mask


# ---------------------------------------------------------------------------------------------------------
# Pasting one frame: events (voxel, value, weight) in PLUS's order
# ---------------------------------------------------------------------------------------------------------


@dataclass
class _Events:
    keys: np.ndarray  # int flat voxel index, (z, y, x) order
    values: np.ndarray  # int32 pixel value
    weights: np.ndarray | None  # LINEAR: fixed-point int32 (FULL) or float64 weights; None for NN
    order: np.ndarray | None = None  # PLUS's processing order (pixel * 8 + corner) when not listed in it
    blocks: list[np.ndarray] | None = None  # with ``order``: events come in 8 corner blocks of these pixels


@dataclass
class _CornerEvents:
    """LINEAR MEAN events of one frame: pixel ``p``'s corner ``c`` (c-th in PLUS's corner order) adds
    ``values[p]`` with weight ``weights[c, p]`` to voxel ``base[p] + offsets[c]``; PLUS's order is
    ``p * 8 + c``. Zero weights are no events."""

    base: np.ndarray  # (n,) flat voxel index of the pixel's first corner
    values: np.ndarray  # (n,) int32
    weights: np.ndarray  # (8, n): fixed-point int (FULL) or float64
    offsets: np.ndarray  # (8,) flat voxel offsets of the corners


class _Paster:
    """Maps frames to voxel events, in PLUS's order, for one grid and configuration."""

    def __init__(self, frame_shape: tuple[int, int], origin: np.ndarray, dims: tuple[int, int, int],
                 config: ReconstructionConfig) -> None:
        self.config = config
        self.dims = dims
        x0, x1, y0, y1 = clip_bounds(frame_shape, config)
        self.window = (slice(y0, y1 + 1), slice(x0, x1 + 1))
        mask = _pixel_mask(frame_shape, config)[self.window]
        self.mask = None if mask.all() else mask.reshape(-1)
        self.v = np.arange(y0, y1 + 1, dtype=np.int64)
        self.u = np.arange(x0, x1 + 1, dtype=np.int64)
        spacing = np.asarray(config.output_spacing_mm, dtype=np.float64)
        t = np.eye(4)
        t[:3, 3] = origin
        s = np.diag([*spacing, 1.0])
        self.volume_from_reference = np.linalg.inv(t @ s)
        self.linear = config.interpolation == "LINEAR"
        self.fixed = config.optimization == "FULL"
        n_vox = dims[0] * dims[1] * dims[2]
        self.key_dtype = np.int32 if n_vox < 2**31 - 1 else np.int64
        # LINEAR MAXIMUM never changes a voxel (value or accumulation) with a 0 pixel: the volume starts at 0
        # and PLUS's test is ">". (NEAREST_NEIGHBOR MAXIMUM does set the accumulation for 0 pixels.)
        self.drop_zero = config.compounding == "MAXIMUM" and self.linear

    def _positions(self, m: np.ndarray) -> list[np.ndarray]:
        """Voxel coordinates of the window's pixels, (rows, cols) per axis: fixed-point int or float64."""
        v, u = self.v, self.u
        if self.fixed:
            f = _fix(m[:3, :])
            big = np.abs(f[:, 3]) + abs(int(v[-1])) * np.abs(f[:, 1]) + abs(int(u[-1])) * np.abs(f[:, 0])
            dt = np.int32 if int(big.max()) < 2**30 else np.int64
            return [((f[i, 3] + v * f[i, 1]).astype(dt)[:, None] + (u * f[i, 0]).astype(dt)[None, :])
                    for i in range(3)]
        vf, uf = v.astype(np.float64), u.astype(np.float64)
        if self.config.optimization == "PARTIAL":
            return [(m[i, 3] + vf * m[i, 1])[:, None] + (uf * m[i, 0])[None, :] for i in range(3)]
        return [((m[i, 0] * uf)[None, :] + (m[i, 1] * vf)[:, None] + m[i, 2] * 0.0) + m[i, 3] for i in range(3)]

    def _linear_mean_events(self, frame: np.ndarray, image_to_reference: np.ndarray) -> _CornerEvents:
        """LINEAR MEAN: the events of one frame as :meth:`events` makes them, with fewer passes over the pixels.

        Exactly the same arithmetic per pixel; the rounded position's and the trilinear bounds checks are
        skipped when every position lies well inside the grid (then both hold for every pixel), the
        fixed-point products are written straight into the (8, n) weight array, and for NONE the ``+ m[i, 2] *
        0`` term of PLUS's product is left out (adding a signed zero changes no position).
        """
        cfg = self.config
        m = self.volume_from_reference @ np.asarray(image_to_reference, dtype=np.float64)
        vals = frame[self.window].reshape(-1).astype(np.int32)
        v, u = self.v, self.u
        keep = self.mask
        if cfg.pixel_rejection_threshold is not None:
            rej = vals >= cfg.pixel_rejection_threshold
            keep = rej if keep is None else keep & rej
        if self.fixed:
            pos = [p.reshape(-1) for p in self._positions(m)]
        else:
            vf, uf = v.astype(np.float64), u.astype(np.float64)
            pos = []
            for i in range(3):
                if cfg.optimization == "PARTIAL":
                    q = np.add((m[i, 3] + vf * m[i, 1])[:, None], (uf * m[i, 0])[None, :])
                else:
                    q = np.add((m[i, 0] * uf)[None, :], (m[i, 1] * vf)[:, None])
                    q += m[i, 3]
                pos.append(q.reshape(-1))
        if keep is not None:
            vals = vals[keep]
            pos = [p[keep] for p in pos]
        n = len(vals)
        dx, dy, _dz = self.dims
        kd = self.key_dtype
        if n == 0:
            return _CornerEvents(base=np.zeros(0, dtype=kd), values=vals, weights=np.zeros((8, 0)),
                                 offsets=np.zeros(8, dtype=kd))
        # well inside: rounded position in the grid and both trilinear corners in it, for every pixel
        if self.fixed:
            inside = all(int(p.min()) >= 0 and int(p.max()) <= ((d - 1) << _FIX_BITS) - _FIX_HALF - 1
                         for p, d in zip(pos, self.dims, strict=True))
        else:
            inside = all(float(p.min()) >= 0.0 and float(p.max()) <= d - 1.5
                         for p, d in zip(pos, self.dims, strict=True))
        if not inside:
            ce = self.events(frame, image_to_reference, _general=True)
            assert isinstance(ce, _CornerEvents)
            return ce
        if self.fixed:
            w = np.empty((8, n), dtype=np.result_type(pos[0].dtype, np.int32))
        else:
            w = np.empty((8, n), dtype=np.float64)
        base = np.empty(n, dtype=kd)
        corners = list(range(7, -1, -1))  # PLUS loops over the corners from the last to the first
        offsets = [((j & 1) * dy + ((j >> 1) & 1)) * dx + ((j >> 2) & 1) for j in corners]
        for a in range(0, n, _CHUNK):  # in chunks that stay in the cache
            b = min(n, a + _CHUNK)
            pc = [p[a:b] for p in pos]
            fr: list[Any]
            rem: list[Any]
            if self.fixed:
                i0: list[Any] = [p >> _FIX_BITS for p in pc]
                fr = [p & (_FIX_ONE - 1) for p in pc]
                rem = [_FIX_ONE - f for f in fr]
                base[a:b] = (i0[2].astype(kd) * dy + i0[1]) * dx + i0[0]
            else:
                i0f: list[Any] = []
                fr = []
                for p in pc:
                    fl = p + _MAGIC  # igsioMath::Floor: add 1.5 * 2^36, truncate
                    np.floor(fl, out=fl)
                    fl -= _MAGIC
                    i0f.append(fl)
                    fr.append(p - fl)
                rem = [1.0 - f for f in fr]
                bf = i0f[2] * float(dy)
                bf += i0f[1]
                bf *= float(dx)
                bf += i0f[0]
                base[a:b] = bf
            fx, fy, fz = fr
            rx, ry, rz = rem

            def mul(x: np.ndarray, y: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
                r = np.multiply(x, y, out=out)
                if self.fixed:  # PLUS's fixed-point product, (x * y + 2^13) >> 14
                    r += _FIX_HALF
                    r >>= _FIX_BITS
                return r

            yz = {(0, 0): mul(ry, rz), (0, 1): mul(ry, fz), (1, 0): mul(fy, rz), (1, 1): mul(fy, fz)}
            for c, j in enumerate(corners):
                mul(fx if (j >> 2) & 1 else rx, yz[((j >> 1) & 1, j & 1)], out=w[c, a:b])
        return _CornerEvents(base=base.astype(kd, copy=False), values=vals, weights=w,
                             offsets=np.array(offsets, dtype=kd))

    def events(self, frame: np.ndarray, image_to_reference: np.ndarray, _general: bool = False
               ) -> _Events | _CornerEvents:
        cfg = self.config
        if self.linear and cfg.compounding == "MEAN" and not _general:
            return self._linear_mean_events(frame, image_to_reference)
        vals = frame[self.window].reshape(-1).astype(np.int32)
        m = self.volume_from_reference @ np.asarray(image_to_reference, dtype=np.float64)
        pos = [p.reshape(-1) for p in self._positions(m)]
        keep = self.mask
        if cfg.pixel_rejection_threshold is not None:
            rej = vals >= cfg.pixel_rejection_threshold
            keep = rej if keep is None else keep & rej
        if self.drop_zero:
            nz = vals > 0
            keep = nz if keep is None else keep & nz
        if keep is not None:
            vals = vals[keep]
            pos = [p[keep] for p in pos]
        dx, dy, dz = self.dims
        kd = self.key_dtype
        if not self.linear:
            idx: list[Any] = ([(p + _FIX_HALF) >> _FIX_BITS for p in pos] if self.fixed
                              else [_round_d(p) for p in pos])
            ok = _inside(idx, (dx, dy, dz))
            if ok is not None:
                idx = [i[ok] for i in idx]
                vals = vals[ok]
            keys = (idx[2].astype(kd) * dy + idx[1]) * dx + idx[0]
            return _Events(keys=keys.astype(kd, copy=False), values=vals, weights=None)
        # Pixels that round outside the grid are skipped (vtkUltraFindExtent), then the trilinear bounds check
        # drops those whose 8 corners are not all inside.
        rnd: list[Any]
        i0: list[Any]
        fr: list[Any]
        if self.fixed:
            rnd = [(p + _FIX_HALF) >> _FIX_BITS for p in pos]
            i0 = [p >> _FIX_BITS for p in pos]
            fr = [p & (_FIX_ONE - 1) for p in pos]
        else:
            rnd = [_round_d(p) for p in pos]
            i0 = [_floor_d(p) for p in pos]
            fr = [p - i for p, i in zip(pos, i0, strict=True)]
        ok = _inside(rnd, (dx, dy, dz))
        ok1 = _inside(i0, (dx, dy, dz), upper=[i + (f != 0) for i, f in zip(i0, fr, strict=True)])
        if ok is not None or ok1 is not None:
            sel = ok1 if ok is None else (ok if ok1 is None else ok & ok1)
            vals = vals[sel]
            i0 = [i[sel] for i in i0]
            fr = [f[sel] for f in fr]
        mul: Callable[[Any, Any], Any]
        if self.fixed:
            rem = [_FIX_ONE - f for f in fr]
            mul = _fmul
        else:
            rem = [1.0 - f for f in fr]
            mul = np.multiply
        fx, fy, fz = fr
        rx, ry, rz = rem
        yz = {(0, 0): mul(ry, rz), (0, 1): mul(ry, fz), (1, 0): mul(fy, rz), (1, 1): mul(fy, fz)}
        base = (i0[2].astype(kd) * dy + i0[1]) * dx + i0[0]
        corners = range(7, -1, -1)  # PLUS loops over the corners from the last to the first
        offsets = [((j & 1) * dy + ((j >> 1) & 1)) * dx + ((j >> 2) & 1) for j in corners]
        ws = [mul(fx if (j >> 2) & 1 else rx, yz[((j >> 1) & 1, j & 1)]) for j in corners]
        if cfg.compounding == "MEAN":
            # Kept corner-major, (8, pixels): the compounder orders the events itself (pixel * 8 + corner).
            return _CornerEvents(base=base.astype(kd, copy=False), values=vals, weights=np.stack(ws),
                                 offsets=np.array(offsets, dtype=kd))
        # MAXIMUM / LATEST use only corners weighing >= 1/8; listed corner by corner with PLUS's order alongside.
        thr = _fix(np.array(0.125)) if self.fixed else 0.125
        sels = [np.flatnonzero(w >= thr) for w in ws]
        keys = np.concatenate([base[g] + off for g, off in zip(sels, offsets, strict=True)])
        order = np.concatenate([g * 8 + c for c, g in enumerate(sels)])
        return _Events(keys=keys.astype(kd, copy=False), values=np.concatenate([vals[g] for g in sels]),
                       weights=np.concatenate([w[g] for w, g in zip(ws, sels, strict=True)]), order=order,
                       blocks=sels)


def _inside(idx: list[np.ndarray], dims: tuple[int, int, int], upper: list[np.ndarray] | None = None
            ) -> np.ndarray | None:
    """Mask of points with ``0 <= idx`` and ``upper <= dims - 1`` on every axis; None when all are inside."""
    up = idx if upper is None else upper
    if all(len(i) == 0 or (int(i.min()) >= 0 and int(u.max()) < n) for i, u, n in zip(idx, up, dims, strict=True)):
        return None
    ok = np.ones(len(idx[0]), dtype=bool)
    for i, u, n in zip(idx, up, dims, strict=True):
        ok &= (i >= 0) & (u < n)
    return ok


# ---------------------------------------------------------------------------------------------------------
# Compounding
# ---------------------------------------------------------------------------------------------------------


def _stable_order(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")``, by one (SIMD) sort of key and index packed into an int64.

    Numpy's stable sort of int32/int64 is a timsort; packing makes every element unique, so the faster
    unstable sort gives the same order (measured 2.7x faster on 4 M keys).
    """
    n = len(keys)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    k = keys.astype(np.int64)
    lo = int(k.min())
    ib = max(1, (n - 1).bit_length())
    if ib + max(1, (int(k.max()) - lo).bit_length()) > 62:
        return np.argsort(keys, kind="stable")
    k -= lo
    k <<= ib
    k |= np.arange(n, dtype=np.int64)
    k.sort()
    k &= (1 << ib) - 1
    return k


def _groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Events grouped by voxel, order kept within a group; groups sorted by size, largest first.

    Returns (order, starts, counts, voxels): ``order[starts[g] + k]`` is the k-th event of voxel ``voxels[g]``.
    """
    order = _stable_order(keys)
    sk = keys[order]
    brk = np.empty(len(sk), dtype=bool)
    brk[:1] = True
    np.not_equal(sk[1:], sk[:-1], out=brk[1:])
    starts = np.flatnonzero(brk)
    counts = np.diff(np.append(starts, len(sk)))
    g = np.argsort(-counts, kind="stable")
    return order, starts[g], counts[g], sk[starts[g]]


class _Compounder:
    """Applies events to the output and accumulation buffers (flat), frame after frame, as PLUS does."""

    def __init__(self, n_voxels: int, config: ReconstructionConfig,
                 dims: tuple[int, int, int] | None = None) -> None:
        self.dims = dims  # (x, y, z); LINEAR MEAN needs it
        self.out = np.zeros(n_voxels, dtype=np.uint8)
        self.acc = np.zeros(n_voxels, dtype=np.uint16)
        self.mode = config.compounding
        self.linear = config.interpolation == "LINEAR"
        self.fixed = config.optimization == "FULL"
        self.optimized = config.optimization != "NONE"
        self.rounds = 0

    def add(self, ev: _Events | _CornerEvents) -> None:
        if isinstance(ev, _CornerEvents):
            self._mean_linear(ev)
            return
        if len(ev.keys) == 0:
            return
        if self.mode == "MEAN":
            self._mean(ev)
        elif self.mode == "MAXIMUM":
            self._maximum(ev)
        else:
            self._latest(ev)

    def _acc_of_weight(self, w: np.ndarray) -> np.ndarray:
        """round(256 * w), the accumulation a LINEAR MAXIMUM/LATEST insertion leaves."""
        if self.fixed:
            a = w.astype(np.int64) * _ACC_UNIT
            return np.where(a < (_ACC_MAX << _FIX_BITS), (a + _FIX_HALF) >> _FIX_BITS, _ACC_MAX)
        a = w * _ACC_UNIT
        return np.where(a < _ACC_MAX, _round_d(a), _ACC_MAX)

    def _nn_acc(self, keys: np.ndarray) -> None:
        if self.optimized:
            self.acc[keys] = _ACC_UNIT
        else:  # the unoptimised path adds 256 per insertion, saturating
            acc = self.acc.astype(np.int64)
            np.add.at(acc, keys, _ACC_UNIT)
            self.acc[:] = np.minimum(acc, _ACC_MAX)

    def _positions(self, ev: _Events) -> np.ndarray:
        return np.arange(len(ev.keys), dtype=np.int64) if ev.order is None else ev.order.astype(np.int64)

    @staticmethod
    def _event_at(ev: _Events, wanted: np.ndarray) -> np.ndarray:
        """Indices of the events at PLUS order positions ``wanted``."""
        if ev.order is None or ev.blocks is None:
            return wanted
        corner, pixel = wanted & 7, wanted >> 3
        out = np.empty(len(wanted), dtype=np.int64)
        start = 0
        for c, block in enumerate(ev.blocks):
            m = np.flatnonzero(corner == c)
            out[m] = start + np.searchsorted(block, pixel[m])
            start += len(block)
        return out

    def _maximum(self, ev: _Events) -> None:
        if not self.linear:
            np.maximum.at(self.out, ev.keys, ev.values.astype(np.uint8))
            self._nn_acc(ev.keys)
            return
        assert ev.weights is not None
        old = self.out[ev.keys]
        np.maximum.at(self.out, ev.keys, ev.values.astype(np.uint8))
        new = self.out[ev.keys]
        # The accumulation is set by the last event that raised the voxel: the first event (in PLUS's order)
        # that carries the final maximum.
        hit = np.flatnonzero((new > old) & (ev.values == new))
        if len(hit) == 0:
            return
        pos = self._positions(ev)[hit]
        hk = ev.keys[hit]
        first = self._scratch(np.iinfo(np.int64).max)
        np.minimum.at(first, hk, pos)
        voxels = np.unique(hk)
        idx = self._event_at(ev, first[voxels])
        self.acc[voxels] = self._acc_of_weight(ev.weights[idx]).astype(np.uint16)
        first[voxels] = np.iinfo(np.int64).max  # keep the scratch array clean for the next frame

    def _latest(self, ev: _Events) -> None:
        last = self._scratch(-1)
        np.maximum.at(last, ev.keys, self._positions(ev))
        touched = np.flatnonzero(last >= 0)
        li = self._event_at(ev, last[touched])
        self.out[touched] = ev.values[li].astype(np.uint8)
        if not self.linear:
            self._nn_acc(ev.keys)
        else:
            assert ev.weights is not None
            self.acc[touched] = self._acc_of_weight(ev.weights[li]).astype(np.uint16)
        last[touched] = -1

    def _scratch(self, fill: int) -> np.ndarray:
        """A per-voxel int64 array holding ``fill`` (reused across frames; callers restore what they change)."""
        key = f"_scratch{fill}"
        arr = getattr(self, key, None)
        if arr is None:
            arr = np.full(len(self.out), fill, dtype=np.int64)
            setattr(self, key, arr)
        return arr

    # --- LINEAR MEAN: run by run, only the insertions that can change a voxel's value in sequence ---
    def _mean_linear(self, ce: _CornerEvents) -> None:
        """LINEAR MEAN for one frame, giving exactly what :meth:`_mean` gives on the same events in PLUS order
        (``pipeline.freehand_mean``: additive accumulation, no-op insertions skipped, runs of pixels sharing
        their first corner handled as one)."""
        from pipeline.freehand_mean import mean_linear

        dims = self.dims
        if dims is None:
            raise ValueError("LINEAR MEAN needs the grid dimensions (_Compounder dims); a bug, report it")

        def plain(keys: np.ndarray, values: np.ndarray, weights: np.ndarray) -> None:
            if len(keys):
                self._mean(_Events(keys=keys, values=values, weights=weights))

        self.rounds += mean_linear(self.out, self.acc, dims, ce, fixed=self.fixed, exact_margin=_EXACT_MARGIN,
                                   dense_fraction=_DENSE_FRACTION, plain=plain)

    # --- MEAN: sequential per voxel, vectorised across voxels (the k-th insertion of every voxel at once) ---
    def _mean(self, ev: _Events) -> None:
        order, starts, counts, voxels = _groups(ev.keys)
        vals = ev.values[order].astype(np.int64)
        o = self.out[voxels].astype(np.int64)
        a = self.acc[voxels].astype(np.int64)
        neg_counts = -counts
        kmax = int(counts[0])
        n_at = np.searchsorted(neg_counts, -np.arange(kmax), side="left")  # groups with more than k events
        if ev.weights is None:
            # NN: acc grows by 256 per insertion until it passes 65279, then PLUS's recursive filter takes over.
            safe = bool(np.all(a + _ACC_UNIT * (counts - 1) <= _ACC_THRESHOLD))
            for k in range(kmax):
                n = int(n_at[k])
                vin = vals[starts[:n] + k]
                on, an = o[:n], a[:n]
                if safe:
                    o[:n] = (vin * _ACC_UNIT + on * an) // (an + _ACC_UNIT)
                    a[:n] = an + _ACC_UNIT
                else:
                    ok = an <= _ACC_THRESHOLD
                    mean = (vin * _ACC_UNIT + on * an) // (an + _ACC_UNIT)
                    over = (0.99609375 * vin + 0.00390625 * on).astype(np.int64)
                    o[:n] = np.where(ok, mean, over)
                    a[:n] = np.where(ok, an + _ACC_UNIT, an)
        else:
            w = ev.weights[order]
            for k in range(kmax):
                n = int(n_at[k])
                e = starts[:n] + k
                vin = vals[e]
                f = w[e]
                on, an = o[:n], a[:n]
                if self.fixed:
                    r = an * (_FIX_ONE // _ACC_UNIT)  # fixed(acc / 256) is exact
                    s = f + r
                    q = np.rint((f * vin + r * on) / s.astype(np.float64) * _FIX_ONE).astype(np.int64)
                    o[:n] = (q + _FIX_HALF) >> _FIX_BITS
                    s256 = s * _ACC_UNIT
                    a[:n] = np.where(s256 < (_ACC_MAX << _FIX_BITS), (s256 + _FIX_HALF) >> _FIX_BITS, _ACC_MAX)
                else:
                    r = an / float(_ACC_UNIT)
                    s = f + r
                    o[:n] = _round_d((f * vin + r * on) / s)
                    s256 = s * _ACC_UNIT
                    a[:n] = np.where(s256 < _ACC_MAX, _round_d(s256), _ACC_MAX)
        self.rounds += kmax
        self.out[voxels] = (o & 0xFF).astype(np.uint8)
        self.acc[voxels] = a.astype(np.uint16)


# ---------------------------------------------------------------------------------------------------------
# Hole filling
# ---------------------------------------------------------------------------------------------------------

_STICKS = np.array([
    [1, 0, 0], [0, 1, 0], [0, 0, 1],
    [1, 1, 0], [1, 0, 1], [0, 1, 1],
    [1, -1, 0], [1, 0, -1], [0, 1, -1],
    [1, 1, 1],
    [-1, 1, 1], [1, -1, 1], [-1, -1, 1],
], dtype=np.int64)  # (x, y, z), PLUS's order


_NOT_FOUND = 100  # steps reported when no filled voxel is within reach (any sum with it exceeds the limit)


class _StickSearch:
    """Along a direction from each hole: the steps (1..reach) to the nearest filled voxel, and its value.

    ``_NOT_FOUND`` steps where there is none within ``reach`` or the line leaves the grid first (PLUS stops
    there). For each direction the whole grid is swept once, plane by plane against the direction,
    ``d(v) = 1 if filled(v + s) else d(v + s) + 1``, and the result is read at the holes. Steps and value
    travel together as one uint16 code ``value << 8 | steps``.
    """

    def __init__(self, filled: np.ndarray, vol: np.ndarray, reach: int, holes: np.ndarray) -> None:
        if not 1 <= reach < _NOT_FOUND:
            raise ValueError(f"stick reach must be 1..{_NOT_FOUND - 1} voxels, got {reach}")
        self.shape = filled.shape
        self._filled = filled
        self._vol = vol
        self._holes = holes  # flat indices into (z, y, x)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        code = np.arange(65536, dtype=np.int64)
        d = code & 0xFF
        # One step further along the chain: steps + 1 while 0 < steps < reach, else nothing found.
        self.lut = np.where((d > 0) & (d < reach), code + 1, 0).astype(np.uint16)
        self.steps = np.arange(256, dtype=np.uint8)
        self.steps[0] = _NOT_FOUND

    def _arrays(self, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if axis not in self._cache:
            order = [axis] + [a for a in range(3) if a != axis]
            n0, n1, n2 = (self.shape[a] for a in order)
            fp = np.zeros((n0, n1 + 2, n2 + 2), dtype=bool)
            fp[:, 1:-1, 1:-1] = np.transpose(self._filled, order)
            fc = np.zeros((n0, n1 + 2, n2 + 2), dtype=np.uint16)
            fc[:, 1:-1, 1:-1] = (np.transpose(self._vol, order).astype(np.uint16) << 8) | 1
            fc[~fp] = 0
            zyx = np.unravel_index(self._holes, self.shape)
            h = [zyx[a] for a in order]
            flat = (h[0] * (n1 + 2) + (h[1] + 1)) * (n2 + 2) + (h[2] + 1)
            self._cache[axis] = (fp, fc, flat)
        return self._cache[axis]

    def search(self, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(steps, values) at the holes along ``step`` ((x, y, z) in {-1, 0, 1}); uint8 (n,) each."""
        s = [int(step[2]), int(step[1]), int(step[0])]  # array order (z, y, x)
        axis = next(a for a in range(3) if s[a] != 0)
        order = [axis] + [a for a in range(3) if a != axis]
        s0, s1, s2 = (s[a] for a in order)
        fp, fc, flat = self._arrays(axis)
        n0, n1p, n2p = fp.shape
        code = np.zeros_like(fc)
        sh = (slice(1 + s1, n1p - 1 + s1), slice(1 + s2, n2p - 1 + s2))
        inner = (slice(1, n1p - 1), slice(1, n2p - 1))
        lut = self.lut
        for p in (range(n0 - 2, -1, -1) if s0 > 0 else range(1, n0)):
            q = p + s0
            dst = code[p][inner]
            np.take(lut, code[q][sh], out=dst, mode="clip")
            np.copyto(dst, fc[q][sh], where=fp[q][sh])
        c = code.reshape(-1)[flat]
        return self.steps[c & 0xFF], (c >> 8).astype(np.uint8)


def _stick_rank(limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Sticks ordered by real length ``total * |s|`` (what PLUS's 1 / length weights rank).

    Returns ``rank[cls, span]`` (uint8; 255 = unusable) for ``cls`` = |s|^2 - 1 and ``span`` = fwd + rvs steps
    (total = span + 1 voxels), and ``weight[rank]`` = PLUS's weight ``1 / (total * |s|)``. Lengths of
    different classes never tie (sqrt 2 and 3 are irrational), so equal ranks are exactly PLUS's equal weights.
    """
    reach = limit - 1
    pairs = sorted((t * math.sqrt(c + 1), c, t) for c in range(3) for t in range(3, reach + 2))
    rank = np.full((3, 256), 255, dtype=np.uint8)
    weight = np.zeros(256)
    for r, (_length, c, t) in enumerate(pairs):
        rank[c, t - 1] = r
        weight[r] = 1.0 / (t * math.sqrt(float(c + 1)))
    return rank, weight


def _fill_sticks(vol: np.ndarray, filled: np.ndarray, holes: np.ndarray, el: HoleFillingElement
                 ) -> tuple[np.ndarray, np.ndarray]:
    """STICK hole filling for the holes ``holes`` (flat indices into (z, y, x)). Returns (values, success)."""
    limit = el.stick_length_limit
    n = len(holes)
    n_st = len(_STICKS)
    reach = limit - 1
    if reach < 2 or n == 0:  # a stick has at least 3 voxels: both ends and the hole
        return np.zeros(n), np.zeros(n, dtype=bool)
    if 3 * limit > 255 or reach >= _NOT_FOUND:
        raise ValueError(f"StickLengthLimit {limit} is too large (at most 85)")
    rank_of, weight_of = _stick_rank(limit)
    search = _StickSearch(filled, vol, reach, holes)
    ranks = np.empty((n_st, n), dtype=np.uint8)
    found = np.empty((n_st, 4, n), dtype=np.uint8)  # span, rvs steps, fwd value, rvs value
    for i, st in enumerate(_STICKS):
        ft, fv = search.search(st)
        rt, rv = search.search(-st)
        span = ft + rt  # fwd + rvs; PLUS searches backwards only while fwd + rvs + 1 <= limit
        ranks[i] = rank_of[int(st @ st) - 1][span]
        found[i] = (span, rt, fv, rv)
    sum_wv = np.zeros(n)
    sum_w = np.zeros(n)
    used = np.zeros(n, dtype=np.int64)
    for _ in range(n_st):
        best = ranks.min(axis=0)
        todo = (used < el.number_of_sticks_to_use) & (best < 255)
        if not np.any(todo):
            break
        for i in range(n_st):  # every stick tied at the best weight counts, summed in PLUS's order
            g = np.flatnonzero(todo & (ranks[i] == best))
            if len(g) == 0:
                continue
            span, rt, fv, rv = (found[i, k, g] for k in range(4))
            w_fwd = (rt + 1.0) / (span + 1.0)
            value = np.trunc((1.0 - w_fwd) * rv + w_fwd * fv)  # PLUS stores it in the voxel type: truncated
            w = weight_of[best[g]]
            sum_wv[g] += value * w
            sum_w[g] += w
            used[g] += 1
            ranks[i, g] = 255
    ok = sum_w != 0
    out = np.zeros(n, dtype=np.float64)
    out[ok] = np.trunc(sum_wv[ok] / sum_w[ok])
    return out, ok


def _kernel(el: HoleFillingElement) -> np.ndarray:
    size = el.size
    rng = (size - 1) / 2.0
    g = np.arange(size, dtype=np.float64) - rng
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    if el.type == "DISTANCE_WEIGHT_INVERSE":
        d = np.sqrt((xx * xx + yy * yy + zz * zz).astype(np.float32)).astype(np.float64)
        with np.errstate(divide="ignore"):
            k = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
        return k.astype(np.float32).astype(np.float64)
    div = el.stdev * el.stdev * 2.0
    term = (2 * math.pi) ** 1.5 * el.stdev ** 3
    return (np.exp(-((xx * xx + yy * yy + zz * zz) / div)) / term).astype(np.float32).astype(np.float64)


def _fill_kernel(vol: np.ndarray, acc: np.ndarray, filled: np.ndarray, holes: np.ndarray, el: HoleFillingElement
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Kernel hole filling (GAUSSIAN, GAUSSIAN_ACCUMULATION, DISTANCE_WEIGHT_INVERSE, NEAREST_NEIGHBOR) at the
    holes ``holes`` (flat indices into (z, y, x)). Returns (values, success)."""
    from scipy import ndimage as ndi

    size = el.size
    half = (size - 1) // 2
    n = len(holes)
    f = filled.astype(np.float64)
    v = vol.astype(np.float64) * f
    cube = float(size ** 3)
    if el.type == "NEAREST_NEIGHBOR":
        out = np.zeros(n)
        done = np.zeros(n, dtype=bool)
        ok = np.zeros(n, dtype=bool)
        for r in range(1, half + 1):
            cnt = ndi.uniform_filter(f, size=2 * r + 1, mode="constant") * (2 * r + 1) ** 3
            sm = ndi.uniform_filter(v, size=2 * r + 1, mode="constant") * (2 * r + 1) ** 3
            c = np.rint(cnt.reshape(-1)[holes])
            s = sm.reshape(-1)[holes]
            now = ~done & (c > 0)
            out[now] = np.trunc(np.rint(s[now]) / c[now])
            ok[now] = c[now] / cube > el.min_ratio
            done |= now
        out[~ok] = 0
        return out, ok
    k = _kernel(el)
    weight = f * (acc.astype(np.float64) if el.type == "GAUSSIAN_ACCUMULATION" else 1.0)
    num = ndi.correlate(vol.astype(np.float64) * weight, k, mode="constant")
    den = ndi.correlate(weight, k, mode="constant")
    known = ndi.correlate(f, np.ones((size, size, size)), mode="constant")
    d = den.reshape(-1)[holes]
    kn = np.rint(known.reshape(-1)[holes])
    ok = (d != 0) & (kn / cube > el.min_ratio)
    out = np.zeros(n)
    out[ok] = np.trunc(num.reshape(-1)[holes][ok] / d[ok])
    return out, ok


def _box_any(mask: np.ndarray, r: int) -> np.ndarray:
    """``scipy.ndimage.maximum_filter(mask, size=2r+1, mode="constant")`` for a bool array, axis by axis with
    running counts (numpy only: STICK hole filling then does not import scipy, which takes longer than it)."""
    out = mask
    for axis in range(mask.ndim):
        n = out.shape[axis]
        c = np.cumsum(out, axis=axis, dtype=np.int32)
        pad = [(0, 0)] * mask.ndim
        pad[axis] = (1, 0)
        c = np.pad(c, pad)  # c[i] = count of out[:i]
        hi = np.minimum(np.arange(n) + r + 1, n)
        lo = np.maximum(np.arange(n) - r, 0)
        out = np.take(c, hi, axis=axis) > np.take(c, lo, axis=axis)
    return out


def fill_holes(volume: np.ndarray, accumulation: np.ndarray, elements: tuple[HoleFillingElement, ...]
               ) -> tuple[np.ndarray, int]:
    """PLUS hole filling: every voxel with accumulation 0 gets the value of the first element that succeeds.

    Parameters
    ----------
    volume : uint8 (z, y, x) reconstructed voxels.
    accumulation : uint16 (z, y, x); 0 marks a hole.
    elements : tried in order per hole; a hole no element can fill becomes 0.

    Returns
    -------
    filled volume (a new array) and the number of holes that got a value.
    """
    if volume.shape != accumulation.shape:
        raise ValueError(f"volume {volume.shape} and accumulation {accumulation.shape} differ in shape")
    filled = accumulation != 0
    out = np.where(filled, volume, 0).astype(np.uint8)
    if not elements or filled.all():
        return out, 0
    reach = max(max(e.stick_length_limit - 1, 0) if e.type == "STICK" else (e.size - 1) // 2 for e in elements)
    # Only holes with a filled voxel within reach can be filled by any element.
    near = _box_any(filled, reach) if reach > 0 else filled
    holes = np.flatnonzero(near & ~filled)
    if len(holes) == 0:
        return out, 0
    pending = np.ones(len(holes), dtype=bool)
    result = np.zeros(len(holes))
    for el in elements:
        idx = np.flatnonzero(pending)
        if len(idx) == 0:
            break
        if el.type == "STICK":
            vals, ok = _fill_sticks(volume, filled, holes[idx], el)
        else:
            vals, ok = _fill_kernel(volume, accumulation, filled, holes[idx], el)
        result[idx[ok]] = vals[ok]
        pending[idx[ok]] = False
    good = ~pending
    out.reshape(-1)[holes[good]] = np.clip(result[good], 0, 255).astype(np.uint8)
    return out, int(good.sum())


# ---------------------------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------------------------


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
    paster = _Paster((rows, cols), origin, dims, config)
    comp = _Compounder(n_vox, config, dims)
    t_setup = time.perf_counter()
    todo = np.flatnonzero(insert)
    for done, i in enumerate(todo, start=1):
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
    log.debug("pasted %d frames in %.2f s (%d mean rounds), hole filling %.2f s", len(todo), t_paste - t_setup,
              comp.rounds, t_fill - t_paste)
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
