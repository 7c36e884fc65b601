"""The realism comparison against real images, and the simulator benchmark, run end to end (small)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from console.cli import main


def test_realism_against_real_images(momot_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png, js = tmp_path / "side.png", tmp_path / "r.json"
    rc = main(["realism", "--real-count", "8", "--subjects", "2", "--per-subject", "2", "--png", str(png),
               "--json", str(js)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "speckle_snr" in out and "histogram intersection" in out
    result = json.loads(js.read_text())
    assert result["real_images"] == 8 and result["simulated_images"] >= 2
    assert 0.0 < result["histogram_intersection"] <= 1.0
    assert cv2.imread(str(png)) is not None


def test_realism_on_presets_with_thin_walls_plots_far_wall_profiles(
        momot_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--presets and --imt-mm draw the simulated side as the benches do; --profiles-png plots both sides' far-wall
    mean profiles aligned at their rise, and the JSON holds the medians and the new far-wall statistics."""
    png, prof, js = tmp_path / "side.png", tmp_path / "prof.png", tmp_path / "r.json"
    rc = main(["realism", "--real-count", "6", "--subjects", "2", "--per-subject", "2", "--presets",
               "--imt-mm", "0.3", "0.6", "--png", str(png), "--profiles-png", str(prof), "--json", str(js)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "far_wall_rise_mm" in out and "far-wall profiles" in out
    result = json.loads(js.read_text())
    assert result["simulated_scanner"] == "presets" and result["simulated_imt_mm"] == [0.3, 0.6]
    assert 0.05 < result["real"]["far_wall_rise_mm"][0] < 1.0
    medians = result["far_wall_profile_median"]
    assert set(medians) == {"real", "simulated, scanner presets, walls 0.3-0.6 mm"}
    assert all(len(v) == 101 for v in medians.values())
    image = cv2.imread(str(prof))
    assert image is not None and image.shape[1] > 600 and cv2.imread(str(png)) is not None


@pytest.mark.expect_log(r"--imt-mm needs")
def test_realism_refuses_a_wall_range_the_simulator_cannot_draw(capsys: pytest.CaptureFixture[str]) -> None:
    # a clear message before any frame is simulated, not numpy's "high - low < 0" (or a subject's own error)
    for lo, hi in (("1.0", "0.3"), ("3", "4")):
        assert main(["realism", "--imt-mm", lo, hi]) != 0
        assert "--imt-mm needs 0.25 <= LO <= HI <= 1.5" in capsys.readouterr().err


def test_sim_benchmark_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", "--frames", "3"]) == 0
    assert "frames per second" in capsys.readouterr().out


def test_bench_console_says_how_fast_the_machine_ran(capsys: pytest.CaptureFixture[str]) -> None:
    """The fixed-rate work's CPU (a control step, a firmware tick) gauges the machine's speed in the run."""
    from console.benchmarks.console import print_cpu_budget, print_machine_speed

    before = {"session-control": 1.0, "simulated firmware (process)": 2.0}
    after = {"session-control": 1.0 + 0.0018 * 100 * 8.0, "simulated firmware (process)": 2.0 + 0.0015 * 250 * 8.0}
    print_machine_speed(before, after, 8.0, 100.0)
    text = capsys.readouterr().out
    assert "a control step took 1.80 ms of CPU, a firmware tick 1.50 ms (1.5 x the fast minutes" in text
    print_machine_speed({}, {}, 8.0, 100.0)  # no /proc figures: says nothing rather than nonsense
    print_cpu_budget({}, {}, 10, 1.0)
    assert "machine" not in capsys.readouterr().out


def test_evaluate_models_gates_new_weights_on_the_real_frames_with_intervals(
        momot_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """carotid evaluate-models --compare: the real set's figures with 95 % block-bootstrap intervals, and the paired
    difference from the shipped weights (here the shipped against themselves: exactly zero, not shown better)."""
    js = tmp_path / "m.json"
    rc = main(["evaluate-models", "--sets", "real-val", "--compare", "--bootstrap", "40", "--json", str(js)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "against themselves" in out and "95 % intervals (block bootstrap" in out
    assert "not shown better" in out
    iv = json.loads(js.read_text())["results"]["real-val"]["intervals_95"]
    assert iv["map50_95_difference"] == [0.0, 0.0] and iv["dice_difference"] == [0.0, 0.0]
    lo, hi = iv["dice"]
    assert 0.9 < lo <= hi < 1.0
    assert main(["evaluate-models", "--sets", "real-val", "--bootstrap", "-1"]) != 0
    assert "--bootstrap needs 0 or more resamples" in capsys.readouterr().err
    assert main(["evaluate-models", "--sets", "real-val", "--compare", "--bootstrap", "0"]) != 0
    assert "--compare prints the paired difference" in capsys.readouterr().err
