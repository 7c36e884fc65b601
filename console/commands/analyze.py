"""``carotid analyze INPUT --out DIR``: IMT, motion-compensated volume and longitudinal view of a sweep.

INPUT is a sweep folder (``docs/sweep-format.md``) or an ``.rrd`` recording (``docs/recording.md``). DIR
receives summary.json, frames.csv, volume.mha, volume_mask.mha, longitudinal.png, longitudinal_overlay.png,
longitudinal_uncompensated.png and analysis.rrd (the sweep with the results, for the Rerun viewer).
The method and every output are described in ``docs/analysis.md``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from console.progress import Progress

HELP = "analyse a sweep or recording: IMT, compensated volume, longitudinal view"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="sweep folder, .rrd recording, PLUS .mha sequence or DICOM cine "
                                                 "loop")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--masks", default="model",
                        help="CCA masks: model (the segmenter, default), truth (a simulated sweep's truth), "
                             "recorded (us/bmode/lumen of an .rrd), or a folder of PNG masks named like the frames")
    parser.add_argument("--flow", choices=("dis", "deepflow"), default="dis",
                        help="optical flow for the compensation: dis (fast, default) or deepflow (the paper's, "
                             "about 10x slower)")
    parser.add_argument("--cutoff-hz", type=float, default=None, help="low-pass cut-off of centroid and area")
    parser.add_argument("--slice-mm", type=float, default=None, help="voxel spacing along the scan (default: "
                                                                     "the median frame step)")
    parser.add_argument("--paper-roi", action="store_true",
                        help="the paper's intima-media ROI (0.5 mm below the lumen; measures IMT <= 0.4 mm only)")
    parser.add_argument("--no-rrd", action="store_true", help="do not write analysis.rrd")
    parser.add_argument("--overwrite", action="store_true", help="replace results already in DIR")
    parser.add_argument("--teleop", action="store_true",
                        help="analyse a session recording that holds no automatic scan (its teleoperation frames); "
                             "refused without this flag")
    parser.add_argument("--plus-config", type=Path, default=None,
                        help="PLUS device-set XML for a PLUS .mha input (its ImageToProbe calibration)")
    parser.add_argument("--frame-spacing-mm", type=float, default=None,
                        help="DICOM cine loop (pose unknown): the distance between frames; they are stacked along "
                             "the frame index, image planes parallel")


def scan_status(scan: dict) -> str:
    """One line on what of a session's recording was analysed: a finished scan, an interrupted one, or
    teleoperation frames (``pipeline.recording.read_sweep_rrd``'s ``meta["scan"]``)."""
    n, length = scan.get("frames"), scan.get("length_mm")
    if scan.get("kind") == "teleoperation":
        return (f"NOT A SCAN: {n} teleoperation frames ({length} mm of probe travel) analysed because --teleop was "
                "given; no automatic scan was recorded")
    if scan.get("complete"):
        return f"scan: complete, frames {scan.get('start_frame')}..{scan.get('end_frame')} ({n} frames, {length} mm)"
    return (f"scan: INCOMPLETE (the session stopped during it; no end marker): {n} frames from frame "
            f"{scan.get('start_frame')}, {length} mm of probe travel; the results cover only that part")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from pipeline.analyze import AnalysisConfig, analyze_sweep
    from pipeline.compensate import CompensationConfig
    from pipeline.intima import IntimaConfig
    from pipeline.load import load_input
    from pipeline.outputs import check_out_dir, write_results

    comp = CompensationConfig(flow=args.flow)
    if args.cutoff_hz is not None:
        comp = replace(comp, cutoff_hz=args.cutoff_hz)
    config = AnalysisConfig(intima=IntimaConfig.paper() if args.paper_roi else IntimaConfig(), compensation=comp,
                            slice_mm=args.slice_mm)
    out = check_out_dir(args.out, overwrite=args.overwrite)  # before any work: refused in a second, not after it
    t0 = time.perf_counter()
    sweep = load_input(args.input, plus_config=args.plus_config, frame_spacing_mm=args.frame_spacing_mm,
                       teleop=args.teleop)
    source = sweep.meta.get("source")
    if isinstance(source, dict) and source.get("kind") == "dicom":
        print(f"{args.input}: DICOM cine loop, {len(sweep)} frames, pixel spacing {sweep.mm_per_row:.4f} x "
              f"{sweep.mm_per_col:.4f} mm (from {source['pixel_spacing_from']}); pose {source['pose']}")
    t_read = time.perf_counter() - t0
    bars: dict[str, Progress] = {}
    labels = {"segment": "segmenting the CCA", "intima": "intima-media", "flow": "compensating (optical flow)",
              "stack": "stacking the volume", "rrd": "writing analysis.rrd"}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = Progress(total, labels.get(stage, stage))
        bar.update(done)

    result = analyze_sweep(sweep, masks=args.masks, config=config, progress=progress, input_path=args.input)
    result.timings_s["read"] = t_read
    paths = write_results(result, sweep, out, overwrite=args.overwrite, rrd=not args.no_rrd,
                          input_name=str(args.input), progress=progress)
    total = time.perf_counter() - t0
    s = result.summary()
    imt = s["imt_mm"]
    imt_text = (f"IMT {imt['mean']:.3f} ± {imt['sd'] if imt['sd'] is not None else float('nan'):.3f} mm over "
                f"{imt['count']} of {s['frames']} frames" if imt["count"] else
                f"no frame with an identifiable intima-media among {s['frames']}")
    print(f"analysed {args.input} ({s['frames']} frames, masks: {result.mask_source}, flow: {args.flow}) in "
          f"{total:.1f} s: {imt_text}; CCA volume {s['volume']['lumen_volume_mm3']:.0f} mm^3")
    scan = sweep.meta.get("scan")
    if isinstance(scan, dict) and scan.get("kind") != "sweep":
        print(scan_status(scan))
    print(f"wrote {out}: {', '.join(sorted(p.name for p in paths.values()))}")
    return 0
