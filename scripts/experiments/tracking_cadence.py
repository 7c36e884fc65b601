"""How often the live console must run the full detector: the tracked box's error against the truth, by cadence.

    .venv/bin/python scripts/experiments/tracking_cadence.py                   # cadences 1 3 4 5 6, subjects 1 3 5 8
    .venv/bin/python scripts/experiments/tracking_cadence.py --every 1 5 --frames 120

Renders one 30 mm sweep per subject (240 frames, the live scan's 0.13 mm a frame at 4 mm/s and 30 frames/s; odd
subjects with the probe 2 mm off the artery and fixed, so the CCA drifts across the image as it curves; subjects
above 4 tilted 2 degrees), runs ``pipeline.tracking.TrackingDetector`` over it with the shipped detector at each
cadence, and prints the box centre's horizontal error against the truth's lumen centroid (mm; what the visual
servo steers by) over the frames where the CCA is visible. Prints the figures of ``docs/console.md``, *Where the
time goes*. Not part of the product.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from device.sim.neck import NeckConfig, SimNeck
from device.sim.scan import SweepPlan, simulate_sweep
from pipeline.detect import Detector
from pipeline.tracking import TrackingDetector


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--every", type=int, nargs="+", default=[1, 3, 4, 5, 6])
    ap.add_argument("--subjects", type=int, nargs="+", default=[1, 3, 5, 8])
    ap.add_argument("--frames", type=int, default=240)
    args = ap.parse_args(argv)
    detector = Detector.load()
    errors: dict[int, list[float]] = {e: [] for e in args.every}
    full: dict[int, int] = dict.fromkeys(args.every, 0)
    for subject in args.subjects:
        neck = SimNeck(subject, NeckConfig(render_threads=2))
        odd = subject % 2 == 1
        plan = SweepPlan(frames=args.frames, length_mm=30.0, lateral="fixed" if odd else "follow",
                         lateral_offset_mm=2.0 if odd else 0.0, tilt_deg=(2.0, 0.0, 0.0) if subject > 4 else (0, 0, 0))
        sweep = [frame for _, frame in simulate_sweep(neck, plan)]
        for every in args.every:
            tracker = TrackingDetector(detector, every=every)
            for frame in sweep:
                det = tracker(frame.image)
                if not frame.truth.visible:
                    continue
                if det is None:
                    errors[every].append(float("nan"))
                    continue
                errors[every].append((0.5 * (det.x0 + det.x1) - frame.truth.centroid_rc[1]) * neck.mm_per_col)
            full[every] += tracker.full_runs
        print(f"subject {subject}: {len(sweep)} frames", flush=True)
    print("full detector on 1 frame in N: the tracked box centre's horizontal error against the truth (mm)")
    print(f"{'N':>3} {'full runs':>9} {'missed':>6} {'bias':>7} {'RMS':>6} {'p95':>6} {'max':>6}")
    for every, values in errors.items():
        v = np.asarray(values)
        ok = v[np.isfinite(v)]
        if ok.size == 0:
            print(f"{every:>3} {full[every]:>9} {v.size:>6}   (no box on any visible frame)")
            continue
        rms = float(np.sqrt(np.mean(ok**2)))
        print(f"{every:>3} {full[every]:>9} {int(np.isnan(v).sum()):>6} {ok.mean():>+7.3f} {rms:>6.3f}"
              f" {np.percentile(np.abs(ok), 95):>6.3f} {np.abs(ok).max():>6.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
