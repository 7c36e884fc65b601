"""Image statistics that characterise a transverse carotid B-mode image, for comparing simulated with real.

All functions take an 8-bit grayscale image (rows, cols) and, where needed, the CCA lumen mask and the pixel
spacing, and first resample the image to a common physical spacing (``COMMON_MM``) so that images from
different scanners and zooms compare fairly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

COMMON_MM = 0.1
"""Images are resampled to this square pixel spacing (mm) before statistics are taken."""


@dataclass(frozen=True)
class ImageStats:
    mean: float  # mean grey level of the whole image
    p10: float
    p50: float
    p90: float
    p99: float
    lumen_mean: float  # mean grey inside the CCA lumen mask
    lumen_core_mean: float  # mean grey inside the lumen mask eroded by 0.7 mm (masks drawn generously)
    wall_ring_mean: float  # mean grey in a 0.5..2.5 mm ring around the lumen (wall and nearby tissue)
    lumen_contrast_db: float  # 20 log10(ring / lumen) on grey levels (+1)
    cnr: float  # (ring - lumen) / sqrt(var ring + var lumen)
    below_minus_above: float  # posterior enhancement: mean 1..4 mm below the lumen minus 1..4 mm beside it
    speckle_snr: float  # mean / std in the most homogeneous tissue patches (median over them)
    speckle_axial_mm: float  # autocorrelation half-width (FWHM/2) along depth in homogeneous tissue
    speckle_lateral_mm: float
    depth_profile: tuple[float, ...]  # mean grey per 10 mm depth band from the top
    dark_share: float = float("nan")  # share of the image's pixels darker than 20 grey levels
    far_wall_haze: float = float("nan")  # mean grey 0.2..0.5 mm inside the lumen boundary, far-wall sector
    far_wall_band: float = float("nan")  # mean grey 0..1 mm outside the lumen boundary, far-wall sector
    lateral_wall_band: float = float("nan")  # the same band beside the lumen (over 45 degrees from below and above)
    far_wall_rise_mm: float = float("nan")  # 10-90 % width of the far wall's first rise from the lumen (far_wall_step)
    far_wall_floor: float = float("nan")  # grey level at the foot of that rise

    def as_dict(self) -> dict[str, float | tuple[float, ...]]:
        return asdict(self)


def _resample(image: np.ndarray, mask: np.ndarray, mm_per_row: float, mm_per_col: float
              ) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = image.shape
    out = (max(round(cols * mm_per_col / COMMON_MM), 8), max(round(rows * mm_per_row / COMMON_MM), 8))
    img = cv2.resize(image.astype(np.float32), out, interpolation=cv2.INTER_AREA)
    msk = cv2.resize(mask.astype(np.uint8), out, interpolation=cv2.INTER_NEAREST).astype(bool)
    return img, msk


def _ring(mask: np.ndarray, inner_mm: float, outer_mm: float) -> np.ndarray:
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5) * COMMON_MM
    return (dist > inner_mm) & (dist <= outer_mm)


def _patches(img: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    means, stds, where = [], [], []
    for r in range(0, img.shape[0] - size, size // 2):
        for c in range(0, img.shape[1] - size, size // 2):
            p = img[r : r + size, c : c + size]
            means.append(p.mean())
            stds.append(p.std())
            where.append((r, c))
    return np.asarray(means), np.asarray(stds), where


def _acf_halfwidth(patch: np.ndarray, axis: int, mm_per_px: float = COMMON_MM) -> float:
    """Half width at half maximum of the patch's autocorrelation along ``axis``, mm (the speckle's size)."""
    p = patch - patch.mean()
    f = np.fft.fft2(p, s=(2 * p.shape[0], 2 * p.shape[1]))
    acf = np.real(np.fft.ifft2(f * np.conj(f)))
    line = acf[:, 0] if axis == 0 else acf[0, :]
    line = line[: p.shape[axis]] / max(line[0], 1e-9)
    below = np.nonzero(line < 0.5)[0]
    if below.size == 0:
        return float("nan")
    k = int(below[0])
    # Linear interpolation of the half-maximum crossing.
    return float((k - 1 + (line[k - 1] - 0.5) / max(line[k - 1] - line[k], 1e-9)) * mm_per_px)


def speckle_size_mm(img: np.ndarray, mm_per_row: float, mm_per_col: float, *, patch_mm: float = 2.0,
                    min_grey: float = 15.0) -> tuple[float, float, float]:
    """Speckle SNR and axial and lateral speckle half-widths (mm) over the image's most homogeneous tissue.

    Patches of ``patch_mm`` (square in pixels along rows: the axial measure is exact, the lateral one assumes
    near-square pixels) brighter than ``min_grey``; the quarter with the lowest relative spread is taken.
    NaN when fewer than four patches qualify.
    """
    size = max(8, round(patch_mm / mm_per_row))
    means, stds, where = _patches(np.asarray(img, dtype=np.float64), size)
    ok = means > min_grey
    if ok.sum() < 4:
        return float("nan"), float("nan"), float("nan")
    rel = stds[ok] / means[ok]
    idx = np.argsort(rel)[: max(int(ok.sum() * 0.25), 2)]
    snr = float(np.median(1.0 / np.maximum(rel[idx], 1e-6)))  # a flat patch (synthetic images): 1e6
    chosen = [where[i] for i in np.nonzero(ok)[0][idx]]
    ax = [_acf_halfwidth(img[r : r + size, c : c + size], 0, mm_per_row) for r, c in chosen]
    la = [_acf_halfwidth(img[r : r + size, c : c + size], 1, mm_per_col) for r, c in chosen]
    return snr, float(np.nanmedian(ax)), float(np.nanmedian(la))


def image_stats(image: np.ndarray, lumen_mask: np.ndarray, *, mm_per_row: float, mm_per_col: float) -> ImageStats:
    """Statistics of one B-mode image with its CCA lumen mask (see :class:`ImageStats`)."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"image must be 8-bit grayscale (rows, cols), got {image.dtype} {image.shape}")
    if lumen_mask.shape != image.shape:
        raise ValueError(f"mask shape {lumen_mask.shape} differs from image shape {image.shape}")
    img, msk = _resample(image, lumen_mask.astype(bool), mm_per_row, mm_per_col)
    flat = img.reshape(-1)
    p10, p50, p90, p99 = (float(v) for v in np.percentile(flat, [10, 50, 90, 99]))
    if msk.sum() < 10:
        raise ValueError("the lumen mask is (nearly) empty: cannot measure lumen statistics")
    lumen = img[msk]
    core_mask = cv2.erode(msk.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)  # 0.7 mm at 0.1 mm/px
    core = float(img[core_mask].mean()) if core_mask.any() else float("nan")
    ring = img[_ring(msk, 0.5, 2.5)]
    rr, cc = np.nonzero(msk)
    r_bottom, c0, c1 = rr.max(), cc.min(), cc.max()
    k = lambda mm: round(mm / COMMON_MM)  # noqa: E731
    below = img[r_bottom + k(1) : r_bottom + k(4), c0 + (c1 - c0) // 4 : c1 - (c1 - c0) // 4]
    r_mid = int(rr.mean())
    beside_l = img[r_mid + k(1) : r_mid + k(4), max(c0 - k(4), 0) : max(c0 - k(1), 0)]
    beside_r = img[r_mid + k(1) : r_mid + k(4), c1 + k(1) : c1 + k(4)]
    beside = np.concatenate([beside_l.reshape(-1), beside_r.reshape(-1)])
    enh = float(below.mean() - beside.mean()) if below.size and beside.size else float("nan")
    # Homogeneous tissue: patches of 2 mm that are bright enough and have the lowest relative spread.
    snr, ax_mm, lat_mm = speckle_size_mm(img, COMMON_MM, COMMON_MM)
    band = k(10.0)
    profile = tuple(float(img[i : i + band].mean()) for i in range(0, img.shape[0] - band // 2, band))
    lm, rm = float(lumen.mean()), float(ring.mean())
    haze, band_far, band_lateral = _far_wall(img, msk)
    step = far_wall_step(image, lumen_mask.astype(bool), mm_per_row=mm_per_row, mm_per_col=mm_per_col)
    return ImageStats(
        mean=float(flat.mean()), p10=p10, p50=p50, p90=p90, p99=p99, dark_share=float(np.mean(flat < 20)),
        lumen_mean=lm, lumen_core_mean=core, wall_ring_mean=rm,
        lumen_contrast_db=float(20.0 * np.log10((rm + 1.0) / (lm + 1.0))),
        cnr=float((rm - lm) / np.sqrt(ring.var() + lumen.var() + 1e-9)),
        below_minus_above=enh, speckle_snr=snr, speckle_axial_mm=ax_mm, speckle_lateral_mm=lat_mm,
        depth_profile=profile, far_wall_haze=haze, far_wall_band=band_far, lateral_wall_band=band_lateral,
        far_wall_rise_mm=step.width_mm if step else float("nan"),
        far_wall_floor=step.foot_level if step else float("nan"),
    )


@dataclass(frozen=True)
class FarWallStep:
    """The far wall's first rise out of the lumen on its mean profile (:func:`far_wall_step`)."""

    s_mm: np.ndarray  # offsets from the lumen mask's boundary, + into the wall
    profile: np.ndarray  # mean grey level at each offset
    foot_level: float
    top_level: float
    at10_mm: float  # where the profile is 10 % of the way from foot to top
    at90_mm: float

    @property
    def width_mm(self) -> float:
        return self.at90_mm - self.at10_mm


def far_wall_step(image: np.ndarray, lumen_mask: np.ndarray, *, mm_per_row: float, mm_per_col: float,
                  knee_fraction: float = 0.3, before_mm: float = 0.6) -> FarWallStep | None:
    """How sharply the far wall rises out of the lumen.

    On the far-wall mean profile of ``pipeline.intima`` (the image along the wall's normals, averaged over the
    far wall, sampled from 1 mm inside the lumen at the image's own spacing), the first rise within
    ``before_mm`` past the mask's boundary that is at least half as steep as the steepest there (on a thick
    wall, the intima's echo comes before the adventitia's) is followed both ways to where its slope falls below
    ``knee_fraction`` of its own steepest: its foot and its top. The width is between the levels 10 % and 90 %
    of the way from foot to top. On a real far wall this is the lumen-intima step; a blurred pulse, speckle
    reduction or haze in the lumen widen it, and it is the edge through which the lumen-intima interface is
    placed. None where the far wall cannot be sampled (``pipeline.intima.sample_far_wall``) or does not rise.
    """
    from pipeline.intima import FarWall, IntimaConfig, sample_far_wall

    wall = sample_far_wall(np.asarray(image), lumen_mask, mm_per_row=mm_per_row, mm_per_col=mm_per_col,
                           config=IntimaConfig(lumen_profile_mm=1.0))
    if not isinstance(wall, FarWall):
        return None
    p, s = wall.profile.astype(np.float64), wall.s
    g = np.gradient(p, s)
    near = np.flatnonzero(s <= before_mm)
    steepest = float(g[near].max())
    if steepest <= 0:
        return None
    # The first rise at least half as steep as the steepest (a thick wall's intima echo before its adventitia).
    peaks = [int(k) for k in near[1:-1] if g[k] >= g[k - 1] and g[k] >= g[k + 1] and g[k] >= 0.5 * steepest]
    i = peaks[0] if peaks else int(near[np.argmax(g[near])])
    top = i
    while top < len(p) - 1 and g[top] > knee_fraction * g[i]:
        top += 1
    foot = i
    while foot > 0 and g[foot] > knee_fraction * g[i]:
        foot -= 1
    lo, hi = float(p[foot]), float(p[top])
    seg, at = np.maximum.accumulate(p[foot:top + 1]), s[foot:top + 1]  # made monotone for the crossings
    a = float(np.interp(lo + 0.1 * (hi - lo), seg, at))
    b = float(np.interp(lo + 0.9 * (hi - lo), seg, at))
    return FarWallStep(s_mm=s, profile=p, foot_level=lo, top_level=hi, at10_mm=a, at90_mm=b)


def _far_wall(img: np.ndarray, msk: np.ndarray, sector_deg: float = 45.0) -> tuple[float, float, float]:
    """Mean grey just inside (0.2..0.5 mm) and just outside (0..1 mm) the lumen boundary, within ``sector_deg``
    of straight below the lumen centroid: how far the far wall's echo spreads into the lumen (the axial blur the
    lumen-intima interface is placed through) and how bright the wall is; and the band outside in the lateral
    sectors (more than ``sector_deg`` from straight below and straight above), where the beam grazes the wall."""
    inside = cv2.distanceTransform(msk.astype(np.uint8), cv2.DIST_L2, 5) * COMMON_MM
    outside = cv2.distanceTransform((~msk).astype(np.uint8), cv2.DIST_L2, 5) * COMMON_MM
    rr, cc = np.nonzero(msk)
    r, c = np.mgrid[: msk.shape[0], : msk.shape[1]]
    from_below = np.degrees(np.abs(np.arctan2(c - cc.mean(), r - rr.mean())))  # 0 straight below, 180 above
    far = from_below <= sector_deg
    near_edge = ~msk & (outside <= 1.0)
    haze = far & msk & (inside > 0.2) & (inside <= 0.5)
    band = far & near_edge
    lateral = near_edge & (from_below > sector_deg) & (from_below < 180.0 - sector_deg)
    return (float(img[haze].mean()) if haze.any() else float("nan"),
            float(img[band].mean()) if band.any() else float("nan"),
            float(img[lateral].mean()) if lateral.any() else float("nan"))


def _median_half_iqr(vals: np.ndarray) -> tuple[float, float]:
    q75, q25 = np.percentile(vals, [75, 25])
    return float(np.median(vals)), float((q75 - q25) / 2)


def summarise(stats: list[ImageStats], *, spread: str = "iqr") -> dict[str, tuple[float, float]]:
    """Per scalar statistic over a set of images: (median, interquartile half-range), or with ``spread="p10_p90"``
    its (10th, 90th) percentiles."""
    if spread not in ("iqr", "p10_p90"):
        raise ValueError(f"spread must be 'iqr' or 'p10_p90', got {spread!r}")

    def _median_iqr(vals: np.ndarray) -> tuple[float, float]:
        if spread == "p10_p90":
            lo, hi = np.percentile(vals, [10, 90])
            return float(lo), float(hi)
        return _median_half_iqr(vals)

    out: dict[str, tuple[float, float]] = {}
    for name in ImageStats.__dataclass_fields__:
        if name == "depth_profile":
            n = min(len(s.depth_profile) for s in stats)
            for i in range(n):
                vals = np.array([s.depth_profile[i] for s in stats])
                out[f"depth_{i * 10}_{i * 10 + 10}mm"] = _median_iqr(vals)
            continue
        vals = np.array([getattr(s, name) for s in stats], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            out[name] = (float("nan"), float("nan"))
            continue
        out[name] = _median_iqr(vals)
    return out


def histogram(images: list[np.ndarray], bins: int = 32) -> np.ndarray:
    """Normalised grey-level histogram (``bins`` bins over 0..255) pooled over images."""
    h = np.zeros(bins)
    for im in images:
        h += np.histogram(im, bins=bins, range=(0, 256))[0]
    return h / max(h.sum(), 1.0)


def histogram_intersection(a: np.ndarray, b: np.ndarray) -> float:
    """1 for identical normalised histograms, 0 for disjoint ones."""
    return float(np.minimum(a, b).sum())
