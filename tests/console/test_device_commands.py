"""``carotid sim-device`` and ``carotid device-check`` as a user runs them."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from console.cli import main


@contextmanager
def sim_device(*args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    proc = subprocess.Popen([sys.executable, "-m", "console.cli", "sim-device", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "sim-device printed no path within 30 s"
        path = proc.stdout.readline().strip()
        assert path, proc.stderr.read() if proc.stderr else ""
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)


def test_sim_device_prints_its_path_and_stops_on_sigterm(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    link = tmp_path / "robot"
    with sim_device("--port", str(link)) as (proc, path):
        assert path == str(link) and link.is_symlink() and os.path.realpath(link).startswith("/dev/pts/")
        assert main(["device-check", "--port", path, "--only", "C5", "C16", "--slack", "2"]) == 0
        out = capsys.readouterr().out
        assert "C5   PASS" in out and "C16  PASS" in out and "2 clauses: 2 PASS, 0 FAIL" in out
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert proc.stderr is not None and "stopped;" in proc.stderr.read()
    assert not link.exists() and not link.is_symlink()


def test_device_check_exits_non_zero_and_names_the_clause(capsys: pytest.CaptureFixture[str]) -> None:
    with sim_device("--violate", "estop-not-held") as (_, path):
        assert main(["device-check", "--port", path, "--only", "C14", "--slack", "2"]) == 1
    out = capsys.readouterr().out
    assert "C14  FAIL  ESTOP:" in out and "SETPOINT while e-stopped answered OK" in out
    assert "1 clauses: 0 PASS, 1 FAIL (C14)" in out


def test_bad_arguments_are_one_clear_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim-device", "--violate", "nonsense", "--duration", "0"]) == 1
    err = capsys.readouterr().err
    assert "unknown nonsense" in err and "Traceback" not in err
    taken = tmp_path / "taken"
    taken.write_text("")
    assert main(["sim-device", "--port", str(taken), "--duration", "0"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["device-check", "--port", "/nonexistent/tty", "--only", "C1"]) == 1
    assert "cannot open /nonexistent/tty" in capsys.readouterr().err


def test_device_check_on_a_missing_port_is_one_line_naming_it(capsys: pytest.CaptureFixture[str]) -> None:
    """Not 21 FAIL lines: one line that names the port and what to do, and a non-zero exit."""
    assert main(["device-check", "--port", "/nonexistent"]) == 1
    out, err = capsys.readouterr()
    assert out == "" and "FAIL" not in err and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert "cannot open /nonexistent: no such port" in lines[0] and "carotid sim-device" in lines[0]
    assert main(["device-check", "--port", "/dev/null"]) == 1  # a file that is not a tty: said so
    assert "/dev/null: it is not a serial port" in capsys.readouterr().err


def test_sim_device_takes_link_faults_and_says_what_the_wire_did(capsys: pytest.CaptureFixture[str]) -> None:
    with sim_device("--faults", "d2h.drop=5%,seed=3") as (proc, path):
        assert main(["device-check", "--port", path, "--only", "C2", "--slack", "2"]) == 1
        out = capsys.readouterr().out
        assert "C2   FAIL  sequence numbers:" in out and "breaks" in out
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert proc.stderr is not None
        err = proc.stderr.read()
    assert "link faults: d2h: drop 5.0%" in err and "dropped" in err
    assert main(["sim-device", "--faults", "drop=lots", "--duration", "0"]) == 1
    assert "not a rate" in capsys.readouterr().err
