"""The image-source warnings: only when frames really stop, once per outage; an ended source says so once."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import console.session as session_mod
from console.session import Session
from device.base import DeviceError, EndOfStreamError, Frame


class _Frames:
    """Frames at 20 Hz during the ``on`` intervals (seconds from the first read), timeouts between, then the end."""

    name = "fake"
    time_offset_s = 0.0
    is_connected = True

    def __init__(self, on: list[tuple[float, float]], end_s: float) -> None:
        self.on, self.end_s = on, end_s
        self.t0: float | None = None
        self.i = 0

    def read(self, timeout_s: float = 1.0) -> Frame:
        now = time.monotonic()
        self.t0 = self.t0 or now
        t = now - self.t0
        if t >= self.end_s:
            raise EndOfStreamError("fake: no more frames (end of stream)")
        if any(a <= t < b for a, b in self.on):
            time.sleep(0.05)
            self.i += 1
            return Frame(image=np.zeros((8, 8), np.uint8), t_s=time.monotonic(), index=self.i, source="fake")
        time.sleep(min(timeout_s, 0.1))
        raise DeviceError(f"fake: no new frame within {timeout_s:.3f} s; is the source running?")


class _Streamer:
    def __init__(self) -> None:
        self.failure = None
        self.events: list[str] = []
        self.stats = SimpleNamespace(live_dropped=0, disk_dropped=0, frames_disk=0)
        self.config = SimpleNamespace(path="x.rrd")

    def frame(self, record: Any) -> None:
        pass

    def event(self, t_s: float, text: str, **kw: Any) -> None:
        self.events.append(text)


def _run(frames: _Frames, seconds: float) -> tuple[list[str], list[str]]:
    robot = SimpleNamespace(state=lambda: SimpleNamespace(force_n=5.0))
    streamer = _Streamer()
    s = Session(robot, frames, lambda img: None, streamer, mm_per_col=0.1)  # type: ignore[arg-type]
    s._pose_at = lambda t: np.eye(4)  # type: ignore[method-assign]
    s._running.set()
    th = threading.Thread(target=s._frame_loop, daemon=True)
    th.start()
    time.sleep(seconds)
    s._running.clear()
    th.join(timeout=10)
    return s.messages, streamer.events


def test_slow_start_and_steady_frames_give_no_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(session_mod, "FIRST_FRAME_S", 5.0)
    messages, _ = _run(_Frames(on=[(1.5, 99.0)], end_s=99.0), 3.0)  # the first frame 1.5 s late, then steady
    assert messages == []


@pytest.mark.expect_log(r"image source ended", r"no new frame within")
def test_frames_that_stop_are_warned_once_and_an_end_is_said_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(session_mod, "FRAME_SILENT_S", 0.5)
    messages, events = _run(_Frames(on=[(0.0, 0.6), (2.0, 2.6)], end_s=2.6), 4.5)
    assert sum("no new frame" in m for m in messages) == 1, messages
    assert any("frames again" in e for e in events)
    assert sum("image source ended" in m for m in messages) == 1, messages
    assert "--loop-video" in messages[-1]


@pytest.mark.expect_log(r"no frame yet")
def test_no_frame_at_all_is_warned_after_the_start_allowance(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(session_mod, "FIRST_FRAME_S", 1.0)
    messages, _ = _run(_Frames(on=[], end_s=99.0), 2.0)
    assert len(messages) == 1 and "no frame yet" in messages[0]
