"""Patient data is served on loopback only; a viewer that fails is an error, not a success."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from console.cli import main
from console.stream import FrameRecord, StreamConfig, Streamer, spawn_viewer


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on ``port``."""
    out = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(f).read_text().splitlines()[1:]:
                parts = line.split()
                addr, p = parts[1].rsplit(":", 1)
                if int(p, 16) == port and parts[3] == "0A":
                    out.append(addr)
    return out


def _recording(path: Path) -> Path:
    meta = {"mm_per_row": 0.1, "mm_per_col": 0.1, "rows": 40, "cols": 30, "frame_rate_hz": 20.0}
    with Streamer(StreamConfig(path=path, reserve_bytes=0), meta) as st:
        for i in range(3):
            st.frame(FrameRecord(index=i, t_s=i / 20, image=np.zeros((40, 30), np.uint8), base_from_probe=np.eye(4),
                                 force_n=5.0))
    return path


def test_review_without_a_display_is_an_error_not_a_success(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["review", str(_recording(tmp_path / "r.rrd"))]) == 1
    captured = capsys.readouterr()
    assert "no display" in captured.err and "--screenshot" in captured.err and "opened" not in captured.out


def test_a_viewer_that_fails_to_start_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="the Rerun viewer exited"):
        spawn_viewer(wait_s=30.0)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("Xvfb") is None or not Path("/proc/net/tcp").exists(),
                    reason="needs Xvfb and /proc/net/tcp")
def test_the_spawned_viewer_listens_on_loopback_only(monkeypatch: pytest.MonkeyPatch) -> None:
    display = f":{90 + os.getpid() % 9}"
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1280x800x24"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    viewer = None
    try:
        time.sleep(1.0)
        monkeypatch.setenv("DISPLAY", display)
        url, viewer = spawn_viewer(str(Path(sys.executable).parent / "rerun"), wait_s=60.0)
        port = int(url.split(":")[2].split("/")[0])
        addrs = _listening(port)
        assert addrs and all(a in ("0100007F", "00000000000000000000000001000000") for a in addrs), addrs
    finally:
        if viewer is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(viewer.pid, signal.SIGTERM)
            viewer.wait(timeout=10)
        xvfb.terminate()
        xvfb.wait(timeout=10)
