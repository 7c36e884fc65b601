"""`carotid bench robot` runs and prints its figures."""

from __future__ import annotations

import pytest

from console.benchmarks import robot as bench


def test_benchmark_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench.run(["--solves", "50", "--pings", "20", "--telemetry-s", "0.3"]) == 0
    out = capsys.readouterr().out
    for needle in ("IK", "FK", "PING -> ACK", "SETPOINT -> ACK", "telemetry received"):
        assert needle in out


def test_benchmark_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        bench.run(["--solves", "1"])
