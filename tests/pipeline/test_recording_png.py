"""Recorded B-mode frames as PNG: read back bit-exact; a lossy encoding is refused by name."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr

from pipeline import recording as schema
from pipeline.recording import RecordingFormatError, read_sweep_rrd


def _write(path: Path, frames: list[np.ndarray], *, codec: str) -> None:
    rec = rr.RecordingStream(schema.APPLICATION_ID)
    rec.save(str(path))
    meta = {"schema": schema.SCHEMA_NAME, "schema_version": schema.SCHEMA_VERSION, "mm_per_row": 0.1,
            "mm_per_col": 0.1, "frame_rate_hz": 10.0}
    rec.log(schema.META, rr.TextDocument(json.dumps(meta)), static=True)
    for i, img in enumerate(frames):
        rec.set_time(schema.TIMELINE_FRAME, sequence=i)
        rec.set_time(schema.TIMELINE_TIME, duration=0.1 * i)
        pose = np.eye(4)
        pose[1, 3] = 0.5 * i
        rec.log(schema.PROBE, rr.Transform3D(translation=pose[:3, 3], quaternion=rr.Quaternion(xyzw=[0, 0, 0, 1])))
        if codec == "png":
            _, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            rec.log(schema.BMODE, rr.EncodedImage(contents=buf.tobytes(), media_type="image/png"))
        elif codec == "jpeg":
            _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
            rec.log(schema.BMODE, rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        else:
            rec.log(schema.BMODE, rr.Image(img, color_model="L"))
    rec.flush()
    del rec


def _frames(n: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.integers(0, 256, (40, 36), dtype=np.uint8) for _ in range(n)]


def test_png_frames_read_back_bit_exact(tmp_path: Path) -> None:
    frames = _frames()
    _write(tmp_path / "png.rrd", frames, codec="png")
    _write(tmp_path / "raw.rrd", frames, codec="raw")
    png = read_sweep_rrd(tmp_path / "png.rrd", with_truth=False)
    raw = read_sweep_rrd(tmp_path / "raw.rrd", with_truth=False)
    assert np.array_equal(np.asarray(png.frames), np.stack(frames))
    assert np.array_equal(np.asarray(png.frames), np.asarray(raw.frames))
    assert (tmp_path / "png.rrd").stat().st_size > 0


def test_lossy_frames_are_refused_by_name(tmp_path: Path) -> None:
    _write(tmp_path / "jpeg.rrd", _frames(2), codec="jpeg")
    with pytest.raises(RecordingFormatError, match="image/jpeg, not lossless"):
        read_sweep_rrd(tmp_path / "jpeg.rrd", with_truth=False)


def test_the_console_records_png_bit_exact_and_smaller(tmp_path: Path) -> None:
    """The streamer's default codec is PNG: B-mode frames come back bit-exact and take well under half of raw."""
    from console.stream import FrameRecord, StreamConfig, Streamer
    from device.sim.neck import NeckConfig, SimNeck

    assert StreamConfig(path=tmp_path / "x.rrd").frame_codec == "png"
    with pytest.raises(ValueError, match="frame_codec"):
        StreamConfig(path=tmp_path / "x.rrd", frame_codec="jpeg")
    neck = SimNeck(2, NeckConfig(render_threads=1))
    images = [neck.render(neck.home_pose(), 0.5 + 0.1 * i).image for i in range(3)]
    rows, cols = images[0].shape
    meta = {"mm_per_row": neck.mm_per_row, "mm_per_col": neck.mm_per_col, "rows": rows, "cols": cols,
            "frame_rate_hz": 30.0, "subject_id": "test", "software_version": "test"}
    sizes = {}
    for codec in ("png", "raw"):
        path = tmp_path / f"{codec}.rrd"
        with Streamer(StreamConfig(path=path, frame_codec=codec), meta) as st:
            for i, img in enumerate(images):
                pose = np.eye(4)
                pose[1, 3] = 0.2 * i
                st.frame(FrameRecord(index=i, t_s=10.0 + i / 30, image=img, base_from_probe=pose, force_n=5.0,
                                     mm_per_row=neck.mm_per_row, mm_per_col=neck.mm_per_col))
        sizes[codec] = st.stats.frame_bytes
        sweep = read_sweep_rrd(path, with_truth=False)
        assert np.array_equal(np.asarray(sweep.frames), np.stack(images)), codec
    assert sizes["raw"] == 3 * rows * cols
    assert sizes["png"] < 0.4 * sizes["raw"], sizes
