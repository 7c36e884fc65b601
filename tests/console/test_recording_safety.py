"""Recordings are patient data: never overwritten, never reported as recorded when not on disk, never left
unreadable by a full disk (console.storage, console.stream)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from console import storage
from console.scan_report import _column, _table
from console.stream import FrameRecord, StreamConfig, Streamer
from pipeline import recording as schema


def _meta() -> dict:
    return {"mm_per_row": 0.08, "mm_per_col": 0.08, "rows": 120, "cols": 100, "frame_rate_hz": 30.0,
            "subject_id": "P-001", "software_version": "test"}


def _frame(i: int, rng: np.random.Generator) -> FrameRecord:
    pose = np.eye(4)
    pose[1, 3] = 0.1 * i
    return FrameRecord(index=i, t_s=10.0 + i / 30, image=rng.integers(0, 256, (120, 100), dtype=np.uint8),
                       base_from_probe=pose, force_n=5.0, mm_per_row=0.08, mm_per_col=0.08)


def _rerun() -> str:
    return shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")


def _verified(path: Path) -> bool:
    out = subprocess.run([_rerun(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    return "1 file verified" in out.stdout + out.stderr


def _frames_in(path: Path) -> list[int]:
    return [int(f) for f in _column(_table(path)[schema.BMODE], schema.TIMELINE_FRAME)]


def _wait(pred, timeout_s: float = 20.0) -> bool:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.02)
    return False


# ---------------------------------------------------------------------------------------------- never overwritten
def test_default_names_are_unique_within_one_millisecond_and_carry_the_subject_id() -> None:
    names = {storage.default_recording_path("P-017", now=1_800_000_000.123) for _ in range(300)}
    assert len(names) >= 295  # 16 bits of suffix: a clash within one millisecond is then refused by claim()
    for n in names:
        assert re.fullmatch(r"\d{8}-\d{6}\.123_P-017_[0-9a-f]{4}\.rrd", n.name), n


def test_subject_ids_are_pseudonyms_not_names() -> None:
    for ok in ("P-017", "sim3", "study_12", storage.new_subject_id()):
        assert storage.check_subject_id(ok) == ok
    for bad in ("John Smith", "JohnSmith", "anonymous", "a/1", "", "x" * 40 + "1"):
        with pytest.raises(ValueError, match="pseudonymous"):
            storage.check_subject_id(bad)


def test_claim_is_exclusive_and_refuses_an_existing_recording(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    storage.claim(path)
    assert path.exists() and path.stat().st_size == 0
    with pytest.raises(FileExistsError, match=r"never overwritten.*--overwrite"):
        storage.claim(path)
    path.write_bytes(b"scan")
    storage.claim(path, overwrite=True)
    assert path.stat().st_size == 0


def test_streamer_refuses_an_existing_file_and_leaves_it_intact(tmp_path: Path) -> None:
    path = tmp_path / "old.rrd"
    rng = np.random.default_rng(0)
    with Streamer(StreamConfig(path=path), _meta()) as st:
        for i in range(5):
            st.frame(_frame(i, rng))
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="never overwritten"):
        Streamer(StreamConfig(path=path), _meta()).open()
    assert path.read_bytes() == before and _verified(path)


def test_space_check_names_the_need_and_the_margin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(storage, "free_bytes", lambda p: 10_000_000)
    with pytest.raises(storage.InsufficientSpaceError) as info:
        storage.check_space(tmp_path / "x.rrd", rows=500, cols=475, frame_rate_hz=30.0, scan_s=7.5)
    text = str(info.value)
    assert "10 MB free" in text and "MiB reserve" in text and "120 s of positioning" in text
    monkeypatch.setattr(storage, "free_bytes", lambda p: 10**12)
    need = storage.check_space(tmp_path / "x.rrd", rows=500, cols=475, frame_rate_hz=30.0, scan_s=7.5)
    assert need > storage.RESERVE_BYTES + 500 * 475 * 30 * 127


# ---------------------------------------------------------------------------------------------- disk full
@pytest.mark.expect_log(r"is nearly full")
def test_recording_closes_cleanly_when_free_space_reaches_the_reserve(tmp_path: Path) -> None:
    path = tmp_path / "full.rrd"
    free = [10**9]
    st = Streamer(StreamConfig(path=path, reserve_bytes=50_000_000, space_check_s=0.05, flush_interval_s=0.05),
                  _meta())
    st._free_bytes = lambda p: free[0]
    rng = np.random.default_rng(1)
    with st:
        for i in range(10):
            st.frame(_frame(i, rng))
        assert _wait(lambda: st.stats.frames_disk == 10)
        free[0] = 40_000_000  # another program fills the disk
        assert _wait(lambda: st.failure is not None)
        for i in range(10, 15):
            st.frame(_frame(i, rng))
    assert "nearly full" in st.failure and str(path) in st.failure  # type: ignore[operator]
    assert st.stats.frames_disk == 10 and st.stats.frames_not_recorded == 5
    assert _verified(path)  # footer written while there was room for it
    assert _frames_in(path) == list(range(10))


@contextlib.contextmanager
def _small_filesystem(size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` (needs root); skips the test where it cannot be mounted."""
    folder = Path(tempfile.mkdtemp(prefix="carotid-small-fs-"))
    if shutil.which("mount") is None:
        folder.rmdir()
        pytest.skip("no mount command")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True)
    if res.returncode != 0:
        folder.rmdir()
        pytest.skip(f"cannot mount a small tmpfs here ({res.stderr.decode().strip()[:80]})")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], capture_output=True)
        with contextlib.suppress(OSError):
            folder.rmdir()


WRITE_ERROR_SCRIPT = r"""
import json, os, sys, time
import numpy as np
from pathlib import Path
from console.stream import FrameRecord, StreamConfig, Streamer, has_abandoned_streams
meta = {"mm_per_row": 0.08, "mm_per_col": 0.08, "rows": 120, "cols": 100, "frame_rate_hz": 30.0}
# Watching the free space is off: the write error itself must be caught (a disk filling faster than the
# watch, a quota, a failing device).
st = Streamer(StreamConfig(path=Path(sys.argv[1]), reserve_bytes=0, flush_interval_s=0.05), meta)
rng = np.random.default_rng(2)
sent = 0
with st:
    for i in range(400):  # 12 kB each: about twice what fits
        st.frame(FrameRecord(index=i, t_s=10.0 + i / 30, image=rng.integers(0, 256, (120, 100), dtype=np.uint8),
                             base_from_probe=np.eye(4), force_n=5.0, mm_per_row=0.08, mm_per_col=0.08))
        sent += 1
        time.sleep(0.002)
        if st.failure:
            break
    t0 = time.monotonic()
    while st.failure is None and time.monotonic() - t0 < 30:
        time.sleep(0.05)
print(json.dumps({"failure": st.failure, "disk": st.stats.frames_disk, "lost": st.stats.frames_not_recorded,
                  "sent": sent}), flush=True)
if has_abandoned_streams():  # as console.cli.main does: Rerun's exit clean-up would wait for its dead writer
    os._exit(0)
"""


def test_write_error_stops_the_recording_and_keeps_it_readable() -> None:
    import json

    with _small_filesystem("2m") as fs:
        path = fs / "f.rrd"
        res = subprocess.run([sys.executable, "-c", WRITE_ERROR_SCRIPT, str(path)], capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        got = json.loads(res.stdout.strip().splitlines()[-1])
        assert "failed" in got["failure"] and str(path) in got["failure"]
        on_disk = _frames_in(path)  # readable as it is
        assert got["disk"] == len(on_disk) > 20  # never more reported than is on disk
        assert on_disk == list(range(len(on_disk)))
        assert got["disk"] + got["lost"] == got["sent"]


def test_demo_on_a_small_disk_is_refused_before_it_starts() -> None:
    with _small_filesystem("2m") as fs:
        res = subprocess.run([sys.executable, "-m", "console.cli", "demo", "--headless", "--out", str(fs / "f.rrd")],
                             capture_output=True, text=True, timeout=120, env=dict(os.environ, SDL_VIDEODRIVER="dummy"))
        assert res.returncode == 1 and "not enough free space" in res.stderr and "Traceback" not in res.stderr
        assert "MiB reserve" in res.stderr and not (fs / "f.rrd").exists()


@pytest.mark.slow
@pytest.mark.expect_log(r"is nearly full")
def test_session_stops_the_scan_and_refuses_reset_when_the_recording_stops(tmp_path: Path) -> None:
    from console.app import simulated_system
    from console.inputs import Action
    from console.session import State

    out = tmp_path / "s.rrd"
    with simulated_system(subject=3, out=out, live=False, analyze=False) as system:
        s = system.session
        assert _wait(lambda: system.streamer.stats.frames_disk >= 5)
        system.streamer._free_bytes = lambda p: 1_000_000  # the disk fills up
        # (on a loaded machine the link may fault first: the recording's failure must still be taken)
        assert _wait(lambda: s.recording_failure is not None)
        assert "nearly full" in s.recording_failure and s.state is State.FAULT  # type: ignore[operator]
        s.act(Action.RESET)
        assert _wait(lambda: any("cannot reset" in m for m in s.messages), 5.0)
        assert s.state is State.FAULT
        recorded = system.streamer.stats.frames_disk
    assert _verified(out) and len(_frames_in(out)) == recorded


def test_demo_refuses_an_existing_out_before_starting(tmp_path: Path) -> None:
    out = tmp_path / "taken.rrd"
    out.write_bytes(b"a patient's scan")
    env = dict(os.environ, SDL_VIDEODRIVER="dummy")
    res = subprocess.run([sys.executable, "-m", "console.cli", "demo", "--headless", "--out", str(out)],
                         capture_output=True, text=True, timeout=60, env=env)
    assert res.returncode == 1 and "never overwritten" in res.stderr and "Traceback" not in res.stderr
    assert out.read_bytes() == b"a patient's scan"


@pytest.mark.expect_log(r"to the recording failed", r"timed out .* the disk is slow")
def test_a_slow_disk_is_retried_at_the_flush_interval_not_at_every_record(tmp_path: Path) -> None:
    """A flush that times out (a slow disk, room left) is tried again after ``flush_interval_s``: retried at every
    record, each try blocking the logging thread for its timeout, the queue would fill and records be dropped,
    and a handful of records would turn a slow disk into a failed recording."""
    from console.stream import _STOP, EventRecord

    class SlowRec:
        flushes = 0

        def flush(self, timeout_sec: float = 0.0) -> None:
            SlowRec.flushes += 1
            raise RuntimeError("flush timed out")

        def log(self, *args: object, **kwargs: object) -> None:
            pass

    st = Streamer(StreamConfig(path=tmp_path / "r.rrd", flush_interval_s=5.0, reserve_bytes=0), {})
    st._rec = SlowRec()
    st._free_bytes = lambda p: 10**12
    st._last_flush = st._last_space_check = time.monotonic() - 10.0  # the first record is due a flush
    for i in range(30):
        st._disk_q.put(EventRecord(t_s=float(i), text="x"))
    st._disk_q.put(_STOP)
    st._run()
    assert SlowRec.flushes == 1 and st.failure is None
