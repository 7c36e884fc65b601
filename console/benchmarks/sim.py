"""``carotid bench sim``: simulated B-mode rendering speed at the default image size."""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench sim", description=__doc__, allow_abbrev=False)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--threads", type=int, default=2, help="render threads (default 2)")
    parser.add_argument("--subject", type=int, default=0)
    args = parser.parse_args(argv)

    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.scan import SweepPlan, sweep_poses

    neck = SimNeck(args.subject, NeckConfig(render_threads=args.threads))
    times, poses = sweep_poses(neck, SweepPlan(frames=args.frames, length_mm=40.0))
    neck.render(poses[0], float(times[0]))  # first call builds the scatterer lattice and tables
    per = []
    t_all = time.perf_counter()
    for t, pose in zip(times, poses, strict=True):
        t0 = time.perf_counter()
        neck.render(pose, float(t))
        per.append(time.perf_counter() - t0)
    total = time.perf_counter() - t_all
    ms = np.array(per) * 1e3
    rows, cols = neck.image_shape
    print(f"simulated B-mode rendering, {rows}x{cols} px ({neck.config.image.depth_mm:.0f} x "
          f"{neck.config.image.width_mm:.0f} mm at {neck.mm_per_row} mm/px), {args.frames} frames with truth, "
          f"{args.threads} thread(s) on {os.cpu_count()} cores")
    print(f"  frames per second: {args.frames / total:.1f}")
    print(f"  per frame: median {np.median(ms):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms, max {ms.max():.1f} ms")
    return 0
