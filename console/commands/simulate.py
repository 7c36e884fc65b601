"""``carotid simulate``: write a simulated sweep (frames, poses, ground truth) in the public sweep format."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from console.progress import Progress

if TYPE_CHECKING:
    from device.sim.neck import SimNeck

HELP = "write a simulated sweep (frames, poses, ground truth)"

log = logging.getLogger(__name__)


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """Options that pick and configure the simulated subject (shared with other commands)."""
    g = parser.add_argument_group("simulated subject")
    g.add_argument("--subject", type=int, default=0, help="subject seed (default 0)")
    g.add_argument("--noise-seed", type=int, default=0, help="seed of the per-frame electronic noise")
    g.add_argument("--fps", type=float, default=30.0, help="frame rate, Hz (default 30)")
    g.add_argument("--depth-mm", type=float, default=40.0, help="image depth, mm (default 40)")
    g.add_argument("--width-mm", type=float, default=38.0, help="image width, mm (default 38)")
    g.add_argument("--mm-per-px", type=float, default=0.08, help="square pixel spacing, mm (default 0.08)")
    g.add_argument("--no-heartbeat", action="store_true", help="no cardiac distension")
    g.add_argument("--no-breathing", action="store_true", help="no breathing motion")
    g.add_argument("--no-drift", action="store_true", help="no slow patient drift")
    g.add_argument("--swallow-at", type=float, nargs="*", metavar="T_S",
                   help="swallow start times in s (default: one drawn from the seed about every 30 s; "
                        "give no value for none)")


def build_neck(args: argparse.Namespace, base_from_patient: np.ndarray | None = None) -> SimNeck:
    from device.sim.bmode import ImageConfig
    from device.sim.neck import NeckConfig
    from device.sim.physiology import PhysiologyConfig

    image = ImageConfig(depth_mm=args.depth_mm, width_mm=args.width_mm, mm_per_row=args.mm_per_px,
                        mm_per_col=args.mm_per_px, frame_rate_hz=args.fps)
    physiology = PhysiologyConfig(
        heartbeat=not args.no_heartbeat, breathing=not args.no_breathing, drift=not args.no_drift,
        swallow_times_s=None if args.swallow_at is None else tuple(args.swallow_at),
    )
    config = NeckConfig(image=image, physiology=physiology, noise_seed=args.noise_seed)
    from device.sim.neck import SimNeck

    return SimNeck(args.subject, config, base_from_patient=base_from_patient)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=300, help="number of frames (default 300)")
    parser.add_argument("--out", type=Path, required=True, help="output sweep folder")
    parser.add_argument("--length-mm", type=float, default=40.0, help="scan length along the neck (default 40)")
    parser.add_argument("--speed-mm-s", type=float, default=None,
                        help="scan speed; overrides --length-mm (length = speed * frames / fps)")
    parser.add_argument("--indentation-mm", type=float, default=5.0, help="probe indentation (default 5)")
    parser.add_argument("--lateral", choices=("follow", "fixed"), default="follow",
                        help="follow the CCA centreline (a perfect servo) or hold the start position")
    parser.add_argument("--lateral-offset-mm", type=float, default=0.0, help="probe offset from the CCA centre")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty folder")
    g = parser.add_argument_group("longitudinal views (--view longitudinal)")
    g.add_argument("--view", choices=("transverse", "longitudinal"), default="transverse",
                   help="transverse: a sweep along the neck (default); longitudinal: --frames clinical IMT views "
                        "of the subject (NAME.png with NAME-LI.txt, NAME-MA.txt and NAME_CF.txt, the CUBS layout "
                        "that carotid evaluate-imt --images reads)")
    g.add_argument("--annotate", type=float, default=0.5,
                   help="share of longitudinal views given burned-in text, ticks, calipers and a dotted line "
                        "(default 0.5)")
    g.add_argument("--presets", action="store_true",
                   help="a random scanner preset per longitudinal view (gain, dynamic range, TGC, frequency, "
                        "resolution, speckle reduction, noise, pixel spacing)")
    g.add_argument("--tilt-deg", type=float, default=0.0, help="rock the probe heel to toe by up to this angle")
    g.add_argument("--imt-mm", type=float, help="the subject's wall thickness, mm (0.25..1.5; default its own)")
    add_sim_arguments(parser)


def _run_longitudinal(args: argparse.Namespace) -> int:
    import csv
    import json

    import cv2

    from device.sim.views import annotate, random_scanner, simulate_longitudinal, truth_contours
    from pipeline.imt_longitudinal import write_points

    if args.imt_mm is not None and not 0.25 <= args.imt_mm <= 1.5:
        raise ValueError(f"--imt-mm must be within 0.25..1.5 mm, got {args.imt_mm}")
    if not 0.0 <= args.annotate <= 1.0:
        raise ValueError(f"--annotate is a share, 0..1, got {args.annotate}")
    out: Path = args.out
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise ValueError(f"{out} is not empty: choose another --out or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    progress = Progress(args.frames, f"simulating longitudinal views of subject {args.subject}")
    for view in range(args.frames):
        rng = np.random.default_rng([args.subject, view, 0x10C])
        scanner = random_scanner(rng) if args.presets else {"mm_per_row": args.mm_per_px}
        sim = simulate_longitudinal(args.subject, view=view, imt_mm=args.imt_mm, scanner=scanner,
                                    tilt_deg=args.tilt_deg)
        img = sim["image"]
        annotated = bool(rng.random() < args.annotate)
        if annotated:
            wall = np.flatnonzero(sim["im_mask"].any(axis=1))
            img = annotate(img, rng, float(wall.mean()) if wall.size else None)
        name = f"subject{args.subject}_view{view:03d}"
        cv2.imwrite(str(out / f"{name}.png"), img)
        li, ma = truth_contours(sim["im_mask"])
        write_points(out / f"{name}-LI.txt", li)
        write_points(out / f"{name}-MA.txt", ma)
        (out / f"{name}_CF.txt").write_text(f"{sim['mm_per_row']:.6f}\n")
        rows.append({"name": name, "imt_centroid_mm": sim["imt_mm"], "mm_per_row": sim["mm_per_row"],
                     "mm_per_col": sim["mm_per_col"], "tilt_deg": sim["tilt_deg"], "annotated": annotated,
                     "lateral_offset_mm": sim["lateral_offset_mm"], "scanner": json.dumps(scanner)})
        progress.update(view + 1)
    with open(out / "truth.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {args.frames} longitudinal views of subject {args.subject} to {out} (NAME.png, NAME-LI.txt, "
          f"NAME-MA.txt, NAME_CF.txt, truth.csv); measure them with: carotid evaluate-imt --images {out} "
          f"--contours {out} --calibration {out}")
    return 0


def run(args: argparse.Namespace) -> int:
    from device.sim.scan import SweepPlan, simulate_sweep, truth_row
    from pipeline.sweep import SweepWriter

    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    if args.view == "longitudinal":
        return _run_longitudinal(args)
    if args.fps <= 0:
        raise ValueError(f"--fps must be > 0, got {args.fps}")
    length = args.length_mm if args.speed_mm_s is None else args.speed_mm_s * args.frames / args.fps
    neck = build_neck(args)
    plan = SweepPlan(frames=args.frames, length_mm=length, indentation_mm=args.indentation_mm,
                     lateral=args.lateral, lateral_offset_mm=args.lateral_offset_mm)
    source = {
        "kind": "simulated", "subject": args.subject, "noise_seed": args.noise_seed,
        "length_mm": length, "speed_mm_s": length * args.fps / max(args.frames - 1, 1),
        "physiology": {"heartbeat": not args.no_heartbeat, "breathing": not args.no_breathing,
                       "drift": not args.no_drift,
                       "swallow_times_s": [float(t) for t in neck.physiology.swallow_times_s
                                           if t < args.frames / args.fps]},
        "imt_mm": neck.subject.imt_mm, "lumen_diameter_mm": 2 * neck.subject.lumen_radius_mm,
    }
    progress = Progress(args.frames, f"simulating subject {args.subject}")
    t0 = time.perf_counter()
    with SweepWriter(args.out, mm_per_row=neck.mm_per_row, mm_per_col=neck.mm_per_col, frame_rate_hz=args.fps,
                     source=source, with_truth=True, overwrite=args.overwrite) as writer:
        for i, (pose, frame) in enumerate(simulate_sweep(neck, plan)):
            writer.add(frame.image, time_s=frame.t_s, base_from_probe=pose, force_n=frame.truth.force_n,
                       lumen_mask=frame.truth.lumen_mask, im_mask=frame.truth.im_mask, truth=truth_row(frame))
            progress.update(i + 1)
    dt = time.perf_counter() - t0
    print(f"wrote {args.frames} frames of subject {args.subject} to {args.out} in {dt:.1f} s "
          f"(IMT {neck.subject.imt_mm:.2f} mm, lumen {2 * neck.subject.lumen_radius_mm:.1f} mm, "
          f"{length:.0f} mm scan)")
    return 0
