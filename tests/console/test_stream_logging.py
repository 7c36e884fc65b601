"""Telemetry is sent in columns (console.stream): every record arrives, with its time and, once a frame has
been logged, the frame it was logged after."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from console.scan_report import _table
from console.stream import TELEMETRY_BATCH, FrameRecord, StreamConfig, Streamer, TelemetryRecord
from pipeline import recording as schema

META = {"mm_per_row": 0.08, "mm_per_col": 0.08, "rows": 50, "cols": 40, "frame_rate_hz": 30.0, "subject_id": "t",
        "software_version": "t"}


def _rows(table: dict, entity: str) -> list[tuple[float, list[float], int | None]]:
    out = []
    for b in table[entity]:
        if "Scalars:scalars" not in b.schema.names:
            continue  # the static series style
        frames = b.column("frame").to_pylist() if "frame" in b.schema.names else [None] * b.num_rows
        times = [t.total_seconds() for t in b.column("time").to_pylist()]
        out += list(zip(times, b.column("Scalars:scalars").to_pylist(), frames, strict=True))
    return sorted(out, key=lambda r: r[0])


def test_every_telemetry_record_arrives_with_its_time_and_frame(tmp_path: Path) -> None:
    path = tmp_path / "t.rrd"
    n = 2 * TELEMETRY_BATCH + 30  # full batches, one split by the first frame, and a rest sent at close
    with Streamer(StreamConfig(path=path), META) as st:
        for i in range(n):
            if i == 37:
                st.frame(FrameRecord(index=4, t_s=100.37, image=np.zeros((50, 40), np.uint8),
                                     base_from_probe=np.eye(4), force_n=1.0))
            st.telemetry(TelemetryRecord(t_s=100 + i / 100, force_n=float(i), force_target_n=None if i < 60 else 5.0,
                                         motor_angles_rad=np.full(6, i * 0.01), imu_quat_xyzw=np.array([0, 0, 0, 1.0])))
    assert st.stats.telemetry == n
    t = _table(path)
    force = _rows(t, schema.ROBOT_FORCE)
    assert [v[0] for _, v, _ in force] == [float(i) for i in range(n)]
    assert np.allclose([s for s, _, _ in force], [100 + i / 100 for i in range(n)])
    assert [f for _, _, f in force] == [None] * 37 + [4] * (n - 37)
    target = _rows(t, schema.ROBOT_FORCE_TARGET)
    assert len(target) == n - 60 and all(v == [5.0] for _, v, _ in target)
    motors = _rows(t, schema.ROBOT_MOTORS)
    assert len(motors) == n and np.allclose(motors[5][1], [0.05] * 6)
    assert len(_rows(t, schema.ROBOT_IMU)) == n


class _FastLive:
    def __init__(self) -> None:
        self.frames = 0

    def set_time(self, *a, **k) -> None:  # type: ignore[no-untyped-def]
        pass

    def reset_time(self) -> None:
        pass

    def log(self, entity, *a, **k) -> None:  # type: ignore[no-untyped-def]
        if entity == schema.BMODE:
            self.frames += 1

    def flush(self, *a, **k) -> None:  # type: ignore[no-untyped-def]
        pass


def test_the_live_view_yields_to_a_recording_that_is_behind(tmp_path: Path) -> None:
    """A slow disk path (here 5 ms a frame) builds a backlog; the live view then gets no turn and drops its
    oldest frames, while every frame reaches the recording."""
    import time

    st = Streamer(StreamConfig(path=tmp_path / "b.rrd", live_queue=4), META)
    st.open()
    live = _FastLive()
    st._live = live
    slow = st._log_frame

    def slow_disk(rec, f, *, live):  # type: ignore[no-untyped-def]
        if not live:
            time.sleep(0.005)
        slow(rec, f, live=live)

    st._log_frame = slow_disk  # type: ignore[method-assign]
    img = np.zeros((50, 40), np.uint8)
    for i in range(200):
        st.frame(FrameRecord(index=i, t_s=float(i), image=img, base_from_probe=np.eye(4), force_n=1.0))
    st.close()
    assert st.stats.frames_disk == 200
    assert st.stats.live_dropped > 100, st.stats.live_dropped
    assert st.stats.frames_live + st.stats.live_dropped == 200
