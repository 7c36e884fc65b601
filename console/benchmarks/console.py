"""``carotid bench console``: the live loop under load, on the simulated device.

A scripted operator finds the CCA and runs a full automatic scan while the detector and the Rerun streaming
run (the live stream goes to an in-memory sink with the same logging cost as a viewer). Prints the
frame-to-log latency (frame acquisition to logged on disk), the control loop period, and frames dropped on
the live path and on disk.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench console", description=__doc__, allow_abbrev=False)
    parser.add_argument("--subject", type=int, default=3)
    parser.add_argument("--length-mm", type=float, default=30.0)
    parser.add_argument("--timeout-s", type=float, default=90.0)
    parser.add_argument("--no-priority", action="store_true",
                        help="leave the control loop at normal priority (what a host without CAP_SYS_NICE gets)")
    args = parser.parse_args(argv)

    from console.app import ScriptedOperator, simulated_system
    from console.session import SessionConfig, State
    from device.control import ScanConfig

    out = Path(tempfile.mkdtemp(prefix="carotid-bench-")) / "bench.rrd"
    config = SessionConfig(scan=ScanConfig(length_mm=args.length_mm), control_priority=not args.no_priority)
    t0 = time.monotonic()
    with simulated_system(subject=args.subject, out=out, live=False, config=config, analyze=False,
                          live_to_memory=True) as system:
        s = system.session
        op = ScriptedOperator(s, start_y_mm=-args.length_mm / 2)
        while time.monotonic() - t0 < args.timeout_s and op.step():
            time.sleep(0.05)
        stats = system.streamer.stats
        periods = np.asarray(s.periods_s[20:]) * 1e3
        steps = np.asarray(s.step_s[20:]) * 1e3
        late = np.asarray(s.wake_late_s[20:]) * 1e3
        state = s.state
        detector = getattr(s.detector, "name", type(s.detector).__name__)
        priority = s.control_priority
    wall = time.monotonic() - t0
    lat = np.asarray(stats.latencies_ms)
    print(f"console live loop on the simulated device (subject {args.subject}, {os.cpu_count()} cores, "
          f"detector: {detector}), {wall:.1f} s, ended in {state.value}")
    print(f"  frames: {stats.frames_disk} on disk, {stats.frames_live} to the live view")
    if stats.flush_ms:
        print(f"  write-error checks (flushing the file every 0.5 s, on the logging thread): {len(stats.flush_ms)}, "
              f"p50 {np.percentile(stats.flush_ms, 50):.1f} ms, max {max(stats.flush_ms):.1f} ms")
    print(f"  frame-to-log latency (frame reaches the console -> on disk): p50 {np.percentile(lat, 50):.1f} ms, "
          f"p95 {np.percentile(lat, 95):.1f} ms   goal p95 <= 50 ms")
    print(f"  acquisition-to-log (the frame's timestamp -> on disk; includes the simulated scanner's rendering): "
          f"p50 {stats.acquisition_latency_ms(50):.1f} ms, p95 {stats.acquisition_latency_ms(95):.1f} ms")
    rate = stats.frames_disk / max(wall, 1e-9)
    print(f"  frame rate reaching the console: {rate:.1f} frames/s (the simulated scanner renders at up to 30)")
    print(f"  control loop period at 100 Hz: p50 {np.percentile(periods, 50):.2f} ms, p99 "
          f"{np.percentile(periods, 99):.2f} ms, max {periods.max():.2f} ms   goal p99 <= 12 ms "
          f"(control thread: {priority} priority)")
    print(f"    of which: step work p50 {np.percentile(steps, 50):.2f} ms, p99 {np.percentile(steps, 99):.2f} ms; "
          f"late wake-up p50 {np.percentile(late, 50):.2f} ms, p99 {np.percentile(late, 99):.2f} ms")
    print(f"  dropped: live {stats.live_dropped}, disk {stats.disk_dropped}   goal disk 0")
    out.unlink(missing_ok=True)
    return 0 if state is State.REVIEW else 1
