"""Longitudinal IMT: a synthetic double-line wall with known interfaces, simulated longitudinal views with exact
truth (subjects >= 1000, not used for tuning), burned-in annotations, contour files and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.imt_longitudinal import (
    LongitudinalConfig,
    annotation_mask,
    imt_from_contours,
    measure_longitudinal_imt,
    read_points,
    write_points,
)

MM = 0.06


def phantom(imt_mm: float, *, rows=420, cols=500, slope=0.04, seed=0, text=False, jugular=False,
            wall_gain=None, bone=False):
    """A B-mode-like longitudinal image: tissue, near wall, dark lumen, intima line, media, adventitia.

    The wall is built in linear amplitude, blurred by a Gaussian PSF (0.3 mm axial FWHM), given speckle and
    log-compressed over 50 dB, like a scanner image. ``jugular`` puts a vein (a dark band with bright walls)
    above the artery's near wall, ``wall_gain`` (cols,) scales the far wall's echoes per column (a faint stretch),
    ``bone`` a bright surface with an acoustic shadow 6 mm under the far wall. Returns (image uint8, LI row
    per column, MA row per column).
    """
    rng = np.random.default_rng(seed)
    z = np.arange(rows)[:, None] * MM
    c = np.arange(cols)[None, :]
    li = 14.0 + slope * c * MM  # mm, depth of the lumen-intima interface per column
    ma = li + imt_mm
    g = 1.0 if wall_gain is None else np.asarray(wall_gain, dtype=np.float64)[None, :]
    amp = np.full((rows, cols), 0.25)
    if jugular:
        amp = np.where((z > li - 11.5) & (z < li - 11.0), 2.0, amp)  # the vein's near wall
        amp = np.where((z >= li - 11.0) & (z < li - 7.5), 0.03, amp)  # the vein's lumen
        amp = np.where((z >= li - 7.5) & (z < li - 7.2), 2.5, amp)  # its far wall
    amp = np.where((z > li - 6.5) & (z < li - 6.0), 2.0, amp)  # near wall
    amp = np.where((z >= li - 6.0) & (z < li), 0.03, amp)  # lumen
    amp = np.where((z >= li) & (z < li + 0.12), 2.2 * g, amp)  # intima echo
    amp = np.where((z >= li + 0.12) & (z < ma), 0.12, amp)  # media
    amp = np.where((z >= ma) & (z < ma + 0.7), 3.0 * g, amp)  # adventitia
    if bone:
        amp = np.where((z >= ma + 6.0) & (z < ma + 6.6), 6.0, amp)
        amp = np.where(z >= ma + 6.6, 0.005, amp)
    speckle = np.abs(rng.normal(size=amp.shape) + 1j * rng.normal(size=amp.shape)) / np.sqrt(2)
    env = cv2.GaussianBlur((amp * speckle).astype(np.float32), (0, 0), sigmaX=0.3 / MM, sigmaY=0.127 / MM)
    db = 20 * np.log10(np.maximum(env, 1e-4) / env.max())
    img = np.clip((db + 50) / 50 * 255, 0, 255).astype(np.uint8)
    if text:
        cv2.putText(img, "CCA LONG  IMT", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 255, 1, cv2.LINE_AA)
        for x in (150, 320):
            cv2.drawMarker(img, (x, int(li[0, x] / MM)), 255, cv2.MARKER_CROSS, 11, 1)
    return img, (li / MM)[0], (ma / MM)[0]


@pytest.mark.parametrize("imt", [0.45, 0.7, 1.1])
def test_synthetic_wall_known_interfaces(imt):
    img, li, ma = phantom(imt, seed=int(imt * 100))
    res = measure_longitudinal_imt(img, MM, config=LongitudinalConfig(segment_mm=None))
    assert res.detected, res.reason
    assert len(res.columns) > 0.5 * img.shape[1]
    assert abs(res.imt_mean_mm - imt) < 0.12
    # the traced interfaces lie on the true ones (within 0.15 mm)
    assert np.median(np.abs(res.li_rows - li[res.columns])) * MM < 0.15
    assert np.median(np.abs(res.ma_rows - ma[res.columns])) * MM < 0.15
    assert res.imt_max_mm >= res.imt_mean_mm


def test_annotations_are_masked_and_columns_under_calipers_skipped():
    img, _li, _ma = phantom(0.7, seed=3, text=True)
    res = measure_longitudinal_imt(img, MM)
    assert res.detected
    assert res.annotation_mask[15:30, 10:150].any()  # the text
    assert not np.isin([150, 320], res.columns).any()  # no measurement right under a caliper cross
    assert abs(res.imt_mean_mm - 0.7) < 0.12
    clean = measure_longitudinal_imt(phantom(0.7, seed=3)[0], MM)
    assert abs(res.imt_mean_mm - clean.imt_mean_mm) < 0.05
    # tissue alone (blurred by the PSF) is not taken for annotation
    assert annotation_mask(phantom(0.7, seed=4)[0].astype(np.float32)).mean() < 0.002


def test_colour_calipers_are_ignored():
    img, _li, _ma = phantom(0.9, seed=5)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    cv2.line(bgr, (100, 200), (300, 260), (0, 255, 255), 1)  # a yellow measurement line across the image
    res = measure_longitudinal_imt(bgr, MM)
    assert res.detected and abs(res.imt_mean_mm - 0.9) < 0.12


def test_no_artery_no_measurement():
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.integers(20, 60, (300, 300)).astype(np.uint8), (0, 0), 2)
    res = measure_longitudinal_imt(noise, 0.08)
    assert not res.detected and res.reason and np.isnan(res.imt_mean_mm)
    assert len(res.li_points) == 0


def test_segment_option_limits_the_measured_length():
    img, _li, _ma = phantom(0.6, seed=6)
    full = measure_longitudinal_imt(img, MM, config=LongitudinalConfig(segment_mm=None))
    part = measure_longitudinal_imt(img, MM)  # the default: 10 mm, as clinicians measure
    assert (part.columns[-1] - part.columns[0]) * MM <= 10.0 + MM
    assert part.segment_end_mm - part.segment_start_mm == pytest.approx(10.0, abs=2 * MM)
    assert len(part.columns) < len(full.columns)
    assert 0.3 < part.quality <= 1.0


def test_traces_are_continuous_curves():
    """The interfaces are whole curves: no jumps of several pixels between neighbouring columns."""
    for seed, imt in ((11, 0.5), (12, 0.8)):
        img, li, _ma = phantom(imt, seed=seed)
        res = measure_longitudinal_imt(img, MM, config=LongitudinalConfig(segment_mm=None))
        assert res.detected, res.reason
        step = np.abs(np.diff(res.li_rows)) * MM
        assert step.max() < 0.05, step.max()
        assert np.abs(np.diff(res.ma_rows)).max() * MM < 0.05
        assert np.max(np.abs(res.li_rows - li[res.columns])) * MM < 0.2


def test_a_vein_above_the_artery_does_not_take_the_far_wall():
    """A jugular vein above the CCA makes the artery's near wall look like the far wall of a vessel."""
    img, li, _ma = phantom(0.6, seed=13, jugular=True)
    res = measure_longitudinal_imt(img, MM)
    assert res.detected, res.reason
    assert np.median(np.abs(res.li_rows - li[res.columns])) * MM < 0.15
    assert abs(res.imt_mean_mm - 0.6) < 0.12


def test_the_segment_is_where_the_far_wall_is_clearest():
    gain = np.where(np.arange(500) < 250, 0.12, 1.0)  # the left half of the far wall barely echoes
    img, _li, _ma = phantom(0.7, seed=14, slope=0.0, wall_gain=gain)
    res = measure_longitudinal_imt(img, MM)
    assert res.detected, res.reason
    assert res.segment_start_mm >= 250 * MM - 1.0
    assert abs(res.imt_mean_mm - 0.7) < 0.12


def test_an_unclear_far_wall_is_refused_with_a_reason():
    img, _li, _ma = phantom(0.7, seed=15, wall_gain=np.full(500, 0.06))
    res = measure_longitudinal_imt(img, MM)
    assert not res.detected and np.isnan(res.imt_mean_mm)
    assert res.reason


def test_a_vein_over_an_unclear_far_wall_is_refused_not_measured():
    """The artery's far wall is there but its double line is not clear enough; the vein's far wall above the
    artery's lumen is a clear bright line under a dark band. It is the near side of the artery's lumen, so the
    image is refused, never measured on it (it was, on the vein's wall 7.5 mm above the far wall)."""
    img, _li, _ma = phantom(0.7, seed=15, wall_gain=np.full(500, 0.06), jugular=True)
    res = measure_longitudinal_imt(img, MM)
    assert not res.detected and np.isnan(res.imt_mean_mm)
    assert "not clear enough" in res.reason


@pytest.mark.parametrize(("seed", "measured"), [(1095, False), (1055, False), (81, False), (1107, True),
                                               (1053, True)])
def test_near_walls_are_never_measured_and_deeper_lines_do_not_hide_the_far_wall(seed, measured):
    """Held-out simulated views of ``carotid evaluate-imt --hard`` (scanner presets, a rocked probe).

    1095 and 1055: the strongest far-wall candidate is the artery's far wall without a clear double line; the
    next one measured was the near wall (1095) or a fascia above the artery (1055), 0.75-1.04 mm off. Both are
    refused now. 81 (a tuning subject): a high-gain preset whose lumen is as bright as tissue; the near wall was
    the strongest candidate and was measured (0.53 mm off): there is no dark lumen above it, so it is refused.
    1107 and 1053: the far wall is measured, and a weaker line deep below the artery that was
    refused as unclear (with a darker band above it) made the image refused before; it is measured now.
    """
    pytest.importorskip("device.sim.neck")
    from console.commands.evaluate_imt import HARD, simulated_view

    sim, _imt, _ann = simulated_view(seed, imt_mm=HARD["imt_mm"], presets=True, tilt_deg=HARD["tilt_deg"])
    res = measure_longitudinal_imt(sim["image"], sim["mm_per_row"], sim["mm_per_col"])
    assert res.detected is measured, res.reason
    if measured:
        band = sim["im_mask"][:, res.columns]
        top = np.argmax(band, axis=0)
        assert np.median(np.abs(res.li_rows - top)) * sim["mm_per_row"] < 0.3  # the far wall, not another
        truth = band.sum(axis=0)[band.any(axis=0)].mean() * sim["mm_per_row"]
        assert abs(res.imt_mean_mm - truth) < 0.1
    else:
        assert any(r in res.reason for r in ("not clear", "no double line", "no dark lumen")), res.reason


def test_a_bone_surface_below_is_not_the_far_wall():
    img, li, _ma = phantom(0.6, seed=16, bone=True)
    res = measure_longitudinal_imt(img, MM)
    assert res.detected, res.reason
    assert np.median(np.abs(res.li_rows - li[res.columns])) * MM < 0.15


def test_simulated_longitudinal_views_meet_the_goal():
    pytest.importorskip("device.sim.neck")
    from console.commands.evaluate_imt import simulate_longitudinal

    errors = []
    for seed in (1001, 1005, 1013):  # held out from tuning (0-99)
        sim = simulate_longitudinal(seed)
        res = measure_longitudinal_imt(sim["image"], sim["mm_per_row"], sim["mm_per_col"])
        assert res.detected, (seed, res.reason)
        band = sim["im_mask"][:, res.columns]
        top = np.argmax(band, axis=0)
        assert np.median(np.abs(res.li_rows - top)) * sim["mm_per_row"] < 0.3  # the right wall
        truth = band.sum(axis=0)[band.any(axis=0)].mean() * sim["mm_per_row"]
        errors.append(res.imt_mean_mm - truth)
    assert np.mean(np.abs(errors)) < 0.10, errors


def test_contour_files_round_trip(tmp_path):
    pts = np.array([[10.0, 20.5], [11.0, 20.75], [12.0, 21.0]])
    p = write_points(tmp_path / "a-LI.txt", pts)
    assert p.read_text().splitlines()[0] == "10.000 20.500"
    np.testing.assert_allclose(read_points(p), pts)
    (tmp_path / "c.txt").write_text("1,2\n3, 4\n\n")
    np.testing.assert_allclose(read_points(tmp_path / "c.txt"), [[1, 2], [3, 4]])
    (tmp_path / "bad.txt").write_text("1 2\nx y\n")
    with pytest.raises(ValueError, match="line 2"):
        read_points(tmp_path / "bad.txt")
    li = np.array([[0, 10.0], [10, 10.0]])
    ma = np.array([[2, 20.0], [12, 20.0]])
    assert imt_from_contours(li, ma, 0.05) == pytest.approx(0.5)


@pytest.mark.parametrize("bad", [dict(smooth_penalty=-1.0), dict(min_imt_mm=2.0, max_imt_mm=1.0),
                                 dict(max_slope_deg=0), dict(segment_mm=-1.0), dict(min_quality=1.5)])
def test_bad_configuration_raises(bad):
    with pytest.raises(ValueError):
        LongitudinalConfig(**bad)


def test_bad_images_raise():
    with pytest.raises(ValueError, match="spacing"):
        measure_longitudinal_imt(np.zeros((100, 100), np.uint8), 0.0)
    with pytest.raises(ValueError, match="shape"):
        measure_longitudinal_imt(np.zeros((10, 10, 10, 3), np.uint8), 0.1)
    with pytest.raises(ValueError, match="too small"):
        measure_longitudinal_imt(np.zeros((5, 5), np.uint8), 0.1)


def test_the_module_docstring_names_only_parameters_that_exist() -> None:
    """Every ``name`` the method's description cites is a LongitudinalConfig field, a result field or a parameter
    of measure_longitudinal_imt (issue 14: an earlier version documented li_fraction and ma_fraction, long gone)."""
    import dataclasses
    import inspect
    import re

    import pipeline.imt_longitudinal as m

    known = {f.name for c in (m.LongitudinalConfig, m.LongitudinalIMT) for f in dataclasses.fields(c)}
    known |= set(inspect.signature(m.measure_longitudinal_imt).parameters)
    quoted = re.findall(r"``([^`]+)``", m.__doc__ or "")
    cited = {w for t in quoted for w in re.findall(r"[a-z][a-z0-9]*_[a-z0-9_]+", t)}
    assert cited and cited <= known, sorted(cited - known)
