"""``carotid analyze`` on sweep folders and recordings, ``carotid evaluate analysis`` and ``carotid bench analyze``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from console.cli import main

SMALL = ["--depth-mm", "30", "--width-mm", "24", "--mm-per-px", "0.1"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "sweep"
    assert main(["simulate", "--subject", "2", "--frames", "30", "--length-mm", "6", "--out", str(out),
                 "--swallow-at", "0.4", *SMALL]) == 0
    return out


def test_analyze_a_sweep_folder(sweep_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "res"
    assert main(["analyze", str(sweep_dir), "--out", str(out), "--masks", "truth"]) == 0
    text = capsys.readouterr().out
    assert "analysed" in text and "IMT" in text and "wrote" in text
    for name in ("summary.json", "frames.csv", "volume.mha", "volume_mask.mha", "longitudinal.png",
                 "longitudinal_overlay.png", "analysis.rrd"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 30 and summary["mask_source"] == "truth" and summary["input"] == str(sweep_dir)
    # The recording it wrote is itself a valid input (re-analysis of a recording).
    again = tmp_path / "again"
    assert main(["analyze", str(out / "analysis.rrd"), "--out", str(again), "--masks", "recorded", "--no-rrd"]) == 0
    s2 = json.loads((again / "summary.json").read_text())
    assert s2["mask_source"] == "recorded" and s2["compensation"]["flow"] == "dis"
    # Recorded masks are not taken as exact (a console's are the segmenter's): the interface is placed on the
    # image, which on these exact masks moves it by hundredths of a millimetre.
    assert abs(s2["positive_frames"] - summary["positive_frames"]) <= 2
    assert abs(s2["imt_mm"]["mean"] - summary["imt_mm"]["mean"]) < 0.03
    assert not (again / "analysis.rrd").exists()


def test_bad_input_is_one_clear_line(sweep_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        (["analyze", str(tmp_path / "missing"), "--out", str(tmp_path / "o1")], "does not exist"),
        (["analyze", str(sweep_dir), "--out", str(tmp_path / "o2"), "--masks", str(tmp_path / "nomasks")],
         "mask folder"),
        (["analyze", str(sweep_dir / "poses.csv"), "--out", str(tmp_path / "o3")], "neither a sweep folder"),
    ]
    for argv, message in cases:
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "meta.json").write_text((sweep_dir / "meta.json").read_text())
    (broken / "poses.csv").write_text((sweep_dir / "poses.csv").read_text())
    (broken / "frames").mkdir()
    proc = subprocess.run([sys.executable, "-m", "console.cli", "analyze", str(broken), "--out", str(tmp_path / "o4"),
                           "--masks", "truth"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "holds 0 PNG files but poses.csv lists 30 frames" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_evaluate_analysis_prints_the_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    assert main(["evaluate", "analysis", "--subjects", "1000", "--frames", "36", "--length-mm", "5", "--out",
                 str(out), "--imt-mm", "0.3", "0.3", "--no-real"]) == 0
    text = capsys.readouterr().out
    assert "| Subject" in text and "| total" in text and "Recall" in text and "criteria:" in text
    assert (out / "bland_altman.png").is_file() and (out / "table.md").is_file()
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["subjects"] == [1000] and "recall" in doc["total"]
    # a thin wall was drawn, and the per-thickness table covers it
    assert "by true IMT" in text
    assert doc["by_true_imt"] and all(0.2 <= b["from_mm"] < 0.4 for b in doc["by_true_imt"])
    assert sum(b["frames"] for b in doc["by_true_imt"]) == doc["per_subject"][0]["stats"]["truth_positive"]


def test_evaluate_analysis_presets_scan_each_subject_with_its_own_scanner() -> None:
    """--presets: each subject's scanner preset is its own and the same every run; off, the default scanner."""
    from console.commands.evaluate import subject_scanner

    a, b = subject_scanner(1000, True), subject_scanner(1001, True)
    assert a == subject_scanner(1000, True) and a != b and subject_scanner(1000, False) is None
    assert 0.25 <= a["axial_fwhm_mm"] <= 0.5 and 0.055 <= a["mm_per_row"] <= 0.09


@pytest.mark.needs_data
def test_evaluate_analysis_prints_real_frames_first(momot_dir: Path) -> None:
    from console.commands.evaluate import real_frames

    real = real_frames(momot_dir, 0.055)
    assert real["frames"] > 30 and "real val" in real["set"]
    assert real["dice_mean"] > 0.9  # the shipped segmenter on recordings it never saw
    assert 0.5 < real["imt_found_model_masks"] <= 1.0
    assert 0.15 <= real["imt_median_mm"] < 1.5
    # the band a physician sees spans the IMT printed: 0.067 mm apart at the centroid column when written (0.102
    # before the band started at the interface found on the image, half a pixel inside both interfaces)
    assert real["band_vs_imt_mae_mm"] < 0.09
    # each recording measured as the analysis measures a sweep (neighbours' profiles): it must not make the
    # segmenter's and the experts' masks disagree more than per frame (0.026 against 0.045 mm when written)
    sw = real["sweep"]
    assert sw["frames_both"] >= real["frames_both"] - 2 and sw["profile_frames"] > 0
    assert sw["imt_model_vs_expert_mask_mad_mm"] <= real["imt_model_vs_expert_mask_mad_mm"]
    assert abs(sw["imt_median_mm"] - real["imt_median_mm"]) < 0.05
    # steady along a real sweep: median change 0.014 mm, 90th percentile 0.066 mm when written
    assert 0.0 <= sw["imt_change_median_mm"] <= sw["imt_change_p90_mm"] < 0.15
    # with how far they could move on another draw of such sweeps (block bootstrap over 5-slice runs)
    for fig in (real, sw):
        lo, hi = fig["imt_model_vs_expert_mask_mad_95_mm"]
        assert 0.0 <= lo <= fig["imt_model_vs_expert_mask_mad_mm"] <= hi < 0.2


def test_real_recordings_are_measured_in_slice_order() -> None:
    from console.commands.evaluate import _recording_order

    names = ["b_slice_10.png", "a_slice_2.png", "b_slice_9.png", "a_slice_1.png", "b_slice_100.png"]
    assert _recording_order(names, ["b", "a", "b", "a", "b"]) == [[3, 1], [2, 0, 4]]


def test_thickness_bins_count_recall_and_error() -> None:
    from console.commands.evaluate import thickness_bins

    results = [{"positive": {"truth": [0.25, 0.27, 0.55, 0.58], "found": [True, False, True, True],
                             "pred": [0.30, float("nan"), 0.50, 0.58]}}]
    bins = thickness_bins(results)
    assert [(round(b["from_mm"], 1), b["frames"]) for b in bins] == [(0.2, 2), (0.5, 2)]
    assert bins[0]["recall"] == 0.5 and bins[0]["mae_mm"] == pytest.approx(0.05)
    assert bins[1]["recall"] == 1.0 and bins[1]["bias_mm"] == pytest.approx(-0.025)


@pytest.mark.slow
def test_bench_analyze_reports_time_and_memory(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "analyze", "--frames", "24", "--flow", "dis"]) == 0
    text = capsys.readouterr().out
    assert "s wall" in text and "peak memory" in text
