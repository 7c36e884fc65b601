"""Incomplete scans are said to be incomplete; teleoperation is not a scan unless asked; bad poses and cut
files get one line naming the file and frame (pipeline.recording, carotid analyze, carotid scan-report)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from console.cli import main
from console.stream import FrameRecord, StreamConfig, Streamer
from pipeline.recording import RecordingFormatError, read_sweep_rrd

META = {"mm_per_row": 0.1, "mm_per_col": 0.1, "rows": 60, "cols": 50, "frame_rate_hz": 20.0, "subject_id": "P-001"}


def _session(path: Path, *, scan: tuple[int, int] | None, n: int = 30, bad_pose_at: int | None = None) -> Path:
    """A console-like session recording: state events, n frames moving 0.2 mm each, optionally a scan marker."""
    rng = np.random.default_rng(0)
    with Streamer(StreamConfig(path=path, reserve_bytes=0), META) as st:
        st.event(1.0, "CONNECT -> TELEOP: connected", state=True, frame=0)
        for i in range(n):
            if scan is not None and i == scan[0]:
                st.scan_marker(start_frame=i, target_force_n=5.0, x_desire_px=25.0)
            pose = np.eye(4)
            pose[1, 3] = 0.2 * i
            if i == bad_pose_at:
                pose[0, 3] = np.nan
            st.frame(FrameRecord(index=i, t_s=2.0 + i / 20, image=rng.integers(0, 255, (60, 50), dtype=np.uint8),
                                 base_from_probe=pose, force_n=5.0, mm_per_row=0.1, mm_per_col=0.1))
            if scan is not None and scan[1] >= 0 and i == scan[1]:
                st.scan_marker(start_frame=scan[0], end_frame=i, target_force_n=5.0, x_desire_px=25.0)
    return path


def test_a_finished_scan_is_read_and_said_complete(tmp_path: Path) -> None:
    sw = read_sweep_rrd(_session(tmp_path / "done.rrd", scan=(10, 25)))
    assert len(sw) == 16 and sw.meta["scan"] == {"kind": "automatic scan", "complete": True, "start_frame": 10,
                                                "end_frame": 25, "frames": 16, "length_mm": 3.0}


@pytest.mark.expect_log(r"did not finish")
def test_an_interrupted_scan_is_said_incomplete(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _session(tmp_path / "cut.rrd", scan=(10, -1))
    sw = read_sweep_rrd(path)
    assert len(sw) == 20 and sw.meta["scan"]["complete"] is False and sw.meta["scan"]["end_frame"] is None
    assert main(["scan-report", str(path)]) == 0
    assert "scan INCOMPLETE" in capsys.readouterr().out


@pytest.mark.expect_log(r"no automatic scan")
def test_teleoperation_is_not_a_scan_unless_asked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _session(tmp_path / "teleop.rrd", scan=None, n=22)
    with pytest.raises(RecordingFormatError, match="no automatic scan.*22 frames are teleoperation.*--teleop"):
        read_sweep_rrd(path)
    assert main(["analyze", str(path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "--teleop" in err and "Traceback" not in err
    sw = read_sweep_rrd(path, teleop=True)
    assert len(sw) == 22 and sw.meta["scan"]["kind"] == "teleoperation"
    from console.commands.analyze import scan_status

    assert scan_status(sw.meta["scan"]).startswith("NOT A SCAN")


def test_a_sweep_recording_without_session_markers_is_read_whole(tmp_path: Path) -> None:
    from pipeline.recording import write_sweep_rrd
    from pipeline.sweep import Sweep

    n = 12
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, 1, 3] = np.arange(n) * 0.3
    sweep = Sweep(frames=np.zeros((n, 20, 20), np.uint8), times_s=np.arange(n) / 10.0, base_from_probe=poses,
                  mm_per_row=0.1, mm_per_col=0.1)
    write_sweep_rrd(sweep, tmp_path / "s.rrd")
    sw = read_sweep_rrd(tmp_path / "s.rrd")
    assert len(sw) == n and sw.meta["scan"]["kind"] == "sweep" and sw.meta["scan"]["complete"]


def test_a_nan_pose_names_file_and_frame(tmp_path: Path) -> None:
    path = _session(tmp_path / "nan.rrd", scan=(0, 9), n=10, bad_pose_at=4)
    with pytest.raises(RecordingFormatError, match=r"nan\.rrd frame 4 'world/probe': the translation is not finite"):
        read_sweep_rrd(path)


def test_a_quaternion_far_from_unit_norm_is_refused(tmp_path: Path) -> None:
    import rerun as rr

    from pipeline import recording as schema

    path = tmp_path / "q.rrd"
    rec = schema.open_recording(path)
    import json

    rec.log(schema.META, rr.TextDocument(json.dumps(dict(META, schema=schema.SCHEMA_NAME,
                                                         schema_version=schema.SCHEMA_VERSION))), static=True)
    for i in range(3):
        rec.set_time(schema.TIMELINE_FRAME, sequence=i)
        rec.set_time(schema.TIMELINE_TIME, duration=i / 20)
        rec.log(schema.BMODE, rr.Image(np.zeros((60, 50), np.uint8), color_model="L"))
        q = [0.0, 0.0, 0.0, 3.2 if i == 1 else 1.0]
        rec.log(schema.PROBE, rr.Transform3D(translation=[0, i, 0], quaternion=rr.Quaternion(xyzw=q)))
    rec.flush()
    rec.disconnect()
    with pytest.raises(RecordingFormatError, match=r"q\.rrd frame 1 'world/probe': the quaternion's norm is 3\.2"):
        read_sweep_rrd(path)


@pytest.mark.expect_log(r"ends in a message cut short")
def test_a_file_cut_mid_message_gets_the_repair_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _session(tmp_path / "whole.rrd", scan=(0, 20), n=21)
    data = path.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) // 2])
    for argv in (["analyze", str(cut), "--out", str(tmp_path / "o")], ["scan-report", str(cut)]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert f"rerun rrd optimize --continue-on-error {cut}" in err and "Traceback" not in err
