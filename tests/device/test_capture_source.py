"""CaptureFrameSource tested on a video file written with cv2.VideoWriter."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from device.base import DeviceError, DeviceNotFoundError, EndOfStreamError, StaleFrameError
from device.capture import CaptureConfig, CaptureFrameSource

N_FRAMES = 12
FPS = 50.0


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("video") / "bmode.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), FPS, (64, 48))
    assert writer.isOpened()
    for i in range(N_FRAMES):
        img = np.full((48, 64, 3), 10 + 20 * i, np.uint8)
        img[20:28, 30:34] = 255
        writer.write(img)
    writer.release()
    return path


def test_replays_every_frame_in_order(video: Path) -> None:
    cfg = CaptureConfig(device=str(video), realtime=False, mm_per_row=0.1, mm_per_col=0.1)
    with CaptureFrameSource(cfg) as src:
        got = []
        for _ in range(N_FRAMES):
            got.append(src.read(timeout_s=2.0))
            time.sleep(0.002)  # a slow reader still gets every frame
        with pytest.raises(EndOfStreamError):
            src.read(timeout_s=2.0)
    assert [f.index for f in got] == list(range(N_FRAMES))
    assert all(f.image.shape == (48, 64) and f.image.dtype == np.uint8 for f in got)
    means = [float(np.median(f.image)) for f in got]
    assert np.allclose(means, [10 + 20 * i for i in range(N_FRAMES)], atol=4)
    t = np.array([f.t_s for f in got])
    assert np.all(np.diff(t) > 0)
    assert got[0].mm_per_row == 0.1 and got[0].source.startswith("capture")


def test_plays_at_the_file_rate_like_a_live_source(video: Path) -> None:
    with CaptureFrameSource(CaptureConfig(device=str(video))) as src:
        got = []
        with pytest.raises(EndOfStreamError):
            while True:
                got.append(src.read(timeout_s=2.0))
    idx = [f.index for f in got]
    assert idx == sorted(set(idx)) and idx[-1] == N_FRAMES - 1  # in order; the last frame is never lost
    t = np.array([f.t_s for f in got])
    assert np.all(np.diff(t) > 0)  # monotonic timestamps
    period = (t[-1] - t[0]) / (idx[-1] - idx[0])
    assert period == pytest.approx(1.0 / FPS, rel=0.3)


def test_latest_raises_when_stale(video: Path) -> None:
    with CaptureFrameSource(CaptureConfig(device=str(video))) as src:
        f = src.read()
        assert src.latest(max_age_ms=500).index >= f.index
        time.sleep(N_FRAMES / FPS + 0.1)  # the file has ended: frames stop coming
        with pytest.raises(StaleFrameError, match="ms old"):
            src.latest(max_age_ms=50)


def test_loop_and_crop_and_colour(video: Path) -> None:
    cfg = CaptureConfig(device=str(video), loop=True, realtime=False, grayscale=False, crop=(8, 4, 32, 16))
    with CaptureFrameSource(cfg) as src:
        frames = [src.read(timeout_s=1.0) for _ in range(2 * N_FRAMES + 3)]
    assert frames[-1].index == 2 * N_FRAMES + 2
    assert frames[0].image.shape == (16, 32, 3)


def test_missing_file_and_device() -> None:
    with pytest.raises(DeviceNotFoundError, match="not found"):
        CaptureFrameSource(CaptureConfig(device="/no/such/video.avi")).connect()
    with pytest.raises(DeviceNotFoundError, match="capture card"):
        CaptureFrameSource(CaptureConfig(device="/dev/video99")).connect()


def test_undecodable_file(tmp_path: Path) -> None:
    bad = tmp_path / "not_a_video.avi"
    bad.write_bytes(b"hello")
    with pytest.raises(DeviceError, match="could not decode"):
        CaptureFrameSource(CaptureConfig(device=str(bad))).connect()


def test_no_io_before_connect_and_read_needs_connect(video: Path) -> None:
    src = CaptureFrameSource(CaptureConfig(device=str(video)))
    assert not src.is_connected
    with pytest.raises(DeviceError, match="not connected"):
        src.read()


@pytest.mark.expect_log(r"does not fit the")
def test_crop_outside_the_image_is_reported(video: Path) -> None:
    src = CaptureFrameSource(CaptureConfig(device=str(video), crop=(0, 0, 500, 500)))
    with src, pytest.raises(DeviceError, match="crop"):
        src.read(timeout_s=1.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"device": ""}, "empty"),
        ({"device": -1}, "index"),
        ({"device": 0, "fps": 0.0}, "fps"),
        ({"device": 0, "crop": (0, 0, 0, 10)}, "crop"),
        ({"device": 0, "mm_per_row": -0.1}, "mm_per_row"),
    ],
)
def test_bad_capture_config(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CaptureConfig(**kwargs)  # type: ignore[arg-type]
