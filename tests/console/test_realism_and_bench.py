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
