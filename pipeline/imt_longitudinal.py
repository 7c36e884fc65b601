"""Intima-media thickness on a longitudinal B-mode image of the common carotid artery (the clinical view).

The far wall of the CCA in a longitudinal view is the "double line": the lumen (dark) above, a first bright
line (the lumen-intima echo), a darker band (the media), and a second, brighter line (the adventitia). IMT is
the distance from the lumen-intima (LI) to the media-adventitia (MA) interface, each located at the leading
(upper) edge of its echo, as sonographers and the public IMT benchmarks trace them.

Steps (far-wall detection and both interfaces by dynamic programming, then sub-pixel edges):

1. **Annotations.** Burned-in text, calipers and markers (crisp, saturated or coloured pixels, unlike tissue
   echoes, which are blurred by the point-spread function) are masked, inpainted for the detection steps,
   and columns where they touch the wall are not measured.
2. **Far wall** (coarse). On a lightly smoothed image, the score of a pixel is the wall band's brightness
   against the band above, weighed by the evidence of a lumen above it (a dark band 4-10 mm tall under a
   bright near wall) and of tissue, not an acoustic shadow, below. Dynamic programming across the columns finds
   the smooth path of highest score (at most ``max_slope_deg``); up to ``candidates`` paths are tried, each
   2 mm from the ones before. Of those that show a double line (steps 3-5), the far wall is the deepest of
   the ones nearly as vessel-like (quality x lumen darkness x lumen evidence) as the most vessel-like one: the
   artery's own near wall under a dark layer of tissue, or a jugular vein above, lie higher; a bone surface
   below is refused by its shadow. Where a wall without a clear double line lies up to a lumen's height
   below a path that does show one, with more lumen evidence above it, that path is the near side of the
   lumen (the near wall, a vein, or tissue above them) and is not measured (``fallback_evidence``): the image
   is refused rather than measured on another line.
3. **Profiles.** The image is resampled along the path (flattened, 0.02 mm steps over
   ``-profile_above_mm .. +profile_below_mm``) and averaged over ``average_mm`` of neighbouring columns, which
   cancels speckle and keeps the interfaces sharp.
4. **Both interfaces at once, as whole curves.** Each interface is a leading edge (dark above, bright below):
   its node score is the profile's rise (at a local maximum of the slope), for LI weighed by how dark the
   lumen right above is, for MA by how bright the adventitia right below is. One dynamic programme over
   (LI, thickness) on columns 0.2 mm apart finds the pair of curves with the highest summed score whose
   steps between columns are bounded and paid for (``smooth_penalty``), with ``min_imt_mm <= MA - LI <=
   max_imt_mm``: no single column can make a trace jump. Sub-sample positions by parabolic interpolation; MA
   is then placed on the steepest rise of the echo amplitude (the display's log compression undone), where
   a blurred step's edge does not depend on its contrast (a thin wall's media, raised by the blur, otherwise
   pushed MA down by up to 0.13 mm). Each interface lies a calibrated distance below its edge that scales
   with the image's axial speckle size (which follows the axial resolution).
5. **Segment.** As clinicians measure: the clearest ``segment_mm`` (10 mm) of far wall, wherever it lies
   (an image does not say which end is distal); the result says where (``segment_start_mm`` ..
   ``segment_end_mm``). Its ``quality`` (0..1, the edges' strength times the share of the segment measured)
   below ``min_quality`` refuses the image ("far wall not clear enough") rather than report a doubtful number;
   so does a "lumen" above the wall less anechoic than ``min_lumen_contrast`` (a near wall under tissue).
6. **IMT** per column is ``(MA - LI) * mm_per_row`` (along the image column, as the images are measured);
   the result gives the mean and the maximum over the segment, and both interfaces as point lists (``x y`` in
   pixels, one pair per line: the format of public IMT benchmarks such as CUBS).

The offsets and thresholds were chosen on simulated longitudinal views of subjects 0-99 across wall
thicknesses 0.25-1.3 mm, scanner presets and probe tilts (``carotid evaluate-imt --hard``); subjects >= 1000
are for evaluation.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage as ndi

from pipeline.image_stats import speckle_size_mm

log = logging.getLogger(__name__)

_STEP_MM = 0.02  # profile sampling step, mm
_SHADOW = "the bright line found casts a shadow (bone)"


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
    candidates: int = 5
    """Far-wall paths tried, best first (each at least 2 mm from the ones before)."""
    fallback_evidence: float = 0.6
    """A path is measured only if its lumen evidence is at least this share of that of every stronger path (one
    tried before it) refused as a wall without a clear double line; and never if a wall so refused lies up to
    ``lumen_max_height_mm`` + 2 mm deeper with more lumen evidence, when that wall was the stronger edge or its
    double line at least half as clear as ``min_quality`` asks (the measured line would then be the near wall
    above that lumen, or tissue above it)."""
    depth_preference: float = 0.5
    """Of the paths whose double line is at least this fraction as clear as the clearest one's, the deepest is
    the far wall."""
    segment_mm: float | None = 10.0
    """Length of far wall measured, as clinicians do: the clearest continuous ``segment_mm`` of the wall found
    (None: all of it)."""
    profile_above_mm: float = 2.4
    profile_below_mm: float = 2.8
    average_mm: float = 1.2
    """Width of the lateral averaging along the wall."""
    min_imt_mm: float = 0.15
    max_imt_mm: float = 2.2
    li_search_above_mm: float = 1.8
    """How far above the coarse far-wall line (which may lie on the adventitia) the lumen-intima interface is
    looked for."""
    profile_smooth_mm: float = 0.03
    """Gaussian smoothing of the averaged profiles."""
    smooth_penalty: float = 0.08
    """Cost, in units of a typical wall edge, of each 0.02 mm step of an interface (or of the thickness)
    between columns 0.2 mm apart: the curves' stiffness."""
    li_offset_mm: float = 0.060
    li_offset_per_speckle: float = 0.850
    ma_offset_mm: float = -0.053
    ma_offset_per_speckle: float = 0.522
    """Where each interface lies below the steepest point of its echo's leading edge: ``offset + per_speckle *
    s``, with ``s`` the image's axial speckle half-width (mm), which follows the axial resolution (a blurrier,
    log-compressed echo rises earlier). Least squares on simulated subjects 0-99 across scanner presets
    (``carotid evaluate-imt --hard --seeds 0 100``); residual SD 0.045 mm (LI) and 0.041 mm (MA)."""
    display_range_db: float = 50.0
    """The dynamic range assumed to undo the display's log compression for the adventitia's edge (0: do not)."""
    default_speckle_mm: float = 0.232
    """``s`` where the image has too little homogeneous tissue to measure it (the tuning set's median)."""
    min_edge_quality: float = 0.2
    """A column counts when both of its edges reach this fraction of the image's typical wall edge."""
    min_quality: float = 0.3
    """Below this measurement quality (0..1: edge strength over the segment times its completeness) the image
    is refused ("far wall not clear enough") rather than measured."""
    min_lumen_contrast: float = 0.45
    """A wall is measured only under a lumen at least this anechoic against the wall's echo
    (``LongitudinalIMT.lumen_contrast``): a double line under a band half as bright as the wall is not the far
    wall (on tuning subjects 0-99 the one near wall measured, under a high-gain "lumen" as bright as tissue, had
    0.44; every correct far wall 0.55 or more; on held-out 1000-1499, 0.51 or more)."""
    annotation_threshold: float = 45.0
    """A bright pixel this much above its 1.5-pixel blur is drawn, not tissue."""

    def __post_init__(self) -> None:
        checks = [
            (self.lumen_mm > 0 and self.wall_mm > 0, "lumen_mm and wall_mm must be > 0"),
            (0 < self.max_slope_deg < 80, "max_slope_deg must be within 0..80"),
            (self.smooth_penalty >= 0, "smooth_penalty must be >= 0"),
            (0 <= self.min_edge_quality < 1 and 0 <= self.min_quality < 1, "quality thresholds must be within 0..1"),
            (0 <= self.min_lumen_contrast < 1, "min_lumen_contrast must be within 0..1"),
            (0 < self.min_imt_mm < self.max_imt_mm, "need 0 < min_imt_mm < max_imt_mm"),
            (self.average_mm > 0, "average_mm must be > 0"),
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
    quality, segment_start_mm, segment_end_mm : see the fields.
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
    quality: float = float("nan")
    """0..1: mean edge strength of the measured columns (in units of the image's typical wall edge, capped at
    1) times the share of the wanted segment length measured."""
    segment_start_mm: float = float("nan")
    segment_end_mm: float = float("nan")
    """Where the measured segment lies along the image, mm from its left edge."""
    speckle_axial_mm: float = float("nan")
    """The image's axial speckle half-width, mm, which set the interfaces' offsets."""
    lumen_contrast: float = float("nan")
    """0..1: how dark and smooth the lumen above the measured wall is against the wall's echo (1: black)."""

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


def _dp_pair(s_li: np.ndarray, s_ma: np.ndarray, k_min: int, k_max: int, step_li: int, step_th: int,
             pen_li: float, pen_th: float) -> tuple[np.ndarray, np.ndarray]:
    """Jointly optimal LI and MA sample indices per column: maximise the summed node scores
    ``s_li[c, li] + s_ma[c, li + th]`` (``s_ma`` may extend past ``s_li``'s samples) with
    ``k_min <= th <= k_max``, ``|li step| <= step_li`` and ``|th step| <= step_th`` between neighbouring
    columns, less ``pen_li`` and ``pen_th`` per sample of step.

    A whole-curve (dynamic programming) solution: a single noisy column cannot make either interface jump.
    """
    n, m = s_li.shape
    m_ma = s_ma.shape[1]
    ths = np.arange(k_min, k_max + 1)
    li_idx = np.arange(m)
    ma_idx = li_idx[:, None] + ths[None, :]
    valid = ma_idx < m_ma
    ma_c = np.minimum(ma_idx, m_ma - 1)

    def node(c: int) -> np.ndarray:
        return np.where(valid, s_li[c][:, None] + s_ma[c][ma_c], -np.inf)

    nt = len(ths)
    moves = [(dl, dt) for dl in range(-step_li, step_li + 1) for dt in range(-step_th, step_th + 1)]
    cost = np.array([pen_li * abs(dl) + pen_th * abs(dt) for dl, dt in moves])[:, None, None]
    acc = node(0)
    back = np.zeros((n, m, nt), dtype=np.int8)
    pad = np.full((m + 2 * step_li, nt + 2 * step_th), -np.inf)
    stack = np.empty((len(moves), m, nt))
    for c in range(1, n):
        pad[step_li:step_li + m, step_th:step_th + nt] = acc
        for k, (dl, dt) in enumerate(moves):  # the state came from (li - dl, th - dt)
            stack[k] = pad[step_li - dl: step_li - dl + m, step_th - dt: step_th - dt + nt]
        stack -= cost
        arg = np.argmax(stack, axis=0)
        back[c] = arg
        acc = np.take_along_axis(stack, arg[None], axis=0)[0] + node(c)
    li = np.zeros(n, dtype=np.int64)
    th = np.zeros(n, dtype=np.int64)
    li[-1], th[-1] = np.unravel_index(int(np.argmax(acc)), acc.shape)
    for c in range(n - 1, 0, -1):
        dl, dt = moves[back[c, li[c], th[c]]]
        li[c - 1] = li[c] - dl
        th[c - 1] = th[c] - dt
    return li, li + ths[th]


def _refine(score: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Sub-sample peak positions: a parabola through the score at k-1, k, k+1 of each row."""
    n, m = score.shape
    r = np.arange(n)
    kc = np.clip(k, 1, m - 2)
    y0, y1, y2 = score[r, kc - 1], score[r, kc], score[r, kc + 1]
    den = y0 - 2 * y1 + y2
    off = np.where(np.abs(den) > 1e-9, 0.5 * (y0 - y2) / np.where(np.abs(den) > 1e-9, den, 1.0), 0.0)
    return kc + np.clip(off, -0.5, 0.5)


def _wall_scores(sm: np.ndarray, step: float, cfg: LongitudinalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Node scores of the lumen-intima and media-adventitia interfaces on smoothed profiles (n, m).

    Both interfaces are leading edges (dark above, bright below). LI: a rise with dark lumen right above it
    (0.15-0.6 mm); MA: a rise into the brightest echo of the wall (the adventitia, 0.05-0.35 mm below).
    Scores are in units of the image's typical wall edge, so they do not depend on gain.
    """
    def rise(p: np.ndarray) -> np.ndarray:
        pos = np.clip(np.gradient(p, step, axis=1), 0.0, None)
        scale = float(np.percentile(pos.max(axis=1), 50)) or 1.0
        # An interface is where the rise is steepest: off a local maximum of the slope a position scores
        # less, so that two points of one echo's rise never pass for the two interfaces.
        peak = np.zeros(pos.shape, dtype=bool)
        peak[:, 1:-1] = (pos[:, 1:-1] >= pos[:, :-2]) & (pos[:, 1:-1] >= pos[:, 2:])
        near = peak | np.roll(peak, 1, axis=1) | np.roll(peak, -1, axis=1)
        return pos / scale * np.where(near, 1.0, 0.25)

    g = rise(sm)

    def shifted_mean(lo_mm: float, hi_mm: float) -> np.ndarray:
        a, b = round(lo_mm / step), round(hi_mm / step)
        c = np.concatenate([np.zeros((sm.shape[0], 1)), np.cumsum(sm, axis=1)], axis=1)
        m = sm.shape[1]
        i = np.arange(m)
        lo = np.clip(i + a, 0, m)
        hi = np.clip(i + b, 0, m)
        return (c[:, hi] - c[:, lo]) / np.maximum(hi - lo, 1)[None, :]

    above = shifted_mean(-0.6, -0.15)
    below_adv = shifted_mean(0.05, 0.35)
    top = float(np.percentile(sm, 98)) or 1.0
    floor = float(np.percentile(sm, 5))
    dark_above = np.clip(1.0 - (above - floor) / max(top - floor, 1.0) * 2.0, 0.0, 1.0)
    bright_below = np.clip((below_adv - floor) / max(top - floor, 1.0), 0.0, 1.0)
    return g * (0.3 + 0.7 * dark_above), g * (0.3 + 0.7 * bright_below), g


def _empty(shape: tuple[int, int], reason: str, far: np.ndarray | None = None,
           ann: np.ndarray | None = None, *, quality: float = float("nan")) -> LongitudinalIMT:
    e = np.zeros(0)
    return LongitudinalIMT(
        detected=False, imt_mean_mm=float("nan"), imt_max_mm=float("nan"), columns=np.zeros(0, dtype=np.int64),
        li_rows=e, ma_rows=e, thickness_mm=e,
        far_wall_rows=np.full(shape[1], np.nan) if far is None else far,
        annotation_mask=np.zeros(shape, dtype=bool) if ann is None else ann, reason=reason, quality=quality)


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
    evidence = _lumen_evidence(smooth, px, ref, cfg)
    score = (wall - lum) * backed * evidence
    top = round((cfg.lumen_mm + 0.5) * px)
    score[:top] = -100.0
    score[rows - round(1.0 * px):] = -100.0
    max_step = max(1, int(np.ceil(np.tan(np.radians(cfg.max_slope_deg)) * mm_col / mm_per_row)))
    _snr, speckle_mm, _lat = speckle_size_mm(clean, mm_per_row, mm_col)
    if not (np.isfinite(speckle_mm) and 0.03 < speckle_mm < 1.0):
        speckle_mm = cfg.default_speckle_mm
    # Each path measured: (result, its lumen evidence, its mean row); and those refused as walls without a
    # clear double line (the bright line of a bone's shadow is not a wall): (evidence, mean row, reason, the
    # number of paths measured before it, the quality of its double line: NaN where it showed none).
    found: list[tuple[LongitudinalIMT, float, float]] = []
    refused: list[tuple[float, float, str, int, float]] = []
    unclear: tuple[float, str] = (0.0, "")  # the most vessel-like path refused as not clear enough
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
        res = _measure_along(clean, ann, path, run, far, mm_per_row, mm_col, cfg, speckle_mm)
        ev = float(np.mean(evidence[path[run[0]:run[1]], np.arange(run[0], run[1])]))
        depth = float(np.mean(path[run[0]:run[1]]))
        if res.detected:
            found.append((res, ev, depth))
        else:
            reason = res.reason or reason
            if res.reason and not res.reason.startswith(_SHADOW):
                refused.append((ev, depth, res.reason, len(found), float(res.quality)))
            if np.isfinite(res.quality) and ev > unclear[0]:  # a double line, but not clear enough
                unclear = (ev, res.reason)
        for c in range(cols):  # keep the next path away (2 mm) from this one
            score[max(path[c] - round(2.0 * px), 0): path[c] + round(2.0 * px) + 1, c] = -100.0
    # A measured path is not taken where it lies up to a lumen's height (plus 2 mm) above a wall refused for
    # want of a clear double line that has more lumen evidence: the line measured is then the near wall over
    # that lumen, a vein's wall above it, or tissue above them ("never measure the near wall"). That wall counts
    # if it was a stronger edge (tried before), or if its double line was at least half as clear as a measured
    # one must be (a weaker single line, or a faint pair, deep below an artery is mostly fascia under dark
    # muscle). Nor is a path taken that looks much less like a vessel's far wall than a stronger one so
    # refused. The image is then refused (the artery's wall is there, but not clear enough), never measured on
    # another line.
    reach = (cfg.lumen_max_height_mm + 2.0) / mm_per_row

    def blocked_by(k: int) -> tuple[float, float, str, int, float] | None:
        _res, ev_k, depth_k = found[k]
        for u in refused:
            before = u[3] <= k
            if (before or u[4] >= 0.5 * cfg.min_quality) and 0.0 < u[1] - depth_k <= reach and u[0] > ev_k:
                return u
            if before and ev_k < cfg.fallback_evidence * u[0]:
                return u
        return None

    blocks = [blocked_by(k) for k in range(len(found))]
    if found and all(b is not None for b in blocks):
        return _empty((rows, cols), max(blocks, key=lambda b: b[0])[2], far_first, ann)  # type: ignore[index]
    found = [f for f, b in zip(found, blocks, strict=True) if b is None]
    if not found and unclear[1]:
        return _empty((rows, cols), unclear[1], far_first, ann)
    if found:
        # The CCA's far wall is the deepest vessel wall with a clear double line under an anechoic lumen: a
        # near wall (the CCA's own under a dark layer of tissue, or the jugular vein's) lies above it. Of the
        # paths nearly as vessel-like as the most vessel-like one, the deepest is taken.
        def vessel(item: tuple[LongitudinalIMT, float, float]) -> float:
            return item[0].quality * item[0].lumen_contrast * item[1]

        most = max(vessel(f) for f in found)
        return max((f for f in found if vessel(f) >= cfg.depth_preference * most),
                   key=lambda f: float(np.mean(f[0].li_rows)))[0]
    return _empty((rows, cols), reason, far_first, ann)


def _best_window(q: np.ndarray, valid: np.ndarray, width: int) -> tuple[int, int]:
    """[start, stop) of the ``width``-column window with the highest summed quality of valid columns."""
    n = len(q)
    if width >= n:
        return 0, n
    c = np.concatenate([[0.0], np.cumsum(np.where(valid, q, 0.0))])
    sums = c[width:] - c[:-width]
    k = int(np.argmax(sums))
    return k, k + width


def _measure_along(clean: np.ndarray, ann: np.ndarray, path: np.ndarray, run: tuple[int, int], far: np.ndarray,
                   mm_per_row: float, mm_col: float, cfg: LongitudinalConfig,
                   speckle_mm: float) -> LongitudinalIMT:
    """Steps 3-6 of the module docstring along one coarse far-wall path (columns ``run``)."""
    rows, cols = clean.shape
    px = 1.0 / mm_per_row
    c0, c1 = run
    seg = np.arange(c0, c1)
    centre = ndi.uniform_filter1d(path[seg].astype(np.float64), size=max(3, round(1.0 / mm_col)), mode="nearest")
    step = _STEP_MM
    t_mm = np.arange(-cfg.profile_above_mm, cfg.profile_below_mm + 1e-9, step)
    prof = _profiles(clean, seg, centre, t_mm * px)
    half = max(1, round(cfg.average_mm / mm_col / 2))
    sm = ndi.gaussian_filter1d(_average_along(prof, half), sigma=max(cfg.profile_smooth_mm / step, 1.0), axis=1)
    s_li, s_ma, _g = _wall_scores(sm, step, cfg)
    li_lo = int(np.searchsorted(t_mm, -cfg.li_search_above_mm))
    li_hi = int(np.searchsorted(t_mm, 0.6))
    # 4. both interfaces at once, as whole curves, on columns about 0.2 mm apart
    dec = max(1, round(0.2 / mm_col))
    idx = np.arange(0, len(seg), dec)
    if idx[-1] != len(seg) - 1:
        idx = np.append(idx, len(seg) - 1)
    k_min = max(1, round(cfg.min_imt_mm / step))
    k_max = max(k_min + 1, round(cfg.max_imt_mm / step))
    step_li = max(1, round(0.04 * dec * mm_col / 0.2 / step))
    li_k, ma_k = _dp_pair(s_li[idx, li_lo:li_hi], s_ma[idx, li_lo:], k_min, k_max, step_li, 1,
                          cfg.smooth_penalty, cfg.smooth_penalty)
    li_k, ma_k = li_k + li_lo, ma_k + li_lo
    allc = np.arange(len(seg))
    li_i = np.rint(np.interp(allc, idx, li_k)).astype(np.int64)
    ma_i = np.rint(np.interp(allc, idx, ma_k)).astype(np.int64)
    rr = np.arange(len(seg))
    q = np.clip(np.minimum(s_li[rr, np.clip(li_i, 0, len(t_mm) - 1)], s_ma[rr, np.clip(ma_i, 0, len(t_mm) - 1)]),
                0.0, 1.0)
    li_t = np.interp(_refine(s_li, li_i), np.arange(len(t_mm)), t_mm) + cfg.li_offset_mm \
        + cfg.li_offset_per_speckle * speckle_mm
    ma_pos = _refine(s_ma, ma_i)
    if cfg.display_range_db > 0:
        # The adventitia's edge, found on the grey levels, is placed on the echo amplitude (the display's log
        # compression undone): there the steepest point of a blurred step is the step itself, whatever the
        # contrast, which a thin wall's blur-raised media lowers (on grey levels it moved up to 0.13 mm).
        amp = np.power(10.0, sm * (cfg.display_range_db / 255.0 / 20.0))
        d_amp = np.gradient(amp, step, axis=1)
        j = np.arange(len(t_mm))[None, :]
        win = (j >= np.rint(ma_pos)[:, None] - round(0.1 / step)) & (j <= np.rint(ma_pos)[:, None] + round(0.3 / step))
        ma_pos = _refine(d_amp, np.argmax(np.where(win, d_amp, -np.inf), axis=1))
    ma_t = np.interp(ma_pos, np.arange(len(t_mm)), t_mm) + cfg.ma_offset_mm + cfg.ma_offset_per_speckle * speckle_mm
    li_abs = centre + li_t * px
    ma_abs = centre + ma_t * px
    if np.median(ma_k - li_k) * step < cfg.min_imt_mm + 0.05:
        # a single bright line (a fascia), not the far wall's double line: the caller tries the next path
        return _empty((rows, cols), "no double line (lumen-intima and media-adventitia) along the far wall",
                      far, ann)
    # columns where annotations touch the wall band are not measured
    band_lo = np.clip(np.floor(li_abs - 0.5 * px).astype(int), 0, rows - 1)
    band_hi = np.clip(np.ceil(ma_abs + 0.5 * px).astype(int), 0, rows - 1)
    cum = np.concatenate([np.zeros((1, cols)), np.cumsum(ann, axis=0)])
    touched = (cum[band_hi + 1, seg] - cum[band_lo, seg]) > 0
    thick = (ma_abs - li_abs) * mm_per_row
    valid = ~touched & (q >= cfg.min_edge_quality) & (thick > 0)
    # 5. the segment: the clearest stretch of ``segment_mm`` of far wall (all of it when None)
    width = len(seg) if cfg.segment_mm is None else max(1, round(cfg.segment_mm / mm_col))
    w0, w1 = _best_window(q, valid, width)
    ok = np.zeros(len(seg), dtype=bool)
    ok[w0:w1] = valid[w0:w1]
    measured_mm = ok.sum() * mm_col
    if measured_mm < min(cfg.min_segment_mm, 1.0):
        return _empty((rows, cols), "far wall found but its interfaces could not be located", far, ann)
    want_mm = (len(seg) if cfg.segment_mm is None else width) * mm_col
    quality = float(np.mean(q[ok]) * min(1.0, measured_mm / max(min(want_mm, 10.0), 1e-9)))
    columns = seg[ok]
    # How anechoic the lumen above is against the wall's echo: a vessel's lumen is dark and smooth, a dark
    # layer of tissue above a fascia is speckled.
    above = _profiles(clean, columns, li_abs[ok], -np.linspace(0.4, 2.5, 12) * px)
    wall_grey = float(np.mean(_profiles(clean, columns, ma_abs[ok], np.linspace(0.0, 0.3, 4) * px)))
    lumen_contrast = float(np.clip(1.0 - (above.mean() + above.std()) / max(wall_grey, 1.0), 0.0, 1.0))
    under = _profiles(clean, columns, ma_abs[ok], np.linspace(1.5, 4.0, 10) * px)
    if under.mean() < 0.4 * above.mean():
        # darker below than the "lumen" above: an acoustic shadow under a bone or calcified surface
        return _empty((rows, cols), f"{_SHADOW}, not the far wall", far, ann)
    if lumen_contrast < cfg.min_lumen_contrast:
        return _empty((rows, cols), f"no dark lumen above the wall (lumen contrast {lumen_contrast:.2f} < "
                      f"{cfg.min_lumen_contrast:.2f})", far, ann, quality=quality)
    res = LongitudinalIMT(
        detected=True, imt_mean_mm=float(np.mean(thick[ok])), imt_max_mm=float(np.max(thick[ok])), columns=columns,
        li_rows=li_abs[ok], ma_rows=ma_abs[ok], thickness_mm=thick[ok], far_wall_rows=far, annotation_mask=ann,
        quality=quality, segment_start_mm=float(seg[w0] * mm_col), segment_end_mm=float((seg[w1 - 1] + 1) * mm_col),
        lumen_contrast=lumen_contrast, speckle_axial_mm=speckle_mm)
    if quality < cfg.min_quality:
        return _empty((rows, cols), f"far wall not clear enough (quality {quality:.2f} < {cfg.min_quality:.2f})",
                      far, ann, quality=quality)
    return res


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
