"""``carotid bench analyze``: wall time and peak memory of ``carotid analyze`` on a simulated sweep.

A sweep of ``--frames`` frames at the default image size (500 x 475 px, 0.08 mm) is simulated into a
temporary sweep folder (not timed), then ``carotid analyze`` runs on it as a separate process, once per flow
method; its wall time (reading, analysis and writing every output, ``analysis.rrd`` included) and its peak
resident memory (the child's ``ru_maxrss``) are reported, with the stage timings from its summary.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _simulate(folder: Path, frames: int, subject: int) -> float:
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "console.cli", "simulate", "--subject", str(subject), "--frames", str(frames),
           "--out", str(folder), "--swallow-at", str(frames / 90.0)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return time.perf_counter() - t0


def _analyze(sweep: Path, out: Path, flow: str, masks: str) -> tuple[float, float, dict[str, float], str]:
    cmd = [sys.executable, "-m", "console.cli", "analyze", str(sweep), "--out", str(out), "--masks", masks,
           "--flow", flow, "--overwrite"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out_text = proc.stdout.read() if proc.stdout else ""
    err_text = proc.stderr.read() if proc.stderr else ""
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"carotid analyze failed ({proc.returncode}): {err_text.strip()[-500:]}")
    peak_mb = usage.ru_maxrss / 1024.0  # Linux reports KiB
    timings = json.loads((out / "summary.json").read_text())["timings_s"]
    return wall, peak_mb, timings, out_text.strip()


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench analyze", description=__doc__, allow_abbrev=False)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--subject", type=int, default=0)
    parser.add_argument("--flow", choices=("dis", "deepflow", "both"), default="both")
    parser.add_argument("--masks", default="truth", help="CCA mask source passed to analyze (default truth)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the sweep and outputs in this folder")
    args = parser.parse_args(argv)
    flows = ("dis", "deepflow") if args.flow == "both" else (args.flow,)
    with tempfile.TemporaryDirectory(prefix="carotid-bench-") as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        sweep = root / "sweep"
        if not (sweep / "poses.csv").is_file():
            t_sim = _simulate(sweep, args.frames, args.subject)
            print(f"simulated {args.frames} frames of subject {args.subject} in {t_sim:.1f} s (not timed below)")
        print(f"carotid analyze on {args.frames} frames of 500x475 px (masks: {args.masks}), {os.cpu_count()} cores:")
        for flow in flows:
            wall, peak, timings, _ = _analyze(sweep, root / f"out_{flow}", flow, args.masks)
            stages = ", ".join(f"{k} {v:.1f}" for k, v in timings.items() if k != "analysis_total")
            print(f"  {flow:8s}: {wall:6.1f} s wall ({args.frames / wall:.1f} frames/s), peak memory {peak:.0f} MB")
            print(f"            stages (s): {stages}")
    return 0
