"""Image statistics for realism: a synthetic speckle image with a dark lumen, speckle size and summaries."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.image_stats import image_stats, speckle_size_mm, summarise


def _speckle(rows: int, cols: int, sigma_rows: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    env = np.abs(rng.normal(size=(rows, cols)) + 1j * rng.normal(size=(rows, cols)))
    env = cv2.GaussianBlur(env.astype(np.float32), (0, 0), sigmaX=1.0, sigmaY=sigma_rows)
    return np.clip(env / env.mean() * 60, 0, 255).astype(np.uint8)


def test_dark_share_and_lumen_statistics() -> None:
    img = _speckle(400, 400, 1.5)
    yy, xx = np.mgrid[:400, :400]
    lumen = (yy - 200) ** 2 + (xx - 200) ** 2 < 60**2
    img[lumen] = 2
    s = image_stats(img, lumen, mm_per_row=0.1, mm_per_col=0.1)
    assert s.dark_share == pytest.approx(np.mean(img < 20), abs=0.02)
    assert s.lumen_mean < 5 and s.wall_ring_mean > 40
    assert s.lumen_contrast_db > 15


def test_far_wall_haze_and_band_look_below_the_lumen_only() -> None:
    """far_wall_haze: 0.2-0.5 mm inside the lumen's edge, within 45 degrees of straight down; far_wall_band: 0-1 mm
    outside it there. A near wall and a haze above the lumen's centre do not count."""
    yy, xx = np.mgrid[:400, :400]
    r = np.hypot(yy - 200, xx - 200) * 0.1  # mm
    lumen = r < 6.0
    img = _speckle(400, 400, 1.5) // 2  # tissue
    img[lumen] = 2
    img[lumen & (r > 5.5)] = 40  # a haze all round the rim, 0.1-0.5 mm inside
    img[(~lumen) & (r < 7.0) & (yy > 200)] = 150  # the far wall
    img[(~lumen) & (r < 7.0) & (yy < 200)] = 90  # the near wall
    s = image_stats(img, lumen, mm_per_row=0.1, mm_per_col=0.1)
    assert s.far_wall_haze == pytest.approx(40, abs=4)
    assert s.far_wall_band == pytest.approx(150, abs=6)
    img[lumen & (r > 5.5) & (yy > 200)] = 2  # no haze at the far wall: only the near side's is left
    assert image_stats(img, lumen, mm_per_row=0.1, mm_per_col=0.1).far_wall_haze < 5


def test_lateral_wall_band_looks_beside_the_lumen_only() -> None:
    """lateral_wall_band: 0-1 mm outside the lumen's edge, over 45 degrees from straight below and straight above
    (where the beam grazes the wall); the far and near walls do not count."""
    yy, xx = np.mgrid[:400, :400]
    r = np.hypot(yy - 200, xx - 200) * 0.1  # mm
    from_below = np.degrees(np.abs(np.arctan2(xx - 200, yy - 200)))
    lumen = r < 6.0
    img = _speckle(400, 400, 1.5) // 2
    img[lumen] = 2
    wall = (~lumen) & (r < 7.0)
    img[wall & (from_below <= 45)] = 150  # far
    img[wall & (from_below >= 135)] = 90  # near
    img[wall & (from_below > 45) & (from_below < 135)] = 60  # beside
    s = image_stats(img, lumen, mm_per_row=0.1, mm_per_col=0.1)
    assert s.lateral_wall_band == pytest.approx(60, abs=6)
    assert s.far_wall_band == pytest.approx(150, abs=6)


def test_axial_speckle_size_follows_the_blur() -> None:
    fine = speckle_size_mm(_speckle(300, 300, 1.0, seed=1), 0.1, 0.1)[1]
    coarse = speckle_size_mm(_speckle(300, 300, 3.0, seed=1), 0.1, 0.1)[1]
    assert 0.05 < fine < coarse
    assert coarse / fine == pytest.approx(3.0, rel=0.35)
    # the same image at half the pixel spacing has half the speckle size in mm
    assert speckle_size_mm(_speckle(300, 300, 3.0, seed=1), 0.05, 0.05)[1] == pytest.approx(coarse / 2, rel=0.3)
    assert np.isnan(speckle_size_mm(np.zeros((100, 100), np.uint8), 0.1, 0.1)[1])  # no tissue: no estimate


def test_summaries_median_iqr_and_percentiles() -> None:
    img = _speckle(200, 200, 1.5)
    lumen = np.zeros(img.shape, bool)
    lumen[80:120, 80:120] = True
    stats = [image_stats(np.clip(img.astype(int) + k, 0, 255).astype(np.uint8), lumen, mm_per_row=0.1,
                         mm_per_col=0.1) for k in range(0, 50, 5)]
    med = summarise(stats)["mean"]
    lo, hi = summarise(stats, spread="p10_p90")["mean"]
    assert lo < med[0] < hi and med[1] > 0
    with pytest.raises(ValueError, match="spread"):
        summarise(stats, spread="sd")


def test_far_wall_step_measures_how_sharply_the_wall_rises_out_of_the_lumen() -> None:
    """far_wall_step: the 10-90 % width of the far wall's first rise from the lumen. On a step blurred by a
    Gaussian of sigma, foot and top lie where the slope is 30 % of its peak (+-1.55 sigma), and 10-90 % of the way
    between them is 2.09 sigma; a thick wall's intima echo is the rise taken, not its brighter adventitia."""
    from scipy import ndimage as ndi

    from pipeline.image_stats import far_wall_step

    mm = 0.05
    yy, xx = np.mgrid[:300, :300]
    r = np.hypot(yy - 150, xx - 150) * mm
    lumen = r < 4.0
    widths = []
    for sigma_mm in (0.06, 0.12):
        wall = np.where(r >= 4.0, 100.0, 3.0)
        img = ndi.gaussian_filter(wall, sigma_mm / mm).astype(np.uint8)
        st = far_wall_step(img, lumen, mm_per_row=mm, mm_per_col=mm)
        assert st is not None
        assert st.width_mm == pytest.approx(2.086 * sigma_mm, abs=0.02)
        assert st.foot_level < 10 and st.top_level > 90
        widths.append(st.width_mm)
    assert widths[1] > 1.6 * widths[0]
    # A thick wall: a dim intima echo 0.1 mm thick, a dark media, the bright adventitia 0.8 mm out.
    layers = np.select([r < 4.0, r < 4.1, r < 4.8], [3.0, 60.0, 20.0], 160.0)
    img = ndi.gaussian_filter(layers, 0.06 / mm).astype(np.uint8)
    st = far_wall_step(img, lumen, mm_per_row=mm, mm_per_col=mm)
    assert st is not None and st.top_level < 70 and abs(st.at10_mm) < 0.15
    s = image_stats(img, lumen, mm_per_row=mm, mm_per_col=mm)
    assert s.far_wall_rise_mm == pytest.approx(st.width_mm) and s.far_wall_floor == pytest.approx(st.foot_level)
    assert far_wall_step(np.full((300, 300), 3, np.uint8), lumen, mm_per_row=mm, mm_per_col=mm) is None
