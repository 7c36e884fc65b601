"""The operator window renders headless; the streamer writes a lossless, verifiable recording."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from console.hud import Hud, HudModel
from console.live_volume import LiveVolume
from console.scan_report import _table
from console.stream import FrameRecord, StreamConfig, Streamer, TelemetryRecord
from pipeline import recording as schema


def test_hud_renders_image_box_gauge_and_help(tmp_path: Path) -> None:
    import pygame

    pygame.font.init()
    img = (np.random.default_rng(0).random((500, 475)) * 80).astype(np.uint8)
    hud = Hud()
    surf = hud.render(HudModel(state="AUTO_SCAN", image=img, box=(200, 150, 300, 250), box_score=0.93,
                               force_n=6.1, target_force_n=6.0, progress=0.4, scan_phase="scanning",
                               help=[("SPACE", "E-STOP")], mm_per_px=0.08))
    arr = pygame.surfarray.array3d(surf)
    green = (arr[..., 1] > 240) & (arr[..., 0] < 80) & (arr[..., 2] < 80)
    assert green.sum() > 500  # the detection box is drawn
    out = hud.save(tmp_path / "hud.png")
    assert out.stat().st_size > 10_000


def _meta() -> dict:
    return {"mm_per_row": 0.08, "mm_per_col": 0.08, "rows": 50, "cols": 40, "frame_rate_hz": 30.0,
            "subject_id": "test", "software_version": "test"}


def test_streamer_writes_every_frame_raw_and_verifies(tmp_path: Path) -> None:
    path = tmp_path / "s.rrd"
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, size=(50, 40), dtype=np.uint8) for _ in range(20)]
    with Streamer(StreamConfig(path=path, frame_codec="raw"), _meta()) as st:  # PNG: tests/pipeline/test_recording_png
        for i, img in enumerate(images):
            pose = np.eye(4)
            pose[1, 3] = i * 0.1
            st.frame(FrameRecord(index=i, t_s=100.0 + i / 30, image=img, base_from_probe=pose, force_n=5.0 + i * 0.01,
                                 box=(10, 10, 20, 20) if i % 2 else None, score=0.9, mm_per_row=0.08, mm_per_col=0.08))
            st.telemetry(TelemetryRecord(t_s=100.0 + i / 30, force_n=5.0, force_target_n=5.0,
                                         motor_angles_rad=np.zeros(6), imu_quat_xyzw=np.array([0, 0, 0, 1.0])))
            st.event(100.0 + i / 30, f"event {i}")
    assert st.stats.frames_disk == 20 and st.stats.disk_dropped == 0
    t = _table(path)
    buffers = [b.column("Image:buffer").to_pylist() for b in t[schema.BMODE]]
    flat = [np.frombuffer(bytes(x[0] if isinstance(x[0], list) else x), dtype=np.uint8) for bb in buffers for x in bb]
    assert len(flat) == 20
    assert all(np.array_equal(a.reshape(50, 40), b) for a, b in zip(flat, images, strict=True))
    assert schema.PROBE in t and schema.ROBOT_FORCE in t and schema.SESSION_EVENTS in t and schema.META in t
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not Path(rerun).exists():
        pytest.skip("rerun CLI not found")
    proc = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert "1 file verified" in (proc.stdout + proc.stderr), proc.stdout + proc.stderr


class _SlowLive:
    """A live stream that cannot keep up: the live queue must drop, the disk must not."""

    def __init__(self) -> None:
        self.n = 0

    def set_time(self, *a, **k) -> None:  # type: ignore[no-untyped-def]
        import time

        time.sleep(0.01)

    def log(self, *a, **k) -> None:  # type: ignore[no-untyped-def]
        self.n += 1

    def reset_time(self) -> None:
        pass

    def flush(self, *a, **k) -> None:  # type: ignore[no-untyped-def]
        pass


def test_live_view_drops_but_disk_keeps_everything(tmp_path: Path) -> None:
    st = Streamer(StreamConfig(path=tmp_path / "l.rrd", live_queue=2), _meta())
    st.open()
    st._live = _SlowLive()
    img = np.zeros((50, 40), np.uint8)
    for i in range(200):
        st.frame(FrameRecord(index=i, t_s=float(i), image=img, base_from_probe=np.eye(4), force_n=1.0))
    st.close()
    assert st.stats.frames_disk == 200
    assert st.stats.live_dropped > 0 and st.stats.frames_live + st.stats.live_dropped == 200


def test_voxels_are_max_compounded_in_the_base_frame() -> None:
    vol = LiveVolume(voxel_size_mm=0.5, threshold=50, every_n_frames=3)
    dim = np.zeros((50, 40), np.uint8)
    dim[10:20, 10:20] = 100
    bright = dim.copy()
    bright[10:20, 10:20] = 200
    pose = np.eye(4)
    pose[:3, 3] = [-3.0, 7.0, 20.0]  # negative and positive coordinates both pack and unpack
    due = [vol.add(img, pose, mm_per_row=0.1, mm_per_col=0.1) for img in (dim, bright, dim)]
    assert due == [False, False, True] and len(vol) == 0  # merged only when asked
    vol.merge()
    keys, values = vol.grid()
    assert len(vol) == 4 and np.all(values == 200)  # a 1 x 1 mm bright square, 0.5 mm voxels
    assert set(keys[:, 1]) == {14} and set(keys[:, 2]) == {42, 43}  # y = 7 mm, z = 20 + 1..2 mm
    assert not vol.add(dim, np.full((4, 4), np.nan), mm_per_row=0.1, mm_per_col=0.1)  # no pose: nothing added


def test_frames_are_recorded_while_the_analysis_results_are_logged(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Logging a scan's results takes 1-2 s: frames that arrive meanwhile go to disk beside it rather than
    waiting behind it, and closing the recording waits until the results are in."""
    import threading
    import time

    from console import stream as stream_mod

    started, done = threading.Event(), threading.Event()
    seen: dict[str, int] = {}

    def slow_log_analysis(rec, result, *, first_frame=0):  # type: ignore[no-untyped-def]
        started.set()
        t0 = time.monotonic()
        while st.stats.frames_logged < 15 and time.monotonic() - t0 < 5.0:  # frames logged meanwhile?
            time.sleep(0.01)
        seen["frames_during"] = st.stats.frames_logged
        time.sleep(0.3)
        done.set()

    monkeypatch.setattr(stream_mod.schema, "log_analysis", slow_log_analysis)
    img = np.zeros((50, 40), np.uint8)

    def frame(i: int) -> FrameRecord:
        return FrameRecord(index=i, t_s=100.0 + i / 30, image=img, base_from_probe=np.eye(4), force_n=5.0,
                           mm_per_row=0.08, mm_per_col=0.08)

    with Streamer(StreamConfig(path=tmp_path / "a.rrd", frame_codec="raw"), _meta()) as st:
        for i in range(5):
            st.frame(frame(i))
        st.analysis(object(), first_frame=0)
        assert started.wait(5.0)
        for i in range(5, 20):
            st.frame(frame(i))
    assert done.is_set()  # close waited for the results
    assert seen["frames_during"] >= 15  # the frames after the results did not wait behind them
    assert st.stats.frames_disk == 20 and st.stats.disk_dropped == 0


def test_the_analysis_thread_writes_nothing_once_the_recording_stopped() -> None:
    """After a write error or a full disk the streamer drops its stream; the results' thread then logs nothing
    more (nothing after the point the file was cut back at, no wait on a dead writer)."""
    from types import SimpleNamespace

    from console.stream import _WhileOpen

    calls: list[str] = []
    rec = SimpleNamespace(log=lambda *a, **k: calls.append("log"), flush=lambda: calls.append("flush"))
    streamer = SimpleNamespace(_rec=rec)
    guarded = _WhileOpen(streamer, rec)  # type: ignore[arg-type]
    guarded.log("x", 1)
    guarded.flush()
    streamer._rec = None  # the recording stopped
    guarded.log("x", 2)
    guarded.flush()
    assert calls == ["log", "flush"]
