"""``carotid bench console``: the live loop under load, on the simulated device.

A scripted operator finds the CCA and runs a full automatic scan while the detector and the Rerun streaming
run (the live stream goes to an in-memory sink with the same logging cost as a viewer). Prints the
frame-to-log latency (frame acquisition to logged on disk), the control loop period, and frames dropped on
the live path and on disk.

``--load N`` runs N busy processes beside it (each spins one core in pure Python, as a package install or a
second program would), so the figures under load are printed by a command, not guessed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

_BUSY = ("import sys; from device.lifeline import die_with_parent; die_with_parent(int(sys.argv[1]))\n"
         "x = 0\nwhile True:\n    x = (x * 1103515245 + 12345) & 0x7FFFFFFF\n")


@contextlib.contextmanager
def busy_processes(n: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``n`` processes that each keep one core busy until the block ends (they also die with this one)."""
    procs = [subprocess.Popen([sys.executable, "-c", _BUSY, str(os.getpid())], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for _ in range(max(n, 0))]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)


_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01


def _cpu_s(stat_path: str) -> float | None:
    """User + system CPU seconds from a /proc .../stat file (None where there is none: not Linux, gone)."""
    try:
        with open(stat_path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) * _TICK_S
    except (OSError, IndexError, ValueError):
        return None


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            parts = f.read().split(b"\0")
    except OSError:
        return str(pid)
    text = " ".join(p.decode(errors="replace") for p in parts if p)
    if "1103515245" in text:
        return "busy process (--load)"
    for name in ("device.sim.scanner", "device.sim.process", "analysis_worker", "resource_tracker"):
        if name in text:
            return {"device.sim.scanner": "simulated scanner (process)", "device.sim.process":
                    "simulated firmware (process)", "analysis_worker": "analysis worker (process)",
                    "resource_tracker": "multiprocessing resource tracker"}[name]
    return text[:40]


def cpu_snapshot() -> dict[str, float]:
    """CPU seconds so far of each thread of this process (by Python thread name) and of each child process."""
    import threading

    out: dict[str, float] = {}
    for t in threading.enumerate():
        tid = getattr(t, "native_id", None)
        if tid is None:
            continue
        v = _cpu_s(f"/proc/self/task/{tid}/stat")
        if v is not None:
            name = "robot link reader" if t.name.startswith("robot on ") else t.name
            out[name] = out.get(name, 0.0) + v
    own = _cpu_s("/proc/self/stat")
    if own is not None:
        out["(this process, all threads)"] = own
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        tasks = []
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/children") as f:
                kids = [int(k) for k in f.read().split()]
        except OSError:
            continue
        for pid in kids:
            v = _cpu_s(f"/proc/{pid}/stat")
            if v is not None:
                out[_cmdline(pid)] = out.get(_cmdline(pid), 0.0) + v
    return out


def print_cpu_budget(before: dict[str, float], after: dict[str, float], frames: int, seconds: float) -> None:
    """Where the CPU went during the scan: ms per frame (and share of one core) of each thread and process."""
    if not before or not after or frames <= 0 or seconds <= 0:
        print("  CPU budget: not available (needs Linux's /proc)")
        return
    rows = [(k, after[k] - before.get(k, 0.0)) for k in after]
    rows = [(k, v) for k, v in rows if v > 0.0]
    rows.sort(key=lambda kv: -kv[1])
    total = sum(v for k, v in rows if not k.startswith("("))
    print(f"  CPU during the scan ({frames} frames in {seconds:.1f} s; {total / seconds:.2f} of "
          f"{os.cpu_count()} cores in threads and processes listed):")
    for k, v in rows:
        print(f"    {k:<40s} {v / frames * 1e3:6.1f} ms a frame   {v / seconds * 100:5.1f} % of a core")


FAST_CONTROL_MS = 1.2
FAST_FIRMWARE_MS = 1.0
"""CPU a control step and a firmware tick took in the fast minutes of 2026-12-18 on the 2-core machine."""


def print_machine_speed(before: dict[str, float], after: dict[str, float], seconds: float, control_hz: float,
                        firmware_hz: float = 250.0) -> None:
    """The CPU that fixed-rate work took during the scan: the control loop's step and the simulated firmware's
    tick do the same work whatever the frame rate, so their cost says how fast the machine ran in this run
    (its speed changes from minute to minute, 1.5x seen within half an hour). With ``--load`` the busy processes'
    share of the cores' caches counts in it too."""
    def per_call(key: str, hz: float) -> float:
        return (after.get(key, 0.0) - before.get(key, 0.0)) / max(seconds * hz, 1e-9) * 1e3

    control = per_call("session-control", control_hz)
    firmware = per_call("simulated firmware (process)", firmware_hz)
    if control > 0 and firmware > 0:
        slow = max(control / FAST_CONTROL_MS, firmware / FAST_FIRMWARE_MS)
        print(f"  the machine's speed in this run: a control step took {control:.2f} ms of CPU, a firmware tick "
              f"{firmware:.2f} ms ({slow:.1f} x the fast minutes of 2026-12-18: {FAST_CONTROL_MS} and "
              f"{FAST_FIRMWARE_MS} ms)")


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench console", description=__doc__, allow_abbrev=False)
    parser.add_argument("--subject", type=int, default=3)
    parser.add_argument("--length-mm", type=float, default=30.0)
    parser.add_argument("--timeout-s", type=float, default=90.0)
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="run N busy processes (one core each) beside the console (default 0)")
    parser.add_argument("--no-priority", action="store_true",
                        help="leave the control loop at normal priority (what a host without CAP_SYS_NICE gets)")
    args = parser.parse_args(argv)
    if not 0 <= args.load <= 64:
        parser.error(f"--load must be 0..64 busy processes, got {args.load}")

    from console.session import SessionConfig
    from device.control import ScanConfig

    out = Path(tempfile.mkdtemp(prefix="carotid-bench-")) / "bench.rrd"
    config = SessionConfig(scan=ScanConfig(length_mm=args.length_mm), control_priority=not args.no_priority)
    with busy_processes(args.load):
        return _run(args, out, config)


def _run(args: argparse.Namespace, out: Path, config: object) -> int:
    from console.app import ScriptedOperator, simulated_system
    from console.session import State

    t0 = time.monotonic()
    with simulated_system(subject=args.subject, out=out, live=False, config=config, analyze=False,
                          live_to_memory=True) as system:
        s = system.session
        stops: list[str] = []
        scan_t: list[float] = []
        cpu: list[dict[str, float]] = []

        def on_transition(old: State, new: State) -> None:
            if new in (State.FAULT, State.ESTOP):
                stops.append(new.value)
            if new is State.AUTO_SCAN or old is State.AUTO_SCAN:
                scan_t.append(time.monotonic())
                cpu.append(cpu_snapshot())

        s.add_transition_listener(on_transition)
        op = ScriptedOperator(s, start_y_mm=-args.length_mm / 2)
        while time.monotonic() - t0 < args.timeout_s and op.step():
            time.sleep(0.05)
        stats = system.streamer.stats
        periods = np.asarray(s.periods_s[20:]) * 1e3
        steps = np.asarray(s.step_s[20:]) * 1e3
        late = np.asarray(s.wake_late_s[20:]) * 1e3
        state = s.state
        record = s.scan_record
        scan_frames = (record.end_frame - record.start_frame + 1) if record is not None and record.end_frame >= 0 \
            else 0
        detector = getattr(s.detector, "name", type(s.detector).__name__)
        priority = s.control_priority
    wall = time.monotonic() - t0
    lat = np.asarray(stats.latencies_ms)
    print(f"console live loop on the simulated device (subject {args.subject}, {os.cpu_count()} cores, "
          f"detector: {detector}), {wall:.1f} s, ended in {state.value}; "
          f"{args.load} busy process(es) beside it")
    print(f"  stops: {len(stops)} (FAULT or ESTOP: {', '.join(stops) or 'none'})   goal none; "
          f"frames in the {args.length_mm:.0f} mm scan: {scan_frames}")
    print(f"  frames: {stats.frames_disk} on disk, {stats.frames_live} to the live view")
    if stats.flush_ms:
        print(f"  write-error checks (flushing the file every 0.5 s, on the logging thread): {len(stats.flush_ms)}, "
              f"p50 {np.percentile(stats.flush_ms, 50):.1f} ms, max {max(stats.flush_ms):.1f} ms")
    print(f"  frame-to-log latency (frame reaches the console -> on disk): p50 {np.percentile(lat, 50):.1f} ms, "
          f"p95 {np.percentile(lat, 95):.1f} ms   goal p95 <= 50 ms")
    print(f"  acquisition-to-log (the frame's timestamp -> on disk; includes the simulated scanner's rendering): "
          f"p50 {stats.acquisition_latency_ms(50):.1f} ms, p95 {stats.acquisition_latency_ms(95):.1f} ms")
    rate = stats.frames_disk / max(wall, 1e-9)
    scan_s = scan_t[-1] - scan_t[0] if len(scan_t) >= 2 else float("nan")
    print(f"  frame rate reaching the console and the recording during the scan: {scan_frames / scan_s:.1f} frames/s "
          f"({scan_frames} frames in {scan_s:.1f} s; whole run, start-up included: {rate:.1f}); the simulated "
          f"scanner renders at up to 30   goal >= 25")
    print(f"  control loop period at 100 Hz: p50 {np.percentile(periods, 50):.2f} ms, p99 "
          f"{np.percentile(periods, 99):.2f} ms, max {periods.max():.2f} ms   goal p99 <= 12 ms "
          f"(control thread: {priority} priority)")
    print(f"    of which: step work p50 {np.percentile(steps, 50):.2f} ms, p99 {np.percentile(steps, 99):.2f} ms; "
          f"late wake-up p50 {np.percentile(late, 50):.2f} ms, p99 {np.percentile(late, 99):.2f} ms")
    print(f"  dropped: live {stats.live_dropped}, disk {stats.disk_dropped}   goal disk 0")
    if len(cpu) >= 2:
        print_cpu_budget(cpu[0], cpu[-1], scan_frames, scan_s)
        print_machine_speed(cpu[0], cpu[-1], scan_s, config.control_hz)  # type: ignore[attr-defined]
    out.unlink(missing_ok=True)
    return 0 if state is State.REVIEW else 1
