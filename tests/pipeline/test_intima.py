"""Intima-media segmentation and IMT (seed eq. 4-7): kernels, phantoms of known IMT, simulated frames, negatives."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage as ndi

from pipeline.intima import (
    FarWall,
    IntimaConfig,
    IntimaResult,
    atrous_kernel,
    echo_threshold_mask,
    measure_far_wall,
    multiscale,
    roi_box,
    sample_far_wall,
    segment_intima_media,
    segment_sweep,
    sweep_profiles,
    truly_positive,
)

MM = 0.08


def phantom(imt_mm: float, *, shape: tuple[int, int] = (260, 240), centre: tuple[float, float] = (110.3, 120.6),
            radius_mm: float = 3.2, speckle_seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A transverse CCA of known IMT: intensities of lumen, intima echo, media, adventitia and tissue, blurred by
    a Gaussian PSF in the intensity domain and log-compressed over 50 dB (the scanner model the 3 dB rule
    assumes). Returns (uint8 image, bool lumen mask)."""
    rr, cc = np.mgrid[0: shape[0], 0: shape[1]]
    r = np.hypot((rr - centre[0]) * MM, (cc - centre[1]) * MM)
    inten = np.full(shape, 1.0)
    inten[r < radius_mm] = 0.01
    inten[(r >= radius_mm) & (r < radius_mm + 0.12)] = 6.0
    inten[(r >= radius_mm + 0.12) & (r < radius_mm + imt_mm)] = 0.3
    inten[(r >= radius_mm + imt_mm) & (r < radius_mm + imt_mm + 0.7)] = 10.0
    if speckle_seed is not None:
        inten = inten * np.random.default_rng(speckle_seed).exponential(1.0, shape)
        inten = ndi.gaussian_filter(inten, (1.6, 3.0))
    else:
        inten = ndi.gaussian_filter(inten, 1.3)
    grey = 255.0 / 50.0 * 10.0 * np.log10(np.maximum(inten, 1e-6)) + 170.0
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8), r < radius_mm


def test_kernels_follow_eq4() -> None:
    k1 = atrous_kernel(1, normalized=False)
    assert np.array_equal(k1, [[1, 2, 1], [2, 4, 2], [1, 2, 1]])
    for i in (1, 2, 3, 5):
        k = atrous_kernel(i)
        assert k.shape == (2 * i + 1, 2 * i + 1)
        assert np.count_nonzero(k) == 9
        assert k.sum() == pytest.approx(1.0)
        nz = np.argwhere(k > 0)
        assert set(nz[:, 0]) == {0, i, 2 * i} and set(nz[:, 1]) == {0, i, 2 * i}
        assert k[i, i] == pytest.approx(4 / 16) and k[0, 0] == pytest.approx(1 / 16)
    with pytest.raises(ValueError, match="i must be >= 1"):
        atrous_kernel(0)


def test_multiscale_details_vanish_on_a_constant_image_and_find_a_bright_line() -> None:
    images, details = multiscale(np.full((40, 30), 77.0), 3)
    assert len(images) == 4 and len(details) == 3
    assert all(np.all(d == 0) for d in details)
    img = np.full((40, 30), 20.0)
    img[18:21] = 200.0  # a bright horizontal echo
    mask = echo_threshold_mask(img, level=3, alpha=0.2)
    assert mask[18:21].all()
    assert not mask[:10].any() and not mask[-10:].any()


@pytest.mark.parametrize("imt_mm", [0.45, 0.7, 1.0, 1.3])
def test_phantom_of_known_imt(imt_mm: float) -> None:
    img, lumen = phantom(imt_mm)
    r = segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM)
    assert r.detected, r.reason
    # 0.04 mm: the ideal phantom is 0.024-0.034 mm low with the knee fraction of 0.3 (0.014-0.023 with 0.2),
    # which was chosen on the simulated scanner, whose speckle reduction works on the log image (docs/analysis.md).
    assert r.imt_mm == pytest.approx(imt_mm, abs=0.04)
    assert r.im_mask.any() and not (r.im_mask & lumen).any()
    # The mask is the far-wall band: below the lumen centre, about IMT thick on the centroid column.
    rows = np.flatnonzero(r.im_mask[:, 121])
    assert rows.min() > 110 and abs(rows.size * MM - imt_mm) <= 0.12
    assert r.coverage >= 0.5 and r.contrast_db > 6


def test_speckled_phantom_stays_within_a_tenth_of_a_millimetre() -> None:
    errs = []
    for seed in range(4):
        img, lumen = phantom(0.8, speckle_seed=seed)
        r = segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM)
        assert r.detected, r.reason
        errs.append(r.imt_mm - 0.8)
    assert np.max(np.abs(errs)) < 0.1


def test_simulated_frames_with_truth_masks() -> None:
    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.scan import SweepPlan, simulate_sweep

    errs = []
    for subject in (3, 8):  # tuning subjects (0-99): thick and thin IMT
        neck = SimNeck(subject, NeckConfig())
        for _, fr in simulate_sweep(neck, SweepPlan(frames=4, length_mm=12.0)):
            r = segment_intima_media(fr.image, fr.truth.lumen_mask, mm_per_row=neck.mm_per_row,
                                     mm_per_col=neck.mm_per_col)
            assert r.detected, r.reason
            errs.append(r.imt_mm - fr.truth.imt_mm)
    assert np.mean(np.abs(errs)) < 0.07 and np.max(np.abs(errs)) < 0.2


def test_negative_frames_say_why() -> None:
    img, lumen = phantom(0.8)
    empty = segment_intima_media(img, np.zeros_like(lumen), mm_per_row=MM, mm_per_col=MM)
    assert not empty.detected and np.isnan(empty.imt_mm) and not empty.im_mask.any()
    assert empty.reason == "no CCA mask"
    flat = segment_intima_media(np.full_like(img, 40), lumen, mm_per_row=MM, mm_per_col=MM)
    assert not flat.detected and flat.reason
    # The far wall below the image: cut the frame just under the lumen.
    cut = segment_intima_media(img[:150], lumen[:150], mm_per_row=MM, mm_per_col=MM)
    assert not cut.detected and cut.reason


def test_paper_roi_is_available_and_limited_to_thin_complexes() -> None:
    cfg = IntimaConfig.paper()
    assert (cfg.above_mm, cfg.below_mm, cfg.level, cfg.alpha) == (2.0, 0.5, 3, 0.2)
    img, lumen = phantom(1.2)
    assert not segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM, config=cfg).detected
    r0, r1, c0, c1 = roi_box(lumen, MM, cfg) or (0, 0, 0, 0)
    bottom = int(np.flatnonzero(lumen.any(axis=1))[-1])
    cols = np.flatnonzero(lumen.any(axis=0))
    assert r0 == bottom - 25 and r1 == bottom + 8 and (c0, c1) == (cols[0], cols[-1] + 1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"alpha": -1.0}, "alpha"), ({"level": 0}, "level"), ({"sector_deg": 1.0}, "sector_deg"),
     ({"min_imt_mm": 2.0, "max_imt_mm": 1.0}, "min_imt_mm"), ({"below_mm": 0.0}, "below_mm"),
     ({"lumen_profile_mm": 0.1}, "lumen_profile_mm"), ({"li_search_mm": 0.7}, "li_search_mm"),
     ({"li_search_mm": 0.5, "lumen_profile_mm": 0.4}, "at most lumen_profile_mm")],
)
def test_bad_config_raises(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        IntimaConfig(**kwargs)  # type: ignore[arg-type]


def test_bad_input_raises() -> None:
    img, lumen = phantom(0.8)
    with pytest.raises(ValueError, match="uint8"):
        segment_intima_media(img.astype(float), lumen, mm_per_row=MM, mm_per_col=MM)
    with pytest.raises(ValueError, match="shape"):
        segment_intima_media(img, lumen[:-1], mm_per_row=MM, mm_per_col=MM)


def test_truly_positive_uses_the_centroid_column() -> None:
    im = np.zeros((3, 10, 10), dtype=bool)
    im[0, 8, 4] = True
    im[1, 8, 7] = True
    im[2, 8, 4] = True
    pos = truly_positive(np.array([1, 1, 0]), im, np.array([4.2, 4.0, 4.0]))
    assert pos.tolist() == [True, False, False]


@pytest.mark.parametrize("grow_mm", [0.1, -0.1])
def test_interface_from_the_image_corrects_a_mask_off_the_wall(grow_mm: float) -> None:
    """A lumen mask 0.1 mm too large (into the wall, as the segmenter's can be) or too small biases the IMT
    by about as much; with ``li_from_image`` the interface is placed on the image instead (the intima echo's
    peak on the thick wall of subject 3, the rise of the merged wall echo on the thin wall of subject 8) and
    the bias goes. On an exact mask it is harmless."""
    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.scan import SweepPlan, simulate_sweep

    plain, from_image, exact, rules = [], [], [], set()
    for subject in (3, 8):  # tuning subjects
        neck = SimNeck(subject, NeckConfig())
        n = round(abs(grow_mm) / neck.mm_per_row)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * n + 1, 2 * n + 1))
        change = cv2.dilate if grow_mm > 0 else cv2.erode
        for _, fr in simulate_sweep(neck, SweepPlan(frames=4, length_mm=12.0)):
            off = change(fr.truth.lumen_mask.astype(np.uint8), kernel).astype(bool)
            kw = {"mm_per_row": neck.mm_per_row, "mm_per_col": neck.mm_per_col}
            a = segment_intima_media(fr.image, off, **kw)
            b = segment_intima_media(fr.image, off, config=IntimaConfig(li_from_image=True), **kw)
            c = segment_intima_media(fr.image, fr.truth.lumen_mask, config=IntimaConfig(li_from_image=True), **kw)
            assert a.detected and b.detected and c.detected
            # The band spans the IMT measured, from the interface found on the image: inside a mask grown into
            # the wall, beyond a shrunk one; never into an exact mask (within 1.5 px at the centroid's column: the
            # outer edge follows each normal's own edge, the IMT the mean profile's).
            col = round(float(np.nonzero(off)[1].mean()))
            assert abs(b.im_mask[:, col].sum() * neck.mm_per_row - b.imt_mm) <= 1.5 * neck.mm_per_row
            if b.interface_mm < -neck.mm_per_row:
                assert (b.im_mask & off).any()
            assert not (c.im_mask & fr.truth.lumen_mask).any() or c.interface_mm < 0
            plain.append(a.imt_mm - fr.truth.imt_mm)
            from_image.append(b.imt_mm - fr.truth.imt_mm)
            exact.append(c.imt_mm - fr.truth.imt_mm)
            rules.add(b.interface_rule)
    assert abs(np.mean(plain)) > 0.05 and np.sign(np.mean(plain)) == -np.sign(grow_mm)  # the shifted mask's bias
    # On the echo model of 2026-12-17 (issue 12: darker tissue, coherent fascia) the image-placed interface's
    # bias is +0.037 / +0.042 mm for the grown / shrunk mask (+0.033 / +0.014 on the previous one).
    assert abs(np.mean(from_image)) < 0.045 and np.mean(np.abs(from_image)) < 0.07
    assert np.mean(np.abs(exact)) < 0.07
    assert rules == {"intima peak", "wall rise"}


def test_sweep_interfaces_take_the_neighbours_rule() -> None:
    from pipeline.intima import IntimaResult, sweep_interfaces

    def res(li: float, rule: str = "wall rise", detected: bool = True) -> IntimaResult:
        return IntimaResult(detected=detected, imt_mm=0.5, im_mask=np.zeros((2, 2), bool), interface_mm=li,
                            interface_rule=rule)

    flips = [res(0.02), res(0.10, "intima peak"), res(0.03), res(0.01), res(0.12, "intima peak"), res(0.03),
             res(0.0, "", detected=False), res(0.02)]
    steady = sweep_interfaces(flips, window=3)
    # the two frames that disagree with their neighbours' rule take those neighbours' median placement
    assert steady[1] == pytest.approx(0.02) and steady[4] == pytest.approx(0.025)
    # wall-rise frames take all their neighbours' median; the undetected frame keeps its own
    assert np.isfinite(steady[[0, 2, 3, 5, 7]]).all() and np.isnan(steady[6])
    # the analysis passes (detected, rule, offset) rather than whole results: the same answer
    as_tuples = sweep_interfaces([(r.detected, r.interface_rule, r.interface_mm) for r in flips], window=3)
    np.testing.assert_array_equal(as_tuples, steady)
    assert np.isnan(sweep_interfaces([res(0.02), res(0.10, "intima peak")], window=3)).all()  # too few
    one_rule = [res(0.10, "intima peak"), res(0.14, "intima peak"), res(0.09, "intima peak"), res(0.12, "intima peak")]
    assert np.isnan(sweep_interfaces(one_rule, window=3)).all()  # intima peaks throughout: each keeps its own


def test_a_fixed_interface_offset_is_used_as_given() -> None:
    img, lumen = phantom(0.7)
    free = segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM, config=IntimaConfig(li_from_image=True))
    fixed = segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM,
                                 config=IntimaConfig(li_from_image=True, li_fixed_mm=free.interface_mm + 0.05))
    assert fixed.detected and fixed.interface_rule == "sweep"
    assert fixed.interface_mm == pytest.approx(free.interface_mm + 0.05)
    assert fixed.imt_mm == pytest.approx(free.imt_mm - 0.05, abs=1e-9)


def _faint_intima_phantom(imt_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A wall whose intima-media is a faint band (no intima peak of its own) in front of a bright adventitia."""
    rr, cc = np.mgrid[0:260, 0:240]
    r = np.hypot((rr - 110.3) * MM, (cc - 120.6) * MM)
    inten = np.full(r.shape, 1.0)
    inten[r < 3.2] = 0.01
    inten[(r >= 3.2) & (r < 3.2 + imt_mm)] = 0.05
    inten[(r >= 3.2 + imt_mm) & (r < 3.2 + imt_mm + 0.7)] = 10.0
    grey = 255.0 / 50.0 * 10.0 * np.log10(np.maximum(ndi.gaussian_filter(inten, 1.3), 1e-6)) + 170.0
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8), r < 3.2


@pytest.mark.parametrize("imt_mm", [0.6, 0.7])
def test_wall_rise_threshold_stays_on_the_intimas_own_rise(imt_mm: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """With a mask short of the wall the interface is placed on the image; where half the wall echo's top lies
    above the intima's own level, the threshold falls to the intima's shoulder (IntimaConfig.li_shoulder_fraction)
    instead of landing on the adventitia's rise (docs/analysis.md, "Thin walls: the interface on the image")."""
    import pipeline.intima as intima

    img, lumen = _faint_intima_phantom(imt_mm)
    short = ndi.binary_erosion(lumen, iterations=2)  # 0.16 mm inside the lumen
    cfg = IntimaConfig(li_from_image=True)
    r = segment_intima_media(img, short, mm_per_row=MM, mm_per_col=MM, config=cfg)
    assert r.detected and r.interface_rule == "wall rise"
    assert abs(r.imt_mm - imt_mm) <= 0.05
    # Without the guards the crossing lies on the adventitia, is refused, and the mask's short edge is kept.
    monkeypatch.setattr(intima, "_rise_threshold",
                        lambda mean, s, start, top, ma, c, floor=0.0: c.li_rise_fraction * mean[top])
    bare = segment_intima_media(img, short, mm_per_row=MM, mm_per_col=MM, config=cfg)
    assert abs(bare.imt_mm - imt_mm) >= 0.08


def test_wall_rise_crossing_next_to_the_media_adventitia_edge_falls_back_to_the_wall_before_it() -> None:
    """The gap guard (IntimaConfig.li_rise_gap_mm): a profile climbing slowly through the intima-media, with no
    shoulder, into the adventitia's steep rise at 0.45 mm. Half the top is crossed 0.01 mm before that edge (an
    IMT of nothing); the guard takes half the highest level more than 0.2 mm before it, on the intima's rise."""
    from pipeline.intima import _rise_threshold

    s = np.arange(-0.3, 2.4 + 1e-9, 0.02)
    mean = np.interp(s, [-0.3, 0.0, 0.38, 0.52, 2.4], [10, 12, 45, 180, 180])
    top, ma = int(np.searchsorted(s, 0.52)), 0.45

    def crossing(**kw: float) -> float:
        level = _rise_threshold(mean, s, 0, top, ma, IntimaConfig(li_from_image=True, **kw))
        return float(s[np.flatnonzero(mean >= level)[0]])

    assert crossing(li_rise_gap_mm=0.0) > ma - 0.05  # unguarded: on the adventitia's rise
    assert crossing() < 0.1 and crossing(li_shoulder_fraction=0.0) < 0.1  # the gap guard alone does it


def test_sampling_then_measuring_is_the_one_frame_measurement() -> None:
    image, lumen = phantom(0.6, speckle_seed=3)
    for cfg in (IntimaConfig(), IntimaConfig(li_from_image=True)):
        whole = segment_intima_media(image, lumen, mm_per_row=MM, mm_per_col=MM, config=cfg)
        wall = sample_far_wall(image, lumen, mm_per_row=MM, mm_per_col=MM, config=cfg)
        assert isinstance(wall, FarWall)
        parts = measure_far_wall(wall, cfg)
        assert whole.detected and parts.imt_mm == whole.imt_mm and parts.interface_rule == whole.interface_rule
        assert np.array_equal(parts.im_mask, whole.im_mask) and np.array_equal(parts.echo_mask, whole.echo_mask)
        # its own mean profile, given, is the same measurement
        again = measure_far_wall(wall, cfg, profile=wall.profile)
        assert again.imt_mm == pytest.approx(whole.imt_mm, abs=1e-9)
    with pytest.raises(ValueError, match="profile of"):
        measure_far_wall(wall, profile=np.zeros(len(wall.s) - 1))
    # a frame that fails before its interfaces gives its result at once
    failed = sample_far_wall(image, np.zeros_like(lumen), mm_per_row=MM, mm_per_col=MM)
    assert isinstance(failed, IntimaResult) and not failed.detected and failed.reason == "no CCA mask"


def test_sampling_deeper_into_the_lumen_only_lengthens_the_profile() -> None:
    """lumen_profile_mm lengthens the profile towards the lumen (carotid realism's far-wall profiles); with the
    rise rule's levels measured from black (li_rise_floor off) the interfaces, the IMT and the mask stay as they
    were. With the floor on, the lumen's level is the lowest of the sampled lumen part, so it may move."""
    image, lumen = phantom(0.5, speckle_seed=5)
    for li_from_image in (False, True):
        base = IntimaConfig(li_from_image=li_from_image, lumen_profile_mm=0.3, li_rise_floor=False)
        a = sample_far_wall(image, lumen, mm_per_row=MM, mm_per_col=MM, config=base)
        deep = IntimaConfig(li_from_image=li_from_image, lumen_profile_mm=1.0, li_rise_floor=False)
        b = sample_far_wall(image, lumen, mm_per_row=MM, mm_per_col=MM, config=deep)
        assert isinstance(a, FarWall) and isinstance(b, FarWall)
        assert a.s[0] == pytest.approx(-0.3) and b.s[0] == pytest.approx(-1.0)
        np.testing.assert_allclose(b.profile[-len(a.s):], a.profile, atol=1e-3)
        ra, rb = measure_far_wall(a, base), measure_far_wall(b, deep)
        assert ra.detected and rb.imt_mm == pytest.approx(ra.imt_mm, abs=1e-6)
        assert rb.interface_rule == ra.interface_rule and np.array_equal(ra.im_mask, rb.im_mask)
    assert IntimaConfig().lumen_profile_mm == 1.0 and IntimaConfig().li_rise_floor


def _hazy_lumen_phantom(imt_mm: float, lumen_echo: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`phantom` (no speckle) with the lumen's echo set: 0.0007 is as dark as real lumens (grey ~9),
    0.05 a hazy one (grey ~104, high gain or a low dynamic range)."""
    rr, cc = np.mgrid[0:260, 0:240]
    r = np.hypot((rr - 110.3) * MM, (cc - 120.6) * MM)
    inten = np.full(r.shape, 1.0)
    inten[r < 3.2] = lumen_echo
    inten[(r >= 3.2) & (r < 3.32)] = 6.0
    inten[(r >= 3.32) & (r < 3.2 + imt_mm)] = 0.3
    inten[(r >= 3.2 + imt_mm) & (r < 3.2 + imt_mm + 0.7)] = 10.0
    grey = 255.0 / 50.0 * 10.0 * np.log10(np.maximum(ndi.gaussian_filter(inten, 1.3), 1e-6)) + 170.0
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8), r < 3.2


@pytest.mark.parametrize("imt_mm", [0.4, 0.6])
def test_wall_rise_levels_are_measured_from_the_lumens_own_grey(imt_mm: float) -> None:
    """IntimaConfig.li_rise_floor: with a mask 0.24 mm short of the wall, the interface is placed on the image by
    the rise rule. Under a dark lumen the floor changes nothing that matters; under a hazy lumen, half the wall
    echo's top from black lies on the lumen's haze itself, and the levels taken from the lumen's grey put the
    interface much nearer the wall (docs/analysis.md, "The lumen's own grey")."""
    def error(lumen_echo: float, floor: bool) -> float:
        img, lumen = _hazy_lumen_phantom(imt_mm, lumen_echo)
        short = ndi.binary_erosion(lumen, iterations=3)
        r = segment_intima_media(img, short, mm_per_row=MM, mm_per_col=MM,
                                 config=IntimaConfig(li_from_image=True, li_rise_floor=floor))
        assert r.detected and r.interface_rule == "wall rise"
        return r.imt_mm - imt_mm

    assert abs(error(0.0007, True) - error(0.0007, False)) <= 0.02
    hazy_black, hazy_floor = error(0.05, False), error(0.05, True)
    assert hazy_black >= 0.25 and abs(hazy_floor) <= 0.5 * abs(hazy_black)


def test_sweep_profiles_average_the_neighbours_within_the_window() -> None:
    from types import SimpleNamespace

    walls = [SimpleNamespace(profile=np.full(4, float(k))) for k in range(6)]
    walls[2] = None  # a frame without a sampled wall: skipped, and given no profile
    out = sweep_profiles(walls, frames=1)  # type: ignore[arg-type]
    assert out[2] is None
    assert out[0] == pytest.approx(np.full(4, 0.5))  # frames 0 and 1
    assert out[1] == pytest.approx(np.full(4, 0.5))  # 0, 1 (2 has none)
    assert out[4] == pytest.approx(np.full(4, 4.0))  # 3, 4, 5
    # probe positions: a neighbour farther than the window ends the walk on that side
    pos = np.array([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [1.5, 0, 0], [9.0, 0, 0], [9.5, 0, 0]], float)
    out = sweep_profiles(walls, pos, frames=3, window_mm=1.2)  # type: ignore[arg-type]
    assert out[3] == pytest.approx(np.full(4, 2.0))  # 1, 3 (2 none, 4 too far)
    assert out[4] == pytest.approx(np.full(4, 4.5))  # 4, 5
    lone = sweep_profiles(walls[:1], frames=3)  # type: ignore[arg-type]
    assert lone == [None]  # no neighbour: the frame keeps its own profile
    with pytest.raises(ValueError, match="frames >= 0"):
        sweep_profiles(walls, frames=-1)  # type: ignore[arg-type]


def test_averaged_profiles_steady_a_simulated_sweep() -> None:
    """A simulated sweep (tuning subject, 15 frames over 10 mm) measured inside its truth masks shrunk by a
    pixel (so the interface is found on the image, as with the segmenter's): on each frame's own profile the
    IMT scatters with the speckle; on the neighbours' mean profile it scatters less and lies nearer the truth.
    (Its spread, measured when written: 0.45x here, 0.20-0.58x on subjects 3, 5, 8 and 21.)"""
    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.scan import SweepPlan, simulate_sweep

    neck = SimNeck(13, NeckConfig())
    frames, masks, truth = [], [], []
    for _, fr in simulate_sweep(neck, SweepPlan(frames=15, length_mm=10.0)):
        frames.append(fr.image)
        masks.append(ndi.binary_erosion(fr.truth.lumen_mask))
        truth.append(fr.truth.imt_mm)
    kw = dict(mm_per_row=neck.mm_per_row, mm_per_col=neck.mm_per_col, config=IntimaConfig(li_from_image=True))
    own = np.array([r.imt_mm for r in segment_sweep(frames, masks, **kw)]) - truth  # type: ignore[arg-type]
    avg = np.array([r.imt_mm for r in segment_sweep(frames, masks, profile_frames=3, **kw)]) - truth  # type: ignore[arg-type]
    assert np.isfinite(own).all() and np.isfinite(avg).all()
    assert np.std(avg) < 0.7 * np.std(own)
    assert np.mean(np.abs(avg)) < np.mean(np.abs(own))  # (a subject's bias stays: on 3, 0.063 -> 0.065 mm)
    with pytest.raises(ValueError, match="differ in number or shape"):
        segment_sweep(frames, masks[:-1], mm_per_row=neck.mm_per_row, mm_per_col=neck.mm_per_col)


def test_real_frames_imt_barely_moves_with_a_hazier_display(momot_dir: Path) -> None:
    """The held-out real frames (the segmenter's masks, made once) measured as shown and with a haze lifted into
    their dark end (g -> g + 30 (1 - g/255): a higher gain or a lower dynamic range). A wall does not change with
    the display; with the rise rule's levels taken from the lumen's own grey the IMT moves 0.015 mm on average and
    99 % of frames stay measured (from black: 0.053 mm and 90 %; scripts/experiments/real_display.py)."""
    from pipeline.segment import Segmenter
    from pipeline.train.realdata import load_momot

    f = load_momot(momot_dir, split="val")
    images = [np.asarray(im) for im in f.images]
    masks = [np.asarray(m, dtype=bool) for m in Segmenter.load().predict_batch(images)]
    cfg = IntimaConfig(li_from_image=True)

    def imts(imgs: list[np.ndarray]) -> np.ndarray:
        return np.array([r.imt_mm if r.detected else np.nan for r in
                         (segment_intima_media(im, m, mm_per_row=0.055, mm_per_col=0.055, config=cfg)
                          for im, m in zip(imgs, masks, strict=True))])

    base = imts(images)
    hazy = imts([np.clip(np.rint(im + 30.0 * (1.0 - im / 255.0)), 0, 255).astype(np.uint8) for im in images])
    both = np.isfinite(base) & np.isfinite(hazy)
    assert np.isfinite(hazy).mean() >= 0.95 and both.sum() >= 0.9 * len(images)
    assert np.mean(np.abs(hazy - base)[both]) < 0.03


# (wall mm, how far the mask reaches into it, px at 0.08 mm) where a mask grown into the wall lost the wall
CASES_INTO_THE_WALL = [(0.5, 3), (0.5, 4), (0.5, 5), (0.6, 3), (0.6, 4), (0.6, 5), (0.6, 6), (0.8, 3), (0.8, 4),
                       (0.8, 5), (0.8, 6)]


def test_a_mask_reaching_into_the_wall_is_measured_from_further_inside() -> None:
    """A lumen mask grown 0.24-0.48 mm into the wall (a generous outline) covers the intima, so from its edge the
    wall reads too thin, too faint or with no interface on the image. ``mask_pullback_mm`` measures such a frame
    once more from 0.3 mm inside the mask: every case then reads within 0.03 mm of the truth. Without it most
    are refused or read 0.2-0.6 mm too thin; on an exact mask nothing changes."""
    on, off = IntimaConfig(li_from_image=True), IntimaConfig(li_from_image=True, mask_pullback_mm=0.0)
    lost = 0
    for imt, n in CASES_INTO_THE_WALL:
        img, lumen = phantom(imt)
        grown = cv2.dilate(lumen.astype(np.uint8),
                           cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * n + 1, 2 * n + 1))).astype(bool)
        a = segment_intima_media(img, grown, mm_per_row=MM, mm_per_col=MM, config=on)
        b = segment_intima_media(img, grown, mm_per_row=MM, mm_per_col=MM, config=off)
        assert a.detected and abs(a.imt_mm - imt) < 0.03, (imt, n, a.reason, a.imt_mm)
        assert a.interface_rule in ("intima peak", "wall rise") and a.interface_mm < -0.2  # inside the mask
        assert (a.im_mask & grown).any()  # the band starts inside the mask, where the wall is
        lost += (not b.detected) or abs(b.imt_mm - imt) > 0.1
    assert lost >= 8
    kept = {0.3: 0, 0.0: 0}  # speckled: a mask 0.24 mm into the wall kept 4 of 6 frames per wall, now all
    for imt in (0.3, 0.5, 0.8):
        for seed in range(6):
            img, lumen = phantom(imt, speckle_seed=seed)
            grown = cv2.dilate(lumen.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))) > 0
            for pb in kept:
                r = segment_intima_media(img, grown, mm_per_row=MM, mm_per_col=MM,
                                         config=IntimaConfig(li_from_image=True, mask_pullback_mm=pb))
                kept[pb] += r.detected and abs(r.imt_mm - imt) < 0.2
    assert kept[0.3] == 18 and kept[0.0] <= 12
    img, lumen = phantom(0.6)
    x = segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM, config=on)
    y = segment_intima_media(img, lumen, mm_per_row=MM, mm_per_col=MM, config=off)
    assert x.detected and x.imt_mm == y.imt_mm and x.interface_mm == y.interface_mm
    with pytest.raises(ValueError, match="mask_pullback_mm"):
        IntimaConfig(mask_pullback_mm=0.8)  # beyond 0.6 mm


def test_the_experts_generous_masks_keep_their_frames(momot_dir: Path) -> None:
    """On the held-out real frames the experts' outlines reach into the far wall on some frames (one reads an IMT
    of 0.01 mm from its edge). Measured once more from 0.3 mm inside, 99 % of frames are measured (97 % without)."""
    from pipeline.train.realdata import load_momot

    f = load_momot(momot_dir, split="val")

    def share(cfg: IntimaConfig) -> float:
        return float(np.mean([segment_intima_media(np.asarray(im), np.asarray(m, dtype=bool), mm_per_row=0.055,
                                                   mm_per_col=0.055, config=cfg).detected
                              for im, m in zip(f.images, f.masks, strict=True)]))

    assert share(IntimaConfig(li_from_image=True)) >= 0.98
    assert share(IntimaConfig(li_from_image=True, mask_pullback_mm=0.0)) < 0.98
