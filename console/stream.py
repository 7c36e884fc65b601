"""Rerun logging off the control thread: the recording on disk is lossless, only the live view may drop.

Producers (the control loop, the frame loop) call ``Streamer.frame(...)``, ``telemetry(...)``, ``event(...)``
and never wait: each call puts a record on a queue and returns. One logging thread takes the records and logs
them, following the schema of ``pipeline.recording`` (``docs/recording.md``):

* to the **disk** recording (``rec.save(path)``: chunks reach the file as they are logged, so a crash keeps
  what was recorded), raw B-mode frames, every one; its queue is large, and a record that cannot be queued is
  counted and reported as an ERROR (data lost), which on this machine does not happen. The file is claimed
  exclusively first (``console.storage.claim``: an existing recording is never overwritten). Frames are PNG
  (``frame_codec``; lossless, bit-exact, about a fifth of the raw size, 3.4 ms a frame here). Every
  ``flush_interval_s`` the logging thread flushes Rerun's file sink: a write error (a full disk, a lost
  device) raises there, and only frames flushed without one count as recorded (``StreamStats.frames_disk``).
  On a write error the file is cut back to the end of the last flush, so what was written stays readable; when
  the free space falls to ``reserve_bytes`` the recording is closed cleanly, footer and all, before the disk
  is full. Either way ``Streamer.failure`` says what happened, the session stops the scan (FAULT) and the
  command exits non-zero;
* to the **live** viewer, when there is one, a second stream with the same recording id: frames as JPEG,
  through a short queue that drops the oldest frame when the viewer falls behind; drops are counted and shown.

One private ``_log_<stream>`` function per data stream.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import re
import threading
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from console.live_volume import LiveVolume
from console.storage import RESERVE_BYTES, claim, free_bytes
from device.frames import centre_col, quat_from_rotation
from pipeline import recording as schema

log = logging.getLogger(__name__)


FRAME_CODECS = ("png", "raw")
PLANE_IMAGE_EVERY = 6
"""Every 6th frame (5 a second) is also drawn in 3D at its pose in the recording (a JPEG: viewing only; at every
third frame these took a sixth of the recording)."""
VOXELS_TO_DISK_EVERY = 10
"""The live volume reaches the recording every 10th update (every 100 frames) and at the end."""
LIVE_YIELDS_AT = 30
"""Records waiting for the disk (about 0.2 s of them) above which the logging thread serves no live item."""
TELEMETRY_BATCH = 50
"""Telemetry records sent in one ``send_columns`` call at most (0.5 s at 100 Hz; also sent at every flush)."""
_PNG_PARAMS = [16, 1, 17, 3, 19, 16]
"""cv2.IMWRITE_PNG_COMPRESSION = 1, cv2.IMWRITE_PNG_STRATEGY = RLE, cv2.IMWRITE_PNG_FILTER = SUB: of the zlib
levels and strategies the fastest on B-mode frames and also the smallest (level 3 is 1.6x the time for a larger
file). The one row filter instead of libpng's adaptive choice among five (each tried on every row): a simulated
frame (237 kB) 3.2 -> 1.8 ms for 48.7 -> 51.7 kB, a real momot frame (531 kB) 11.2 -> 6.0 ms for 108 -> 119 kB
(2026-12-18, issue 15: the encoding was a third of the logging thread's CPU)."""


@dataclass(frozen=True, kw_only=True)
class StreamConfig:
    path: Path
    live: bool = False
    """Also stream to a spawned native viewer (needs a display)."""
    live_queue: int = 8
    disk_queue: int = 20_000
    jpeg_quality: int = 85
    voxel_size_mm: float = 0.5
    voxel_every_n_frames: int = 10
    voxel_threshold: int = 70
    rerun_executable: str | None = None
    live_to_memory: bool = False
    """Benchmarks: the live stream goes to an in-memory sink instead of a spawned viewer (same logging cost)."""
    overwrite: bool = False
    """Replace an existing file at ``path`` (the operator's ``--overwrite``); otherwise it is refused."""
    flush_interval_s: float = 0.5
    """How often the logging thread flushes the file and checks for write errors (frames count as recorded
    only once flushed)."""
    reserve_bytes: int = -1
    """Stop recording when the free space falls to this (-1: ``console.storage.RESERVE_BYTES``; 0: never)."""
    space_check_s: float = 1.0
    frame_codec: str = "png"
    """How B-mode frames are recorded: "png" (lossless, bit-exact, about 4.5x smaller than raw on B-mode: the
    dark lumen and deep field compress well) or "raw" (an L8 ``Image``: no encoding cost)."""

    def __post_init__(self) -> None:
        if self.live_queue < 1 or self.disk_queue < 100:
            raise ValueError("live_queue must be >= 1 and disk_queue >= 100")
        if self.frame_codec not in FRAME_CODECS:
            raise ValueError(f"frame_codec must be one of {', '.join(FRAME_CODECS)}, got {self.frame_codec!r}")
        if not 0.1 <= self.voxel_size_mm <= 5.0:
            raise ValueError("voxel_size_mm must be within 0.1..5 mm")
        if not 0.01 <= self.flush_interval_s <= 10.0:
            raise ValueError("flush_interval_s must be within 0.01..10 s")


@dataclass(frozen=True)
class FrameRecord:
    index: int
    t_s: float
    image: np.ndarray
    base_from_probe: np.ndarray
    force_n: float
    box: tuple[float, float, float, float] | None = None
    score: float = 0.0
    mm_per_row: float = 0.0
    mm_per_col: float = 0.0
    arrived_s: float | None = None
    """Host monotonic time the frame reached the console (``t_s`` is when it was acquired)."""


@dataclass(frozen=True)
class DetectionRecord:
    index: int
    t_s: float
    box: tuple[float, float, float, float] | None
    score: float


@dataclass(frozen=True)
class TelemetryRecord:
    t_s: float
    force_n: float
    force_target_n: float | None
    motor_angles_rad: np.ndarray
    imu_quat_xyzw: np.ndarray


@dataclass(frozen=True)
class EventRecord:
    t_s: float
    text: str
    level: str = "INFO"
    state: bool = False
    frame: int | None = None


@dataclass(frozen=True)
class ScanMarker:
    start_frame: int
    end_frame: int
    target_force_n: float
    x_desire_px: float


@dataclass(frozen=True)
class LayoutRecord:
    review: bool


@dataclass(frozen=True)
class AnalysisRecord:
    result: Any
    first_frame: int


@dataclass
class StreamStats:
    frames_disk: int = 0
    """Frames on disk: logged and flushed to the file without a write error."""
    frames_logged: int = 0
    """Frames handed to the recording (``frames_disk`` plus those not yet flushed)."""
    frames_not_recorded: int = 0
    """Frames that arrived after the recording stopped (write error or full disk) or were lost with it."""
    frames_live: int = 0
    live_dropped: int = 0
    disk_dropped: int = 0
    telemetry: int = 0
    events: int = 0
    frame_bytes: int = 0
    """Bytes of the B-mode frames handed to the recording (encoded size)."""
    latencies_ms: list[float] = field(default_factory=list)
    """Frame arrival at the console to logged on disk (the console's own path)."""
    acquisition_latencies_ms: list[float] = field(default_factory=list)
    """Frame acquisition (its timestamp) to logged on disk: includes the image source's own delay."""
    flush_ms: list[float] = field(default_factory=list)
    """How long each write-error check (a flush of the file sink, on the logging thread) took."""

    def latency_ms(self, q: float) -> float:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else float("nan")

    def acquisition_latency_ms(self, q: float) -> float:
        v = self.acquisition_latencies_ms
        return float(np.percentile(v, q)) if v else float("nan")


FLUSH_TIMEOUT_S = 5.0
FLUSH_TIMEOUTS_TO_FAIL = 6
FULL_BYTES = 1_000_000
"""A flush that times out with less than this free counts as a write error at once (the disk is full)."""
LOOPBACK = "127.0.0.1"


def spawn_viewer(rerun_executable: str | None = None, *, args: tuple[str, ...] = (), wait_s: float = 15.0,
                 settle_s: float = 1.0) -> tuple[str, Any]:
    """Start a native Rerun viewer that listens on loopback only (recordings are patient data; the viewer's own
    default, and ``rr.spawn``'s, is every interface); returns (its gRPC URL, the process) once it accepts
    connections. The
    viewer runs in its own session: it stays open when the console ends, as a viewer the operator looks at
    should. Raises ``RuntimeError`` with the viewer's last words when it does not start (e.g. no display)."""
    import shutil
    import socket
    import subprocess
    import sys

    exe = rerun_executable or shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        port = s.getsockname()[1]
    import tempfile

    # Its log goes to an unlinked file, not a pipe: a viewer left running would block on a full pipe.
    with tempfile.TemporaryFile() as log_file:
        proc = subprocess.Popen([exe, "--bind", LOOPBACK, "--port", str(port), "--memory-limit", "75%", *args],
                                stdout=subprocess.DEVNULL, stderr=log_file, start_new_session=True)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                log_file.seek(0)
                text = re.sub(r"\x1b\[[0-9;]*m", "", log_file.read().decode(errors="replace"))
                err = [ln.strip() for ln in text.splitlines() if ln.strip()]
                raise RuntimeError(f"the Rerun viewer exited ({proc.returncode}): {(err or ['no output'])[-1][:240]}")
            with socket.socket() as s:
                listening = s.connect_ex((LOOPBACK, port)) == 0
            if listening:  # and still running a moment later (a viewer without a display ends after listening)
                time.sleep(settle_s)
                if proc.poll() is None:
                    return f"rerun+http://{LOOPBACK}:{port}/proxy", proc
                continue
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"the Rerun viewer did not listen on {LOOPBACK}:{port} within {wait_s:.0f} s")


_ABANDONED: list[Any] = []
"""Recording streams whose file writer failed (see ``Streamer._write_failed``)."""


def has_abandoned_streams() -> bool:
    """Whether a recording stream was abandoned after a write error. Rerun's own clean-up at interpreter exit then
    waits for its dead file writer for ever (measured with rerun-sdk 0.41 on a full file system), so a program
    that saw one ends with ``os._exit`` after its own clean-up (``console.cli.main`` does)."""
    return bool(_ABANDONED)
_STOP = object()


class _WhileOpen:
    """``rec`` for the analysis' logging thread while it is still the streamer's recording: once the recording
    stops (a write error, a full disk) every call does nothing, so the thread writes nothing after the point the
    file was cut back or closed at, and never waits on a dead writer."""

    def __init__(self, streamer: Streamer, rec: Any) -> None:
        self._streamer, self._rec = streamer, rec

    def __getattr__(self, name: str) -> Any:
        if self._streamer._rec is not self._rec:
            return lambda *a, **k: None
        return getattr(self._rec, name)

ANALYSIS_LOG_TIMEOUT_S = 45.0
"""How long closing waits for the analysis results still being logged into the recording (within the 60 s that
``Streamer.close`` gives the logging thread, so that its last flush and the footer come after the results)."""


class Streamer:
    """Owns the Rerun recording(s) and the logging thread. ``open()`` / ``close()`` or ``with``."""

    def __init__(self, config: StreamConfig, meta: Mapping[str, Any]) -> None:
        self.config = config
        self.meta = dict(meta)
        self.stats = StreamStats()
        self.recording_id = str(uuid.uuid4())
        self._disk_q: queue.Queue[Any] = queue.Queue(maxsize=config.disk_queue)
        self._live_q: queue.Queue[Any] = queue.Queue(maxsize=config.live_queue)
        self._thread: threading.Thread | None = None
        self._analysis_threads: list[threading.Thread] = []
        self._rec: Any = None
        self._live: Any = None
        self._voxel_flushes = 0
        self.volume = LiveVolume(voxel_size_mm=config.voxel_size_mm, threshold=config.voxel_threshold,
                                 every_n_frames=config.voxel_every_n_frames)
        """The live view's progressive 3-D volume (``console.live_volume``)."""
        self._last_frame = -1
        self._telemetry: list[tuple[TelemetryRecord, int]] = []  # (record, frame at its time), sent in columns
        self.failure: str | None = None
        """Why the recording stopped before ``close()`` (a write error, the disk full), or None."""
        self._good_bytes = 0  # file size at the last flush without error: the end of a whole message
        self._flush_timeouts = 0
        self._cut_back = False
        self._last_flush = 0.0
        self._last_space_check = 0.0
        self._free_bytes = free_bytes

    # ------------------------------------------------------------------------------------------ lifecycle
    def open(self) -> Streamer:
        import rerun as rr

        from layouts.blueprints import live_blueprint

        claim(self.config.path, overwrite=self.config.overwrite)  # O_EXCL: this session is the only writer
        rec = rr.RecordingStream(schema.APPLICATION_ID, recording_id=self.recording_id)
        try:
            rec.save(str(self.config.path))
        except Exception:
            self.config.path.unlink(missing_ok=True)
            raise
        meta = dict(self.meta, schema=schema.SCHEMA_NAME, schema_version=schema.SCHEMA_VERSION)
        rec.log(schema.META, rr.TextDocument(json.dumps(meta, indent=2, default=float)), static=True)
        rec.log(schema.ROBOT_FORCE, rr.SeriesLines(names="measured force (N)", colors=[255, 200, 0]), static=True)
        rec.log(schema.ROBOT_FORCE_TARGET, rr.SeriesLines(names="target force (N)", colors=[0, 200, 255]), static=True)
        rec.log(schema.FRAME_FORCE, rr.SeriesLines(names="force at frame (N)"), static=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        self._log_plane(rec)
        rec.send_blueprint(live_blueprint())
        self._rec = rec
        if self.config.live:
            live = rr.RecordingStream(schema.APPLICATION_ID, recording_id=self.recording_id)
            try:
                if self.config.live_to_memory:
                    self._live_memory = live.memory_recording()
                else:  # not rr.spawn(): its viewer listens on every interface (0.0.0.0)
                    url, _ = spawn_viewer(self.config.rerun_executable)
                    live.connect_grpc(url, default_blueprint=live_blueprint())
                live.log(schema.META, rr.TextDocument(json.dumps(meta, indent=2, default=float)), static=True)
                live.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
                self._log_plane(live)
                live.send_blueprint(live_blueprint())
                self._live = live
            except Exception as exc:  # no viewer is not fatal: the recording on disk goes on
                log.warning("live Rerun viewer could not be started (%s); recording to %s only", exc, self.config.path)
        self._last_flush = self._last_space_check = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="rerun-logger", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is None:
            return
        self._disk_q.put(_STOP)
        self._thread.join(timeout=60.0)
        self._thread = None
        if self._live is not None:
            try:
                self._live.flush(timeout_sec=10.0)
            except Exception as exc:
                log.warning("live viewer: %s", exc)
        if self._rec is not None:
            self._confirm()  # the last flush: a write error here is a failure like any other
        if self._rec is not None:
            self._rec.disconnect()  # writes the footer
            self._rec = None
        if self._cut_back:
            self._truncate()
        if self.stats.disk_dropped:
            log.error("%d records could not be written to %s", self.stats.disk_dropped, self.config.path)
        if self.failure:
            log.error("recording %s: %s", self.config.path, self.failure)

    # ------------------------------------------------------------------------------------------ disk
    def _confirm(self) -> bool:
        """Flush the file sink; frames logged before it count as recorded only when it succeeds. False (and
        the recording stopped) on a write error."""
        rec = self._rec
        if rec is None:
            return False
        t0 = time.perf_counter()
        try:
            self._send_telemetry(rec)
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as exc:
            # Rerun's file writer met an error (ENOSPC, EIO) and stopped: flush() then raises at once, or (seen
            # too) waits for its timeout. A timeout on a disk that still has room may be a slow disk: only
            # FLUSH_TIMEOUTS_TO_FAIL of them in a row count as a failure.
            timed_out = "timed out" in str(exc).lower()
            self._flush_timeouts = self._flush_timeouts + 1 if timed_out else 0
            full = self._free_bytes(self.config.path) < FULL_BYTES
            if not timed_out or full or self._flush_timeouts >= FLUSH_TIMEOUTS_TO_FAIL:
                self._write_failed(str(exc))
            else:
                log.warning("flushing %s timed out (%d); the disk is slow", self.config.path, self._flush_timeouts)
                self._last_flush = time.monotonic()  # next try after flush_interval_s, not at the very next record
            return False
        self._flush_timeouts = 0
        if len(self.stats.flush_ms) < 100_000:
            self.stats.flush_ms.append((time.perf_counter() - t0) * 1e3)
        try:
            self._good_bytes = os.path.getsize(self.config.path)
        except OSError as exc:
            self._write_failed(f"the file is gone ({exc})")
            return False
        self.stats.frames_disk = self.stats.frames_logged
        self._last_flush = time.monotonic()
        return True

    def _write_failed(self, why: str) -> None:
        """Writing failed: stop the recording and cut the file back to the end of the last whole flush, so that
        what was written stays readable (without a footer: ``rerun rrd optimize`` can add one)."""
        free = self._free_bytes(self.config.path)
        self.failure = (f"writing the recording {self.config.path} failed ({why}; {free / 1e6:.1f} MB free): "
                        f"recording stopped; {self.stats.frames_disk} frames are on disk")
        log.error("%s", self.failure)
        self.stats.frames_not_recorded += self.stats.frames_logged - self.stats.frames_disk
        self.stats.frames_logged = self.stats.frames_disk
        rec, self._rec = self._rec, None
        self._cut_back = True
        # Not disconnect(): after a write error it can wait for the dead writer for ever (seen). The stream is
        # kept, unused, until the program ends, so that dropping it cannot write (or wait) either.
        _ABANDONED.append(rec)
        time.sleep(0.2)  # Rerun's writer thread may still try to finish the file: cut after it (and at close)
        self._truncate()

    def _truncate(self) -> None:
        try:
            with open(self.config.path, "r+b") as fh:
                fh.truncate(self._good_bytes)
        except OSError as exc:
            log.error("could not cut %s back to its last whole message: %s", self.config.path, exc)

    def _check_space(self) -> None:
        """While recording: close the recording cleanly (footer included) while there is still room for it."""
        reserve = RESERVE_BYTES if self.config.reserve_bytes < 0 else self.config.reserve_bytes
        self._last_space_check = time.monotonic()
        if reserve == 0 or self._rec is None:
            return
        try:
            free = self._free_bytes(self.config.path)
        except OSError:
            return
        if free > reserve:
            return
        if not self._confirm():
            return
        self.failure = (f"the disk holding {self.config.path} is nearly full ({free / 1e6:.1f} MB free, reserve "
                        f"{reserve / 1e6:.0f} MB): recording stopped and closed; {self.stats.frames_disk} frames "
                        "are on disk")
        log.error("%s", self.failure)
        rec, self._rec = self._rec, None
        try:
            rec.disconnect()  # the footer: the file verifies
        except Exception as exc:
            log.error("closing %s: %s", self.config.path, exc)

    def __enter__(self) -> Streamer:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ producers
    def _put(self, record: Any, *, live: bool) -> None:
        if self.failure is not None:  # the recording has stopped: nothing more reaches the disk
            if isinstance(record, FrameRecord):
                self.stats.frames_not_recorded += 1
            return
        try:
            self._disk_q.put_nowait(record)
        except queue.Full:
            self.stats.disk_dropped += 1
            log.error("recording queue full: a %s record was lost", type(record).__name__)
        if live and self._live is not None:
            try:
                self._live_q.put_nowait(record)
            except queue.Full:
                try:
                    self._live_q.get_nowait()  # drop the oldest: the live view shows the newest
                    self.stats.live_dropped += 1
                except queue.Empty:
                    pass
                try:
                    self._live_q.put_nowait(record)
                except queue.Full:
                    self.stats.live_dropped += 1

    def frame(self, record: FrameRecord) -> None:
        self._put(record, live=True)

    def detection(self, index: int, t_s: float, box: tuple[float, float, float, float] | None, score: float) -> None:
        """The detector's result for frame ``index`` (box XYXY in pixels, or None: no CCA)."""
        self._put(DetectionRecord(index=index, t_s=t_s, box=box, score=score), live=True)

    def telemetry(self, record: TelemetryRecord) -> None:
        self._put(record, live=False)

    def scan_marker(self, *, start_frame: int, target_force_n: float, x_desire_px: float, end_frame: int = -1) -> None:
        """Which frames the automatic scan covers (static, rewritten at the scan's end)."""
        self._put(
            ScanMarker(
                start_frame=start_frame, end_frame=end_frame, target_force_n=target_force_n, x_desire_px=x_desire_px
            ),
            live=False,
        )

    def layout(self, *, review: bool) -> None:
        """Switch the recording's (and the live viewer's) layout: review after the analysis, live before."""
        self._put(LayoutRecord(review=review), live=True)

    def analysis(self, result: Any, *, first_frame: int) -> None:
        """Results of ``carotid analyze`` for the scan starting at ``first_frame``, into the recording."""
        self._put(AnalysisRecord(result=result, first_frame=first_frame), live=True)

    def event(
        self, t_s: float, text: str, *, level: str = "INFO", state: bool = False, frame: int | None = None
    ) -> None:
        self._put(EventRecord(t_s=t_s, text=text, level=level, state=state, frame=frame), live=False)

    # ------------------------------------------------------------------------------------------ consumer
    def _run(self) -> None:
        while True:
            try:
                item = self._disk_q.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is _STOP:
                for t in self._analysis_threads:  # the analysis results are part of the recording
                    t.join(timeout=ANALYSIS_LOG_TIMEOUT_S)
                with contextlib.suppress(Exception):  # (the flush at close reports a write error)
                    self._send_telemetry(self._rec)
                self._flush_voxels(final=True)
                self._drain_live()
                return
            if item is not None and self._rec is not None:
                try:
                    self._dispatch(self._rec, item, live=False)
                except Exception:
                    log.exception("logging a %s to the recording failed", type(item).__name__)
            elif isinstance(item, FrameRecord):
                self.stats.frames_not_recorded += 1
            now = time.monotonic()
            if self._rec is not None and now - self._last_flush >= self.config.flush_interval_s:
                self._confirm()
            if self._rec is not None and now - self._last_space_check >= self.config.space_check_s:
                self._check_space()
            # The live view waits while the recording is behind: its short queue then drops its oldest frames
            # (counted in live_dropped), so a busy host costs the viewer frames, never the recording.
            if self._disk_q.qsize() <= LIVE_YIELDS_AT:
                self._drain_live(max_items=1)

    def _drain_live(self, max_items: int = 1000) -> None:
        for _ in range(max_items):
            try:
                item = self._live_q.get_nowait()
            except queue.Empty:
                return
            try:
                self._dispatch(self._live, item, live=True)
            except Exception as exc:
                log.warning("live viewer logging failed (%s); disabling the live view", exc)
                self._live = None
                return

    def _dispatch(self, rec: Any, item: Any, *, live: bool) -> None:
        if isinstance(item, FrameRecord):
            self._log_frame(rec, item, live=live)
        elif isinstance(item, DetectionRecord):
            self._log_detection(rec, item.index, item.t_s, item.box, item.score)
        elif isinstance(item, TelemetryRecord):
            self._log_telemetry(rec, item)
        elif isinstance(item, EventRecord):
            self._log_event(rec, item)
        elif isinstance(item, LayoutRecord):
            from layouts.blueprints import live_blueprint, review_blueprint

            rec.send_blueprint(review_blueprint() if item.review else live_blueprint(), make_active=True)
        elif isinstance(item, AnalysisRecord):
            # On a thread of its own: logging a scan's results (every frame's masks, the compensated frames
            # PNG-encoded) takes 1-2 s, and frames queued behind it here waited that long (the demo's whole-run
            # frame-to-log p95 was 0.8-1.8 s). Rerun's streams take records from several threads; time is per
            # thread, and each result frame sets its own.
            t = threading.Thread(target=self._log_analysis_guarded, args=(rec, item), name="rerun-analysis",
                                 daemon=True)
            self._analysis_threads = [a for a in self._analysis_threads if a.is_alive()] + [t]
            t.start()
        elif isinstance(item, ScanMarker):
            import rerun as rr

            rec.log(
                schema.SCAN,
                rr.AnyValues(
                    start_frame=item.start_frame,
                    end_frame=item.end_frame,
                    target_force_n=item.target_force_n,
                    x_desire_px=item.x_desire_px,
                ),
                static=True,
            )

    # ------------------------------------------------------------------------------------------ streams
    def _log_plane(self, rec: Any) -> None:
        """Static geometry that places the image in E's x-z plane (pinhole trick, see docs/recording.md)."""
        import rerun as rr

        rows, cols = self.meta.get("rows"), self.meta.get("cols")
        mm_r, mm_c = self.meta.get("mm_per_row"), self.meta.get("mm_per_col")
        if not (rows and cols and mm_r and mm_c):
            return
        d = 5.0
        rec.log(
            schema.PROBE_PLANE,
            rr.Transform3D(translation=[0.0, d, 0.0], mat3x3=[[1, 0, 0], [0, 0, -1], [0, 1, 0]]),
            static=True,
        )
        rec.log(
            schema.PROBE_PLANE_IMAGE,
            rr.Pinhole(
                focal_length=[d / mm_c, d / mm_r],
                principal_point=[centre_col(cols), 0.0],
                resolution=[cols, rows],
                image_plane_distance=d,
            ),
            static=True,
        )

    def _log_frame(self, rec: Any, f: FrameRecord, *, live: bool) -> None:
        import cv2
        import rerun as rr

        rec.set_time(schema.TIMELINE_FRAME, sequence=f.index)
        rec.set_time(schema.TIMELINE_TIME, duration=f.t_s)
        self._last_frame = max(self._last_frame, f.index)
        q = quat_from_rotation(f.base_from_probe[:3, :3])
        rec.log(schema.PROBE, rr.Transform3D(translation=f.base_from_probe[:3, 3], quaternion=rr.Quaternion(xyzw=q)))
        if live:
            ok, jpg = cv2.imencode(".jpg", f.image, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
            if ok:
                enc = rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg")
                rec.log(schema.BMODE, enc)
                rec.log(schema.PROBE_PLANE_IMAGE, enc)
            self.stats.frames_live += 1
        else:
            png = None
            if self.config.frame_codec == "png":
                ok, buf = cv2.imencode(".png", f.image, _PNG_PARAMS)
                png = buf.tobytes() if ok else None
            if png is not None:
                rec.log(schema.BMODE, rr.EncodedImage(contents=png, media_type="image/png"))
                self.stats.frame_bytes += len(png)
            else:
                rec.log(schema.BMODE, rr.Image(f.image, color_model="L"))
                self.stats.frame_bytes += int(f.image.nbytes)
            if f.index % PLANE_IMAGE_EVERY == 0:  # the 3D view needs no full rate; every frame is above
                ok, jpg = cv2.imencode(".jpg", f.image, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
                if ok:
                    rec.log(schema.PROBE_PLANE_IMAGE, rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
        if f.box is not None:  # a detection that came with its frame (else it arrives as a DetectionRecord)
            self._log_detection(rec, f.index, f.t_s, f.box, f.score)
        if np.isfinite(f.force_n):
            rec.log(schema.FRAME_FORCE, rr.Scalars(f.force_n))
        if not live:
            self.stats.frames_logged += 1
            now = time.monotonic()
            self.stats.latencies_ms.append((now - (f.t_s if f.arrived_s is None else f.arrived_s)) * 1e3)
            self.stats.acquisition_latencies_ms.append((now - f.t_s) * 1e3)
            self._accumulate_voxels(f)

    def _log_detection(
        self, rec: Any, index: int, t_s: float, box: tuple[float, float, float, float] | None, score: float
    ) -> None:
        import rerun as rr

        rec.set_time(schema.TIMELINE_FRAME, sequence=index)
        rec.set_time(schema.TIMELINE_TIME, duration=t_s)
        if box is not None:
            rec.log(
                schema.DETECTION,
                rr.Boxes2D(
                    array=[box], array_format=rr.Box2DFormat.XYXY, labels=[f"CCA {score:.2f}"], colors=[0, 255, 0]
                ),
            )
        else:
            rec.log(schema.DETECTION, rr.Clear(recursive=False))

    def _log_telemetry(self, rec: Any, t: TelemetryRecord) -> None:
        """Telemetry (100 Hz) is buffered and sent as columns (``_send_telemetry``) before each flush of the
        file: a quarter of the cost of four ``log`` calls a record, the largest share of this thread's work."""
        self._telemetry.append((t, self._last_frame))
        self.stats.telemetry += 1
        if len(self._telemetry) >= TELEMETRY_BATCH:
            self._send_telemetry(rec)

    def _send_telemetry(self, rec: Any) -> None:
        import rerun as rr

        batch, self._telemetry = self._telemetry, []
        if not batch or rec is None:
            return
        times = np.array([t.t_s for t, _ in batch], dtype=np.float64)
        frames = np.array([f for _, f in batch], dtype=np.int64)
        on_frames = frames >= 0  # so that force and motors also plot against frames (once there is one)

        def send(entity: str, values: np.ndarray, rows: np.ndarray) -> None:
            if not rows.any():
                return
            index = [rr.TimeColumn(schema.TIMELINE_TIME, duration=times[rows])]
            if on_frames[rows].all():
                index.append(rr.TimeColumn(schema.TIMELINE_FRAME, sequence=frames[rows]))
            v = values[rows]
            cols = rr.Scalars.columns(scalars=v.reshape(-1))
            if v.ndim == 2:
                cols = cols.partition(lengths=[v.shape[1]] * v.shape[0])
            rec.send_columns(entity, indexes=index, columns=cols)

        everyone = np.ones(len(batch), dtype=bool)
        force = np.array([t.force_n for t, _ in batch], dtype=np.float64)
        target = np.array([np.nan if t.force_target_n is None else t.force_target_n for t, _ in batch])
        motors = np.array([np.asarray(t.motor_angles_rad, dtype=np.float64) for t, _ in batch])
        imu = np.array([np.asarray(t.imu_quat_xyzw, dtype=np.float64) for t, _ in batch])
        if on_frames.any() and not on_frames.all():  # the first frame arrived within this batch: split it
            for part in (~on_frames, on_frames):
                send(schema.ROBOT_FORCE, force, part)
                send(schema.ROBOT_FORCE_TARGET, target, part & np.isfinite(target))
                send(schema.ROBOT_MOTORS, motors, part)
                send(schema.ROBOT_IMU, imu, part)
            return
        send(schema.ROBOT_FORCE, force, everyone)
        send(schema.ROBOT_FORCE_TARGET, target, np.isfinite(target))
        send(schema.ROBOT_MOTORS, motors, everyone)
        send(schema.ROBOT_IMU, imu, everyone)

    def _log_event(self, rec: Any, e: EventRecord) -> None:
        import rerun as rr

        rec.reset_time()
        rec.set_time(schema.TIMELINE_TIME, duration=e.t_s)
        if e.frame is not None:
            rec.set_time(schema.TIMELINE_FRAME, sequence=e.frame)
        level = getattr(rr.TextLogLevel, e.level, rr.TextLogLevel.INFO)
        rec.log(schema.SESSION_STATE if e.state else schema.SESSION_EVENTS, rr.TextLog(e.text, level=level))
        if self._live is not None and rec is self._rec:
            try:
                self._live.set_time(schema.TIMELINE_TIME, duration=e.t_s)
                self._live.log(
                    schema.SESSION_STATE if e.state else schema.SESSION_EVENTS, rr.TextLog(e.text, level=level)
                )
            except Exception:
                log.debug("live event logging failed", exc_info=True)
        self.stats.events += 1

    def _log_analysis_guarded(self, rec: Any, a: AnalysisRecord) -> None:
        try:
            self._log_analysis(rec if rec is self._live else _WhileOpen(self, rec), a)
        except Exception:
            log.exception("logging a %s to the recording failed", type(a).__name__)

    def _log_analysis(self, rec: Any, a: AnalysisRecord) -> None:
        """Analysis results; the logging itself belongs to ``pipeline.recording`` (shared with analyze)."""
        log_results = getattr(schema, "log_analysis", None)
        if log_results is None:
            log.warning("this build cannot log analysis results into the recording")
            return
        log_results(rec, a.result, first_frame=a.first_frame)

    # ------------------------------------------------------------------------------------------ voxels
    def _accumulate_voxels(self, f: FrameRecord) -> None:
        """The frame into the live 3-D view (``console.live_volume``); the grid is logged every N frames."""
        if self.volume.add(f.image, f.base_from_probe, mm_per_row=f.mm_per_row, mm_per_col=f.mm_per_col):
            self._flush_voxels()

    def _flush_voxels(self, *, final: bool = False) -> None:
        """The grid into the live view every ``voxel_every_n_frames`` frames; into the recording only every
        ``VOXELS_TO_DISK_EVERY``-th time and at the end (each is the whole, growing grid: logging all of them
        took more of the file than the B-mode frames)."""
        import rerun as rr

        self.volume.merge()
        if not len(self.volume):
            return
        self._voxel_flushes += 1
        to_disk = final or self._voxel_flushes % VOXELS_TO_DISK_EVERY == 0
        if not to_disk and self._live is None:
            return
        keys, values = self.volume.grid()
        grid = rr.VoxelGridMap(
            keys,
            voxel_size=[self.config.voxel_size_mm] * 3,
            values=values.astype(np.float32),
            value_range=[0.0, 255.0],
            colormap=rr.components.Colormap.Grayscale,
        )
        for rec in (self._rec if to_disk else None, self._live):
            if rec is None:
                continue
            try:
                rec.log(schema.VOLUME, grid)
            except Exception:
                log.debug("voxel logging failed", exc_info=True)
