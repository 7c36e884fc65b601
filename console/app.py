"""Putting a session together: the simulated system for the demo, real hardware for ``carotid scan``, the
scripted operator of the headless demo, and the operator window loop."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from console.analysis_worker import AnalysisWorker
from console.inputs import Action, InputMapper
from console.session import ScanRecord, Session, SessionConfig, State
from console.stream import StreamConfig, Streamer
from device.control import TeleopCommand
from device.frames import centre_col

log = logging.getLogger(__name__)

SOFTWARE_VERSION = "0.1.0"
RENDER_THREADS = 1
# The console's simulated scanner renders on one thread: on the 2-core machine, with the console's own threads and
# the firmware's process busy, its two row blocks on two threads cost more CPU a frame (26-30 against 24 ms) and
# made every other thread wait (bench console --load 1: frame-to-log p95 170-330 ms on 2 threads, 30-47 on 1).
# ``carotid bench sim`` and training render on 2 (a machine to themselves).
# A swallow every 6 s from 14 s: whenever the scan starts, its measured part (6.5 s) holds at least one.
DEMO_SWALLOWS_S = tuple(14.0 + 6.0 * k for k in range(20))
ANALYZE_SIM_FPS = 5.0
"""Frame rate of the simulated scanner while the console analyses a scan (see ``simulated_system``)."""


def load_detector(mm_per_px: float) -> Any:
    """The learned detector when its weights load; otherwise the classical stand-in, with a warning."""
    try:
        import torch

        from pipeline.detect import Detector
        from pipeline.tracking import TrackingDetector

        torch.set_num_threads(1)  # live: one core for detection, the other for rendering, control and logging
        det = Detector.load()
        det.name = f"learned ({det.info.get('version', '?')})"  # type: ignore[attr-defined]
        # The full detector on every fifth frame, the box tracked between (pipeline.tracking): a box on every
        # frame at a fifth of the CPU (0.009 mm more lateral error RMS than on every frame, far under the servo's
        # 1 px deadband; pipeline.tracking.DEFAULT_EVERY).
        return TrackingDetector(det)
    except Exception as exc:  # no weights shipped yet, or torch missing: the stand-in says what it is
        from console.standin import ClassicalDetector

        log.warning("learned CCA detector unavailable (%s); using the classical stand-in", exc)
        return ClassicalDetector(mm_per_px)


def preload_analysis() -> None:
    """Import the analysis pipeline now, before the robot's link runs: importing it after the scan loads
    extension modules (scipy, OpenCV's contrib parts), and a dynamic load holds the interpreter lock for up
    to ~0.2 s, which the 100 Hz control loop and the serial reader would feel."""
    import pipeline.analyze
    import pipeline.recording
    import pipeline.segment
    import pipeline.volumes  # noqa: F401


def _start_worker(analyze: bool) -> AnalysisWorker | None:
    """The analysis worker process (warming up while the operator works) and the parent's own imports."""
    if not analyze:
        return None
    worker = AnalysisWorker()
    worker.start()
    preload_analysis()  # the parent unpickles the result and logs it: it needs these modules too
    return worker


def _closer(worker: AnalysisWorker | None) -> Any:
    """Closing the worker: after the session's report, which it (or a child process) may still be writing."""
    def close() -> None:
        if _REPORTS:
            log.info("waiting for the session's report before closing")
            wait_for_reports()
        if worker is not None:
            worker.close()

    return close


def default_recording_path(subject: str) -> Path:
    """``recordings/<time to the ms>_<pseudonymous subject id>_<random>.rrd`` (``console.storage``)."""
    from console.storage import default_recording_path as make

    return make(subject)


def _check_space(out: Path, rows: int, cols: int, fps: float, config: SessionConfig | None, reserve: int) -> None:
    """Before a session: room for the planned scan (``console.storage.check_space``); skipped when the
    recording's free-space watch is off (``reserve`` 0: tests on small file systems)."""
    if reserve == 0:
        return
    from console.storage import check_space

    scan = (config or SessionConfig()).scan
    check_space(out, rows=rows, cols=cols, frame_rate_hz=fps, scan_s=scan.length_mm / scan.speed_mm_s)


_ACTIVE: list[Any] = []
"""The close-down of each running session (``_close_once``), for a shutdown that cannot unwind the stack (the
operator window's display going away: ``watch_display``)."""


def _close_once(session: Session, closers: tuple[Any, ...]) -> Any:
    """Stop the session, then every closer in turn (each failure logged, the rest still run: the recording
    must get its footer); a second call does nothing."""
    done: list[bool] = []

    def close() -> None:
        if done:
            return
        done.append(True)
        with contextlib.suppress(ValueError):
            _ACTIVE.remove(close)
        session.stop()
        for closer in closers:
            try:
                closer()
            except Exception as exc:  # keep closing the rest: the recording must be finalised
                log.error("closing: %s", exc)

    return close


def watch_display() -> bool:
    """When the operator window's X display goes away, Xlib calls its I/O error handler and then ends the
    program (no ``finally`` runs: the recording had no footer). The handler installed here closes every running
    session first (robot stopped, helpers ended, recording closed), says so in one line, and exits with 1.
    Returns whether it was installed (X11 only)."""
    import ctypes
    import os
    import sys

    if not os.environ.get("DISPLAY") or os.environ.get("SDL_VIDEODRIVER", "x11") not in ("x11", ""):
        return False
    try:
        x11 = ctypes.CDLL("libX11.so.6")  # the library SDL opened: one handler per process
    except OSError:
        return False

    def on_io_error(display: Any) -> int:
        print("carotid: the operator window's display went away; closing the session", file=sys.stderr,
              flush=True)
        for close in list(_ACTIVE):
            try:
                close()
            except Exception as exc:
                print(f"carotid: closing: {exc}", file=sys.stderr, flush=True)
        print("carotid: session closed (the recording is complete); exiting", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(1)

    global _IO_HANDLER
    _IO_HANDLER = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p)(on_io_error)  # kept alive: Xlib holds it
    x11.XSetIOErrorHandler(_IO_HANDLER)
    return True


_IO_HANDLER: Any = None


@dataclass
class System:
    session: Session
    streamer: Streamer
    robot: Any
    frames: Any
    sim: Any = None


@dataclass(frozen=True, kw_only=True)
class Rig:
    """What the demo and real hardware differ in, as data for the one builder (``assembled_system``): the
    robot's serial link, the frame source and what the recording's metadata says about them. The rest of a
    session (safety envelope, recording, detector, analysis worker, close-down) is the same for both."""

    serial: Any
    """``device.serial.SerialRobotConfig``: the simulated firmware's pseudo-terminal or the real port."""
    frames: Any
    """The ``FrameSource``: the simulated scanner or the capture card."""
    rows: int
    cols: int
    mm_per_row: float
    mm_per_col: float
    frame_rate_hz: float
    subject_id: str
    source: dict[str, Any]
    """The recording's ``source`` (``docs/recording.md``): a simulated subject or a robot and its capture."""
    time_offset_s: float = 0.0
    sim: Any = None
    """The simulated robot and neck (``System.sim``), None on hardware."""
    on_transition: Callable[[State, State], None] | None = None
    """A listener of the session's transitions (the demo slows its scanner while the scan is analysed)."""
    closers: tuple[Callable[[], None], ...] = ()
    """Run after the common close-down (the simulated robot's stop)."""

    def meta(self) -> dict[str, Any]:
        """The recording's metadata (``docs/recording.md``)."""
        return {
            "mm_per_row": self.mm_per_row,
            "mm_per_col": self.mm_per_col,
            "rows": self.rows,
            "cols": self.cols,
            "frame_rate_hz": self.frame_rate_hz,
            "subject_id": self.subject_id,
            "software_version": SOFTWARE_VERSION,
            "source": self.source,
            "geometry": _geometry_meta(self.serial.geometry),
            "calibration": {"time_offset_s": self.time_offset_s},
        }


@contextlib.contextmanager
def assembled_system(rig: Rig, stream: StreamConfig, *, config: SessionConfig | None, analyze: bool,
                     worker: AnalysisWorker | None) -> Iterator[System]:
    """A running session on ``rig``: the robot behind the safety envelope, the recording (``stream``), the
    detector, the analysis after the scan (in ``worker``) when ``analyze``; closed on exit, and on a failure
    before the session runs the frame source and the robot are let go (the caller closes the worker)."""
    from device.safety import SafeRobot, SafetyLimits
    from device.serial import SerialRobot

    limits = SafetyLimits()
    robot = SafeRobot(SerialRobot(rig.serial), limits)
    meta = rig.meta()
    try:
        streamer = Streamer(stream, meta)
        detector = load_detector(rig.mm_per_col)
        streamer.open()
    except BaseException:
        rig.frames.disconnect()
        robot.disconnect()
        raise
    session = Session(
        robot,
        rig.frames,
        detector,
        streamer,
        config,
        mm_per_col=rig.mm_per_col,
        force_limit_n=limits.force_limit_n,
        on_scan_done=(lambda rec: analyze_scan(rec, meta, streamer, worker)) if analyze else None,
    )
    if rig.on_transition is not None:
        session.add_transition_listener(rig.on_transition)
    close = _close_once(session, (rig.frames.disconnect, robot.disconnect, streamer.close, _closer(worker),
                                  *rig.closers))
    try:
        _ACTIVE.append(close)
        session.start()
        yield System(session=session, streamer=streamer, robot=robot, frames=rig.frames, sim=rig.sim)
    finally:
        close()


@contextlib.contextmanager
def simulated_system(
    *,
    subject: int,
    out: Path,
    live: bool,
    config: SessionConfig | None = None,
    analyze: bool = True,
    rerun_executable: str | None = None,
    live_to_memory: bool = False,
    swallow_at_s: tuple[float, ...] | None = DEMO_SWALLOWS_S,
    overwrite: bool = False,
    reserve_bytes: int = -1,
    link_faults: str | None = None,
) -> Iterator[System]:
    """The whole console on the simulated robot (firmware on a pseudo-terminal) and neck.

    ``link_faults`` damages the cable on purpose (``device.sim.faults.FaultSpec``: packets dropped, corrupted,
    duplicated or delayed, the cable pulled), as ``carotid demo --link-faults`` asks.

    The neck has heartbeat, breathing, drift and swallows at ``swallow_at_s`` (session seconds; the default
    puts one inside the demo's scan; None: drawn from the subject's seed)."""
    from console.storage import check_out_free
    from device.sim.frame_source import SimFrameSource, SimFrameSourceConfig
    from device.sim.neck import NeckConfig
    from device.sim.physiology import PhysiologyConfig
    from device.sim.robot import SimRobot, SimRobotConfig

    faults = None
    if link_faults:  # a bad SPEC is refused before anything starts
        from device.sim.faults import FaultSpec

        faults = FaultSpec.parse(link_faults)
    check_out_free(out, overwrite=overwrite)  # before any process starts
    from device.lifeline import reclaim_stale

    reclaim_stale()  # shared memory and folders of a simulated session that was killed
    # The firmware in its own process (device.sim.process): its telemetry keeps time whatever the host does.
    neck_config = NeckConfig(render_threads=RENDER_THREADS, physiology=PhysiologyConfig(swallow_times_s=swallow_at_s))
    img = neck_config.image  # the space check before any process starts
    _check_space(out, round(img.depth_mm / img.mm_per_row), round(img.width_mm / img.mm_per_col), img.frame_rate_hz,
                 config, reserve_bytes)
    worker = _start_worker(analyze)
    try:
        sim = SimRobot(SimRobotConfig(subject=subject, separate_process=True, neck=neck_config, faults=faults))
        with sim:
            assert sim.neck is not None
            neck = sim.neck
            # Nothing renders in this process: the scanner process (device.sim.scanner) builds its own
            # scatterer lattice before its first timed frame, so this process keeps its 55 MB and its second.
            rows, cols = neck.image_shape
            frames = SimFrameSource(sim, SimFrameSourceConfig(separate_process=True))

            def pace(old: State, new: State) -> None:
                # Rendering the simulated scanner costs the host most of a core, which a real scanner does not:
                # while the scan is analysed the simulated one renders slowly and the analysis gets the CPU.
                if new is State.ANALYZE:
                    frames.set_frame_rate(ANALYZE_SIM_FPS)
                elif old is State.ANALYZE:
                    frames.set_frame_rate(None)

            rig = Rig(
                serial=sim.serial_config(), frames=frames, rows=rows, cols=cols, mm_per_row=neck.mm_per_row,
                mm_per_col=neck.mm_per_col, frame_rate_hz=neck.config.image.frame_rate_hz,
                subject_id=f"sim-{subject}",
                source={
                    "kind": "simulated",
                    "subject": subject,
                    "physiology": {
                        "heartbeat": True,
                        "breathing": True,
                        "drift": True,
                        "swallow_times_s": [float(t) for t in neck.physiology.swallow_times_s if t < 600],
                    },
                },
                sim=sim, on_transition=pace, closers=(sim.stop,),
            )
            stream = StreamConfig(path=out, live=live or live_to_memory, rerun_executable=rerun_executable,
                                  live_to_memory=live_to_memory, overwrite=overwrite, reserve_bytes=reserve_bytes)
            with assembled_system(rig, stream, config=config, analyze=analyze, worker=worker) as system:
                yield system
    finally:
        _closer(worker)()  # also when the session never started (closing twice is harmless)


@contextlib.contextmanager
def hardware_system(
    *,
    port: str,
    capture: str,
    mm_per_px: float,
    subject_id: str,
    out: Path,
    live: bool,
    config: SessionConfig | None = None,
    crop: tuple[int, int, int, int] | None = None,
    time_offset_s: float = 0.0,
    analyze: bool = True,
    rerun_executable: str | None = None,
    overwrite: bool = False,
    loop_video: bool = False,
) -> Iterator[System]:
    """The console on the real robot (serial port) and a capture card (or a video file standing in)."""
    from console.storage import check_out_free
    from device.capture import CaptureConfig, CaptureFrameSource
    from device.serial import SerialRobotConfig

    check_out_free(out, overwrite=overwrite)  # before any device is opened
    worker = _start_worker(analyze)
    try:
        device: int | str = int(capture) if capture.isdigit() else capture
        cap = CaptureConfig(
            device=device, crop=crop, mm_per_row=mm_per_px, mm_per_col=mm_per_px, time_offset_s=time_offset_s,
            loop=loop_video,
        )
        frames = CaptureFrameSource(cap)
        try:
            frames.connect()  # find out the image size before the recording's metadata is written
            first = frames.read(timeout_s=2.0)
            rows, cols = first.image.shape[:2]
            rig = Rig(
                serial=SerialRobotConfig(port=port), frames=frames, rows=rows, cols=cols, mm_per_row=mm_per_px,
                mm_per_col=mm_per_px, frame_rate_hz=cap.fps or 30.0, subject_id=subject_id,
                source={"kind": "robot", "port": port, "capture": str(capture)}, time_offset_s=time_offset_s,
            )
            _check_space(out, rows, cols, float(rig.frame_rate_hz), config, -1)
        except BaseException:
            frames.disconnect()
            raise
        stream = StreamConfig(path=out, live=live, rerun_executable=rerun_executable, overwrite=overwrite)
        with assembled_system(rig, stream, config=config, analyze=analyze, worker=worker) as system:
            yield system
    finally:
        _closer(worker)()  # also when the session never started (closing twice is harmless)


def _geometry_meta(geometry: Any) -> dict[str, Any]:
    """The robot's geometry (``device.kinematics.Geometry``) for the recording's metadata."""
    import dataclasses

    try:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(geometry).items()}
    except TypeError:
        return {"repr": repr(geometry)}


def analyze_scan(record: ScanRecord, meta: dict[str, Any], streamer: Streamer,
                 worker: AnalysisWorker | None = None) -> dict[str, Any]:
    """After the scan: the analysis pipeline on the scan's frames (in ``worker``'s process when given); results
    into the recording and into a folder beside it (``<recording>_analysis/``: the outputs of ``carotid
    analyze``). Returns the summary."""
    if len(record.frames) < 10:
        raise ValueError(f"the scan has only {len(record.frames)} frames; nothing to analyse")
    from console.analysis_worker import run_analysis
    from pipeline.sweep import Sweep

    times = np.asarray(record.times_s)
    keep = np.concatenate([[True], np.diff(times) > 0])
    sweep = Sweep(
        frames=np.stack(record.frames)[keep],
        times_s=times[keep],
        base_from_probe=np.stack(record.poses)[keep],
        mm_per_row=meta["mm_per_row"],
        mm_per_col=meta["mm_per_col"],
        force_n=np.asarray(record.force_n)[keep],
        meta={"source": meta.get("source", {}), "frame_rate_hz": meta.get("frame_rate_hz", 30.0),
              "scan": {"kind": "automatic scan", "complete": True, "start_frame": record.start_frame,
                       "end_frame": record.end_frame, "frames": int(keep.sum()),
                       "length_mm": round(float(np.linalg.norm(record.poses[-1][:3, 3] - record.poses[0][:3, 3])),
                                          2)}},
    )
    out = streamer.config.path.with_name(streamer.config.path.stem + "_analysis")
    name = str(streamer.config.path)
    result, summary = worker.run(sweep, out, name) if worker is not None else run_analysis(sweep, str(out), name)
    streamer.analysis(result, first_frame=record.start_frame)
    # The report is written beside REVIEW, not before it (it takes a few seconds): the HUD names the page once it
    # exists, and the console waits for it before closing (wait_for_reports).
    summary["report"] = str(out / "report.html")
    start_session_report(out, worker)
    return summary


REPORT_TIMEOUT_S = 60.0
_REPORTS: list[threading.Thread] = []


def start_session_report(folder: Path, worker: AnalysisWorker | None = None) -> threading.Thread:
    """``write_session_report`` on a thread of its own (it waits on the worker or a child process: no CPU here)."""
    t = threading.Thread(target=write_session_report, args=(folder, worker), name="session-report", daemon=True)
    _REPORTS.append(t)
    t.start()
    return t


def wait_for_reports(timeout_s: float = REPORT_TIMEOUT_S) -> None:
    """Wait for the session reports still being written (before the worker that writes them is closed)."""
    deadline = time.monotonic() + timeout_s
    for t in list(_REPORTS):
        t.join(max(deadline - time.monotonic(), 0.0))
        if not t.is_alive():
            _REPORTS.remove(t)


def write_session_report(folder: Path, worker: AnalysisWorker | None = None, *,
                         timeout_s: float = REPORT_TIMEOUT_S) -> Path | None:
    """``carotid report`` of a session's analysis folder into ``folder/report.html``, for REVIEW (the HUD
    names it). Off the console's process, as the analysis (its plotting would otherwise hold the interpreter
    lock against the control loop): in ``worker``'s process, warm, else in a process of its own that dies with
    the console (``device.lifeline``). The scan's figures come from the recording the folder's summary names
    (this session's, still open: the scan is on disk by now). A failure is a warning, never the analysis'
    failure: ``carotid report`` can be rerun. Returns the page."""
    import os
    import subprocess
    import sys

    page = folder / "report.html"
    if worker is not None:
        try:
            line = worker.report(folder)
        except Exception as exc:  # the report's own error (an unreadable input): said, not the analysis' failure
            log.warning("the session's report was not written (%s); make it with: carotid report %s", exc, folder)
            return None
        if line is not None:
            log.info("%s", line)
            return page
    code = ("import sys; from device.lifeline import die_with_parent; die_with_parent(int(sys.argv[1])); "
            "from console.cli import main; sys.exit(main(sys.argv[2:]))")
    try:
        res = subprocess.run([sys.executable, "-c", code, str(os.getpid()), "report", str(folder), "--out", str(page)],
                             capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning("the session's report was not written (%s); make it with: carotid report %s", exc, folder)
        return None
    if res.returncode != 0 or not page.is_file():
        why = (res.stderr or res.stdout).strip().splitlines()[-1:] or [f"exit {res.returncode}"]
        log.warning("the session's report was not written (%s); make it with: carotid report %s", why[0], folder)
        return None
    log.info("%s", res.stdout.strip())
    return page


class ScriptedOperator:
    """The headless demo's operator: finds the CCA by teleoperation commands, then starts the scan.

    Phases: go to the scan's start along the neck, sweep across the neck until the detector sees the CCA,
    centre it and settle the contact force near the target, press "start scan", wait for the scan.
    """

    def __init__(self, session: Session, *, start_y_mm: float = -15.0, target_force_n: float = 6.0) -> None:
        self.s = session
        self.start_y_mm = start_y_mm
        self.target_force_n = target_force_n
        self.phase = "to start"
        self.log: list[str] = []
        self._search_dir = 1.0
        self._steady_since: float | None = None
        self.resets = 0
        self.max_resets = 10  # a loaded 2-core host can starve the simulated device for 100 ms now and then

    def _say(self, text: str) -> None:
        self.log.append(text)
        log.info("scripted operator: %s", text)

    def step(self) -> bool:
        """One decision (call at ~20 Hz); False when done."""
        from device.base import DeviceError

        try:
            return self._step()
        except DeviceError as exc:  # e.g. the link is lost for a moment: the session shows FAULT
            self._say(f"waiting: {exc}")
            self.s.set_teleop(TeleopCommand())
        return self._recover()

    def _recover(self) -> bool:
        """As an operator would: after a fault whose cause is gone (the link is back), press reset."""
        s = self.s
        if s.state is State.FAULT and self.resets < self.max_resets and not s.robot.lost:
            paused = bool(s.link_pauses) and s.link_pauses[-1].outcome == "paused"
            self.resets += 0 if paused else 1  # confirming a paused scan's resume is the documented flow
            self._say(f"fault ({s.fault_reason}); the link is back: reset ({self.resets}/{self.max_resets})"
                      + (", confirming the paused scan's resume" if paused else ""))
            s.act(Action.RESET)
            self.phase = "scanning" if paused else "to start"  # a resumed scan goes on by itself
            time.sleep(0.2)
        return s.state not in (State.REVIEW, State.ESTOP) and not (
            s.state is State.FAULT and self.resets >= self.max_resets
        )

    def _step(self) -> bool:
        s = self.s
        state = s.robot.state()
        home = s.robot.home_base_from_probe
        offset = np.linalg.inv(home) @ state.base_from_probe
        y = offset[1, 3]
        det, det_t = s.latest_detection()
        fresh = det is not None and time.monotonic() - det_t < 0.3
        cmd = TeleopCommand()
        vz = float(np.clip(1.2 * (self.target_force_n - state.force_n), -3.0, 3.0))
        if s.state is State.TELEOP:
            if self.phase == "to start":
                vy = float(np.clip(2.0 * (self.start_y_mm - y), -8.0, 8.0))
                cmd = TeleopCommand(vy_mm_s=vy, vz_mm_s=vz)
                if abs(self.start_y_mm - y) < 0.5:
                    self.phase = "search" if not fresh else "centre"
                    self._say(f"at the start position y = {y:.1f} mm; {'CCA in view' if fresh else 'searching'}")
            elif self.phase == "search":
                if fresh:
                    self.phase = "centre"
                    self._say("CCA detected; centring it")
                else:
                    x = offset[0, 3]
                    if abs(x) > 8.5:
                        self._search_dir = -np.sign(x)
                    cmd = TeleopCommand(vx_mm_s=4.0 * self._search_dir, vz_mm_s=vz)
            elif self.phase == "centre":
                if not fresh:
                    self.phase = "search"
                    return True
                assert det is not None  # (fresh)
                cols = s.image_cols or 475
                err_px = det.centre[0] - centre_col(cols)
                vx = float(np.clip(0.04 * err_px, -4.0, 4.0))
                cmd = TeleopCommand(vx_mm_s=vx, vz_mm_s=vz)
                ok = abs(err_px) < 8 and abs(self.target_force_n - state.force_n) < 0.4
                now = time.monotonic()
                if ok:
                    self._steady_since = self._steady_since or now
                    if now - self._steady_since > 0.5:
                        s.set_teleop(TeleopCommand())
                        time.sleep(0.1)
                        s.act(Action.START_SCAN)
                        self.phase = "scanning"
                        self._say(f"CCA centred ({err_px:+.1f} px), force {state.force_n:.2f} N: start scan")
                        return True
                else:
                    self._steady_since = None
            elif self.phase == "scanning" and s.state is State.TELEOP:
                self._say("the scan did not start; trying again")
                self.phase = "centre"
            s.set_teleop(cmd)
            return True
        if s.state is State.AUTO_SCAN:
            s.set_teleop(TeleopCommand())
            return True
        return self._recover()


def run_window(
    session: Session,
    mapper: InputMapper,
    *,
    fps: float = 30.0,
    duration_s: float | None = None,
    screenshot: Path | None = None,
) -> None:
    """The operator window: pygame events to the session, the HUD at ``fps``. Esc or closing the window quits."""
    import pygame

    from console.hud import WINDOW, Hud

    screen = pygame.display.set_mode(WINDOW)
    watch_display()  # after SDL has opened the display: losing it closes the session instead of killing it
    pygame.display.set_caption("carotid: operator console")
    hud = Hud(screen)
    clock = pygame.time.Clock()
    t0 = time.monotonic()
    while True:
        for event in pygame.event.get():
            for action in mapper.handle(event):
                if action is Action.QUIT:
                    return
                session.act(action)
        session.set_teleop(mapper.command() if session.state is State.TELEOP else TeleopCommand())
        hud.render(session.hud_model(speed_scale=mapper.speed_scale, help_lines=mapper.help_lines()))
        pygame.display.flip()
        shot_after = 3.0 if duration_s is None else min(3.0, duration_s * 0.8)
        if screenshot is not None and time.monotonic() - t0 > shot_after:
            hud.save(screenshot)
            screenshot = None
        if duration_s is not None and time.monotonic() - t0 > duration_s:
            return
        clock.tick(fps)
