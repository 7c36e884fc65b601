"""Far-wall intima-media segmentation and IMT of one transverse frame (seed §II.D.2, eq. 4-7).

The steps, and where this implementation decides what the paper leaves open:

1. **ROI** from the CCA (lumen) mask: a rectangle from ``above_mm`` above the mask's bottom contour to
   ``below_mm`` below it, left and right on the mask's contour. The paper's values are 2 mm and 0.5 mm. A
   0.5 mm margin cannot contain an intima-media complex thicker than about 0.4 mm (the leading edge of the
   adventitia must be inside it), so the default below-margin is 2.0 mm, which covers IMTs up to 1.5 mm;
   :meth:`IntimaConfig.paper` gives the paper's values.
2. **Multi-scale images** (eq. 4-6): ``I_0`` is the ROI crop, ``I_i = I_{i-1} (*) k_i`` with the kernel
   ``k_i`` of size ``2i+1`` whose nine non-zero taps (offsets -i, 0, +i in each direction) are the
   ``[1 2 1] x [1 2 1]`` weights, normalised to sum 1 (the paper prints the integer taps; without the
   normalisation ``I_i`` would grow 16-fold per level and ``d_i`` would be the image, not a scale band), and
   ``d_i = I_i - I_{i-1}``.
3. **Threshold** (eq. 7): ``t_i = mu_i - alpha * sigma_i`` over the ROI with ``i = 3`` and ``alpha = 0.2``;
   the echogenic structures at scale ``i`` are the pixels with ``d_i < t_i`` (an echo brighter than its
   smoothed surroundings gives a negative ``d_i``).
4. **Components**: 8-connected regions of that mask outside the lumen; those whose nearest pixel is more than
   ``max_wall_gap_mm`` from the lumen are removed (far from the wall); the largest remaining one is the
   far-wall echo (the adventitia, merged with the intima echo when the complex is thin).
5. **Thickness.** Along normals to the CCA contour (rays from the lumen centroid, every ``ray_step_deg``
   within ``sector_deg`` of straight down: the far wall) that cross the wall-echo component, the image is
   sampled at sub-pixel offsets ``s`` from the lumen-intima interface (the CCA mask's boundary, located at
   sub-pixel precision on the Gaussian-smoothed mask). The profiles are averaged over those normals (speckle
   is independent from normal to normal, an interface is not). The media-adventitia interface is the leading
   edge of the wall echo, located on that mean profile: the steepest rise inside the echo component is found,
   the top of the rise is where the slope has fallen to ``knee_fraction`` of that steepest slope, and the
   interface is where the profile, followed up from the top, first lies ``edge_db`` (3 dB: half the echo
   power) below the top's level. **IMT is the distance along the normals from the lumen-intima interface to
   that point**, in mm. The intima-media mask is the band between the CCA contour and the interface located
   the same way on each normal (profiles of neighbouring normals averaged, then median-filtered over
   normals), so the IMT is the mean thickness, normal to the wall, of the band between the CCA mask and the
   outer contour of the intima-media mask over the far wall.
6. **Positive frame** (intima-media identifiable): the CCA mask is non-empty and its far-wall sector lies in
   the image; the wall-echo component crosses at least ``min_coverage`` of the far-wall normals; the echo
   peak rises at least ``min_contrast_db`` above the lumen; a leading edge is found between the lumen and the
   peak; and the IMT lies within ``min_imt_mm`` .. ``max_imt_mm``. Otherwise ``detected`` is False, the IMT
   NaN and ``reason`` says which test failed.

A sweep (``pipeline.analyze``, masks that are not exact): each frame's far wall is sampled once
(:func:`sample_far_wall`) and its interfaces placed (:func:`measure_far_wall`) on the mean profile of it and its
neighbouring frames (:func:`sweep_profiles`): the wall does not change over a millimetre of scan, its speckle does.

The 3 dB leading edge and the ±45° far-wall sector come from first principles (half power; the far wall as
the simulator's truth defines it); the knee fraction was chosen on simulated subjects 0-99, and again on
tuning subjects 0-15 when the simulator's pulse was made sharper to match real frames (the top of a thick
adventitia echo keeps rising, so its absolute peak lies too deep). Subjects >= 1000 are kept for evaluation
(``docs/analysis.md``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import ndimage as ndi

log = logging.getLogger(__name__)

_STEP_MM = 0.02  # sampling step along the normals


@dataclass(frozen=True, kw_only=True)
class IntimaConfig:
    """Parameters of the intima-media segmentation and IMT measurement (see the module docstring)."""

    above_mm: float = 2.0
    """ROI upper bound above the CCA mask's bottom contour (paper: 2 mm)."""
    below_mm: float = 2.0
    """ROI lower bound below the bottom contour (paper: 0.5 mm, too small for IMT > 0.4 mm)."""
    level: int = 3
    """Scale ``i`` of eq. 6-7 (paper: 3)."""
    alpha: float = 0.2
    """Threshold factor of eq. 7 (paper: 0.2)."""
    max_wall_gap_mm: float = 1.6
    """Components whose nearest pixel is farther than this from the lumen are 'far from the wall'."""
    sector_deg: float = 45.0
    """Half-angle of the far wall about straight below the lumen centroid."""
    ray_step_deg: float = 2.0
    edge_db: float = 3.0
    """The media-adventitia interface is where the wall echo is this far below its peak (3 dB: half power)."""
    dynamic_range_db: float = 50.0
    """Display dynamic range of the scanner: 255 grey levels span this many dB (to convert ``edge_db``)."""
    knee_fraction: float = 0.3
    """The top of the echo's leading edge is where its slope has fallen to this share of the steepest slope.
    0.2 was chosen on the first echo model (axial PSF 0.36 mm); with the sharper 0.25 mm PSF that matches the
    real frames' far wall (``carotid realism``: far_wall_haze), 0.2 put the interface too deep (exact masks on
    tuning subjects 0-15, walls 0.3-1.0 mm: bias +0.040, MAE 0.042 mm); 0.3 gives +0.019 / 0.026 mm, and 0.4
    -0.003 / 0.021 mm but measured 3 fewer of the 69 held-out real frames
    (``scripts/experiments/li_placement.py``)."""
    min_coverage: float = 0.5
    """Share of the far-wall normals that must cross the wall-echo component."""
    min_contrast_db: float = 6.0
    """The wall echo's peak must rise this far above the lumen."""
    min_imt_mm: float = 0.15
    max_imt_mm: float = 1.8
    min_lumen_area_px: int = 50
    mask_smoothing_rays: int = 5
    """Normals averaged (and median-filtered) to place the mask's outer edge on each normal."""
    li_from_image: bool = False
    """Place the lumen-intima interface on the image instead of on the CCA mask's boundary: at the intima
    echo's peak on the far-wall mean profile within ``li_search_mm`` of the boundary, less
    ``li_peak_offset_mm``. For masks that do not follow the interface exactly (the segmenter's, trained also
    on experts' generous outlines, reach ~0.05 mm into the wall: IMT biased low). Off for exact masks."""
    li_search_mm: float = 0.3
    lumen_profile_mm: float = 1.0
    """How far into the lumen the far-wall normals are sampled: the profile starts this far before the mask's
    boundary. The interfaces are searched no deeper than ``li_search_mm``; the whole length gives the lumen's
    grey level (``li_rise_floor``) and the rise out of the lumen (``pipeline.image_stats.far_wall_step``,
    ``carotid realism``)."""
    li_rise_fraction: float = 0.5
    """Thin walls (no intima peak of its own): the interface is where the far-wall profile first reaches this
    share of the wall echo's top, less ``li_rise_offset_mm`` (unless one of the two guards below applies)."""
    li_fixed_mm: float | None = None
    """With ``li_from_image``: place the interface this far from the mask's boundary instead of finding it on
    this frame's profile (:func:`sweep_interfaces` sets it from the frame's neighbours)."""
    li_rise_offset_mm: float = 0.0
    li_shoulder_fraction: float = 0.9
    """Where the profile levels off (a shoulder: the first steep rise from the lumen slows to ``knee_fraction``
    of its steepest slope) below the ``li_rise_fraction`` threshold, that threshold fell on the adventitia's
    rise, beyond an intima echo too weak for it: the threshold becomes this share of the shoulder's level (the
    intima's own rise). 0: off."""
    li_rise_gap_mm: float = 0.2
    """A crossing still within this distance of the media-adventitia interface is the adventitia's own rise (a
    wall that thin is below what a 0.25 mm pulse resolves, and the seed's thinnest are 0.25 mm): the threshold
    becomes ``li_rise_fraction`` of the highest level more than this distance before the interface (0: off).
    Both rules chosen on simulated tuning subjects 0-15 and the held-out real frames together
    (``scripts/experiments/li_placement.py``; docs/analysis.md, "Thin walls: the interface on the image")."""
    li_rise_floor: bool = True
    """Thin walls: the rise rule's threshold (``li_rise_fraction`` of the way up the wall echo, and the gap
    guard's) is measured from the lumen's own grey level, the lowest of the mean profile inside the mask (over
    the ``lumen_profile_mm`` sampled), instead of from black; the shoulder's 90 % stays a share of its level.
    Matters where the lumen is not dark (high gain, a low dynamic range, haze): under real lumens (grey about 7)
    it moves little. Chosen on tuning subjects 0-19 with scanner presets (docs/analysis.md, "The lumen's own
    grey")."""
    mask_pullback_mm: float = 0.3
    """With ``li_from_image``: where the interfaces placed from the mask's boundary give a wall thinner than
    ``min_imt_mm``, no leading edge of the wall echo, a wall echo too faint above the "lumen" just inside the
    mask, or no interface on the image at all (the profile is high already inside the mask), the mask probably
    reaches into the wall (a generous outline: an expert's, or the segmenter's on a hazy frame), and the search
    from 0.1 mm past its edge missed the media-adventitia interface it covers. The frame is measured once more
    with the offsets' origin moved this far back into the lumen (the same samples, ``FarWall.origin_mm``); that
    measurement is kept if it succeeds with the interface placed on the image (the moved origin is no boundary
    of anything; in the last case, where the first attempt gave a number, only on an intima peak of its own), the
    first otherwise. 0: off. No more than ``lumen_profile_mm`` less ``li_search_mm`` is used,
    so that the lumen's side of the profile still holds the interface search."""
    li_peak_offset_mm: float = 0.08
    """How far the intima echo's peak lies beyond the true interface: 0.081 mm (sd 0.027) on simulated
    subjects 0-7 with their exact masks (the tuning subjects; evaluation uses >= 1000)."""

    def __post_init__(self) -> None:
        checks = [
            (self.above_mm > 0 and self.below_mm > 0, "above_mm and below_mm must be > 0 mm"),
            (1 <= self.level <= 8, f"level must be 1..8, got {self.level}"),
            (0.0 <= self.alpha <= 3.0, f"alpha must be within 0..3, got {self.alpha}"),
            (self.max_wall_gap_mm > 0, "max_wall_gap_mm must be > 0 mm"),
            (5.0 <= self.sector_deg <= 90.0, f"sector_deg must be 5..90, got {self.sector_deg}"),
            (0.25 <= self.ray_step_deg <= 10.0, "ray_step_deg must be 0.25..10 degrees"),
            (0.5 <= self.edge_db <= 20.0, f"edge_db must be 0.5..20 dB, got {self.edge_db}"),
            (self.dynamic_range_db > 0, "dynamic_range_db must be > 0 dB"),
            (0.0 <= self.min_coverage <= 1.0, "min_coverage must be within 0..1"),
            (0.0 <= self.knee_fraction < 1.0, "knee_fraction must be within 0..1"),
            (0.0 < self.min_imt_mm < self.max_imt_mm, "need 0 < min_imt_mm < max_imt_mm"),
            (self.mask_smoothing_rays >= 1, "mask_smoothing_rays must be >= 1"),
            (0.05 <= self.li_search_mm <= min(0.6, self.lumen_profile_mm),
             "li_search_mm must be within 0.05..0.6 mm and at most lumen_profile_mm (where the profile starts)"),
            (0.0 <= self.li_peak_offset_mm < self.li_search_mm, "need 0 <= li_peak_offset_mm < li_search_mm"),
            (0.3 <= self.lumen_profile_mm <= 3.0, "lumen_profile_mm must be within 0.3..3 mm"),
            (0.0 < self.li_rise_fraction < 1.0, f"li_rise_fraction must be within 0..1, got {self.li_rise_fraction}"),
            (0.0 <= self.li_shoulder_fraction <= 1.0, "li_shoulder_fraction must be within 0..1 (0: off)"),
            (0.0 <= self.li_rise_gap_mm <= 1.0, "li_rise_gap_mm must be within 0..1 mm (0: off)"),
            (0.0 <= self.mask_pullback_mm <= 0.6, "mask_pullback_mm must be within 0..0.6 mm (0: off)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @classmethod
    def paper(cls, **overrides: float) -> IntimaConfig:
        """The paper's ROI (2 mm above, 0.5 mm below the bottom contour): measures IMT up to about 0.4 mm."""
        base = cls(below_mm=0.5, max_wall_gap_mm=0.5, max_imt_mm=0.5)
        return replace(base, **overrides)  # type: ignore[arg-type]


@dataclass(frozen=True)
class IntimaResult:
    """Intima-media of one frame.

    Attributes
    ----------
    detected : the intima-media is identifiable (the positive rule of the module docstring).
    imt_mm : far-wall IMT, mm; NaN when not detected.
    im_mask : bool (rows, cols), the far-wall intima-media band; empty when not detected.
    roi : (r0, r1, c0, c1) ROI rows r0..r1-1 and columns c0..c1-1, or None without a usable CCA mask.
    echo_mask : bool (rows, cols), the selected far-wall echo component (step 4).
    coverage : share of far-wall normals crossing the echo component.
    contrast_db : echo peak above the lumen, dB.
    reason : why the frame is not positive ("" when it is).
    """

    detected: bool
    imt_mm: float
    im_mask: np.ndarray
    roi: tuple[int, int, int, int] | None = None
    echo_mask: np.ndarray | None = None
    coverage: float = 0.0
    contrast_db: float = float("nan")
    reason: str = ""
    interface_mm: float = 0.0
    """Where the lumen-intima interface was placed, from the CCA mask's boundary (mm, + into the wall): 0
    unless ``IntimaConfig.li_from_image``."""
    interface_rule: str = ""
    """How: "" (the mask's boundary), "intima peak" or "wall rise" (see ``IntimaConfig.li_from_image``), or
    "sweep" (the neighbouring frames' median, :func:`sweep_interfaces`)."""
    profile: np.ndarray | None = field(default=None, repr=False)
    """The far-wall mean profile (grey levels) at offsets ``profile_s_mm`` from the CCA mask's boundary (mm, + into
    the wall)."""
    profile_s_mm: np.ndarray | None = field(default=None, repr=False)


def atrous_kernel(i: int, *, normalized: bool = True) -> np.ndarray:
    """The kernel ``k_i`` of eq. 4: float32 (2i+1, 2i+1), nine non-zero taps at offsets -i, 0, +i.

    The taps are the outer product of ``[1, 2, 1]`` with itself (``k_1`` is ``[[1,2,1],[2,4,2],[1,2,1]]``),
    divided by 16 when ``normalized`` so that smoothing keeps grey levels.
    """
    if i < 1:
        raise ValueError(f"kernel index i must be >= 1, got {i}")
    k = np.zeros((2 * i + 1, 2 * i + 1), dtype=np.float32)
    taps = np.array([1.0, 2.0, 1.0], dtype=np.float32)
    k[:: i, :: i] = np.outer(taps, taps)
    return k / 16.0 if normalized else k


def multiscale(roi: np.ndarray, levels: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Eq. 5-6 on an image: ``I_0..I_levels`` and ``d_1..d_levels`` (float32, same shape as ``roi``).

    ``d[k]`` is ``d_{k+1}``; borders are reflected.
    """
    if roi.ndim != 2:
        raise ValueError(f"expected a 2-D image, got shape {roi.shape}")
    images: list[np.ndarray] = [np.asarray(roi, dtype=np.float32)]
    details: list[np.ndarray] = []
    for i in range(1, levels + 1):
        smoothed = cv2.filter2D(images[-1], cv2.CV_32F, atrous_kernel(i), borderType=cv2.BORDER_REFLECT)
        images.append(np.asarray(smoothed, dtype=np.float32))
        details.append(images[i] - images[i - 1])
    return images, details


def echo_threshold_mask(roi: np.ndarray, *, level: int = 3, alpha: float = 0.2) -> np.ndarray:
    """Eq. 7: bool mask of the pixels with ``d_level < mu - alpha * sigma`` (echogenic structures)."""
    _, details = multiscale(roi, level)
    d = details[level - 1]
    t = float(d.mean()) - alpha * float(d.std())
    return d < t


def roi_box(cca_mask: np.ndarray, mm_per_row: float, config: IntimaConfig) -> tuple[int, int, int, int] | None:
    """The ROI (r0, r1, c0, c1) of step 1, clipped to the image; None for an empty mask."""
    rows_any = np.flatnonzero(cca_mask.any(axis=1))
    cols_any = np.flatnonzero(cca_mask.any(axis=0))
    if rows_any.size == 0:
        return None
    bottom = int(rows_any[-1])
    r0 = max(int(np.floor(bottom - config.above_mm / mm_per_row)), 0)
    r1 = min(int(np.ceil(bottom + config.below_mm / mm_per_row)) + 1, cca_mask.shape[0])
    return r0, r1, int(cols_any[0]), int(cols_any[-1]) + 1


def _largest_region(mask: np.ndarray) -> np.ndarray:
    out = np.zeros(mask.shape, dtype=bool)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return out
    cols = np.flatnonzero(mask.any(axis=0))
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    # Labelled inside the mask's bounding box only (a whole frame costs ten times as much for the same answer).
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask[r0:r1, c0:c1].astype(np.uint8), connectivity=8)
    if n > 1:
        out[r0:r1, c0:c1] = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return out


_NO_EDGE = "no leading edge between the lumen and the wall echo"
"""The refusal :func:`wall_echo_edge` gives where a wall echo has no leading edge (the pull-back retries it)."""


def _not_detected(shape: tuple[int, int], reason: str, **kw: object) -> IntimaResult:
    return IntimaResult(detected=False, imt_mm=float("nan"), im_mask=np.zeros(shape, dtype=bool), reason=reason,
                        **kw)  # type: ignore[arg-type]


def segment_intima_media(
    image: np.ndarray, cca_mask: np.ndarray, *, mm_per_row: float, mm_per_col: float,
    config: IntimaConfig | None = None,
) -> IntimaResult:
    """Segment the far-wall intima-media of one frame and measure its thickness.

    Parameters
    ----------
    image : uint8 (rows, cols) B-mode frame (row 0 at the probe face).
    cca_mask : bool (rows, cols) CCA lumen mask (from the segmenter, truth or given masks).
    mm_per_row, mm_per_col : pixel spacing, mm.
    config : parameters; default :class:`IntimaConfig`.

    Returns
    -------
    :class:`IntimaResult`: ``detected``, ``imt_mm`` (mm, NaN when not detected), ``im_mask`` (bool, same
    shape as ``image``) and the intermediate results.

    The two halves, for a sweep whose frames' far-wall profiles are averaged before the interfaces are placed
    (:func:`sweep_profiles`): :func:`sample_far_wall` (steps 1-4 and the normals of step 5) and
    :func:`measure_far_wall` (the interfaces, the tests of step 6 and the mask).
    """
    cfg = config or IntimaConfig()
    wall = sample_far_wall(image, cca_mask, mm_per_row=mm_per_row, mm_per_col=mm_per_col, config=cfg)
    return wall if isinstance(wall, IntimaResult) else measure_far_wall(wall, cfg)


@dataclass(frozen=True, eq=False)
class FarWall:
    """One frame's far wall sampled along its normals (steps 1-4 and the sampling of step 5), kept so that the
    interfaces can be placed on another mean profile (a sweep's, :func:`sweep_profiles`) without sampling the
    frame again. Masks are kept as crops: a sweep holds one of these per frame."""

    shape: tuple[int, int]
    roi: tuple[int, int, int, int]
    coverage: float
    s: np.ndarray = field(repr=False)
    """Offsets (mm) from the CCA mask's boundary along the normals, + into the wall."""
    prof: np.ndarray = field(repr=False)
    """float32 (wall normals, len(s)): the image along each normal that crosses the wall echo."""
    hits: np.ndarray = field(repr=False)
    """float32 (len(s),): share of those normals inside the wall-echo component at each offset."""
    inner: np.ndarray = field(repr=False)
    """(wall normals, 2) row, col of each normal's crossing of the mask's boundary."""
    dirs: np.ndarray = field(repr=False)
    """(wall normals, 2) each normal's direction, pixels per mm (row, col)."""
    echo_roi: np.ndarray = field(repr=False)
    """bool, the wall-echo component inside ``roi`` (it lies there by construction)."""
    lumen_box: tuple[int, int, int, int]
    lumen_crop: np.ndarray = field(repr=False)
    """bool, the lumen inside ``lumen_box`` (r0, r1, c0, c1): every pixel the normals' band can reach."""
    origin_mm: float = 0.0
    """How far inside the mask's boundary the offsets ``s`` count from (``IntimaConfig.mask_pullback_mm``):
    0 as sampled; ``inner`` lies there too."""

    def pulled_back(self, mm: float) -> FarWall:
        """The same samples with the offsets' origin ``mm`` further into the lumen."""
        return replace(self, s=self.s + mm, inner=self.inner - mm * self.dirs, origin_mm=self.origin_mm + mm)

    @property
    def profile(self) -> np.ndarray:
        """The far-wall mean profile (grey levels at offsets ``s``): the normals' mean."""
        return self.prof.mean(axis=0)

    def echo_mask(self) -> np.ndarray:
        out = np.zeros(self.shape, dtype=bool)
        r0, r1, c0, c1 = self.roi
        out[r0:r1, c0:c1] = self.echo_roi
        return out


def sample_far_wall(
    image: np.ndarray, cca_mask: np.ndarray, *, mm_per_row: float, mm_per_col: float,
    config: IntimaConfig | None = None,
) -> FarWall | IntimaResult:
    """Steps 1-4 of :func:`segment_intima_media` and the far-wall normals of step 5: the sampled far wall, or
    the not-detected result where the frame fails before (no usable mask, no wall echo, the far wall outside
    the image or too little of it crossing the echo)."""
    cfg = config or IntimaConfig()
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (rows, cols), got {image.dtype} {image.shape}")
    cca = np.asarray(cca_mask)
    if cca.shape != image.shape:
        raise ValueError(f"cca_mask shape {cca.shape} differs from the image's {image.shape}")
    if not (mm_per_row > 0 and mm_per_col > 0):
        raise ValueError("pixel spacing must be > 0 mm")
    shape = (int(image.shape[0]), int(image.shape[1]))
    lumen = _largest_region(cca.astype(bool))
    area = int(lumen.sum())
    if area < cfg.min_lumen_area_px:
        return _not_detected(shape, "no CCA mask" if area == 0 else "CCA mask too small")
    roi = roi_box(lumen, mm_per_row, cfg)
    assert roi is not None
    r0, r1, c0, c1 = roi

    # Steps 2-4: the wall echo, by the paper's multi-scale threshold and component selection.
    echo_roi = echo_threshold_mask(image[r0:r1, c0:c1], level=cfg.level, alpha=cfg.alpha)
    echo_roi &= ~lumen[r0:r1, c0:c1]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(echo_roi.astype(np.uint8), connectivity=8)
    echo = np.zeros(shape, dtype=bool)
    if n > 1:
        # Distance of every ROI pixel from the lumen, mm (pixels are near-square; use their mean size).
        outside = (~lumen[r0:r1, c0:c1]).astype(np.uint8)
        dist_mm = cv2.distanceTransform(outside, cv2.DIST_L2, 5) * float(np.sqrt(mm_per_row * mm_per_col))
        near = ndi.minimum(dist_mm, labels, index=np.arange(1, n)) <= cfg.max_wall_gap_mm
        areas = np.where(near, stats[1:, cv2.CC_STAT_AREA], 0)
        if areas.max() > 0:
            echo[r0:r1, c0:c1] = labels == 1 + int(np.argmax(areas))
    common = {"roi": roi, "echo_mask": echo}
    if not echo.any():
        return _not_detected(shape, "no wall echo near the far wall", **common)

    # Step 5: normals over the far wall, sub-pixel lumen-intima interface on each.
    rr, cc = np.nonzero(lumen)
    centre = np.array([rr.mean(), cc.mean()])
    theta = np.radians(np.arange(-cfg.sector_deg, cfg.sector_deg + 1e-9, cfg.ray_step_deg))
    dirs = np.stack([np.cos(theta) / mm_per_row, np.sin(theta) / mm_per_col], -1)  # px per mm: (row, col)
    radius_mm = np.sqrt(area * mm_per_row * mm_per_col / np.pi)
    rho = np.arange(0.0, 2.0 * radius_mm + 1.0, _STEP_MM)
    # Smooth only a window around the lumen (the blur is the expensive part on a full frame).
    wr0, wc0 = max(int(rr.min()) - 8, 0), max(int(cc.min()) - 8, 0)
    wr1, wc1 = min(int(rr.max()) + 9, shape[0]), min(int(cc.max()) + 9, shape[1])
    soft = cv2.GaussianBlur(lumen[wr0:wr1, wc0:wc1].astype(np.float32), (0, 0), 1.0)
    pts = centre[None, None, :] + rho[None, :, None] * dirs[:, None, :]
    soft_on_rays = ndi.map_coordinates(soft, [pts[..., 0] - wr0, pts[..., 1] - wc0], order=1, cval=0.0)
    inside = soft_on_rays >= 0.5
    li_rho = np.full(len(theta), np.nan)
    for k in range(len(theta)):
        run = np.flatnonzero(inside[k])
        if run.size == 0:
            continue
        # First exit from the mask after entering it (the centroid of a crescent may lie outside).
        after = np.flatnonzero(~inside[k, run[0]:])
        if after.size == 0:
            continue
        j = run[0] + int(after[0])
        v0, v1 = float(soft_on_rays[k, j - 1]), float(soft_on_rays[k, j])
        frac = (v0 - 0.5) / (v0 - v1) if v0 != v1 else 0.5
        li_rho[k] = rho[j - 1] + float(np.clip(frac, 0.0, 1.0)) * _STEP_MM
    s = np.arange(-cfg.lumen_profile_mm, cfg.max_imt_mm + 0.6 + 1e-9, _STEP_MM)
    valid = np.isfinite(li_rho)
    at = centre[None, None, :] + (np.nan_to_num(li_rho)[:, None, None] + s[None, :, None]) * dirs[:, None, :]
    in_image = ((at[..., 0] >= 0) & (at[..., 0] <= shape[0] - 1) & (at[..., 1] >= 0)
                & (at[..., 1] <= shape[1] - 1)).all(axis=1)
    valid &= in_image
    if valid.sum() < max(3, cfg.min_coverage * len(theta)):
        return _not_detected(shape, "far wall outside the image", **common)
    prof = ndi.map_coordinates(image.astype(np.float32), [at[..., 0], at[..., 1]], order=1, mode="nearest")
    hits = ndi.map_coordinates(echo.astype(np.float32), [at[..., 0], at[..., 1]], order=0, cval=0.0) > 0.5
    gap = (s >= -0.1) & (s <= cfg.max_wall_gap_mm + 0.3)
    wall = valid & hits[:, gap].any(axis=1)
    coverage = float(wall.sum()) / len(theta)
    common["coverage"] = coverage
    if coverage < cfg.min_coverage or wall.sum() < 3:
        return _not_detected(shape, f"wall echo covers {coverage:.0%} of the far wall", **common)
    idx = np.flatnonzero(wall)
    inner = centre + li_rho[idx][:, None] * dirs[idx]
    reach = np.concatenate([inner + s[0] * dirs[idx], inner + s[-1] * dirs[idx]])
    b0 = np.clip(np.floor(reach.min(axis=0)).astype(int) - 2, 0, None)
    b1 = np.minimum(np.ceil(reach.max(axis=0)).astype(int) + 3, shape)
    box = (int(b0[0]), int(b1[0]), int(b0[1]), int(b1[1]))
    return FarWall(shape=shape, roi=roi, coverage=coverage, s=s, prof=prof[idx].astype(np.float32),
                   hits=hits[idx].mean(axis=0).astype(np.float32), inner=inner, dirs=dirs[idx],
                   echo_roi=echo[r0:r1, c0:c1].copy(), lumen_box=box,
                   lumen_crop=lumen[box[0]:box[1], box[2]:box[3]].copy())


def measure_far_wall(wall: FarWall, config: IntimaConfig | None = None, *,
                     profile: np.ndarray | None = None) -> IntimaResult:
    """The rest of :func:`segment_intima_media` on a sampled far wall: the interfaces placed on ``profile``
    (default the frame's own mean profile; a sweep's average of neighbouring frames' from
    :func:`sweep_profiles`, on the same offsets ``wall.s``), the tests of step 6 and the intima-media mask (whose
    outer edge follows this frame's own normals). ``config`` should be the one the wall was sampled with, or
    differ from it only in how the interfaces are placed."""
    cfg = config or IntimaConfig()
    shape, s, prof = wall.shape, wall.s, wall.prof
    common: dict[str, object] = {"roi": wall.roi, "echo_mask": wall.echo_mask(), "coverage": wall.coverage}
    mean = wall.profile if profile is None else np.asarray(profile, dtype=np.float64)
    if mean.shape != s.shape:
        raise ValueError(f"profile of {mean.shape} samples, the far wall's offsets have {s.shape}")
    common.update(profile=mean, profile_s_mm=s - wall.origin_mm)
    # Measured once more from further inside the mask where it seems to reach into the wall (mask_pullback_mm).
    pullback = min(cfg.mask_pullback_mm, cfg.lumen_profile_mm - cfg.li_search_mm)
    retry = cfg.li_from_image and cfg.li_fixed_mm is None and pullback > 1e-9 and wall.origin_mm == 0
    edge = wall_echo_edge(mean, s, wall.hits, cfg)
    if isinstance(edge, str):
        first = _not_detected(shape, edge, **common)
        return _pulled_back(wall, cfg, mean, first) if retry and edge == _NO_EDGE else first
    ma, ig, top = edge
    i0 = int(np.searchsorted(s, 0.0))
    drop = cfg.edge_db * 255.0 / cfg.dynamic_range_db
    li, rule = 0.0, ""  # the lumen-intima interface, offset from the offsets' origin (the mask's boundary)
    if cfg.li_from_image and cfg.li_fixed_mm is not None:
        li, rule = float(cfg.li_fixed_mm) + wall.origin_mm, "sweep"
    elif cfg.li_from_image:
        w = np.flatnonzero((s >= -cfg.li_search_mm) & (s <= cfg.li_search_mm))
        k = int(w[int(np.argmax(mean[w]))])
        if w[0] < k < w[-1] and s[k] - cfg.li_peak_offset_mm < ma:  # an interior peak before the media
            li, rule = float(s[k]) - cfg.li_peak_offset_mm, "intima peak"
        else:  # a thin wall: intima and adventitia echoes merged, one rise from the lumen
            floor = float(mean[s < 0].min()) if cfg.li_rise_floor and (s < 0).any() else 0.0
            half = _rise_threshold(mean, s, int(w[0]), top, ma, cfg, floor)
            up = np.flatnonzero(mean[w[0]:top + 1] >= half)
            if up.size and up[0] > 0:
                j = w[0] + int(up[0])
                a, b = float(mean[j - 1]), float(mean[j])
                x = float(s[j - 1]) + (half - a) / (b - a) * _STEP_MM if b > a else float(s[j])
                if abs(x - cfg.li_rise_offset_mm) <= cfg.li_search_mm and x - cfg.li_rise_offset_mm < ma:
                    li, rule = x - cfg.li_rise_offset_mm, "wall rise"
    common.update(interface_mm=li - wall.origin_mm, interface_rule=rule)
    lumen_level = float(mean[(s >= -0.3) & (s <= -0.15)].mean())
    contrast = (float(mean[top]) - lumen_level) * cfg.dynamic_range_db / 255.0
    common["contrast_db"] = contrast
    if contrast < cfg.min_contrast_db:
        first = _not_detected(shape, f"wall echo only {contrast:.1f} dB above the lumen", **common)
        return _pulled_back(wall, cfg, mean, first) if retry else first
    imt = ma - li
    if not cfg.min_imt_mm <= imt <= cfg.max_imt_mm:
        first = _not_detected(shape, f"IMT {imt:.2f} mm outside {cfg.min_imt_mm}..{cfg.max_imt_mm} mm", **common)
        return _pulled_back(wall, cfg, mean, first) if retry and imt < cfg.min_imt_mm else first

    # The mask: the band from the CCA contour to the interface on each wall normal.
    n_rays = len(prof)
    half = cfg.mask_smoothing_rays // 2
    per_ray = np.full(n_rays, ma)
    local_win = np.flatnonzero((s >= s[ig] - 0.2) & (s <= s[ig] + 0.2))
    for n_k in range(n_rays):
        local = prof[max(n_k - half, 0): n_k + half + 1].mean(axis=0)
        found = _edge_on_profile(local, s, local_win, i0, drop, cfg.knee_fraction)
        if found is not None:
            per_ray[n_k] = found[0]
    if n_rays >= 3:
        per_ray = ndi.median_filter(per_ray, size=min(cfg.mask_smoothing_rays, n_rays), mode="nearest")
    # Half a pixel in from both interfaces along each normal: cv2.fillPoly fills every pixel row that either edge
    # rounds to, so a band of T px would come out about T + 1 px thick (the longitudinal view counts its pixels).
    half_px = 0.5 / np.linalg.norm(wall.dirs, axis=1)  # mm along each normal
    inner = wall.inner + (li + half_px)[:, None] * wall.dirs
    outer = wall.inner + np.maximum(per_ray - half_px, li + half_px)[:, None] * wall.dirs
    poly = np.concatenate([inner, outer[::-1]])[:, ::-1]  # (x, y) = (col, row) for OpenCV
    band = np.zeros(shape, dtype=np.uint8)
    cv2.fillPoly(band, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    im_mask = band > 0
    r0, r1, c0, c1 = wall.lumen_box
    im_mask[:r0] = im_mask[r1:] = False  # the band lies inside the box (a guard against rounding at its edge)
    im_mask[:, :c0] = im_mask[:, c1:] = False
    if li >= wall.origin_mm:  # the band starts at or beyond the mask's edge: no pixel of the mask is the wall's
        im_mask[r0:r1, c0:c1] &= ~wall.lumen_crop
    # else the mask reaches past the lumen-intima interface found on the image (a generous outline): the band
    # starts at that interface, inside the mask, so that it spans the IMT measured (the analysis's label volume
    # gives the intima-media priority there: the lumen ends where its intima begins).
    result = IntimaResult(detected=True, imt_mm=float(imt), im_mask=im_mask, **common)  # type: ignore[arg-type]
    if retry and not rule:  # neither rule placed the interface: the profile is high already inside the mask
        again = _pulled_back(wall, cfg, mean, result)
        # A number replaces a number only on an intima echo of its own: a level crossing inside the mask may
        # be the lumen's speckle.
        return again if again.interface_rule == "intima peak" else result
    return result


def _pulled_back(wall: FarWall, cfg: IntimaConfig, mean: np.ndarray, first: IntimaResult) -> IntimaResult:
    """:func:`measure_far_wall` with the offsets' origin ``mm`` (``IntimaConfig.mask_pullback_mm``, as far as the
    profile allows) inside the mask, or ``first``, the attempt from the mask's own edge, where that fails."""
    mm = min(cfg.mask_pullback_mm, cfg.lumen_profile_mm - cfg.li_search_mm)
    r = measure_far_wall(wall.pulled_back(mm), cfg, profile=mean)
    # Only an interface placed on the image counts: the moved origin is no boundary of anything.
    return r if r.detected and r.interface_rule else first


def wall_echo_edge(profile: np.ndarray, s: np.ndarray, hits: np.ndarray, config: IntimaConfig | None = None
                   ) -> tuple[float, int, int] | str:
    """The media-adventitia interface on a far-wall mean profile, as :func:`measure_far_wall` places it: the
    leading edge of the wall echo (``IntimaConfig.edge_db`` below the top of its steepest rise) within the
    offsets where the wall-echo component lies (``hits``, :class:`FarWall`). Returns (offset mm, index of the
    steepest rise, index of its top), or why there is none."""
    cfg = config or IntimaConfig()
    in_echo = np.flatnonzero(np.asarray(hits) >= 0.3)
    if in_echo.size == 0:
        return "wall echo not below the lumen"
    search = np.flatnonzero((s >= max(0.1, s[in_echo[0]] - 0.3)) & (s <= min(cfg.max_imt_mm + 0.5, s[in_echo[-1]])))
    if search.size < 2:
        return "wall echo not below the lumen"
    i0 = int(np.searchsorted(s, 0.0))
    drop = cfg.edge_db * 255.0 / cfg.dynamic_range_db
    edge = _edge_on_profile(np.asarray(profile), s, search, i0, drop, cfg.knee_fraction)
    return _NO_EDGE if edge is None else edge


def _rise_threshold(mean: np.ndarray, s: np.ndarray, start: int, top: int, ma: float, cfg: IntimaConfig,
                    floor: float = 0.0) -> float:
    """The grey level whose first crossing from ``start`` marks the lumen-intima interface on a wall without an
    intima peak of its own (``IntimaConfig.li_rise_fraction``, ``li_shoulder_fraction``, ``li_rise_gap_mm``)."""
    half = floor + cfg.li_rise_fraction * (float(mean[top]) - floor)
    up = np.flatnonzero(mean[start:top + 1] >= half)
    if cfg.li_shoulder_fraction > 0 and up.size and up[0] > 1:
        j = start + int(up[0])
        g = np.gradient(mean)[start:j + 1]
        steep = [q for q in range(1, len(g) - 1)
                 if g[q] >= g[q - 1] and g[q] >= g[q + 1] and g[q] >= 0.3 * g.max() and g[q] > 0]
        if steep:  # the first steep rise from the lumen, followed to where it levels off
            q = steep[0]
            while q < len(g) - 1 and g[q] > cfg.knee_fraction * g[steep[0]]:
                q += 1
            if q < len(g) - 2 and float(mean[start + q]) < half:
                half = cfg.li_shoulder_fraction * float(mean[start + q])  # near the shoulder's top
                up = np.flatnonzero(mean[start:top + 1] >= half)
    before = np.flatnonzero((s >= s[start]) & (s <= ma - cfg.li_rise_gap_mm))
    if cfg.li_rise_gap_mm > 0 and up.size and before.size >= 2 and s[start + int(up[0])] > ma - cfg.li_rise_gap_mm:
        half = floor + cfg.li_rise_fraction * (float(mean[before].max()) - floor)
    return half


def _edge_on_profile(
    profile: np.ndarray, s: np.ndarray, window: np.ndarray, start: int, drop: float, knee_fraction: float
) -> tuple[float, int, int] | None:
    """The leading edge of the wall echo on a profile: (offset mm, index of steepest rise, index of its top).

    The steepest rise is searched in ``window`` (indices); the top of the edge is where the slope, going
    deeper, falls below ``knee_fraction`` of that steepest slope; the edge is where the profile, followed up
    from the top towards ``start``, falls ``drop`` grey levels below the top's level.
    """
    grad = np.gradient(profile)
    ig = int(window[np.argmax(grad[window])])
    if grad[ig] <= 0:
        return None
    top = ig
    while top < len(profile) - 2 and grad[top] > knee_fraction * grad[ig]:
        top += 1
    level = float(profile[top]) - drop
    k = top
    while k > start and profile[k] > level:
        k -= 1
    if profile[k] > level:
        return None
    a, b = float(profile[k]), float(profile[k + 1])
    frac = (level - a) / (b - a) if b != a else 0.0
    return float(s[k] + frac * (s[k + 1] - s[k])), ig, top


def sweep_interfaces(results: Sequence[IntimaResult | tuple[bool, str, float]], *, window: int = 7) -> np.ndarray:
    """Per frame, a steadier interface offset from the detected frames within ``window`` frames of it, or NaN
    where the frame keeps its own placement (``interface_mm``). ``results`` are the frames' results, or their
    ``(detected, interface_rule, interface_mm)``:

    * a frame placed by another rule than most of its neighbours takes the median offset of those (at least
      three);
    * a frame placed on the rise of a merged wall echo ("wall rise") takes the median offset of all its
      neighbours: that rule has no echo peak of its own to anchor it, and it is noisy from frame to frame;
    * a frame placed on the intima's own peak, as most of its neighbours are, keeps its own.

    With a mask that does not follow the lumen-intima interface (the segmenter's), the interface is placed on
    the image (``li_from_image``) by one of two rules: at the intima echo's own peak, or, on a thin wall whose
    intima and adventitia echoes have merged, on the rise of the merged echo. Near the wall thickness where
    the two meet, the rule flips between neighbouring frames and the IMT jumps with it (0.2 mm seen) although
    the wall does not. An intima-peak placement follows its own mask's edge as that jitters from frame to frame
    (smoothing it made thick walls worse: largest error 0.16 -> 0.26 mm on subject 1000).
    """
    items = [(r.detected, r.interface_rule, r.interface_mm) if isinstance(r, IntimaResult) else r for r in results]
    rules = [rule if detected and rule in ("intima peak", "wall rise") else "" for detected, rule, _ in items]
    li = np.array([offset for _, _, offset in items], dtype=np.float64)
    out = np.full(len(li), np.nan)
    for i, own in enumerate(rules):
        if not own:
            continue
        lo, hi = max(i - window, 0), min(i + window + 1, len(rules))
        near = [j for j in range(lo, hi) if rules[j]]
        count = {x: sum(rules[j] == x for j in near) for x in ("intima peak", "wall rise")}
        majority = max(count, key=lambda x: count[x])
        if own != majority and count[majority] > count[own] and count[majority] >= 3:
            out[i] = float(np.median([li[j] for j in near if rules[j] == majority]))
        elif own == "wall rise" and len(near) >= 3:
            out[i] = float(np.median(li[near]))
    return out


def sweep_profiles(walls: Sequence[FarWall | None], positions_mm: np.ndarray | None = None, *, frames: int = 3,
                   window_mm: float = 1.5) -> list[np.ndarray | None]:
    """Per frame, the mean far-wall profile of it and its neighbours, for :func:`measure_far_wall`.

    The neighbours are the frames with a sampled far wall among the ``frames`` frames either side, up to the
    first one whose probe position (``positions_mm``, (N, 3)) lies more than ``window_mm`` from the frame's own
    (every one of them when ``positions_mm`` is None). None where the frame has no sampled wall or no such
    neighbour (it keeps its own profile).

    Why: a frame's mean profile is an average over one short arc of far wall, a few speckle cells wide, and
    its speckle moves the interfaces from frame to frame (on blurrier scanners enough for the sweep's
    consistency check to drop one frame in seven). The wall does not change over a millimetre of scan, its
    speckle does, so the neighbours' profiles, each at offsets from its own mask's boundary, are averaged.
    """
    if frames < 0 or not window_mm > 0:
        raise ValueError(f"need frames >= 0 and window_mm > 0, got {frames}, {window_mm}")
    n = len(walls)
    pos = None if positions_mm is None else np.asarray(positions_mm, dtype=np.float64).reshape(n, -1)
    own = [w.profile if w is not None else None for w in walls]
    out: list[np.ndarray | None] = [None] * n
    for i, w in enumerate(walls):
        if w is None:
            continue
        picked = [own[i]]
        for step in (-1, 1):
            for j in range(i + step, i + step * (frames + 1), step):
                if not 0 <= j < n or (pos is not None and np.linalg.norm(pos[j] - pos[i]) > window_mm):
                    break
                p = own[j]
                if p is not None and p.shape == own[i].shape:  # type: ignore[union-attr]
                    picked.append(p)
        if len(picked) > 1:
            out[i] = np.mean(np.stack(picked), axis=0)
    return out


def segment_sweep(
    frames: np.ndarray | Sequence[np.ndarray], cca_masks: np.ndarray | Sequence[np.ndarray], *, mm_per_row: float,
    mm_per_col: float, config: IntimaConfig | None = None, profile_frames: int = 0,
    positions_mm: np.ndarray | None = None, window_mm: float = 1.5,
) -> list[IntimaResult]:
    """:func:`segment_intima_media` on every frame of a sweep (frames uint8 (rows, cols), masks bool, in scan
    order); with ``profile_frames`` > 0 each frame measured on its neighbours' mean profile
    (:func:`sweep_profiles`, as ``pipeline.analyze`` does for masks that are not exact)."""
    if len(frames) != len(cca_masks) or any(np.shape(f) != np.shape(m)
                                            for f, m in zip(frames, cca_masks, strict=True)):
        raise ValueError("frames and CCA masks differ in number or shape")
    cfg = config or IntimaConfig()
    sampled = [sample_far_wall(f, m, mm_per_row=mm_per_row, mm_per_col=mm_per_col, config=cfg)
               for f, m in zip(frames, cca_masks, strict=True)]
    walls = [w if isinstance(w, FarWall) else None for w in sampled]
    profiles: list[np.ndarray | None] = [None] * len(walls)
    if profile_frames > 0:
        profiles = sweep_profiles(walls, positions_mm, frames=profile_frames, window_mm=window_mm)
    return [w if isinstance(w, IntimaResult) else measure_far_wall(w, cfg, profile=p)
            for w, p in zip(sampled, profiles, strict=True)]


def truly_positive(truth_visible: np.ndarray, truth_im_masks: np.ndarray, centroid_col: np.ndarray) -> np.ndarray:
    """Ground-truth positive frames: visible, and the truth IM mask is non-empty on the centroid column.

    Parameters
    ----------
    truth_visible : (N,) 0/1; truth_im_masks : bool (N, rows, cols); centroid_col : (N,) px (NaN if none).
    """
    out = np.zeros(len(truth_visible), dtype=bool)
    for i, (v, m, c) in enumerate(zip(truth_visible, truth_im_masks, centroid_col, strict=True)):
        if v and np.isfinite(c):
            col = int(np.clip(round(float(c)), 0, m.shape[1] - 1))
            out[i] = bool(m[:, col].any())
    return out
