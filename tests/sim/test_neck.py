"""The simulated neck: determinism, anatomy ranges, truth against the image, speckle coherence, physiology."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from device.sim.anatomy import SubjectParams
from device.sim.bmode import ImageConfig
from device.sim.neck import NeckConfig, SimNeck, patient_placement
from device.sim.physiology import PhysiologyConfig, PhysiologyParams, distension_waveform

STILL = PhysiologyConfig(heartbeat=False, breathing=False, drift=False, swallow_times_s=())
SMALL = ImageConfig(depth_mm=32.0, width_mm=24.0, mm_per_row=0.1, mm_per_col=0.1, n_lines=128)


def over_cca(neck: SimNeck, y_mm: float = 0.0, dx_mm: float = 0.0, indentation_mm: float = 5.0) -> np.ndarray:
    pose = neck.home_pose(indentation_mm)
    cx, _ = neck.subject.cca_centre(y_mm)
    pose[:3, 3] += [float(cx) + dx_mm, y_mm, 0.0]
    return pose


def test_same_seed_same_frame_and_threads_do_not_matter() -> None:
    a = SimNeck(3, NeckConfig(image=SMALL, render_threads=1))
    b = SimNeck(3, NeckConfig(image=SMALL, render_threads=2))
    pose = over_cca(a)
    fa, fb = a.render(pose, 1.25), b.render(pose, 1.25)
    assert np.array_equal(fa.image, fb.image)
    assert np.array_equal(fa.truth.lumen_mask, fb.truth.lumen_mask)
    assert fa.truth.imt_mm == fb.truth.imt_mm
    # Another noise seed changes only the electronic noise, not the anatomy or the speckle.
    c = SimNeck(3, NeckConfig(image=SMALL, noise_seed=9)).render(pose, 1.25)
    assert not np.array_equal(c.image, fa.image)
    assert np.corrcoef(c.image.ravel(), fa.image.ravel())[0, 1] > 0.97


def test_subjects_differ_and_stay_in_physiological_ranges() -> None:
    subjects = [SubjectParams.from_seed(i) for i in range(60)]
    a, b = subjects[0], subjects[1]
    for name, value in vars(a).items():
        if name in ("subject", "texture_phases"):
            continue
        assert value != getattr(b, name), f"{name} does not vary between subjects"
    ys = np.linspace(-40, 40, 81)
    for s in subjects:
        assert 5.5 <= 2 * s.lumen_radius_mm <= 8.0
        _, z = s.cca_centre(ys)
        assert z.min() >= 12.0 and z.max() <= 25.0
        imt = s.imt_at(ys)
        assert imt.min() >= 0.3 and imt.max() <= 1.5
        assert 4.0 <= float(s.contact_force_n(5.0)) <= 9.0
    rng = np.random.default_rng(0)
    for _ in range(30):
        p = PhysiologyParams.draw(rng)
        assert 50 <= p.heart_rate_bpm <= 100 and 0.05 <= p.distension <= 0.12
        assert 0.2 <= p.breath_rate_hz <= 0.3 and 0.5 <= p.breath_amplitude_mm <= 2.0


def test_truth_masks_agree_with_anatomy_and_image() -> None:
    neck = SimNeck(5, NeckConfig(image=SMALL, physiology=STILL))
    pose = over_cca(neck, dx_mm=2.0, indentation_mm=3.0)
    frame = neck.render(pose, 0.5)
    t = frame.truth
    assert t.visible and t.area_px > 0
    expected_px = np.pi * neck.subject.lumen_radius_mm**2 / (neck.mm_per_row * neck.mm_per_col)
    assert t.area_px == pytest.approx(expected_px, rel=0.08)
    # Centroid column: the CCA is 2 mm to the left of the image centre (probe moved +2 mm in x).
    cols = neck.image_shape[1]
    assert t.centroid_rc[1] == pytest.approx((cols - 1) / 2 - 2.0 / neck.mm_per_col, abs=1.5)
    x0, y0, x1, y1 = t.box
    assert x0 < t.centroid_rc[1] < x1 and y0 < t.centroid_rc[0] < y1
    # The lumen is dark in the image, the wall around it bright, and the IM mask lies just below the lumen.
    inner = cv2.erode(t.lumen_mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    ring = cv2.dilate(t.lumen_mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool) & ~t.lumen_mask
    assert frame.image[inner].mean() < 0.3 * frame.image[ring].mean()
    col = round(t.centroid_rc[1])
    im_rows = np.nonzero(t.im_mask[:, col])[0]
    lumen_rows = np.nonzero(t.lumen_mask[:, col])[0]
    assert im_rows.min() == lumen_rows.max() + 1  # the far wall starts right below the lumen
    assert np.nonzero(t.im_mask)[0].min() > t.centroid_rc[0]  # and only the far (deep) wall is marked
    assert t.imt_mm == pytest.approx(t.imt_anatomical_mm, rel=0.15)


def test_far_wall_double_line_at_the_true_thickness() -> None:
    # A subject with a thick intima-media complex, imaged with the default probe.
    subject = next(i for i in range(200) if SubjectParams.from_seed(i).imt_mm > 1.0)
    neck = SimNeck(subject, NeckConfig(physiology=STILL, image=ImageConfig(speckle_reduction=0.0)))
    frame = neck.render(over_cca(neck), 0.2)
    t = frame.truth
    col = round(t.centroid_rc[1])
    band = slice(col - 6, col + 7)
    profile = frame.image[:, band].astype(float).mean(axis=1)
    im_rows = np.nonzero(t.im_mask[:, band].any(axis=1))[0]
    top, bottom = im_rows.min(), im_rows.max() + 1  # lumen-intima and media-adventitia interfaces (rows)
    px = neck.mm_per_row
    assert (bottom - top) * px == pytest.approx(t.imt_mm, abs=1.5 * px)
    intima_peak = profile[top - 2 : top + 4].max()
    media_min = profile[top + 3 : bottom].min()
    adventitia_peak = profile[bottom : bottom + 8].max()
    lumen_level = profile[top - 15 : top - 5].mean()
    assert intima_peak > 1.6 * media_min and adventitia_peak > 1.6 * media_min
    assert lumen_level < media_min
    # Leading edge of the adventitia echo (half-way between the media dip and the peak) at the true boundary.
    seg = profile[top + 3 : bottom + 8]
    k0 = int(np.argmin(seg[: bottom - top - 3]))
    half = 0.5 * (seg[k0] + seg[k0:].max())
    edge = top + 3 + k0 + int(np.argmax(seg[k0:] >= half))
    assert abs(edge - bottom) * px <= 0.25


def test_sub_millimetre_shift_gives_correlated_frames_and_recoverable_flow() -> None:
    neck = SimNeck(2, NeckConfig(image=SMALL, physiology=STILL))
    pose = over_cca(neck)
    a = neck.render(pose, 0.0).image
    along = pose.copy()
    along[1, 3] += 0.15  # out of plane: one frame at 4.5 mm/s and 30 Hz
    b = neck.render(along, 0.0).image
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.85
    lateral = pose.copy()
    lateral[0, 3] += 0.3  # in plane: the image content moves 3 px to the left
    c = neck.render(lateral, 0.0).image
    flow = cv2.calcOpticalFlowFarneback(a, c, None, 0.5, 3, 21, 5, 7, 1.5, 0)
    roi = (slice(40, 260), slice(30, 210))
    assert np.median(flow[roi][..., 0]) == pytest.approx(-0.3 / neck.mm_per_col, abs=0.4)
    assert abs(np.median(flow[roi][..., 1])) < 0.4
    back = np.roll(c, 3, axis=1)
    assert np.corrcoef(a[:, 10:-10].ravel(), back[:, 10:-10].ravel())[0, 1] > 0.9
    # No motion: exactly the same image, so exactly zero flow.
    again = neck.render(pose, 0.0).image
    assert np.array_equal(a, again)


def test_truth_area_shows_the_heartbeat_period() -> None:
    physiology = PhysiologyConfig(heartbeat=True, breathing=False, drift=False, swallow_times_s=())
    neck = SimNeck(7, NeckConfig(image=ImageConfig(depth_mm=30, width_mm=20, mm_per_row=0.1, mm_per_col=0.1,
                                                   n_lines=64), physiology=physiology))
    pose = over_cca(neck, indentation_mm=3.0)
    fps = 30.0
    times = np.arange(0, 8.0, 1 / fps)
    area = np.array([neck.render(pose, float(t)).truth.area_px for t in times], dtype=float)
    spectrum = np.abs(np.fft.rfft(area - area.mean()))
    freqs = np.fft.rfftfreq(len(area), 1 / fps)
    peak = freqs[1:][np.argmax(spectrum[1:])]
    hr_hz = neck.physiology.params.heart_rate_bpm / 60.0
    assert peak == pytest.approx(hr_hz, rel=0.1)
    swing = area.max() / area.min() - 1.0
    assert swing == pytest.approx((1 + neck.physiology.params.distension) ** 2 - 1, rel=0.3)


def test_waveform_has_systolic_upstroke_and_returns_to_diastole() -> None:
    p = np.linspace(0, 1, 1001)
    w = distension_waveform(p)
    assert w[0] == pytest.approx(0, abs=1e-6) and w[-1] == pytest.approx(0, abs=1e-3)
    assert 0.08 <= p[np.argmax(w)] <= 0.2
    assert w.max() == pytest.approx(1.0, abs=1e-6)


def test_breathing_and_swallow_move_the_neck() -> None:
    neck = SimNeck(4, NeckConfig(image=SMALL, physiology=PhysiologyConfig(drift=False, swallow_times_s=(10.0,))))
    t = np.arange(0, 9.5, 0.05)
    d = np.array([neck.physiology.displacement_mm(float(x)) for x in t])
    p2p = np.linalg.norm(d.max(0) - d.min(0))
    assert 0.4 <= p2p <= 2.1
    swallow = np.array([neck.physiology.displacement_mm(float(x)) for x in np.arange(10.0, 11.0, 0.02)])
    assert np.linalg.norm(swallow - d[0], axis=1).max() >= 2.5


def test_contact_force_and_vein_collapse() -> None:
    neck = SimNeck(6, NeckConfig(image=SMALL, physiology=STILL))
    forces = [neck.force_n(over_cca(neck, indentation_mm=i), 0.0) for i in (-1.0, 0.0, 2.0, 4.0, 5.0, 7.0)]
    assert forces[0] == 0.0 and forces[1] == 0.0
    assert all(b > a for a, b in itertools.pairwise(forces[1:]))
    assert 4.0 <= forces[4] <= 9.0
    light = neck.render(over_cca(neck, indentation_mm=1.0), 0.0).truth
    hard = neck.render(over_cca(neck, indentation_mm=8.5), 0.0).truth
    assert hard.force_n > 10.0
    assert hard.ijv_depth_axis_mm < 0.3 * light.ijv_depth_axis_mm  # the vein collapses ...
    assert hard.area_px > 0.85 * light.area_px  # ... before the artery does
    lifted = neck.render(over_cca(neck, indentation_mm=-2.0), 0.0)
    assert lifted.truth.force_n == 0.0 and lifted.image.mean() < 2.0 and not lifted.truth.visible


def test_patient_placement_puts_the_skin_under_the_home_probe() -> None:
    home = np.eye(4)
    home[:3, 3] = [0.0, 0.0, 180.0]
    placement = patient_placement(home, indentation_mm=5.0)
    neck = SimNeck(1, NeckConfig(image=SMALL, physiology=STILL), base_from_patient=placement)
    assert neck.force_n(home, 0.0) == pytest.approx(float(neck.subject.contact_force_n(5.0)), rel=1e-6)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ImageConfig(depth_mm=-1),
        lambda: ImageConfig(mm_per_row=0),
        lambda: ImageConfig(frequency_mhz=50),
        lambda: NeckConfig(render_threads=0),
        lambda: PhysiologyConfig(swallow_interval_s=0),
        lambda: SimNeck(-3),
        lambda: patient_placement(np.eye(3)),
    ],
)
def test_bad_parameters_raise_clear_errors(make) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=r"must|shape"):
        make()


def test_bad_pose_or_time_raise() -> None:
    neck = SimNeck(0, NeckConfig(image=SMALL))
    with pytest.raises(ValueError, match="4x4"):
        neck.render(np.full((4, 4), np.nan), 0.0)
    with pytest.raises(ValueError, match="rotation"):
        neck.render(np.diag([2.0, 1.0, 1.0, 1.0]), 0.0)
    with pytest.raises(ValueError, match="t_s"):
        neck.render(np.eye(4), -1.0)


def test_dark_tissue_bright_smooth_fascia_and_a_clean_far_wall() -> None:
    """The echo model of issue 12: most of a frame is as dark as real frames (no echo shows as grey 1, their
    floor), the interfaces are bright, and no fascia line crosses the lumen, whose haze leaves the far wall's
    lumen-intima interface clean."""
    neck = SimNeck(1003)
    frame = neck.render(over_cca(neck), 1.0)
    img, t = frame.image, frame.truth
    assert img.min() == ImageConfig().black_level == 1
    assert np.mean(img < 20) > 0.62  # real frames: 0.69-0.82 (0.62 before the change)
    assert np.percentile(img, 99.5) > 150  # specular fascia and walls
    core = cv2.erode(t.lumen_mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.percentile(img[core], 95) < 60  # no bright line across the lumen
    rows = np.nonzero(t.lumen_mask[:, round(t.centroid_rc[1])])[0]
    r_mid = (rows.min() + rows.max()) // 2
    cols = slice(round(t.centroid_rc[1]) - 8, round(t.centroid_rc[1]) + 9)
    near_half = img[rows.min() + 3 : r_mid, cols].astype(float).mean()
    far_half = img[r_mid : rows.max() - 3, cols].astype(float).mean()
    assert far_half < near_half  # the haze is on the near side
    lifted = neck.render(over_cca(neck, indentation_mm=-2.0), 0.0)
    assert (lifted.image == 1).all()  # no contact, no echo: the display floor


def test_the_far_walls_echo_spreads_into_the_lumen_no_more_than_on_real_frames() -> None:
    """carotid realism's far_wall_haze (docs/simulator.md, "The far wall"): the real frames' median is 8.7 grey
    levels (10-90 %: 3.7-36.5); the 0.36 mm pulse gave 28.4 over 60 frames, which made the lumen-intima interface
    placed on the image too deep on real frames. With the 0.25 mm pulse: 16.3. Six frames of three held-out
    subjects must stay below 22, between the two."""
    from pipeline.image_stats import image_stats

    haze = []
    for subject in (1000, 1004, 1007):
        neck = SimNeck(subject)
        for k, t_s in enumerate((0.3, 0.9)):
            frame = neck.render(over_cca(neck, y_mm=-6.0 + 12.0 * k), t_s)
            haze.append(image_stats(frame.image, frame.truth.lumen_mask, mm_per_row=neck.mm_per_row,
                                    mm_per_col=neck.mm_per_col).far_wall_haze)
    assert float(np.median(haze)) < 22.0, haze


def test_the_image_alone_is_the_rendered_frame_s_image() -> None:
    # The console's simulated scanner renders without the truth (device.sim.scanner): the same pixels.
    neck = SimNeck(4, NeckConfig(image=SMALL, render_threads=1))
    pose = over_cca(neck, y_mm=3.0)
    for t in (0.0, 0.37, 2.5):
        assert np.array_equal(neck.render_image(pose, t), neck.render(pose, t).image)
    with pytest.raises(ValueError, match="t_s"):
        neck.render_image(pose, float("nan"))
