"""Motion and cardiac-cycle compensation of a sweep's CCA masks and images (seed §II.D.3, eq. 8-10).

1. Each frame's CCA mask ``M_i`` gives a centroid ``c_i`` and an area ``A_i``. The centroids are first put
   in one in-plane frame by the change of the probe's position (the frames are "translated according to the
   change of probe end position"): frame i's pixel (row, col) lies at (row, col) + ``offsets_rc[i]`` in the
   image plane of frame 0.
2. ``x_i``, ``y_i`` and ``A_i`` are low-pass filtered (zero-phase Butterworth, ``cutoff_hz`` below any heart
   rate) to ``x^_i``, ``y^_i``, ``A^_i``. Frames whose mask is missing or much smaller than the others
   (``min_area_fraction`` of the median: the artery leaving the image, a failed segmentation) take
   interpolated values and contribute no mask. ``A^`` is rescaled so that its mean over those frames equals
   the mean of ``A`` (the filter's end transients would otherwise change the CCA volume).
3. ``M~_i``: ``M_i`` translated by ``(x^_i - x_i, y^_i - y_i)`` and scaled about ``c^_i`` by
   ``sqrt(A^_i / A_i)`` (a linear scale, so that the area becomes ``A^_i``).
4. Eq. 8: ``M^_i`` is the Gaussian-weighted mean (``sigma_frames``, ``window`` frames either side) of the
   neighbouring ``M~_j``, each shifted by the probe's in-plane motion between frames j and i; missing
   neighbours are left out of the weights.
5. Eq. 9: one threshold ``tau`` for the whole sweep, chosen so that ``sum_i Area(M^_i > tau)`` equals
   ``sum_i A^_i`` (the volume of the CCA is kept).
6. Eq. 10: both the original and the compensated binary mask are expanded, ``1`` inside, ``1 - d/d_max`` at
   distance ``0 < d < d_max`` pixels, ``0`` beyond (``d_max = 100``).
7. Dense optical flow from the expanded compensated mask to the expanded original mask (DeepFlow, the
   paper's, or DIS, much faster) gives, for every pixel of the compensated frame, where to sample the
   original frame; the B-mode image and the intima-media mask are warped by it. There is no information
   beyond ``d_max`` from both masks: the flow is computed on the region where either expansion is non-zero
   and tapered to zero over its outer tenth.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import signal

from pipeline.masks import MaskStack, mask_areas, to_stack

log = logging.getLogger(__name__)

FLOW_METHODS = ("dis", "deepflow")
_DIS_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}

ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class CompensationConfig:
    """Parameters of :func:`compensate` (see the module docstring)."""

    cutoff_hz: float = 0.15
    """Low-pass cut-off for centroid and area, Hz: below the slowest heart rate (45 bpm = 0.75 Hz) and below
    breathing (0.2-0.3 Hz), above the artery's course along a scan at a few mm/s (wavelengths >= 60 mm)."""
    filter_order: int = 2
    """Butterworth order; applied forward and backward (zero phase, twice the attenuation in dB)."""
    window: int = 4
    """``w`` of eq. 8: masks either side of a frame in the temporal Gaussian."""
    sigma_frames: float = 2.0
    d_max_px: float = 100.0
    """``d_max`` of eq. 10, pixels (paper: 100)."""
    flow: str = "dis"
    """Dense optical flow: ``dis`` (default, fast) or ``deepflow`` (the paper's)."""
    dis_preset: str = "medium"
    min_area_fraction: float = 0.3
    threads: int = 2

    def __post_init__(self) -> None:
        checks = [
            (self.cutoff_hz > 0, f"cutoff_hz must be > 0 Hz, got {self.cutoff_hz}"),
            (1 <= self.filter_order <= 8, f"filter_order must be 1..8, got {self.filter_order}"),
            (0 <= self.window <= 50, f"window must be 0..50 frames, got {self.window}"),
            (self.sigma_frames > 0, "sigma_frames must be > 0"),
            (self.d_max_px >= 1, f"d_max_px must be >= 1 px, got {self.d_max_px}"),
            (self.flow in FLOW_METHODS, f"flow must be one of {', '.join(FLOW_METHODS)}, got {self.flow!r}"),
            (self.dis_preset in _DIS_PRESETS, f"dis_preset must be one of {', '.join(_DIS_PRESETS)}"),
            (0.0 <= self.min_area_fraction < 1.0, "min_area_fraction must be within 0..1"),
            (1 <= self.threads <= 64, "threads must be 1..64"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)


@dataclass
class Compensation:
    """Result of :func:`compensate`. Pixel coordinates are each frame's own; N frames.

    Attributes
    ----------
    centroids_rc : float (N, 2) (row, col) of the original masks, px; NaN where the mask is missing.
    areas_px : float (N,) original mask areas (0 where missing).
    centroids_filtered_rc, areas_filtered_px : the low-passed centroid and area (eq. 8's targets).
    offsets_rc : float (N, 2) the probe's in-plane motion: frame i's pixel p lies at p + offsets_rc[i] in
        frame 0's image plane, px.
    valid : bool (N,) frames whose mask took part (see ``min_area_fraction``).
    threshold : the re-threshold ``tau`` of eq. 9.
    masks : compensated CCA masks ``M^_i > tau`` (N, rows, cols), a :class:`pipeline.masks.MaskStack`.
    images : uint8 (N, rows, cols) B-mode frames warped by the flow (unchanged where not ``valid``).
    im_masks : intima-media masks warped by the same flow (a ``MaskStack``; None if none were given).
    flow_dice : float (N,) Dice of the warped original mask against the compensated one (NaN if not valid):
        how well the flow realises the compensation.
    timings_s : seconds per stage.
    """

    centroids_rc: np.ndarray
    areas_px: np.ndarray
    centroids_filtered_rc: np.ndarray
    areas_filtered_px: np.ndarray
    offsets_rc: np.ndarray
    valid: np.ndarray
    threshold: float
    masks: MaskStack
    images: np.ndarray
    im_masks: MaskStack | None
    flow_dice: np.ndarray
    method: str
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def areas_compensated_px(self) -> np.ndarray:
        """Areas of the compensated masks (N,), px."""
        return mask_areas(self.masks).astype(np.float64)

    @property
    def centroids_compensated_rc(self) -> np.ndarray:
        """Centroids (N, 2) of the compensated masks, px; NaN where empty."""
        return mask_centroids(self.masks)


def mask_centroids(masks: np.ndarray | MaskStack) -> np.ndarray:
    """Centroids (N, 2) as (row, col) px of bool masks (N, rows, cols); NaN for empty masks."""
    out = np.full((len(masks), 2), np.nan)
    if isinstance(masks, MaskStack):  # on each frame's box, not the whole frame
        for i in range(len(masks)):
            box = masks.box(i)
            if box is not None:
                r0, r1, c0, c1 = box
                mom = cv2.moments(masks.window(i, r0, r1, c0, c1).astype(np.uint8), binaryImage=True)
                if mom["m00"] > 0:
                    out[i] = (mom["m01"] / mom["m00"] + r0, mom["m10"] / mom["m00"] + c0)
        return out
    for i, m in enumerate(masks):
        mom = cv2.moments(m.astype(np.uint8), binaryImage=True)
        if mom["m00"] > 0:
            out[i] = (mom["m01"] / mom["m00"], mom["m10"] / mom["m00"])
    return out


def probe_offsets_px(base_from_probe: np.ndarray, mm_per_row: float, mm_per_col: float) -> np.ndarray:
    """In-plane probe motion relative to frame 0, (N, 2) as (rows, cols) px.

    The probe translation since frame 0, expressed along frame 0's x_e (columns) and z_e (rows) axes: the
    image content a base-fixed point makes moves by minus this. Rotations between frames are assumed small
    (a scan keeps the probe's orientation).
    """
    poses = np.asarray(base_from_probe, dtype=np.float64)
    ref_from_base = np.linalg.inv(poses[0])
    rel = ref_from_base[None] @ poses
    t = rel[:, :3, 3]
    return np.stack([t[:, 2] / mm_per_row, t[:, 0] / mm_per_col], axis=-1)


def lowpass(values: np.ndarray, rate_hz: float, cutoff_hz: float, order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth low-pass of a uniformly sampled series (N,) about its linear trend; NaNs are
    interpolated first.

    Series too short for the filter's transient (under 3 samples, or a cut-off at or above Nyquist) come back
    unfiltered.
    """
    x = np.asarray(values, dtype=np.float64)
    n = len(x)
    ok = np.isfinite(x)
    if ok.sum() == 0:
        return x.copy()
    if not ok.all():
        x = np.interp(np.arange(n), np.flatnonzero(ok), x[ok])
    if n < 3 or cutoff_hz >= 0.5 * rate_hz:
        return x
    # The linear trend (the artery's course over a short sweep) passes untouched; only the rest is filtered,
    # which also keeps the filter's end transients small.
    k = np.arange(n, dtype=np.float64)
    trend = np.polyval(np.polyfit(k, x, 1), k)
    sos = signal.butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos")
    padlen = min(n - 1, int(3 * rate_hz / cutoff_hz))
    return trend + np.asarray(signal.sosfiltfilt(sos, x - trend, padtype="odd", padlen=padlen))


def expand(mask: np.ndarray, d_max_px: float) -> np.ndarray:
    """Eq. 10: float32 (rows, cols), 1 on the mask, ``1 - d/d_max`` at distance d < d_max px, 0 beyond."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return np.zeros(m.shape, dtype=np.float32)
    d = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.clip(1.0 - d / np.float32(d_max_px), 0.0, 1.0).astype(np.float32)


def rethreshold(soft: np.ndarray, target_area_px: float) -> float:
    """Eq. 9: the threshold tau with ``(soft > tau).sum()`` closest to ``target_area_px``."""
    flat = np.asarray(soft, dtype=np.float32).ravel()
    flat = flat[flat > 0]
    k = round(target_area_px)
    if k <= 0 or flat.size == 0:
        return 1.0
    if k >= flat.size:
        return 0.0
    # The k-th largest value: ``> tau`` keeps about k pixels (ties aside).
    return float(np.partition(flat, flat.size - k - 1)[flat.size - k - 1])


_local = threading.local()


def _flow_engine(method: str, preset: str) -> object:
    key = (method, preset)
    engines = getattr(_local, "engines", None)
    if engines is None:
        engines = _local.engines = {}
    if key not in engines:
        if method == "dis":
            engines[key] = cv2.DISOpticalFlow.create(_DIS_PRESETS[preset])
        else:
            try:
                engines[key] = cv2.optflow.createOptFlow_DeepFlow()
            except AttributeError as exc:
                raise RuntimeError("DeepFlow needs opencv-contrib-python-headless (cv2.optflow is missing); "
                                   "reinstall it, or use --flow dis") from exc
    return engines[key]


def dense_flow(src: np.ndarray, dst: np.ndarray, *, method: str = "dis", preset: str = "medium") -> np.ndarray:
    """Dense flow float32 (rows, cols, 2) as (dx, dy) px with ``src(p) ~ dst(p + flow(p))``.

    ``src`` and ``dst`` are float images in 0..1 (expanded masks), quantised to 8 bits for OpenCV.
    """
    if method not in FLOW_METHODS:
        raise ValueError(f"flow method must be one of {', '.join(FLOW_METHODS)}, got {method!r}")
    a = np.clip(np.rint(src * 255.0), 0, 255).astype(np.uint8)
    b = np.clip(np.rint(dst * 255.0), 0, 255).astype(np.uint8)
    engine = _flow_engine(method, preset)
    flow = engine.calc(a, b, None)  # type: ignore[attr-defined]
    return np.asarray(flow, dtype=np.float32)


def _bbox(mask: np.ndarray, margin: int) -> tuple[int, int, int, int] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (max(int(rows[0]) - margin, 0), min(int(rows[-1]) + margin + 1, h),
            max(int(cols[0]) - margin, 0), min(int(cols[-1]) + margin + 1, w))


def _warp_by_flow(
    image: np.ndarray, im_mask: np.ndarray | None, original: np.ndarray, compensated: np.ndarray,
    cfg: CompensationConfig,
) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Warp one frame (and its IM mask) so that ``original`` maps onto ``compensated``; returns the Dice."""
    box = _bbox(original | compensated, int(np.ceil(cfg.d_max_px)) + 1)
    if box is None:
        return image, im_mask, float("nan")
    if np.array_equal(original, compensated):
        return image, im_mask, 1.0  # no correction: exactly zero flow, not a solver's near-zero
    r0, r1, c0, c1 = box
    e_orig = expand(original[r0:r1, c0:c1], cfg.d_max_px)
    e_comp = expand(compensated[r0:r1, c0:c1], cfg.d_max_px)
    flow = dense_flow(e_comp, e_orig, method=cfg.flow, preset=cfg.dis_preset)
    taper = np.clip(np.maximum(e_orig, e_comp) / 0.1, 0.0, 1.0)
    flow *= taper[..., None]
    gy, gx = np.mgrid[r0:r1, c0:c1].astype(np.float32)
    map_x = gx + flow[..., 0]
    map_y = gy + flow[..., 1]
    out = image.copy()
    out[r0:r1, c0:c1] = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    warped_orig = cv2.remap(original.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0.5
    comp = compensated[r0:r1, c0:c1]
    denom = int(warped_orig.sum()) + int(comp.sum())
    dice = 2.0 * float((warped_orig & comp).sum()) / denom if denom else float("nan")
    im_out = None
    if im_mask is not None:
        im_out = im_mask.copy()
        im_out[r0:r1, c0:c1] = cv2.remap(im_mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0.5
    return out, im_out, dice


def compensate(
    images: np.ndarray, masks: np.ndarray | MaskStack, *, times_s: np.ndarray, base_from_probe: np.ndarray,
    mm_per_row: float, mm_per_col: float, im_masks: np.ndarray | MaskStack | None = None,
    config: CompensationConfig | None = None, progress: ProgressFn | None = None,
) -> Compensation:
    """Compensate heartbeat and patient motion (the module docstring's steps 1-7).

    Parameters
    ----------
    images : uint8 (N, rows, cols) B-mode frames.
    masks : bool (N, rows, cols) CCA lumen masks (a dense array or a :class:`pipeline.masks.MaskStack`).
    times_s : (N,) frame times, s (the low-pass runs at their median rate).
    base_from_probe : (N, 4, 4) probe poses, mm.
    mm_per_row, mm_per_col : pixel spacing, mm.
    im_masks : bool (N, rows, cols) intima-media masks to carry through the same flow, or None.
    config : parameters; default :class:`CompensationConfig`.
    progress : called as ``progress(done, total)`` while the flow runs.
    """
    cfg = config or CompensationConfig()
    images = np.asarray(images)
    stack = to_stack(masks)
    n = len(images)
    if images.ndim != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be uint8 (N, rows, cols), got {images.dtype} {images.shape}")
    if stack.shape != images.shape:
        raise ValueError(f"masks {stack.shape} and images {images.shape} differ in shape")
    if im_masks is not None and tuple(im_masks.shape) != images.shape:
        raise ValueError(f"im_masks {tuple(im_masks.shape)} and images {images.shape} differ in shape")
    times_s = np.asarray(times_s, dtype=np.float64)
    if times_s.shape != (n,):
        raise ValueError(f"{n} frames but {times_s.shape} times")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    # Steps 1-2: centroid and area, in frame 0's plane, low-passed.
    areas = stack.areas().astype(np.float64)
    cents = mask_centroids(stack)
    median_area = float(np.median(areas[areas > 0])) if (areas > 0).any() else 0.0
    valid = (areas > 0) & (areas >= cfg.min_area_fraction * median_area)
    offsets = probe_offsets_px(base_from_probe, mm_per_row, mm_per_col)
    rate = 1.0 / float(np.median(np.diff(times_s))) if n > 1 else 1.0
    common = np.where(valid[:, None], cents + offsets, np.nan)
    filt_common = np.stack([lowpass(common[:, k], rate, cfg.cutoff_hz, cfg.filter_order) for k in (0, 1)], -1)
    filt_cents = filt_common - offsets
    filt_areas = lowpass(np.where(valid, areas, np.nan), rate, cfg.cutoff_hz, cfg.filter_order)
    if valid.any() and filt_areas[valid].sum() > 0:
        # The filter's end transients can shift the mean area; keep the original masks' mean (the volume).
        filt_areas = filt_areas * (areas[valid].sum() / filt_areas[valid].sum())
    if not valid.any():
        filt_areas = np.zeros(n)
        filt_cents = np.full((n, 2), np.nan)
    timings["filter"] = time.perf_counter() - t0

    # Steps 3-5 in a window around all masks (the artery never fills the frame).
    t0 = time.perf_counter()
    shape = images.shape[1:]
    union = stack.union(valid) if valid.any() else np.zeros(shape, dtype=bool)
    comp_masks = MaskStack(n, shape)
    tau = 1.0
    if valid.any():
        h = round(np.sqrt(median_area))
        win = _bbox(union, h // 2 + 10)
        assert win is not None
        r0, _, c0, _ = win
        soft = _temporal_gaussian(stack, valid, cents, areas, filt_cents, filt_areas, offsets, win, cfg)
        support = np.array([s is not None for s in soft], dtype=bool)
        positive = [s[2][s[2] > 0] for s in soft if s is not None]
        tau = rethreshold(np.concatenate(positive) if positive else np.zeros(0, np.float32),
                          float(filt_areas[support].sum()))
        del positive
        for i, s in enumerate(soft):
            if s is not None:
                comp_masks.put(i, r0 + s[0], c0 + s[1], s[2] > tau)
        del soft
    timings["masks"] = time.perf_counter() - t0

    # Steps 6-7: expansion, flow, warping.
    t0 = time.perf_counter()
    out_images = images.copy()
    out_im = None if im_masks is None else to_stack(im_masks).copy()
    dice = np.full(n, np.nan)
    has_mask = comp_masks.nonempty()
    todo = [i for i in range(n) if valid[i] and has_mask[i]]

    def work(i: int) -> tuple[int, np.ndarray, np.ndarray | None, float]:
        im_i = None if out_im is None else out_im[i]
        img, im_w, d = _warp_by_flow(images[i], im_i, stack[i], comp_masks[i], cfg)
        return i, img, im_w, d

    done = 0
    with ThreadPoolExecutor(max_workers=cfg.threads, thread_name_prefix="flow") as pool:
        for i, img, im_w, d in pool.map(work, todo):
            out_images[i] = img
            if out_im is not None and im_w is not None:
                out_im[i] = im_w
            dice[i] = d
            done += 1
            if progress is not None:
                progress(done, len(todo))
    timings["flow"] = time.perf_counter() - t0
    log.info("compensation: tau %.3f, %d/%d frames warped (%s), median flow Dice %.3f", tau, len(todo), n,
             cfg.flow, float(np.nanmedian(dice)) if np.isfinite(dice).any() else float("nan"))
    return Compensation(
        centroids_rc=np.where(valid[:, None], cents, np.nan), areas_px=np.where(valid, areas, 0.0),
        centroids_filtered_rc=filt_cents, areas_filtered_px=filt_areas, offsets_rc=offsets, valid=valid,
        threshold=tau, masks=comp_masks, images=out_images, im_masks=out_im, flow_dice=dice, method=cfg.flow,
        timings_s=timings,
    )


def _temporal_gaussian(
    masks: MaskStack, valid: np.ndarray, cents: np.ndarray, areas: np.ndarray, filt_cents: np.ndarray,
    filt_areas: np.ndarray, offsets: np.ndarray, win: tuple[int, int, int, int], cfg: CompensationConfig,
) -> list[tuple[int, int, np.ndarray] | None]:
    """Steps 3-4 (M~ and eq. 8) inside ``win``: per frame the soft mask ``M^`` (float32) cropped to where it is
    non-zero, as (row, col) of that crop in ``win`` and the crop; None where it is zero everywhere. (The
    whole window for every frame would cost more memory than the frames.)"""
    r0, r1, c0, c1 = win
    n = len(masks)
    size = (c1 - c0, r1 - r0)
    weights = np.exp(-0.5 * (np.arange(-cfg.window, cfg.window + 1) / cfg.sigma_frames) ** 2)
    out: list[tuple[int, int, np.ndarray] | None] = []
    crops: dict[int, np.ndarray] = {}  # the window's masks of frames i - w .. i + w only
    for i in range(n):
        for j in [j for j in crops if j < i - cfg.window]:
            del crops[j]
        acc = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
        total = 0.0
        for k, w in zip(range(-cfg.window, cfg.window + 1), weights, strict=True):
            j = i + k
            if j < 0 or j >= n or not valid[j]:
                continue
            crop = crops.get(j)
            if crop is None:
                crop = crops[j] = masks.window(j, r0, r1, c0, c1).astype(np.float32)
            # M~_j: move c_j to c^_j and scale about it so the area becomes A^_j; then shift by the probe's
            # in-plane motion from frame j to frame i (eq. 8 sums masks at corresponding positions).
            s = float(np.sqrt(max(filt_areas[j], 1.0) / areas[j]))
            cy, cx = cents[j] - (r0, c0)
            ty, tx = filt_cents[j] - (r0, c0) + (offsets[j] - offsets[i])
            mat = np.array([[s, 0.0, tx - s * cx], [0.0, s, ty - s * cy]], dtype=np.float64)
            acc += np.float32(w) * cv2.warpAffine(crop, mat, size, flags=cv2.INTER_LINEAR,
                                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            total += float(w)
        if total > 0:
            acc /= np.float32(total)
        nz = acc > 0
        rows = np.flatnonzero(nz.any(axis=1))
        if rows.size == 0:
            out.append(None)
            continue
        cols = np.flatnonzero(nz.any(axis=0))
        a0, a1, b0, b1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        out.append((a0, b0, acc[a0:a1, b0:b1].copy()))
    return out
