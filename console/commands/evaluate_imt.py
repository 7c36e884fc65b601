"""``carotid evaluate-imt``: accuracy of the longitudinal IMT measurement (``carotid imt --view longitudinal``).

Simulated (default): longitudinal views of simulated subjects (the probe turned 90 degrees about its axis so
the image runs along the neck, centred on the CCA within a few tenths of a millimetre, at a random cardiac
phase, indentation and tilt), some with burned-in text and calipers (``--annotate``). The truth is the
simulator's exact far-wall intima-media band: its thickness along each measured column (the mask's pixel
count times the row spacing, averaged over the columns the method measured) and ``imt_mm`` (along the
lumen's centroid column, exact). Subjects 0-99 were used to choose the method's parameters: evaluate on
1000 and above.

Real: ``--images DIR --contours DIR`` with expert LI/MA contours (``x y`` per line, pixels, as in the CUBS
data set: ``NAME-LI.txt`` and ``NAME-MA.txt``, or ``NAME_LI.txt``/``NAME_MA.txt``), pixel spacing from
``--pixel-mm`` or ``--calibration DIR`` (``NAME_CF.txt`` holding mm per pixel). The expert IMT is the mean
vertical LI-MA distance over the contours' common x range.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from console.progress import Progress
from device.sim.views import annotate, random_scanner, simulate_longitudinal

__all__ = ["annotate", "random_scanner", "simulate_longitudinal", "simulate_reslice"]

HELP = "measure the accuracy of longitudinal IMT on simulated (or real, with expert contours) images"

HARD = {"imt_mm": (0.25, 1.3), "presets": True, "tilt_deg": 6.0}
"""What ``--hard`` sets: walls of 0.25-1.3 mm, each image on its own scanner preset, the probe rocked up to 6°."""


def simulated_view(seed: int, *, imt_mm: tuple[float, float] | None = None, presets: bool = False,
                   tilt_deg: float = 0.0, annotate_share: float = 0.5) -> tuple[dict[str, Any], float | None, bool]:
    """Subject ``seed``'s simulated longitudinal view as this command draws it: (the view of
    :func:`simulate_longitudinal`, with ``image`` annotated where drawn; the wall thickness drawn in ``imt_mm``
    or None; whether burned-in text and calipers were added)."""
    vrng = np.random.default_rng([seed, 991])
    imt = None if imt_mm is None else float(vrng.uniform(*imt_mm))
    sim = simulate_longitudinal(seed, imt_mm=imt, scanner=random_scanner(vrng) if presets else None,
                                tilt_deg=tilt_deg)
    rng = np.random.default_rng([seed, 77])
    annotated = bool(rng.random() < annotate_share)
    if annotated:
        wall = np.flatnonzero(sim["im_mask"].any(axis=1))
        sim = {**sim, "image": annotate(sim["image"], rng, float(wall.mean()) if wall.size else None)}
    return sim, imt, annotated

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, nargs=2, metavar=("FIRST", "STOP"), default=(1000, 1050),
                        help="simulated subjects FIRST..STOP-1 (default 1000 1050; 0-99 were used for tuning)")
    parser.add_argument("--annotate", type=float, default=0.5,
                        help="share of simulated images given burned-in text and calipers (default 0.5)")
    parser.add_argument("--imt-mm", type=float, nargs=2, metavar=("LO", "HI"),
                        help="draw each simulated subject's wall thickness uniformly in LO..HI mm (0.25..1.5) "
                             "instead of the subject's own (0.4..1.3)")
    parser.add_argument("--presets", action="store_true",
                        help="random scanner presets per image (gain, dynamic range, TGC, frequency, resolution, "
                             "speckle reduction, noise, pixel spacing 0.055-0.09 mm)")
    parser.add_argument("--tilt-deg", type=float, default=0.0,
                        help="rock the probe heel to toe by up to this angle (the artery runs at a slant)")
    parser.add_argument("--hard", action="store_true",
                        help="shorthand for --imt-mm 0.25 1.3 --presets --tilt-deg 6: the whole range at once")
    parser.add_argument("--reslice", action="store_true",
                        help="measure on resliced views instead: simulated transverse sweeps along the neck, the "
                             "image columns on the probe axis stacked frame by frame (the seed's longitudinal "
                             "reslice); truth: the mean of the frames' imt_mm")
    parser.add_argument("--frames", type=int, default=150, help="--reslice: frames per sweep (default 150)")
    parser.add_argument("--length-mm", type=float, default=20.0, help="--reslice: sweep length (default 20 mm)")
    parser.add_argument("--images", type=Path, help="real longitudinal images (PNG/JPG/TIFF) instead of simulation")
    parser.add_argument("--contours", type=Path, help="expert contours for --images (NAME-LI.txt, NAME-MA.txt)")
    parser.add_argument("--pixel-mm", type=float, help="pixel spacing of --images, mm")
    parser.add_argument("--calibration", type=Path, help="folder of NAME_CF.txt files (mm per pixel) for --images")
    parser.add_argument("--out", type=Path, help="write per-image results (CSV), contours and overlay PNGs here")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


# ---------------------------------------------------------------------------------------------------------
# Simulated longitudinal views
# ---------------------------------------------------------------------------------------------------------


def simulate_reslice(seed: int, *, frames: int = 150, length_mm: float = 20.0) -> dict[str, Any]:
    """A longitudinal view resliced from a simulated transverse sweep (heartbeat on, no breathing or drift).

    The sweep follows the CCA, so the column on the probe axis of every frame cuts the artery's centre; those
    columns (5-pixel means), side by side, are the longitudinal reslice. Returns ``image`` (rows, frames),
    ``mm_per_row``, ``mm_per_col`` (the frame spacing) and ``imt_mm`` (mean of the frames' truth).
    """
    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.physiology import PhysiologyConfig
    from device.sim.scan import SweepPlan, simulate_sweep

    phys = PhysiologyConfig(heartbeat=True, breathing=False, drift=False, swallow_times_s=())
    neck = SimNeck(seed, NeckConfig(physiology=phys))
    cols, imts = [], []
    for _pose, fr in simulate_sweep(neck, SweepPlan(frames=frames, length_mm=length_mm)):
        c = fr.image.shape[1] // 2
        cols.append(fr.image[:, c - 2: c + 3].mean(axis=1))
        imts.append(fr.truth.imt_mm)
    return {"image": np.stack(cols, axis=1).astype(np.uint8), "mm_per_row": neck.mm_per_row,
            "mm_per_col": length_mm / max(frames - 1, 1), "imt_mm": float(np.nanmean(imts))}


# ---------------------------------------------------------------------------------------------------------
# Real images with expert contours
# ---------------------------------------------------------------------------------------------------------


def _find_contour(folder: Path, stem: str, kind: str) -> Path | None:
    for pattern in (f"{stem}-{kind}.txt", f"{stem}_{kind}.txt", f"{stem}.{kind}.txt", f"{stem}-{kind.lower()}.txt",
                    f"{stem}_{kind.lower()}.txt"):
        p = folder / pattern
        if p.is_file():
            return p
    return None


def _real_cases(args: argparse.Namespace) -> list[dict[str, Any]]:
    if args.contours is None:
        raise ValueError("--images needs --contours (expert NAME-LI.txt / NAME-MA.txt files)")
    if args.pixel_mm is None and args.calibration is None:
        raise ValueError("--images needs --pixel-mm or --calibration")
    images = sorted(p for p in Path(args.images).iterdir()
                    if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"))
    if not images:
        raise FileNotFoundError(f"no images in {args.images}")
    cases = []
    for p in images:
        li, ma = _find_contour(args.contours, p.stem, "LI"), _find_contour(args.contours, p.stem, "MA")
        if li is None or ma is None:
            log.warning("%s: no LI/MA contours in %s; skipped", p.name, args.contours)
            continue
        mm = args.pixel_mm
        if args.calibration is not None:
            cf = args.calibration / f"{p.stem}_CF.txt"
            if not cf.is_file():
                log.warning("%s: no %s; skipped", p.name, cf)
                continue
            mm = float(cf.read_text().split()[0])
        cases.append({"name": p.name, "path": p, "li": li, "ma": ma, "mm": float(mm)})
    return cases


# ---------------------------------------------------------------------------------------------------------


def _summary(errors: np.ndarray, detected: int, total: int, seconds: float) -> dict[str, Any]:
    e = errors[np.isfinite(errors)]
    if e.size == 0:
        return {"images": total, "detected": detected, "mae_mm": float("nan")}
    return {"images": total, "detected": detected, "mae_mm": float(np.mean(np.abs(e))), "bias_mm": float(np.mean(e)),
            "sd_mm": float(np.std(e, ddof=1)) if e.size > 1 else 0.0,
            "p90_abs_mm": float(np.percentile(np.abs(e), 90)), "max_abs_mm": float(np.max(np.abs(e))),
            "seconds_per_image": seconds / max(total, 1)}


def _print_bins(rows: list[dict[str, Any]]) -> None:
    """Recall and error by 0.1 mm bins of the true wall thickness (along the lumen's centroid column)."""
    truth = np.array([r["truth_centroid_mm"] for r in rows], dtype=np.float64)
    if not np.isfinite(truth).any():
        return
    print("  by true IMT:  bin (mm)     images  measured  MAE (mm)  max |error| (mm)  far wall misplaced")
    edges = np.arange(np.floor(np.nanmin(truth) * 10) / 10, np.nanmax(truth) + 0.1, 0.1)
    for lo in edges:
        sel = [r for r, t in zip(rows, truth, strict=True) if lo <= t < lo + 0.1]
        if not sel:
            continue
        found = [r for r in sel if r["detected"]]
        err = np.array([r["error_mm"] for r in found], dtype=np.float64)
        err = err[np.isfinite(err)]
        wrong = sum(r.get("li_offset_mm", 0.0) > 0.5 for r in found)
        mae = f"{np.mean(np.abs(err)):.3f}" if err.size else "   -"
        mx = f"{np.max(np.abs(err)):.3f}" if err.size else "   -"
        print(f"                {lo:.1f}-{lo + 0.1:.1f}   {len(sel):6d}  {len(found):8d}  {mae:>8}  {mx:>16}"
              f"  {wrong:18d}")


def run(args: argparse.Namespace) -> int:
    import cv2

    from console.commands.imt import overlay
    from pipeline.imt_longitudinal import (
        LongitudinalConfig,
        imt_from_contours,
        measure_longitudinal_imt,
        read_points,
        write_points,
    )

    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    rows_out: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    if args.images:
        cases = _real_cases(args)
        prog = Progress(len(cases), "measuring")
        for i, case in enumerate(cases):
            img = cv2.imread(str(case["path"]), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"{case['path']} is not a readable image")
            res = measure_longitudinal_imt(img, case["mm"])
            expert = imt_from_contours(read_points(case["li"]), read_points(case["ma"]), case["mm"])
            rows_out.append({"name": case["name"], "truth_mm": expert, "imt_mm": res.imt_mean_mm,
                             "error_mm": res.imt_mean_mm - expert, "detected": res.detected, "reason": res.reason})
            if args.out and res.detected:
                write_points(args.out / f"{Path(case['name']).stem}-LI.txt", res.li_points)
                write_points(args.out / f"{Path(case['name']).stem}-MA.txt", res.ma_points)
            prog.update(i + 1)
        kind = f"images in {args.images} against their contours (an expert's, or the simulator's)"
    elif args.reslice:
        first, stop = args.seeds
        prog = Progress(stop - first, "simulating sweeps and measuring")
        for i, seed in enumerate(range(first, stop)):
            sim = simulate_reslice(seed, frames=args.frames, length_mm=args.length_mm)
            # the truth is the mean over the whole sweep: so is the measurement (not the default 10 mm)
            res = measure_longitudinal_imt(sim["image"], sim["mm_per_row"], sim["mm_per_col"],
                                           config=LongitudinalConfig(segment_mm=None))
            rows_out.append({"name": f"subject{seed}", "imt_mm": res.imt_mean_mm, "truth_mm": sim["imt_mm"],
                             "error_mm": res.imt_mean_mm - sim["imt_mm"], "detected": res.detected,
                             "reason": res.reason, "columns": len(res.columns)})
            if args.out:
                cv2.imwrite(str(args.out / f"reslice{seed}.png"), sim["image"])
                if res.detected:
                    cv2.imwrite(str(args.out / f"reslice{seed}_imt.png"), overlay(sim["image"], res))
            prog.update(i + 1)
        kind = (f"longitudinal reslices of simulated sweeps, subjects {first}-{stop - 1} ({args.frames} frames over "
                f"{args.length_mm:g} mm, heartbeat on)")
    else:
        first, stop = args.seeds
        if stop <= first:
            raise ValueError(f"--seeds needs FIRST < STOP, got {first} {stop}")
        if first < 100:
            log.warning("subjects 0-99 were used to choose the method's parameters; evaluate on 1000 and above")
        prog = Progress(stop - first, "simulating and measuring")
        if args.hard:
            args.imt_mm = args.imt_mm or HARD["imt_mm"]
            args.presets = HARD["presets"]
            args.tilt_deg = args.tilt_deg or HARD["tilt_deg"]
        if args.imt_mm is not None and not 0.25 <= args.imt_mm[0] <= args.imt_mm[1] <= 1.5:
            raise ValueError(f"--imt-mm needs 0.25 <= LO <= HI <= 1.5, got {args.imt_mm[0]} {args.imt_mm[1]}")
        for i, seed in enumerate(range(first, stop)):
            sim, imt, annotated = simulated_view(seed, imt_mm=args.imt_mm, presets=args.presets,
                                                 tilt_deg=args.tilt_deg, annotate_share=args.annotate)
            img = sim["image"]
            res = measure_longitudinal_imt(img, sim["mm_per_row"], sim["mm_per_col"])
            row: dict[str, Any] = {"name": f"subject{seed}", "annotated": annotated, "imt_mm": res.imt_mean_mm,
                                   "subject_imt_mm": imt if imt is not None else float("nan"),
                                   "tilt_deg": sim["tilt_deg"], "quality": getattr(res, "quality", float("nan")),
                                   "imt_max_mm": res.imt_max_mm, "detected": res.detected, "reason": res.reason,
                                   "truth_centroid_mm": sim["imt_mm"], "columns": len(res.columns)}
            if res.detected:
                cols_mask = sim["im_mask"][:, res.columns]
                per_col = cols_mask.sum(axis=0) * sim["mm_per_row"]
                on_wall = per_col > 0
                truth = float(np.mean(per_col[on_wall])) if on_wall.any() else float("nan")
                row["truth_mm"] = truth
                # where the true band starts, against the measured LI: a wrong wall shows here
                top = np.argmax(cols_mask, axis=0).astype(np.float64)
                gap = np.abs(res.li_rows - top)[on_wall] * sim["mm_per_row"]
                row["li_offset_mm"] = float(np.median(gap)) if gap.size else float("nan")
                row["error_mm"] = res.imt_mean_mm - truth
                row["error_centroid_mm"] = res.imt_mean_mm - sim["imt_mm"]
            else:
                row["truth_mm"] = float("nan")
                row["error_mm"] = float("nan")
                row["error_centroid_mm"] = float("nan")
            rows_out.append(row)
            if args.out:
                stem = f"subject{seed}"
                cv2.imwrite(str(args.out / f"{stem}.png"), img)
                if res.detected:
                    write_points(args.out / f"{stem}-LI.txt", res.li_points)
                    write_points(args.out / f"{stem}-MA.txt", res.ma_points)
                    cv2.imwrite(str(args.out / f"{stem}_imt.png"), overlay(img, res))
            prog.update(i + 1)
        kind = f"simulated subjects {first}-{stop - 1} ({args.annotate:.0%} with burned-in annotations)"
    seconds = time.perf_counter() - t0
    err = np.array([r["error_mm"] for r in rows_out], dtype=np.float64)
    detected = sum(bool(r["detected"]) for r in rows_out)
    summary = _summary(err, detected, len(rows_out), seconds)
    if not args.images and not args.reslice:
        offsets = np.array([r.get("li_offset_mm", np.nan) for r in rows_out], dtype=np.float64)
        summary["wrong_wall"] = int(np.sum(offsets > 0.5))
        summary["vs_centroid_column"] = _summary(np.array([r["error_centroid_mm"] for r in rows_out]), detected,
                                                 len(rows_out), seconds)
        ann = np.array([r["annotated"] for r in rows_out])
        summary["annotated_mae_mm"] = _summary(err[ann], int(np.sum(ann)), int(np.sum(ann)), seconds)["mae_mm"]
        summary["clean_mae_mm"] = _summary(err[~ann], int(np.sum(~ann)), int(np.sum(~ann)), seconds)["mae_mm"]
    if args.out:
        import csv

        keys = sorted({k for r in rows_out for k in r})
        with open(args.out / "results.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows_out)
    if args.json:
        print(json.dumps({"data": kind, **summary}, indent=2))
        return 0
    print(f"longitudinal IMT on {kind}")
    print(f"  detected {summary['detected']} of {summary['images']}"
          + (f"; far wall misplaced (LI > 0.5 mm from the true band) in {summary['wrong_wall']}"
             if "wrong_wall" in summary else ""))
    if np.isfinite(summary.get("mae_mm", float("nan"))):
        what = ("the frames' mean truth" if args.reslice else
                "the contours" if args.images else "truth over the measured columns")
        print(f"  error vs {what}: MAE {summary['mae_mm']:.3f} mm, bias "
              f"{summary['bias_mm']:+.3f} mm, SD {summary['sd_mm']:.3f} mm, 90th percentile |error| "
              f"{summary['p90_abs_mm']:.3f} mm, max {summary['max_abs_mm']:.3f} mm")
        if "vs_centroid_column" in summary:
            c = summary["vs_centroid_column"]
            print(f"  error vs the truth along the lumen centroid column: MAE {c['mae_mm']:.3f} mm, bias "
                  f"{c['bias_mm']:+.3f} mm")
            print(f"  MAE with annotations {summary['annotated_mae_mm']:.3f} mm, without "
                  f"{summary['clean_mae_mm']:.3f} mm")
    if not args.images and not args.reslice:
        _print_bins(rows_out)
    print(f"  {summary.get('seconds_per_image', 0.0) * 1e3:.0f} ms per image (simulation included)")
    return 0
