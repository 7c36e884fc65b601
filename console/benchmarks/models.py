"""``carotid bench models``: detector and segmenter frames per second on one default-size frame.

The frame is a simulated 500 x 475 B-mode (the simulator's default: 40 x 38 mm at 0.08 mm/px); timings are of
the full wrapper call (grey conversion, resizing, network, decoding / resizing back), one frame at a time, as
the live loop calls them.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _time(fn, image: np.ndarray, n: int) -> np.ndarray:
    for _ in range(5):
        fn(image)
    per = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn(image)
        per.append(time.perf_counter() - t0)
    return np.array(per) * 1e3


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench models", description=__doc__, allow_abbrev=False)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--frames", type=int, default=300, help="detector calls timed (default 300)")
    parser.add_argument("--seg-frames", type=int, default=60, help="segmenter calls timed (default 60)")
    args = parser.parse_args(argv)

    import torch

    from device.sim.neck import SimNeck
    from pipeline.detect import Detector
    from pipeline.segment import Segmenter

    torch.set_num_threads(args.threads)
    neck = SimNeck(0)
    image = neck.render(neck.home_pose(5.0), 0.5).image
    det, seg = Detector.load(), Segmenter.load()
    rows, cols = image.shape
    print(f"models on one {rows}x{cols} frame, {args.threads} thread(s) on {os.cpu_count()} cores, "
          f"torch {torch.__version__}")
    found = det(image)
    box = None if found is None else found.box()
    for name, fn, n, goal in (
            ("detector", det, args.frames, 60.0),
            (f"segmenter, both passes ({seg.size} px, {seg.refine_size} px)", seg, args.seg_frames, 15.0),
            (f"segmenter in the detector's box ({seg.refine_size} px)", lambda im: seg(im, box=box), args.seg_frames,
             15.0)):
        if box is None and "box" in name:
            continue
        ms = _time(fn, image, n)
        fps = 1e3 / float(np.median(ms))
        label = f"{name} ({det.size} px net)" if fn is det else name
        print(f"  {label:<44}: {fps:6.1f} frames/s (median {np.median(ms):.2f} ms, "
              f"p95 {np.percentile(ms, 95):.2f} ms; goal >= {goal:.0f} frames/s)")
    return 0
