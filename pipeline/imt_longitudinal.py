"""Intima-media thickness on a longitudinal B-mode image of the common carotid artery (the clinical view).

The far wall of the CCA in a longitudinal view is the "double line": the lumen (dark) above, a first bright
line (the lumen-intima echo), a darker band (the media), and a second, brighter line (the adventitia). IMT is
the distance from the lumen-intima (LI) to the media-adventitia (MA) interface, each located at the leading
(upper) edge of its echo, as sonographers and the public IMT benchmarks trace them.

Steps (a classical pipeline: far-wall detection by dynamic programming, then sub-pixel edges):

1. **Annotations.** Burned-in text, calipers and markers (crisp, saturated or coloured pixels, unlike tissue
   echoes, which are blurred by the point-spread function) are masked, inpainted for the detection steps,
   and columns where they touch the wall are not measured.
2. **Far wall** (coarse). On a lightly smoothed image, the score of a pixel is the brightness of the band just
   below it minus twice the mean of the band above (``lumen_mm`` tall: the lumen must be dark). Dynamic
   programming across the columns finds the smooth path of highest score (at most ``max_slope_deg``); columns
   where the wall-to-lumen contrast is weak are dropped, and the longest contiguous run is kept.
3. **Profiles.** The image is resampled along the path (flattened, 0.01 mm steps over
   ``-profile_above_mm .. +profile_below_mm``) and averaged over ``average_mm`` of neighbouring columns, which
   cancels speckle and keeps the interfaces sharp. Twice: the second time along the smoothed LI found the
   first time.
4. **Edges.** On each averaged profile: the lumen floor and the first echo peak after the steepest rise give
   LI where the profile first crosses ``li_fraction`` of the rise (leading edge); the adventitia peak is the
   strongest echo ``min_imt_mm .. max_imt_mm`` below LI, and MA is where the profile, followed up from that
   peak, falls below ``ma_fraction`` of the rise from the media's minimum. Sub-pixel by linear interpolation.
   Both interfaces are then median-filtered along the wall.
5. **IMT** per column is ``(MA - LI) * mm_per_row`` (along the image column, as the images are measured);
   the result gives the mean and the maximum over the measured segment, and both interfaces as point lists
   (``x y`` in pixels, one pair per line: the format of public IMT benchmarks such as CUBS).

The two fractions were chosen on simulated longitudinal views of subjects 0-99; subjects >= 1000 are for
evaluation (``carotid evaluate-imt``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage as ndi

log = logging.getLogger(__name__)

_STEP_MM = 0.01  # profile sampling step


@dataclass(frozen=True, kw_only=True)
class LongitudinalConfig:
    """Parameters of :func:`measure_longitudinal_imt` (lengths in mm)."""

    lumen_mm: float = 2.0
    """Height of the dark band (lumen) required right above the far wall."""
    lumen_min_height_mm: float = 4.0
    lumen_max_height_mm: float = 10.0
    """The lumen's height in the image (from the near wall to the far wall), for the near-wall test."""
    wall_mm: float = 0.8
    """Height of the bright band (the wall) below the far-wall line, for the coarse search."""
    max_slope_deg: float = 20.0
    """Steepest far wall the path may follow."""
    min_contrast: float = 18.0
    """Least grey-level difference between the wall band and the lumen band for a column to count."""
    min_segment_mm: float = 3.0
    """Shortest far-wall segment that is measured."""
    candidates: int = 3
    """Far-wall paths tried, best first, until one shows the double line."""
    segment_mm: float | None = None
    """Measure only the central ``segment_mm`` of the detected wall (None: all of it)."""
    profile_above_mm: float = 1.8
    profile_below_mm: float = 2.8
    average_mm: float = 1.2
    """Width of the lateral averaging along the wall."""
    min_imt_mm: float = 0.2
    max_imt_mm: float = 2.2
    li_search_above_mm: float = 1.2
    """How far above the coarse far-wall line the lumen-intima rise is looked for."""
    first_rise_fraction: float = 0.8
    """The lumen-intima rise is the first slope maximum reaching this fraction of the steepest one."""
    knee_fraction: float = 0.35
    """LI: where the slope after the steepest lumen-intima rise has fallen to this fraction of it."""
    ma_drop_db: float = 4.5
    """MA: this far below the adventitia peak on its leading edge (6 dB would be half amplitude)."""
    dynamic_range_db: float = 50.0
    """The display's log-compression range (255 grey levels), to turn ``ma_drop_db`` into grey levels."""
    profile_smooth_mm: float = 0.03
    """Gaussian smoothing of the averaged profiles."""
    median_mm: float = 1.0
    """Median filter along the wall applied to the interfaces."""
    annotation_threshold: float = 45.0
    """A bright pixel this much above its 1.5-pixel blur is drawn, not tissue."""

    def __post_init__(self) -> None:
        checks = [
            (self.lumen_mm > 0 and self.wall_mm > 0, "lumen_mm and wall_mm must be > 0"),
            (0 < self.max_slope_deg < 80, "max_slope_deg must be within 0..80"),
            (0 < self.knee_fraction < 1, "knee_fraction must be within 0..1"),
            (self.ma_drop_db > 0 and self.dynamic_range_db > 0, "ma_drop_db and dynamic_range_db must be > 0"),
            (0 < self.min_imt_mm < self.max_imt_mm, "need 0 < min_imt_mm < max_imt_mm"),
            (self.average_mm > 0 and self.median_mm >= 0, "average_mm must be > 0 and median_mm >= 0"),
            (self.segment_mm is None or self.segment_mm > 0, "segment_mm must be > 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


@dataclass
class LongitudinalIMT:
    """IMT measured on one longitudinal image.

    Attributes
    ----------
    detected : a far-wall segment was found and measured.
    imt_mean_mm, imt_max_mm : over the measured columns, mm (NaN when not detected).
    columns : (n,) int, the measured image columns.
    li_rows, ma_rows : (n,) float, sub-pixel rows of the lumen-intima and media-adventitia interfaces.
    thickness_mm : (n,) IMT per measured column, mm.
    far_wall_rows : (cols,) float, the coarse far-wall path (NaN where not valid).
    annotation_mask : bool (rows, cols), pixels taken for burned-in annotations.
    reason : why nothing was measured ("" when detected).
    """

    detected: bool
    imt_mean_mm: float
    imt_max_mm: float
    columns: np.ndarray
    li_rows: np.ndarray
    ma_rows: np.ndarray
    thickness_mm: np.ndarray
    far_wall_rows: np.ndarray = field(repr=False)
    annotation_mask: np.ndarray = field(repr=False)
    reason: str = ""

    @property
    def li_points(self) -> np.ndarray:
        """(n, 2) float ``x y`` pixel coordinates of the LI interface."""
        return np.stack([self.columns.astype(np.float64), self.li_rows], axis=1)

    @property
    def ma_points(self) -> np.ndarray:
        """(n, 2) float ``x y`` pixel coordinates of the MA interface."""
        return np.stack([self.columns.astype(np.float64), self.ma_rows], axis=1)

    @property
    def length_mm(self) -> float:
        """Length of the measured segment along the image x axis (column span), in columns x spacing."""
        return float("nan") if len(self.columns) == 0 else float(self.columns[-1] - self.columns[0])


def to_gray(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey levels (float32 (rows, cols)) and a mask of coloured pixels (bool) from a gray or BGR(A) image."""
    img = np.asarray(image)
    if img.ndim == 2:
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255)
        return img.astype(np.float32), np.zeros(img.shape, dtype=bool)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        bgr = img[:, :, :3].astype(np.int16)
        colour = (bgr.max(axis=2) - bgr.min(axis=2)) > 40
        return cv2.cvtColor(img[:, :, :3].astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float32), colour
    raise ValueError(f"an image is (rows, cols) or (rows, cols, 3|4), got shape {img.shape}")


def annotation_mask(gray: np.ndarray, colour: np.ndarray | None = None, *, threshold: float = 45.0) -> np.ndarray:
    """Pixels of burned-in annotations: crisp bright strokes (text, calipers, markers) and coloured pixels.

    Tissue echoes are blurred by the system's point-spread function; drawn strokes are 1-3 pixels wide and
    stand far above their own slight blur. Bright crisp pixels and coloured pixels are taken, with the
    connected strokes they belong to, and dilated by 2 pixels.
    """
    g = np.asarray(gray, dtype=np.float32)
    blur = cv2.GaussianBlur(g, (0, 0), 1.5)
    crisp = (g > 150) & (g - blur > threshold)
    mask = crisp if colour is None else (crisp | colour)
    if mask.any():
        # Grow along the strokes: bright neighbours of crisp pixels belong to the same glyph.
        bright = g > 0.6 * float(np.percentile(g[mask], 50)) if mask.any() else g > 255
        seeds = ndi.binary_dilation(mask, iterations=1)
        mask = ndi.binary_propagation(seeds & bright, mask=bright & ndi.binary_dilation(mask, iterations=3)) | mask
        mask = ndi.binary_dilation(mask, iterations=2)
    return mask


def _inpaint(gray: np.ndarray, mask: np.ndarray) -> np.ndarray:
    if not mask.any():
        return gray
    u8 = np.clip(gray, 0, 255).astype(np.uint8)
    return cv2.inpaint(u8, mask.astype(np.uint8), 5, cv2.INPAINT_TELEA).astype(np.float32)


def _band_mean(s: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Mean of rows r+lo .. r+hi-1 (clipped at the image) for every pixel (r, c)."""
    rows = s.shape[0]
    c = np.concatenate([np.zeros((1, s.shape[1]), np.float64), np.cumsum(s, axis=0, dtype=np.float64)])
    r = np.arange(rows)
    a = np.clip(r + lo, 0, rows)
    b = np.clip(r + hi, 0, rows)
    n = np.maximum(b - a, 1)
    return ((c[b] - c[a]) / n[:, None]).astype(np.float32)


def _lumen_evidence(s: np.ndarray, px: float, ref: float, cfg: LongitudinalConfig) -> np.ndarray:
    """For each pixel taken as the far wall: how much it looks like the bottom of a lumen, 0..1.

    Over lumen heights ``lumen_min_height_mm .. lumen_max_height_mm``, the best product of the near-wall
    contrast (a 0.8 mm band on top of the lumen against the lumen's mean, saturating at 30 grey levels) and
    the lumen's darkness against the image's tissue level ``ref``. A thin dark layer (fat) above a bright line
    is not a lumen: over the lumen's height its mean is not dark.
    """
    rows = s.shape[0]
    c = np.concatenate([np.zeros((1, s.shape[1]), np.float64), np.cumsum(s, axis=0, dtype=np.float64)])
    r = np.arange(rows)

    def band(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        a = np.clip(lo, 0, rows)
        b = np.clip(hi, 0, rows)
        return (c[b] - c[a]) / np.maximum(b - a, 1)[:, None]

    best = np.zeros(s.shape)
    margin = max(1, round(0.3 * px))
    near_h = max(1, round(0.8 * px))
    step = max(1, round(0.25 * px))
    for h in range(round(cfg.lumen_min_height_mm * px), round(cfg.lumen_max_height_mm * px) + 1, step):
        top = r - h
        inside = band(top + margin, r - margin)
        roof = band(top - near_h, top)
        ev = np.clip((roof - inside) / 30.0, 0.0, 1.0) * np.clip(1.0 - inside / max(ref, 1.0), 0.0, 1.0)
        best = np.maximum(best, np.where((top - near_h >= 0)[:, None], ev, 0.0))
    return best.astype(np.float32)


def _dp_path(score: np.ndarray, max_step: int, penalty: float) -> np.ndarray:
    """Row per column maximising the summed score with |step| <= max_step and a cost per row of step."""
    rows, cols = score.shape
    acc = score[:, 0].astype(np.float64).copy()
    back = np.zeros((rows, cols), dtype=np.int16)
    shifts = np.arange(-max_step, max_step + 1)
    for c in range(1, cols):
        best = np.full(rows, -np.inf)
        arg = np.zeros(rows, dtype=np.int16)
        for s in shifts:
            cand = np.full(rows, -np.inf)
            if s >= 0:
                cand[s:] = acc[: rows - s] - penalty * abs(s)
            else:
                cand[:s] = acc[-s:] - penalty * abs(s)
            better = cand > best
            best = np.where(better, cand, best)
            arg = np.where(better, s, arg)
        acc = best + score[:, c]
        back[:, c] = arg
    path = np.zeros(cols, dtype=np.int64)
    path[-1] = int(np.argmax(acc))
    for c in range(cols - 1, 0, -1):
        path[c - 1] = path[c] - back[path[c], c]
    return path


def _longest_run(valid: np.ndarray, max_gap: int) -> tuple[int, int] | None:
    """[start, stop) of the longest run of True, bridging gaps of up to ``max_gap`` False values."""
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return None
    breaks = np.flatnonzero(np.diff(idx) > max_gap + 1)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks, [len(idx) - 1]])
    k = int(np.argmax(idx[stops] - idx[starts]))
    return int(idx[starts[k]]), int(idx[stops[k]]) + 1


def _profiles(img: np.ndarray, cols: np.ndarray, centre_rows: np.ndarray, t_px: np.ndarray) -> np.ndarray:
    """Bilinear samples ``img[centre_rows[c] + t, cols[c]]`` -> (len(cols), len(t))."""
    map_y = (centre_rows[:, None] + t_px[None, :]).astype(np.float32)
    map_x = np.broadcast_to(cols[:, None].astype(np.float32), map_y.shape).copy()
    return cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _average_along(prof: np.ndarray, half: int) -> np.ndarray:
    """Mean of each profile with its ``half`` neighbours on each side (fewer at the ends)."""
    if half <= 0:
        return prof
    c = np.concatenate([np.zeros((1, prof.shape[1])), np.cumsum(prof, axis=0, dtype=np.float64)])
    n = prof.shape[0]
    i = np.arange(n)
    a = np.clip(i - half, 0, n)
    b = np.clip(i + half + 1, 0, n)
    return (c[b] - c[a]) / (b - a)[:, None]


def _crossing_up(p: np.ndarray, level: np.ndarray, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """For each row of ``p``: the sub-sample position of the last sample below ``level`` before ``stop``
    (searching back from ``stop`` to ``start``), interpolated to the crossing. NaN if none."""
    n, m = p.shape
    j = np.arange(m)[None, :]
    inside = (j >= start[:, None]) & (j <= stop[:, None])
    below = (p < level[:, None]) & inside
    # last below-level sample before the peak
    last = np.where(below.any(axis=1), m - 1 - np.argmax(below[:, ::-1], axis=1), -1)
    out = np.full(n, np.nan)
    ok = (last >= 0) & (last + 1 < m)
    r = np.flatnonzero(ok)
    k = last[r]
    p0, p1 = p[r, k], p[r, k + 1]
    frac = np.where(p1 != p0, (level[r] - p0) / np.where(p1 != p0, p1 - p0, 1.0), 0.5)
    out[r] = k + np.clip(frac, 0.0, 1.0)
    return out


def _edges(prof: np.ndarray, t_mm: np.ndarray, cfg: LongitudinalConfig) -> tuple[np.ndarray, np.ndarray]:
    """LI and MA positions (mm, on the profiles' t axis) for each averaged profile (NaN where not found).

    LI: after the steepest rise near the coarse far-wall line (t = 0), where the slope has fallen to
    ``knee_fraction`` of that steepest slope (the top of the lumen-intima echo's leading edge). MA: the
    strongest echo (a local maximum) ``min_imt_mm .. max_imt_mm`` below LI is the adventitia; MA is where the
    profile, followed up from that peak, lies ``ma_drop_db`` below it (half amplitude: the leading edge of a
    blurred step).
    """
    n, m = prof.shape
    step = float(t_mm[1] - t_mm[0])
    rows = np.arange(n)
    idx = np.arange(m)[None, :]
    sm = ndi.gaussian_filter1d(prof, sigma=max(cfg.profile_smooth_mm / step, 1.0), axis=1)
    d = np.gradient(sm, step, axis=1)  # grey levels per mm
    # The lumen-intima rise: the first local maximum of the slope, near the coarse line, that reaches
    # ``first_rise_fraction`` of the steepest slope there (the coarse line may sit on the adventitia's rise).
    w_li = ((t_mm >= -cfg.li_search_above_mm) & (t_mm <= 0.6))[None, :]
    dw = np.where(w_li, d, -np.inf)
    top = dw.max(axis=1)
    peak = np.zeros_like(w_li, shape=(n, m))
    peak[:, 1:-1] = (d[:, 1:-1] >= d[:, :-2]) & (d[:, 1:-1] > d[:, 2:])
    cand = peak & w_li & (d >= cfg.first_rise_fraction * top[:, None])
    k_rise = np.where(cand.any(axis=1), np.argmax(cand, axis=1), np.argmax(dw, axis=1))
    dmax = d[rows, k_rise]
    # LI: first sample after the steepest rise whose slope is below knee * steepest slope
    below = (idx > k_rise[:, None]) & (d < cfg.knee_fraction * dmax[:, None])
    k_knee = np.where(below.any(axis=1), np.argmax(below, axis=1), -1)
    ok = (k_knee > 0) & (dmax > 0)
    kk = np.clip(k_knee, 1, m - 1)
    d0, d1 = d[rows, kk - 1], d[rows, kk]
    thr = cfg.knee_fraction * dmax
    frac = np.where(d0 != d1, (d0 - thr) / np.where(d0 != d1, d0 - d1, 1.0), 0.0)
    li_idx = np.where(ok, kk - 1 + np.clip(frac, 0.0, 1.0), np.nan)
    li = np.interp(li_idx, np.arange(m), t_mm, left=np.nan, right=np.nan)
    # MA: the adventitia peak (a local maximum) below LI, and its half-amplitude leading edge
    li_safe = np.where(np.isfinite(li), li, 0.0)
    t = t_mm[None, :]
    win = (t >= li_safe[:, None] + cfg.min_imt_mm) & (t <= li_safe[:, None] + cfg.max_imt_mm)
    k_adv = np.argmax(np.where(win, sm, -np.inf), axis=1)
    interior = (k_adv > 0) & (k_adv < m - 1) & win[rows, np.clip(k_adv - 1, 0, m - 1)] \
        & win[rows, np.clip(k_adv + 1, 0, m - 1)]
    adv = sm[rows, k_adv]
    level = adv - cfg.ma_drop_db * 255.0 / cfg.dynamic_range_db
    lo = np.searchsorted(t_mm, li_safe)
    ma_idx = _crossing_up(sm, level, lo, k_adv)
    ma = np.interp(ma_idx, np.arange(m), t_mm, left=np.nan, right=np.nan)
    lumen = sm[rows, np.clip(k_rise - round(0.5 / step), 0, m - 1)]
    bad = (~ok | ~interior | ~np.isfinite(ma) | (ma - li < cfg.min_imt_mm)
           | (adv - lumen < cfg.min_contrast))
    li[bad] = np.nan
    ma[bad] = np.nan
    return li, ma


def _nan_median_filter(x: np.ndarray, half: int) -> np.ndarray:
    if half <= 0:
        return x
    n = len(x)
    pad = np.concatenate([np.full(half, np.nan), x, np.full(half, np.nan)])
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)[:n]
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out = np.nanmedian(win, axis=1)
    return np.where(np.isfinite(x), out, np.nan)


def _empty(shape: tuple[int, int], reason: str, far: np.ndarray | None = None,
           ann: np.ndarray | None = None) -> LongitudinalIMT:
    e = np.zeros(0)
    return LongitudinalIMT(
        detected=False, imt_mean_mm=float("nan"), imt_max_mm=float("nan"), columns=np.zeros(0, dtype=np.int64),
        li_rows=e, ma_rows=e, thickness_mm=e,
        far_wall_rows=np.full(shape[1], np.nan) if far is None else far,
        annotation_mask=np.zeros(shape, dtype=bool) if ann is None else ann, reason=reason)


def measure_longitudinal_imt(image: np.ndarray, mm_per_row: float, mm_per_col: float | None = None, *,
                             config: LongitudinalConfig | None = None) -> LongitudinalIMT:
    """Find the far wall on a longitudinal CCA image and measure its intima-media thickness.

    Parameters
    ----------
    image : (rows, cols) grey (uint8 or float 0..255) or (rows, cols, 3) BGR; row 0 nearest the probe, the
        artery running left to right; burned-in text and calipers may be present.
    mm_per_row, mm_per_col : pixel spacing, mm (square pixels when ``mm_per_col`` is None).
    config : parameters (:class:`LongitudinalConfig`).

    Returns
    -------
    :class:`LongitudinalIMT`; ``detected`` False with a ``reason`` when no far wall is found.

    Raises
    ------
    ValueError
        Bad image shape or spacing.
    """
    cfg = config or LongitudinalConfig()
    if not (mm_per_row > 0 and np.isfinite(mm_per_row)):
        raise ValueError(f"pixel spacing must be > 0 mm, got {mm_per_row}")
    mm_col = float(mm_per_row if mm_per_col is None else mm_per_col)
    if not mm_col > 0:
        raise ValueError(f"pixel spacing must be > 0 mm, got {mm_per_col}")
    gray, colour = to_gray(image)
    rows, cols = gray.shape
    if rows < 20 or cols < 20:
        raise ValueError(f"image of {rows}x{cols} pixels is too small")
    px = 1.0 / mm_per_row  # pixels per mm, along rows
    ann = annotation_mask(gray, colour, threshold=cfg.annotation_threshold)
    clean = _inpaint(gray, ann)
    smooth = cv2.GaussianBlur(clean, (0, 0), sigmaX=max(0.3 / mm_col, 0.5), sigmaY=max(0.06 * px, 0.5))
    # 1. coarse far wall
    lum = _band_mean(smooth, -round(cfg.lumen_mm * px), -round(0.25 * px))
    wall = _band_mean(smooth, round(0.05 * px), round(cfg.wall_mm * px) + 1)
    below = _band_mean(smooth, round(1.5 * px), round(4.0 * px))
    # The edge is weighed by the evidence of a lumen above it (a dark band under a near wall), and by tissue,
    # not an acoustic shadow (as under bone), below it.
    tissue = smooth[smooth > 5.0]
    ref = float(np.percentile(tissue, 60)) if tissue.size > 100 else 30.0
    backed = np.clip((below - lum) / 10.0, 0.0, 1.0)
    score = (wall - lum) * backed * _lumen_evidence(smooth, px, ref, cfg)
    top = round((cfg.lumen_mm + 0.5) * px)
    score[:top] = -100.0
    score[rows - round(1.0 * px):] = -100.0
    max_step = max(1, int(np.ceil(np.tan(np.radians(cfg.max_slope_deg)) * mm_col / mm_per_row)))
    # Other dark-above-bright edges (a thick fat layer on a bright fascia) can outscore the far wall; when no
    # double line is found along the best path, the next best path away from it is tried.
    best: LongitudinalIMT | None = None
    reason = "no far wall: no long enough dark-lumen / bright-wall edge"
    far_first: np.ndarray | None = None
    for _attempt in range(cfg.candidates):
        path = _dp_path(score, max_step, penalty=2.0)
        cc = np.arange(cols)
        contrast = wall[path, cc] - lum[path, cc]
        valid = (contrast >= cfg.min_contrast) & (lum[path, cc] < wall[path, cc] * 0.5)
        run = _longest_run(valid, max_gap=round(1.0 / mm_col))
        far = np.where(valid, path.astype(np.float64), np.nan)
        far_first = far if far_first is None else far_first
        if run is None or (run[1] - run[0]) * mm_col < cfg.min_segment_mm:
            break
        res = _measure_along(clean, ann, path, run, far, mm_per_row, mm_col, cfg)
        if res.detected:
            best = res
            break
        reason = res.reason or reason
        for c in range(cols):  # keep the next path away (2 mm) from this one
            score[max(path[c] - round(2.0 * px), 0): path[c] + round(2.0 * px) + 1, c] = -100.0
    if best is not None:
        return best
    return _empty((rows, cols), reason, far_first, ann)


def _measure_along(clean: np.ndarray, ann: np.ndarray, path: np.ndarray, run: tuple[int, int], far: np.ndarray,
                   mm_per_row: float, mm_col: float, cfg: LongitudinalConfig) -> LongitudinalIMT:
    """Steps 3-5 of the module docstring along one coarse far-wall path (columns ``run``)."""
    rows, cols = clean.shape
    px = 1.0 / mm_per_row
    c0, c1 = run
    seg = np.arange(c0, c1)
    centre = ndi.uniform_filter1d(path[seg].astype(np.float64), size=max(3, round(1.0 / mm_col)), mode="nearest")
    t_mm = np.arange(-cfg.profile_above_mm, cfg.profile_below_mm + 1e-9, _STEP_MM)
    t_px = t_mm * px
    half = max(1, round(cfg.average_mm / mm_col / 2))
    li = ma = np.full(len(seg), np.nan)
    used = centre
    for k in range(2):
        used = centre
        prof = _profiles(clean, seg, used, t_px)
        li, ma = _edges(_average_along(prof, half), t_mm, cfg)
        good = np.isfinite(li)
        if k == 1 or good.sum() < 3:
            break
        # the second pass follows the LI found by the first (smoothed)
        found = used + np.interp(seg, seg[good], li[good]) * px
        centre = ndi.uniform_filter1d(found, size=max(3, round(1.0 / mm_col)), mode="nearest")
    mhalf = round(cfg.median_mm / mm_col / 2)
    li_abs = _nan_median_filter(used + li * px, mhalf)
    ma_abs = _nan_median_filter(used + ma * px, mhalf)
    # columns where annotations touch the wall band are not measured
    band_lo = np.clip(np.floor(np.nan_to_num(li_abs, nan=0) - 0.5 * px).astype(int), 0, rows - 1)
    band_hi = np.clip(np.ceil(np.nan_to_num(ma_abs, nan=0) + 0.5 * px).astype(int), 0, rows - 1)
    cum = np.concatenate([np.zeros((1, cols)), np.cumsum(ann, axis=0)])
    touched = (cum[band_hi + 1, seg] - cum[band_lo, seg]) > 0
    ok = np.isfinite(li_abs) & np.isfinite(ma_abs) & ~touched
    if cfg.segment_mm is not None:
        mid = 0.5 * (seg[0] + seg[-1])
        ok &= np.abs(seg - mid) * mm_col <= cfg.segment_mm / 2
    if ok.sum() * mm_col < min(cfg.min_segment_mm, 1.0):
        return _empty((rows, cols), "far wall found but its interfaces could not be located", far, ann)
    columns = seg[ok]
    thick = (ma_abs[ok] - li_abs[ok]) * mm_per_row
    return LongitudinalIMT(
        detected=True, imt_mean_mm=float(np.mean(thick)), imt_max_mm=float(np.max(thick)), columns=columns,
        li_rows=li_abs[ok], ma_rows=ma_abs[ok], thickness_mm=thick, far_wall_rows=far, annotation_mask=ann)


# ---------------------------------------------------------------------------------------------------------
# Contour files
# ---------------------------------------------------------------------------------------------------------


def write_points(path: str | Path, points: np.ndarray) -> Path:
    """Write (n, 2) ``x y`` pixel coordinates, one pair per line (the IMT benchmarks' contour format)."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    path.write_text("".join(f"{x:.3f} {y:.3f}\n" for x, y in pts))
    return path


def read_points(path: str | Path) -> np.ndarray:
    """Read an ``x y`` per line contour file (whitespace or comma separated) as (n, 2) float."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} does not exist")
    pts = []
    for i, line in enumerate(path.read_text().splitlines()):
        parts = line.replace(",", " ").split()
        if not parts:
            continue
        try:
            pts.append((float(parts[0]), float(parts[1])))
        except (ValueError, IndexError):
            raise ValueError(f"{path} line {i + 1}: {line!r} is not 'x y'") from None
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def imt_from_contours(li: np.ndarray, ma: np.ndarray, mm_per_row: float, mm_per_col: float | None = None) -> float:
    """Mean IMT (mm) between two contours: the vertical distance MA - LI over their common x range."""
    mm_col = mm_per_row if mm_per_col is None else mm_per_col
    li = li[np.argsort(li[:, 0])]
    ma = ma[np.argsort(ma[:, 0])]
    x0, x1 = max(li[0, 0], ma[0, 0]), min(li[-1, 0], ma[-1, 0])
    if not x1 > x0:
        raise ValueError("the two contours do not overlap along x")
    xs = np.arange(np.ceil(x0), np.floor(x1) + 1)
    d = np.interp(xs, ma[:, 0], ma[:, 1]) - np.interp(xs, li[:, 0], li[:, 1])
    del mm_col
    return float(np.mean(d) * mm_per_row)
