"""Sweeps as .rrd recordings (schema v1): exact round trip, truth, recorded masks, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from device.frames import pose_from_quat, quat_from_rotation, rotation_from_rotvec, rotvec_from_rotation
from pipeline import recording as schema
from pipeline.recording import (
    RecordingFormatError,
    open_recording,
    read_recorded_masks,
    read_sweep_rrd,
    write_sweep_rrd,
)
from pipeline.sweep import Sweep


@pytest.fixture(autouse=True)
def _strict() -> None:
    rr.set_strict_mode(True)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def _sweep(n: int = 5, truth: bool = True) -> Sweep:
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, size=(n, 24, 18), dtype=np.uint8)
    poses = np.stack([pose_from_quat(rng.normal(size=3) * 20, quat_from_rotation(_rotation(rng))) for _ in range(n)])
    lumen = rng.random((n, 24, 18)) > 0.7
    im = rng.random((n, 24, 18)) > 0.9
    cols = {"frame": np.arange(n, dtype=float), "time_s": 0.5 + np.arange(n) / 30.0, "imt_mm": rng.random(n),
            "visible": np.ones(n), "centroid_col": rng.random(n) * 18}
    force = rng.random(n) * 5
    force[1] = np.nan
    return Sweep(frames=frames, times_s=0.5 + np.arange(n) / 30.0, base_from_probe=poses, mm_per_row=0.08,
                 mm_per_col=0.09, force_n=force, lumen_masks=lumen if truth else None,
                 im_masks=im if truth else None, truth=cols if truth else None,
                 meta={"frame_rate_hz": 30.0, "source": {"kind": "test", "subject": 7}})


def test_schema_constants_are_unchanged() -> None:
    assert (schema.APPLICATION_ID, schema.SCHEMA_NAME, schema.SCHEMA_VERSION) == ("carotid", "carotid-recording", 2)
    assert (schema.TIMELINE_FRAME, schema.TIMELINE_TIME) == ("frame", "time")
    assert (schema.META, schema.BMODE, schema.LUMEN, schema.INTIMA_MEDIA) == (
        "meta", "us/bmode", "us/bmode/lumen", "us/bmode/intima_media")
    assert (schema.FRAME_FORCE, schema.PROBE, schema.ANALYSIS) == ("us/force_n", "world/probe", "analysis")
    assert (schema.CLASS_LUMEN, schema.CLASS_INTIMA_MEDIA) == (1, 2)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    s = _sweep()
    path = write_sweep_rrd(s, tmp_path / "s.rrd")
    r = read_sweep_rrd(path)
    assert np.array_equal(r.frames, s.frames)  # raw L8: byte-exact
    assert np.allclose(r.times_s, s.times_s, atol=1e-9)
    assert np.allclose(r.base_from_probe, s.base_from_probe, atol=2e-5)  # Transform3D stores float32
    assert np.allclose(r.force_n, s.force_n, equal_nan=True)
    assert (r.mm_per_row, r.mm_per_col) == (0.08, 0.09)
    assert r.meta["source"] == {"kind": "test", "subject": 7} and r.meta["frame_numbers"] == list(range(5))
    assert r.lumen_masks is not None and np.array_equal(r.lumen_masks, s.lumen_masks)
    assert r.im_masks is not None and np.array_equal(r.im_masks, s.im_masks)
    assert r.truth is not None and s.truth is not None
    assert np.allclose(r.truth["imt_mm"], s.truth["imt_mm"]) and np.allclose(r.truth["visible"], 1.0)
    # The meta document carries what the schema asks for.
    from rerun.chunk import RrdReader

    meta = None
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path == "/meta":
            meta = json.loads(chunk.to_record_batch().column("TextDocument:text")[0].values[0].as_py())
    assert meta is not None
    for key, value in (("schema", "carotid-recording"), ("schema_version", schema.SCHEMA_VERSION),
                           ("rows", 24), ("cols", 18),
                       ("mm_per_row", 0.08), ("mm_per_col", 0.09), ("frame_rate_hz", 30.0)):
        assert meta[key] == value
    no_truth = read_sweep_rrd(path, with_truth=False)
    assert no_truth.truth is None and no_truth.lumen_masks is None
    with pytest.raises(FileExistsError):
        write_sweep_rrd(s, path)


def test_poses_on_the_time_timeline_are_interpolated(tmp_path: Path) -> None:
    s = _sweep(truth=False)
    rec = open_recording(tmp_path / "t.rrd")
    meta = {"schema": schema.SCHEMA_NAME, "schema_version": 1, "mm_per_row": 0.1, "mm_per_col": 0.1,
            "rows": 24, "cols": 18, "frame_rate_hz": 30.0}
    rec.log(schema.META, rr.TextDocument(json.dumps(meta)), static=True)
    for i in range(len(s)):
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(s.times_s[i]))
        rec.log(schema.BMODE, rr.Image(s.frames[i], color_model="L"))
    rec.reset_time()
    for k, t in enumerate(np.linspace(0.4, 0.7, 10)):  # robot-rate poses, time only
        rec.set_time("time", duration=float(t))
        rec.log(schema.PROBE, rr.Transform3D(translation=[float(k), 0.0, 0.0]))
    rec.flush()
    rec.disconnect()
    r = read_sweep_rrd(tmp_path / "t.rrd")
    expected_x = np.interp(s.times_s, np.linspace(0.4, 0.7, 10), np.arange(10.0))
    assert np.allclose(r.base_from_probe[:, 0, 3], expected_x, atol=1e-5)


def test_interpolated_rotations_are_slerp(tmp_path: Path) -> None:
    """Between two pose samples the angle grows linearly in time, as live (``device.timesync``); nlerp would be
    off by up to ~1e-4 rad at the 0.3 rad per sample here."""
    s = _sweep(truth=False)
    rec = open_recording(tmp_path / "t.rrd")
    meta = {"schema": schema.SCHEMA_NAME, "schema_version": 1, "mm_per_row": 0.1, "mm_per_col": 0.1,
            "rows": 24, "cols": 18, "frame_rate_hz": 30.0}
    rec.log(schema.META, rr.TextDocument(json.dumps(meta)), static=True)
    for i in range(len(s)):
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(s.times_s[i]))
        rec.log(schema.BMODE, rr.Image(s.frames[i], color_model="L"))
    rec.reset_time()
    pose_t = np.linspace(s.times_s[0] - 0.01, s.times_s[-1] + 0.01, 4)  # the frames fall between samples
    for k, t in enumerate(pose_t):
        rec.set_time("time", duration=float(t))
        q = quat_from_rotation(rotation_from_rotvec([0.0, 0.0, 0.3 * k]))
        rec.log(schema.PROBE, rr.Transform3D(translation=[float(k), 0.0, 0.0], quaternion=rr.Quaternion(xyzw=q)))
    rec.flush()
    rec.disconnect()
    r = read_sweep_rrd(tmp_path / "t.rrd")
    k = np.interp(s.times_s, pose_t, np.arange(4.0))
    assert np.allclose(r.base_from_probe[:, 0, 3], k, atol=1e-5)
    angle = np.array([rotvec_from_rotation(p[:3, :3])[2] for p in r.base_from_probe])
    assert np.allclose(angle, 0.3 * k, atol=1e-6)


def test_recorded_masks(tmp_path: Path) -> None:
    s = _sweep(truth=False)
    rec = open_recording(tmp_path / "m.rrd")
    from pipeline.recording import log_sweep

    log_sweep(rec, s)
    rec.set_time("frame", sequence=2)
    rec.log(schema.LUMEN, rr.SegmentationImage(np.ones((24, 18), np.uint8)))
    rec.flush()
    rec.disconnect()
    m = read_recorded_masks(tmp_path / "m.rrd")
    assert m is not None and m.shape == (5, 24, 18) and m[2].all() and not m[[0, 1, 3, 4]].any()
    assert read_recorded_masks(tmp_path / "m.rrd", entity="nothing/here") is None


def test_a_session_recording_reads_its_automatic_scan(tmp_path: Path) -> None:
    from pipeline.recording import log_sweep

    s = _sweep(n=6, truth=False)
    rec = open_recording(tmp_path / "session.rrd")
    log_sweep(rec, s)
    rec.log(schema.SCAN, rr.AnyValues(start_frame=1, end_frame=-1, target_force_n=5.0, x_desire_px=9.0), static=True)
    rec.log(schema.SCAN, rr.AnyValues(start_frame=1, end_frame=4, target_force_n=5.0, x_desire_px=9.0), static=True)
    rec.set_time("frame", sequence=2)
    rec.log(schema.LUMEN, rr.SegmentationImage(np.ones((24, 18), np.uint8)))
    rec.flush()
    rec.disconnect()
    r = read_sweep_rrd(tmp_path / "session.rrd")
    assert r.meta["frame_numbers"] == [1, 2, 3, 4] and r.meta["scan_frames"] == [1, 4]
    assert np.array_equal(r.frames, s.frames[1:5])
    masks = read_recorded_masks(tmp_path / "session.rrd", frame_numbers=r.meta["frame_numbers"])
    assert masks is not None and masks.shape == (4, 24, 18) and masks[1].all() and not masks[0].any()
    assert len(read_sweep_rrd(tmp_path / "session.rrd", scan_only=False)) == 6
    # Written again (as carotid analyze does into analysis.rrd), the frames keep their numbers.
    again = read_sweep_rrd(write_sweep_rrd(r, tmp_path / "again.rrd"))
    assert again.meta["frame_numbers"] == [1, 2, 3, 4] and np.array_equal(again.frames, r.frames)


def _write(path: Path, *, meta: dict | None, pose_frames: range, image: np.ndarray | None = None) -> Path:
    rec = open_recording(path)
    if meta is not None:
        rec.log(schema.META, rr.TextDocument(json.dumps(meta)), static=True)
    img = np.zeros((6, 5), np.uint8) if image is None else image
    for i in range(4):
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=i / 30.0)
        rec.log(schema.BMODE, rr.Image(img, color_model="L" if img.ndim == 2 else "RGB"))
        if i in pose_frames:
            rec.log(schema.PROBE, rr.Transform3D(translation=[0.0, i, 0.0]))
    rec.flush()
    rec.disconnect()
    return path


def test_bad_recordings_give_clear_errors(tmp_path: Path) -> None:
    good_meta = {"schema": schema.SCHEMA_NAME, "schema_version": 1, "mm_per_row": 0.1, "mm_per_col": 0.1}
    with pytest.raises(RecordingFormatError, match="is missing"):
        read_sweep_rrd(tmp_path / "nope.rrd")
    (tmp_path / "garbage.rrd").write_bytes(b"this is not a recording" * 10)
    with pytest.raises(RecordingFormatError, match=r"not a readable Rerun recording|no static 'meta'"):
        read_sweep_rrd(tmp_path / "garbage.rrd")
    with pytest.raises(RecordingFormatError, match="no static 'meta'"):
        read_sweep_rrd(_write(tmp_path / "a.rrd", meta=None, pose_frames=range(4)))
    with pytest.raises(RecordingFormatError, match=r"2 frame\(s\) \(2, 3\) have a 'us/bmode' image but no"):
        read_sweep_rrd(_write(tmp_path / "b.rrd", meta=good_meta, pose_frames=range(2)))
    with pytest.raises(RecordingFormatError, match="newer than this reader"):
        read_sweep_rrd(_write(tmp_path / "c.rrd", meta=dict(good_meta, schema_version=99), pose_frames=range(4)))
    with pytest.raises(RecordingFormatError, match="mm_per_row"):
        read_sweep_rrd(_write(tmp_path / "d.rrd", meta=dict(good_meta, mm_per_row=0), pose_frames=range(4)))
    with pytest.raises(RecordingFormatError, match="8-bit single-channel"):
        read_sweep_rrd(_write(tmp_path / "e.rrd", meta=good_meta, pose_frames=range(4),
                              image=np.zeros((6, 5, 3), np.uint8)))
    ok = read_sweep_rrd(_write(tmp_path / "f.rrd", meta=good_meta, pose_frames=range(4)))
    assert len(ok) == 4 and np.allclose(ok.base_from_probe[:, 1, 3], np.arange(4))
