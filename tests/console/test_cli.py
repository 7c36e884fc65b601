"""The ``carotid`` command line: simulate writes a readable sweep with truth; bad input gives one clear line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from console.cli import main
from pipeline.sweep import read_sweep


def test_simulate_writes_a_sweep_with_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    rc = main(["simulate", "--subject", "3", "--frames", "6", "--out", str(out), "--length-mm", "1",
               "--depth-mm", "30", "--width-mm", "20", "--mm-per-px", "0.1"])
    assert rc == 0
    s = read_sweep(out)
    assert len(s) == 6 and s.shape == (300, 200)
    assert s.truth is not None and s.lumen_masks is not None and s.lumen_masks.any()
    assert np.all(np.isfinite(s.truth["imt_mm"])) and np.all(s.truth["visible"] == 1)
    assert s.base_from_probe[-1, 1, 3] - s.base_from_probe[0, 1, 3] == pytest.approx(1.0, abs=1e-5)
    assert s.meta["source"]["subject"] == 3
    assert "wrote 6 frames" in capsys.readouterr().out


def test_bad_input_is_one_clear_line_not_a_traceback(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("x")
    cases = [
        (["simulate", "--frames", "0", "--out", str(tmp_path / "a")], "--frames must be >= 1"),
        (["simulate", "--frames", "2", "--out", str(tmp_path / "taken")], "not empty"),
        (["simulate", "--frames", "2", "--out", str(tmp_path / "b"), "--mm-per-px", "5"], "mm_per_row must be"),
        (["bench", "nope"], "no benchmark named"),
        # a bad link-fault SPEC is refused before any process starts, and nothing is recorded
        (["demo", "--headless", "--link-faults", "drop=200%", "--out", str(tmp_path / "f.rrd")],
         "link fault drop must be a rate"),
        (["demo", "--headless", "--link-faults", "bogus=1", "--out", str(tmp_path / "g.rrd")], "unknown fault"),
    ]
    for argv, message in cases:
        proc = subprocess.run([sys.executable, "-m", "console.cli", *argv], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 1, proc.stderr
        assert message in proc.stderr
        assert "Traceback" not in proc.stderr
    assert not (tmp_path / "f.rrd").exists() and not (tmp_path / "g.rrd").exists()


def test_help_lists_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in ("demo", "simulate", "realism", "bench"):
        assert name in out


def test_the_command_table_lists_every_command_module_once() -> None:
    """console.cli.COMMANDS is the explicit table of sub-commands: a module in console/commands that is not in
    it (or a listed module that is gone) fails here, not silently at the user's prompt."""
    import pkgutil

    import console.commands
    from console.cli import COMMANDS

    modules = {m.name for m in pkgutil.iter_modules(console.commands.__path__) if not m.name.startswith("_")}
    listed = [module for _, module in COMMANDS]
    assert sorted(listed) == sorted(modules)
    assert len({name for name, _ in COMMANDS}) == len(COMMANDS)
    for name, module in COMMANDS:
        assert name == module.replace("_", "-")  # the command is its module's name, spelled for a shell
