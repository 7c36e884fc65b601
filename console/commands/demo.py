"""``carotid demo``: the whole console on the simulated robot and neck.

With a display it opens the operator window (keyboard or gamepad) and the Rerun viewer. Without one, or with
``--headless``, a scripted operator finds the CCA by teleoperation commands, starts the automatic scan and
waits for it; the recording is written as it goes and a summary is printed at the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from console.session import LinkPause, ScanRecord, Session
    from console.stream import StreamStats

HELP = "run the console on the simulated device and neck (headless: a scripted operator)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--headless", action="store_true", help="no window: a scripted operator runs the scan")
    parser.add_argument("--out", type=Path, default=None,
                        help="recording (default recordings/<time to the ms>_sim<N>_<random>.rrd); an existing file "
                             "is refused")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out recording")
    parser.add_argument("--subject", type=int, default=3, help="simulated subject seed (default 3)")
    parser.add_argument("--length-mm", type=float, default=30.0, help="scan length (default 30 mm)")
    parser.add_argument("--speed-mm-s", type=float, default=4.0, help="scan speed (default 4 mm/s)")
    parser.add_argument("--timeout-s", type=float, default=90.0, help="give up after this long (headless)")
    parser.add_argument("--no-analyze", action="store_true", help="skip the analysis after the scan")
    parser.add_argument("--screenshot", type=Path, default=None, help="save the operator window as PNG")
    parser.add_argument("--duration-s", type=float, default=None, help="close the window after this long")
    parser.add_argument("--link-faults", metavar="SPEC", default=None,
                        help="damage the simulated cable on purpose: e.g. 'drop=1%%,corrupt=1%%' or "
                             "'pull=20s+300ms' (the SPEC of carotid sim-device --faults, in the README)")
    parser.add_argument(
        "--swallow-at",
        type=float,
        nargs="*",
        default=None,
        metavar="T_S",
        help="the simulated patient swallows at these simulated times (default: every 6 s from 14 s, so that "
        "every scan holds one; give none for no swallow)",
    )


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("darwin", "win32")


def run(args: argparse.Namespace) -> int:
    from console.app import (
        DEMO_SWALLOWS_S,
        ScriptedOperator,
        default_recording_path,
        run_window,
        simulated_system,
        wait_for_reports,
    )
    from console.session import SessionConfig, State
    from device.control import ScanConfig

    headless = args.headless or not has_display()
    if not args.headless and headless:
        print("carotid demo: no display found; running headless with a scripted operator (--headless)")
    out = args.out or default_recording_path(f"sim{args.subject}")
    config = SessionConfig(scan=ScanConfig(length_mm=args.length_mm, speed_mm_s=args.speed_mm_s))
    rerun_exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    t0 = time.monotonic()
    with simulated_system(
        subject=args.subject,
        out=out,
        live=not headless,
        config=config,
        analyze=not args.no_analyze,
        rerun_executable=rerun_exe,
        swallow_at_s=DEMO_SWALLOWS_S if args.swallow_at is None else tuple(args.swallow_at),
        overwrite=args.overwrite,
        link_faults=args.link_faults,
    ) as system:
        session = system.session
        to_review: float | None = None
        if headless:
            operator = ScriptedOperator(session, start_y_mm=-args.length_mm / 2.0)
            while time.monotonic() - t0 < args.timeout_s and operator.step() and not session.recording_failure:
                time.sleep(0.05)
            # Let the analysis finish (it logs into the recording) before closing.
            while session.state is State.ANALYZE and time.monotonic() - t0 < args.timeout_s + 120:
                time.sleep(0.2)
            to_review = time.monotonic() - t0
            wait_for_reports()  # written beside REVIEW (console.app.start_session_report)
            if args.screenshot:
                _screenshot(session, args.screenshot)
        else:
            import pygame

            from console.inputs import InputMapper

            pygame.init()
            try:
                run_window(session, InputMapper(), screenshot=args.screenshot, duration_s=args.duration_s)
            finally:
                pygame.quit()
        state = session.state
        record = session.scan_record
        stats = system.streamer.stats
        periods = session.periods_s[10:]
        messages = list(session.messages)
        if session.frames_without_pose:
            messages.append(f"{session.frames_without_pose} frame(s) before the first telemetry were not recorded")
        analysis = session.analysis_summary
        history = list(session.sm.history)
        failure = session.recording_failure or system.streamer.failure
        scan_span = None
        link = system.sim.fault_summary() if system.sim is not None else ""
        pauses = list(session.link_pauses)
        link_stats = getattr(getattr(system.robot, "inner", None), "stats", None)
        stale_steps = session.stale_steps
        wire = getattr(system.sim, "wire", None)
        pulls = list(wire.pull_log) if wire is not None else []
        if record.times_s and system.sim is not None and system.sim.firmware is not None:
            t0_sim = system.sim.firmware.start_monotonic_s
            scan_span = (record.times_s[0] - t0_sim, record.times_s[-1] - t0_sim)
            swallows = [float(t) for t in system.sim.neck.physiology.swallow_times_s if t < scan_span[1] + 5]
    wall = time.monotonic() - t0
    _summary(out, state.value, record, stats, periods, wall, messages, to_review)
    if link:
        print(f"link faults injected: {link}")
    for line in link_pause_lines(pauses, pulls):
        print(line)
    if link_stats is not None and (link_stats.late_reads or link_stats.lost_events or stale_steps):
        print(f"robot link: lost {link_stats.lost_events} time(s); the host's reader late {link_stats.late_reads} "
              f"time(s) with telemetry waiting (longest {link_stats.late_read_max_s * 1e3:.0f} ms: not a loss, "
              f"docs/protocol.md H9); {stale_steps} control step(s) sent nothing for telemetry over 100 ms old; "
              f"{link_stats.device_gaps} gap(s) over 100 ms in the device's own telemetry clock")
    if scan_span is not None:
        inside = [t for t in swallows if scan_span[0] <= t <= scan_span[1]]
        print(
            f"the scan ran from {scan_span[0]:.1f} to {scan_span[1]:.1f} s of simulated time, with heartbeat, "
            f"breathing and {len(inside)} swallow(s) during it"
            + (f" (at {', '.join(f'{t:.1f}' for t in inside)} s)" if inside else "")
        )
    if analysis:
        imt = analysis.get("imt_mm", {})
        mean, sd = imt.get("mean"), imt.get("sd")
        print(
            f"analysis ({analysis.get('mask_source')} masks): IMT {mean if mean is None else round(mean, 3)} mm "
            f"(sd {sd if sd is None else round(sd, 3)}) on {analysis.get('positive_frames')} of "
            f"{analysis.get('frames')} frames; results in {analysis.get('folder')}"
        )
        if analysis.get("report") and Path(analysis["report"]).is_file():
            print(f"report: {analysis['report']} (open it in a browser; `carotid report --pdf` prints it)")
        elif analysis.get("report"):
            print(f"report: not written (see the warning above); make it with: carotid report {analysis.get('folder')}")
    reached_review = any(new is State.REVIEW for _, _, new, _ in history)
    failure = failure or system.streamer.failure  # (a write error can also come with the last flush at close)
    if failure:
        print(f"carotid demo: error: {failure}", file=sys.stderr)
        return 1
    if headless and not reached_review:
        print(f"carotid demo: the scan did not complete (ended in {state.value})", file=sys.stderr)
        return 1
    return 0


def link_pause_lines(pauses: list[LinkPause], pulls: list[tuple[float, float]]) -> list[str]:
    """What each scan paused by a lost link measured: from the cable pull (the faulty wire's own times) to
    the host's fault (its watchdog), the last setpoint, the link back and the resume."""
    out = []
    for p in pauses:
        # The pull this loss followed (the host faults within its watchdog of it, or soon after it ends).
        pull = max((a for a, b in pulls if a <= p.t_lost_s and not b + 0.5 < p.t_lost_s), default=None)
        back = next((b for a, b in pulls if a == pull), float("nan"))
        if pull is not None:
            head = (f"cable pulled during the scan: the host faulted {(p.t_lost_s - pull) * 1e3:.0f} ms after the "
                    f"pull (watchdog 100 ms without telemetry), its last setpoint {(p.last_command_s - pull) * 1e3:.0f}"
                    f" ms after it (none reached the robot: the cable was out); cable back after "
                    f"{(back - pull) * 1e3:.0f} ms")
        else:
            head = "link lost during the scan (no cable pull then: the host or the line was late)"
        tail = (f"; resumed at y = {p.y_resume_mm:+.2f} mm, where the robot held ({p.moved_mm:.2f} mm on from the "
                f"last telemetry before the loss: it finished the last setpoint it had), on the operator's reset "
                f"{p.t_resumed_s - p.t_lost_s:.2f} s after the loss"
                if p.outcome == "resumed" else f"; not resumed ({p.outcome})")
        out.append(f"{head}; scan paused at y = {p.y_stop_mm:+.2f} mm (the last telemetry){tail}")
    return out


def _screenshot(session: Session, path: Path) -> None:
    import pygame

    from console.hud import Hud

    pygame.font.init()
    hud = Hud()
    hud.render(session.hud_model())
    hud.save(path)


def _summary(
    out: Path,
    state: str,
    record: ScanRecord,
    stats: StreamStats,
    periods: list[float],
    wall: float,
    messages: list[str],
    to_review: float | None = None,
) -> None:
    import numpy as np

    from console.scan_report import scan_report

    print(f"recording: {out}")
    print(
        f"session ended in {state} after {wall:.1f} s"
        + (f" (REVIEW reached after {to_review:.1f} s; the report and the close-down after it)"
           if to_review is not None and state == "REVIEW" else "")
        + f"; frames recorded {stats.frames_disk} "
        f"(disk dropped {stats.disk_dropped}, live dropped {stats.live_dropped})"
        + (f"; {stats.frames_not_recorded} frames NOT recorded (the recording stopped)"
           if stats.frames_not_recorded else "")
    )
    if periods:
        p = np.asarray(periods) * 1e3
        print(f"control loop period: median {np.median(p):.2f} ms, p99 {np.percentile(p, 99):.2f} ms")
    if stats.latencies_ms:
        print(
            f"frame-to-log latency: p50 {stats.latency_ms(50):.1f} ms, p95 {stats.latency_ms(95):.1f} ms "
            f"(from acquisition, with the simulated scanner's rendering: p95 "
            f"{stats.acquisition_latency_ms(95):.1f} ms)"
        )
    try:
        report = scan_report(out)
        print(report.text())
    except Exception as exc:
        print(f"scan report unavailable: {exc}")
    for m in messages[-5:]:
        print(f"note: {m}")
