"""A recording whose last message is cut short (a session killed while Rerun's writer had half a message on
disk) is read up to its last whole message, with a warning, by both readers; a whole file is left alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from console.scan_report import _table
from pipeline import recording as schema
from pipeline.recording import read_sweep_rrd, whole_messages_length


def _write(path: Path, frames: list[np.ndarray]) -> None:
    """A recording as the console writes one: the meta first, then frames flushed as they come."""
    import json

    import rerun as rr

    rec = rr.RecordingStream(schema.APPLICATION_ID)
    rec.save(str(path))
    meta = {"schema": schema.SCHEMA_NAME, "schema_version": schema.SCHEMA_VERSION, "mm_per_row": 0.1,
            "mm_per_col": 0.1, "frame_rate_hz": 10.0}
    rec.log(schema.META, rr.TextDocument(json.dumps(meta)), static=True)
    rec.flush()
    for i, img in enumerate(frames):
        rec.set_time(schema.TIMELINE_FRAME, sequence=i)
        rec.set_time(schema.TIMELINE_TIME, duration=0.1 * i)
        pose = rr.Transform3D(translation=[0.0, 0.5 * i, 0.0], quaternion=rr.Quaternion(xyzw=[0, 0, 0, 1]))
        rec.log(schema.PROBE, pose)
        rec.log(schema.BMODE, rr.Image(img, color_model="L"))
        rec.flush()
    del rec



@pytest.mark.expect_log(r"ends in a message cut short")
def test_a_cut_recording_reads_up_to_its_last_whole_message(tmp_path: Path) -> None:
    import struct

    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, (60, 50), dtype=np.uint8) for _ in range(6)]
    whole = tmp_path / "whole.rrd"
    _write(whole, frames)
    assert whole_messages_length(whole) is None
    assert len(read_sweep_rrd(whole, with_truth=False).frames) == 6
    data = whole.read_bytes()
    # Cut inside the last data message before the end marker, as a kill during a write leaves it.
    pos, starts = 12, []
    while pos + 16 <= len(data):
        kind, length = struct.unpack_from("<QQ", data, pos)
        if kind == 0:
            break
        starts.append((pos, length))
        pos += 16 + length
    last, length = starts[-1]
    cut_at = last + 16 + length // 2
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[:cut_at])
    assert whole_messages_length(cut) == last
    back = read_sweep_rrd(cut, with_truth=False)
    n = len(back.frames)
    assert 1 <= n <= 6
    assert np.array_equal(np.asarray(back.frames), np.stack(frames[:n]))
    assert len(_table(cut)[schema.BMODE]) >= 1
    assert cut.read_bytes() == data[:cut_at]  # the file itself is not touched


def test_not_an_rrd_is_not_cut(tmp_path: Path) -> None:
    p = tmp_path / "x.rrd"
    p.write_bytes(b"not a recording at all")
    assert whole_messages_length(p) is None
