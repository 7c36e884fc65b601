"""The whole analysis on a small simulated sweep: results against truth, every output file, mask sources."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.analyze import AnalysisConfig, analyze_sweep
from pipeline.load import load_input
from pipeline.outputs import FRAME_COLUMNS, write_results
from pipeline.sweep import Sweep, SweepFormatError, write_sweep
from pipeline.volumes import read_metaimage, read_nrrd


def small_sweep(subject: int = 4, frames: int = 40) -> Sweep:
    """A simulated sweep (tuning subject) on a small image: 30 x 24 mm at 0.1 mm, heartbeat and breathing."""
    from device.sim.bmode import ImageConfig
    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.physiology import PhysiologyConfig
    from device.sim.scan import SweepPlan, simulate_sweep, truth_row
    from pipeline.sweep import TRUTH_COLUMNS

    image = ImageConfig(depth_mm=30.0, width_mm=24.0, mm_per_row=0.1, mm_per_col=0.1)
    neck = SimNeck(subject, NeckConfig(image=image, physiology=PhysiologyConfig(swallow_times_s=(0.5,))))
    got = list(simulate_sweep(neck, SweepPlan(frames=frames, length_mm=8.0)))
    rows = [truth_row(f) for _, f in got]
    truth = {c: np.array([r.get(c, np.nan) for r in rows]) for c in TRUTH_COLUMNS if c in rows[0]}
    truth["frame"] = np.arange(frames, dtype=float)
    truth["time_s"] = np.array([f.t_s for _, f in got])
    return Sweep(frames=np.stack([f.image for _, f in got]), times_s=truth["time_s"],
                 base_from_probe=np.stack([p for p, _ in got]), mm_per_row=0.1, mm_per_col=0.1,
                 force_n=truth["force_n"], lumen_masks=np.stack([f.truth.lumen_mask for _, f in got]),
                 im_masks=np.stack([f.truth.im_mask for _, f in got]), truth=truth,
                 meta={"frame_rate_hz": 30.0, "source": {"kind": "simulated", "subject": subject}})


@pytest.fixture(scope="module")
def sweep() -> Sweep:
    return small_sweep()


@pytest.fixture(scope="module")
def result(sweep: Sweep):  # type: ignore[no-untyped-def]
    return analyze_sweep(sweep, masks="truth")


def test_the_intima_media_label_wins_over_a_generous_lumen_mask() -> None:
    from pipeline.analyze import frame_labels
    from pipeline.reslice import LABEL_INTIMA_MEDIA, LABEL_LUMEN

    lumen = np.zeros((6, 4), bool)
    lumen[:4] = True  # a mask that reaches a row into the band
    band = np.zeros((6, 4), bool)
    band[3:5] = True
    lab = frame_labels(lumen, band)
    assert lab.dtype == np.uint8
    assert (lab[:3] == LABEL_LUMEN).all() and (lab[3:5] == LABEL_INTIMA_MEDIA).all() and (lab[5] == 0).all()


def test_results_against_truth(sweep: Sweep, result) -> None:  # type: ignore[no-untyped-def]
    n = len(sweep)
    assert result.cca_masks.shape == sweep.frames.shape and result.mask_source == "truth"
    assert result.im_identified.sum() >= 0.8 * n
    assert sweep.truth is not None
    err = (result.imt_mm - sweep.truth["imt_mm"])[result.im_identified]
    assert np.abs(err).mean() < 0.08
    comp = result.compensation
    assert comp.masks.shape == sweep.frames.shape and comp.valid.all()
    assert abs(comp.areas_compensated_px.sum() / result.cca_masks.sum() - 1) < 0.03
    assert result.volume.data.shape == result.labels.data.shape
    assert set(np.unique(result.labels.data)) <= {0, 1, 2}
    truth_volume = float(sweep.lumen_masks.sum()) * 0.1 * 0.1 * result.volume.spacing_mm[1]  # type: ignore[union-attr]
    assert result.lumen_volume_mm3 == pytest.approx(truth_volume, rel=0.1)
    view = result.longitudinal
    assert view.image.shape[1] == pytest.approx(8.0 / 0.1, abs=4) and view.im_mask.any()
    # The view's band reads what the frames measured (a physician reads both), within a pixel. (An invariant,
    # not the test of the half-pixel inset: this view's 0.1 mm rows read 1.3 mm before and after it; that one
    # is test_intima's band-thickness check.)
    assert abs(view.imt_mm - float(np.mean(result.imt_mm[result.im_identified]))) <= 0.1
    assert result.longitudinal_uncompensated is not None
    assert set(result.timings_s) >= {"masks", "intima", "compensation", "reconstruction", "reslice"}


def test_every_output_is_written_and_readable(tmp_path: Path, sweep: Sweep, result) -> None:  # type: ignore[no-untyped-def]
    paths = write_results(result, sweep, tmp_path / "out", input_name="test")
    for name in ("summary.json", "frames.csv", "volume.mha", "volume_mask.mha", "longitudinal.png",
                 "longitudinal_overlay.png", "analysis.rrd"):
        assert (tmp_path / "out" / name).is_file(), name
        assert name in paths
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] == len(sweep) and summary["positive_frames"] == int(result.im_identified.sum())
    assert summary["imt_mm"]["count"] == summary["positive_frames"] and summary["imt_mm"]["mean"] > 0
    assert {"intima", "compensation", "write"} <= set(summary["timings_s"])
    with open(tmp_path / "out" / "frames.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == FRAME_COLUMNS and len(rows) == len(sweep) + 1
    imt_col = FRAME_COLUMNS.index("imt_mm")
    ident_col = FRAME_COLUMNS.index("im_identified")
    for r in rows[1:]:
        assert (r[imt_col] == "") == (r[ident_col] == "0")
    for vol in (read_metaimage(tmp_path / "out" / "volume.mha"), read_nrrd(tmp_path / "out" / "volume.nrrd")):
        assert np.array_equal(vol.data, result.volume.data)
        assert tuple(vol.spacing_mm) == pytest.approx(result.volume.spacing_mm)
        assert np.allclose(vol.origin_mm, result.volume.origin_mm)
        assert np.allclose(vol.direction, result.volume.direction)
    mask = read_metaimage(tmp_path / "out" / "volume_mask.mha")
    assert mask.data.max() == 2
    png = cv2.imread(str(tmp_path / "out" / "longitudinal_overlay.png"))
    assert png is not None and png.shape == (*result.longitudinal.image.shape, 3)
    from pipeline.recording import read_recorded_masks, read_sweep_rrd

    back = read_sweep_rrd(tmp_path / "out" / "analysis.rrd")
    assert np.array_equal(back.frames, sweep.frames)
    masks = read_recorded_masks(tmp_path / "out" / "analysis.rrd")
    assert masks is not None and np.array_equal(masks, result.cca_masks)
    with pytest.raises(FileExistsError, match="--overwrite"):
        write_results(result, sweep, tmp_path / "out")


def test_mask_sources(tmp_path: Path, sweep: Sweep, monkeypatch: pytest.MonkeyPatch) -> None:
    short = Sweep(frames=sweep.frames[:12], times_s=sweep.times_s[:12], base_from_probe=sweep.base_from_probe[:12],
                  mm_per_row=0.1, mm_per_col=0.1)
    folder = tmp_path / "masks"
    folder.mkdir()
    assert sweep.lumen_masks is not None
    for i in range(12):
        cv2.imwrite(str(folder / f"{i:06d}.png"), sweep.lumen_masks[i].astype(np.uint8) * 255)
    given = analyze_sweep(short, masks=folder, config=AnalysisConfig(uncompensated_view=False))
    assert np.array_equal(given.cca_masks, sweep.lumen_masks[:12])
    (folder / "000003.png").unlink()
    with pytest.raises(ValueError, match="lacks 1 of 12 masks"):
        analyze_sweep(short, masks=folder)
    with pytest.raises(ValueError, match="no truth masks"):
        analyze_sweep(short, masks="truth")
    with pytest.raises(ValueError, match=r"needs an \.rrd"):
        analyze_sweep(short, masks="recorded")
    monkeypatch.setitem(sys.modules, "pipeline.segment", None)  # as if the segmenter were not built
    with pytest.raises(ValueError, match="--masks truth"):
        analyze_sweep(short, masks="model")


def test_inputs(tmp_path: Path, sweep: Sweep) -> None:
    write_sweep(Sweep(frames=sweep.frames[:3], times_s=sweep.times_s[:3], base_from_probe=sweep.base_from_probe[:3],
                      mm_per_row=0.1, mm_per_col=0.1), tmp_path / "s")
    assert len(load_input(tmp_path / "s")) == 3
    with pytest.raises(SweepFormatError, match="does not exist"):
        load_input(tmp_path / "missing")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(SweepFormatError, match=r"neither a sweep folder nor an \.rrd"):
        load_input(tmp_path / "x.txt")
    one = Sweep(frames=sweep.frames[:1], times_s=sweep.times_s[:1], base_from_probe=sweep.base_from_probe[:1],
                mm_per_row=0.1, mm_per_col=0.1)
    with pytest.raises(ValueError, match="at least 2 frames"):
        analyze_sweep(one, masks=np.zeros((1, *sweep.shape), bool))


def test_a_mask_that_jumps_to_another_structure_is_resegmented_in_the_ccas_place() -> None:
    """One frame of a short simulated sweep gets a larger, CCA-like dark disc pasted beside the artery: the
    segmenter alone takes it (the largest region), the sweep guard puts that frame's mask back on the CCA."""
    from device.sim.neck import SimNeck
    from pipeline.cca_masks import guard_sweep_masks
    from pipeline.metrics_detect import iou
    from pipeline.segment import Segmenter

    neck = SimNeck(2003)
    frames, truths = [], []
    for k in range(9):
        pose = neck.home_pose(5.0)
        pose[:3, 3] += neck.base_from_patient[:3, :3] @ np.array([0.0, 0.5 * k, 0.0])
        f = neck.render(pose, 0.1 * k)
        frames.append(f.image.copy())
        truths.append(f.truth)
    x0, y0, x1, y1 = truths[4].box
    big = cv2.resize(frames[4][y0 - 10:y1 + 10, x0 - 10:x1 + 10], None, fx=1.4, fy=1.4)
    img = frames[4]
    at = 40 if x0 > img.shape[1] / 2 else img.shape[1] - big.shape[1] - 40
    img[y0:y0 + big.shape[0], at:at + big.shape[1]] = big[: img.shape[0] - y0]
    seg = Segmenter.load()
    masks = np.stack(seg.predict_batch(frames))
    assert iou(masks[4], truths[4].lumen_mask) < 0.1  # the precondition: alone, the segmenter is fooled
    before = masks.copy()
    assert guard_sweep_masks(np.stack(frames), masks, seg) == [4]
    assert iou(masks[4], truths[4].lumen_mask) > 0.85
    assert np.array_equal(np.delete(masks, 4, axis=0), np.delete(before, 4, axis=0))  # the others are kept


def test_the_library_entry_point_names_the_homes_own_objects() -> None:
    """``pipeline.analyze`` re-exports what its neighbours define (the inputs, the mask sources, the output files):
    one object under each name, never a copy that could drift."""
    import pipeline.analyze as analyze
    import pipeline.cca_masks as cca_masks
    import pipeline.load as load
    import pipeline.outputs as outputs

    homes = {load: ("load_input",),
             cca_masks: ("ProgressFn", "cca_masks_for", "segment_cca", "guard_sweep_masks", "read_mask_folder",
                         "GUARD_WINDOW", "GUARD_DISTANCE"),
             outputs: ("FRAME_COLUMNS", "OUTPUT_FILES", "write_frames_csv", "check_out_dir", "write_results")}
    for home, names in homes.items():
        for name in names:
            assert getattr(analyze, name) is getattr(home, name), name


def test_masks_that_are_not_exact_are_measured_on_the_neighbours_profiles(tmp_path: Path, sweep: Sweep) -> None:
    """A folder's masks (not exact: the interface is found on the image) are measured on the mean far-wall
    profile of each frame and its neighbours (AnalysisConfig.profile_frames): as pipeline.intima.segment_sweep
    measures them with the probe's positions; with 0, each frame on its own profile."""
    from pipeline.intima import IntimaConfig, segment_sweep

    assert sweep.lumen_masks is not None
    folder = tmp_path / "masks"
    folder.mkdir()
    masks = [cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) for m in sweep.lumen_masks[:16]]
    for i, m in enumerate(masks):
        cv2.imwrite(str(folder / f"{i:06d}.png"), m * 255)
    short = Sweep(frames=sweep.frames[:16], times_s=sweep.times_s[:16], base_from_probe=sweep.base_from_probe[:16],
                  mm_per_row=0.1, mm_per_col=0.1)
    off = AnalysisConfig(uncompensated_view=False, imt_consistency_mm=None, profile_frames=0)
    on = AnalysisConfig(uncompensated_view=False, imt_consistency_mm=None)
    a, b = analyze_sweep(short, masks=folder, config=off), analyze_sweep(short, masks=folder, config=on)
    kw = dict(mm_per_row=0.1, mm_per_col=0.1, config=IntimaConfig(li_from_image=True))
    bools = [m.astype(bool) for m in masks]
    own = [r.imt_mm for r in segment_sweep(list(short.frames), bools, **kw)]  # type: ignore[arg-type]
    avg = [r.imt_mm for r in segment_sweep(list(short.frames), bools, profile_frames=on.profile_frames,
                                           positions_mm=short.base_from_probe[:, :3, 3],
                                           window_mm=on.profile_window_mm, **kw)]  # type: ignore[arg-type]
    assert np.allclose(a.imt_mm, own, equal_nan=True) and np.allclose(b.imt_mm, avg, equal_nan=True)
    assert not np.allclose(a.imt_mm, b.imt_mm, equal_nan=True)
    with pytest.raises(ValueError, match="profile_frames >= 0"):
        AnalysisConfig(profile_frames=-1)
