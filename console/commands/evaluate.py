"""``carotid evaluate analysis``: the analysis pipeline's accuracy on simulated subjects with known truth.

Each subject is a seeded simulated neck (seeds >= 1000 by default: the pipeline's parameters were chosen
on seeds 0-99, the segmenter trained on 0-199) scanned over ``--length-mm`` in ``--frames`` frames with
heartbeat, breathing, drift and one swallow. The sweep is analysed in memory exactly as ``carotid analyze``
does, and compared with the simulator's truth:

* IMT: a frame is truly positive when the CCA is visible and the truth intima-media mask is non-empty on the
  lumen centroid's column; the IMT error (predicted - true ``imt_mm``) is taken over frames positive for
  both; recall = frames positive for both / truly positive frames. Table columns follow the paper's Table I.
* Cardiac band: power of the CCA area sequence in 0.7-2.5 times the true heart rate (from the truth's cardiac
  phase), compensated against the original masks' areas; the share removed.
* Volume: the compensated lumen in the stacked label volume against the truth lumen masks stacked on the
  same grid (the cycle-averaged truth volume); the diastolic truth volume is shown for reference.
* Longitudinal band: the longitudinal view's ``imt_longitudinal_mm`` against the mean IMT of the frames
  measured (what a physician reads twice should agree), per subject.

Prints the table and writes ``bland_altman.png``, ``evaluation.json`` and ``table.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from console.progress import Progress

HELP = "accuracy of the analysis (IMT, recall, compensation, volume) on simulated subjects"

log = logging.getLogger(__name__)

TARGETS = ("analysis",)


def _subjects(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part[1:]:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    if not out:
        raise argparse.ArgumentTypeError("no subjects given")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", choices=TARGETS, help="what to evaluate: analysis")
    parser.add_argument("--subjects", type=_subjects, default=_subjects("1000-1004"),
                        help="subject seeds, e.g. 1000-1004 or 1000,1003 (default 1000-1004; the parameters were "
                             "chosen on 0-99)")
    parser.add_argument("--frames", type=int, default=300, help="frames per sweep (default 300)")
    parser.add_argument("--length-mm", type=float, default=40.0, help="scan length (default 40 mm)")
    parser.add_argument("--swallow-at", type=float, default=None,
                        help="swallow start, s (default: a third into the sweep)")
    parser.add_argument("--masks", choices=("truth", "model"), default="truth",
                        help="CCA masks: truth (default) or model (the segmenter)")
    parser.add_argument("--flow", choices=("dis", "deepflow"), default="dis", help="optical flow (default dis)")
    parser.add_argument("--out", type=Path, default=Path("recordings/evaluation-analysis"),
                        help="folder for bland_altman.png, evaluation.json, table.md")
    parser.add_argument("--keep-sweeps", action="store_true", help="also write each simulated sweep to --out")
    parser.add_argument("--no-real", action="store_true",
                        help="skip the real frames (the held-out momot recordings in shared/data)")
    parser.add_argument("--real-mm-per-px", type=float, default=0.055,
                        help="pixel spacing assumed for the real frames (momot gives none; default 0.055 mm)")
    parser.add_argument("--imt-mm", type=float, nargs=2, metavar=("LO", "HI"),
                        help="draw each subject's wall thickness uniformly in LO..HI mm (0.25..1.5) instead of the "
                             "subject's own (0.4..1.3): thin walls, e.g. --imt-mm 0.25 0.6")
    parser.add_argument("--presets", action="store_true",
                        help="scan each subject with a scanner preset of its own (gain, dynamic range, TGC, "
                             "frequency, axial 0.25-0.5 mm and lateral 0.5-1.1 mm resolution, speckle reduction, "
                             "noise, 0.055-0.09 mm pixels: device.sim.views.random_scanner) instead of the default")


def subject_scanner(seed: int, presets: bool) -> dict[str, Any] | None:
    """``--presets``: subject ``seed``'s scanner preset (``device.sim.views.random_scanner``, its own stream);
    None: the default scanner."""
    if not presets:
        return None
    from device.sim.views import random_scanner

    return random_scanner(np.random.default_rng([seed, 0x5CA7]))


def check_imt_range(imt_range: tuple[float, float] | None) -> None:
    """``--imt-mm LO HI`` as the benches accept it (the simulator's walls: 0.25..1.5 mm), else a ValueError that
    says so."""
    if imt_range is not None and not 0.25 <= imt_range[0] <= imt_range[1] <= 1.5:
        raise ValueError(f"--imt-mm needs 0.25 <= LO <= HI <= 1.5, got {imt_range[0]} {imt_range[1]}")


def subject_imt_mm(seed: int, imt_range: tuple[float, float] | None) -> float | None:
    """The wall thickness drawn for ``seed`` within ``imt_range`` (None: the subject's own)."""
    if imt_range is None:
        return None
    return float(np.random.default_rng([seed, 0x1417]).uniform(*imt_range))


def _simulate(seed: int, frames: int, length_mm: float, swallow_s: float, progress: Progress,
              imt_mm: float | None = None, scanner: dict[str, Any] | None = None) -> Any:
    import dataclasses

    from device.sim.bmode import ImageConfig
    from device.sim.neck import NeckConfig, SimNeck
    from device.sim.physiology import PhysiologyConfig
    from device.sim.scan import SweepPlan, simulate_sweep, truth_row
    from pipeline.sweep import TRUTH_COLUMNS, Sweep

    image = ImageConfig(**scanner) if scanner else ImageConfig()
    neck = SimNeck(seed, NeckConfig(image=image, physiology=PhysiologyConfig(swallow_times_s=(swallow_s,)),
                                    noise_seed=seed))
    if imt_mm is not None:
        neck.subject = dataclasses.replace(neck.subject, imt_mm=imt_mm)
    plan = SweepPlan(frames=frames, length_mm=length_mm)
    imgs, poses, times, lumen, im, rows = [], [], [], [], [], []
    for i, (pose, fr) in enumerate(simulate_sweep(neck, plan)):
        imgs.append(fr.image)
        poses.append(pose)
        times.append(fr.t_s)
        lumen.append(fr.truth.lumen_mask)
        im.append(fr.truth.im_mask)
        rows.append(truth_row(fr))
        progress.update(i + 1)
    truth = {c: np.array([r.get(c, np.nan) for r in rows], dtype=float) for c in TRUTH_COLUMNS if c in rows[0]}
    truth["frame"] = np.arange(frames, dtype=float)
    truth["time_s"] = np.asarray(times)
    source = {"kind": "simulated", "subject": seed, "swallow_times_s": [swallow_s], "length_mm": length_mm,
              "imt_mm": neck.subject.imt_mm, "heart_rate_bpm": neck.physiology.params.heart_rate_bpm,
              "scanner": scanner or "default"}
    return Sweep(frames=np.stack(imgs), times_s=np.asarray(times), base_from_probe=np.stack(poses),
                 mm_per_row=neck.mm_per_row, mm_per_col=neck.mm_per_col, force_n=truth["force_n"],
                 lumen_masks=np.stack(lumen), im_masks=np.stack(im), truth=truth,
                 meta={"frame_rate_hz": neck.config.image.frame_rate_hz, "source": source})


def _truth_volume(sweep: Any, result: Any) -> tuple[float, float]:
    """(cycle-averaged, diastolic) truth lumen volume on the analysis' own grid, mm^3."""
    from pipeline.reconstruct import StackReconstructor

    cfg = result.config
    rec = StackReconstructor.for_poses(sweep.base_from_probe, image_shape=sweep.shape, mm_per_row=sweep.mm_per_row,
                                       mm_per_col=sweep.mm_per_col, slice_mm=cfg.slice_mm, max_gap_mm=cfg.max_gap_mm)
    for i in range(len(sweep)):
        rec.add(sweep.frames[i], sweep.base_from_probe[i], labels=sweep.lumen_masks[i].astype(np.uint8))
    lab = rec.label_volume()
    mean = float((lab.data == 1).sum()) * lab.voxel_volume_mm3
    dist = sweep.truth["distension"]
    diastolic = mean * float(np.nanmean(1.0 / (1.0 + dist) ** 2))
    return mean, diastolic


def _evaluate_subject(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    from pipeline.analyze import AnalysisConfig, analyze_sweep
    from pipeline.compensate import CompensationConfig
    from pipeline.intima import truly_positive
    from pipeline.masks import mask_areas
    from pipeline.metrics import cardiac_band, heart_rate_hz, imt_stats, power_removed, relative_error

    duration = args.frames / 30.0
    swallow = args.swallow_at if args.swallow_at is not None else duration / 3.0
    t0 = time.perf_counter()
    sweep = _simulate(seed, args.frames, args.length_mm, swallow, Progress(args.frames, f"simulating subject {seed}"),
                      imt_mm=subject_imt_mm(seed, args.imt_mm), scanner=subject_scanner(seed, args.presets))
    t_sim = time.perf_counter() - t0
    if args.keep_sweeps:
        from pipeline.sweep import write_sweep

        write_sweep(sweep, args.out / f"sweep_{seed}", overwrite=True)
    bars: dict[str, Progress] = {}

    def progress(stage: str, done: int, total: int) -> None:
        bars.setdefault(stage, Progress(total, f"subject {seed}: {stage}")).update(done)

    t0 = time.perf_counter()
    config = AnalysisConfig(compensation=CompensationConfig(flow=args.flow))
    result = analyze_sweep(sweep, masks=args.masks, config=config, progress=progress)
    t_an = time.perf_counter() - t0
    tr = sweep.truth
    truth_pos = truly_positive(tr["visible"], sweep.im_masks, tr["centroid_col"])
    stats = imt_stats(result.imt_mm, tr["imt_mm"], result.im_identified, truth_pos)
    raw = imt_stats(result.imt_mm, tr["imt_mm"], result.im_identified_per_frame, truth_pos)
    both = result.im_identified & truth_pos & np.isfinite(result.imt_mm)
    rate = 1.0 / float(np.median(np.diff(sweep.times_s)))
    hr = heart_rate_hz(tr["cardiac_phase"], sweep.times_s)
    band = cardiac_band(hr)
    comp = result.compensation
    areas0 = mask_areas(result.cca_masks).astype(float)
    removed = power_removed(areas0, comp.areas_compensated_px, rate, band)
    v_mean, v_dia = _truth_volume(sweep, result)
    v_comp = result.lumen_volume_mm3
    seg = {}
    if args.masks == "model":
        from pipeline.metrics_detect import dice

        d = [dice(a, b) for a, b, v in zip(result.cca_masks, sweep.lumen_masks, tr["visible"], strict=True) if v]
        seg = {"cca_dice_mean": float(np.nanmean(d))}
    return {
        "subject": seed, "imt_truth_anatomical_mm": float(sweep.meta["source"]["imt_mm"]),
        "heart_rate_hz": hr, "cardiac_band_hz": list(band), "stats": stats.as_dict(),
        "stats_without_consistency_check": raw.as_dict(),
        "pairs": {"pred": result.imt_mm[both].tolist(), "truth": tr["imt_mm"][both].tolist()},
        "positive": {"truth": tr["imt_mm"][truth_pos].tolist(), "found": both[truth_pos].tolist(),
                     "pred": result.imt_mm[truth_pos].tolist()},
        "cardiac_power_removed": removed, "volume_mm3": v_comp, "truth_volume_mean_mm3": v_mean,
        "truth_volume_diastolic_mm3": v_dia, "volume_error": relative_error(v_comp, v_mean),
        "volume_error_vs_diastolic": relative_error(v_comp, v_dia),
        "flow_dice_median": float(np.nanmedian(comp.flow_dice)), "timings_s": dict(result.timings_s),
        "simulate_s": t_sim, "analyze_s": t_an, "im_negative_reasons": _reasons(result.im_reasons, truth_pos),
        # What a physician reads twice: the longitudinal view's band and the frames' mean IMT.
        "imt_longitudinal_mm": float(result.longitudinal.imt_mm),
        "imt_frames_mean_mm": float(np.nanmean(np.where(result.im_identified, result.imt_mm, np.nan)))
        if result.im_identified.any() else float("nan"),
        **seg,
    }


def real_frames(momot: Path, mm_per_px: float) -> dict[str, Any]:
    """The analysis' steps on the real frames of the held-out momot recordings (no IMT truth there).

    The segmenter's CCA masks against the experts' (Dice, IoU), and the far-wall IMT measured on each frame
    twice, inside the segmenter's mask and inside the expert's (both with the interface placed on the image,
    as for any mask that is not exact): the share of frames with an IMT, its median and range, and how far the
    two masks' IMTs differ on the frames both measure.
    """
    from pipeline.analyze import AnalysisConfig
    from pipeline.intima import IntimaConfig, segment_intima_media, segment_sweep
    from pipeline.metrics_detect import dice, iou
    from pipeline.segment import Segmenter
    from pipeline.train.realdata import load_momot

    data = load_momot(Path(momot), split="val")
    seg = Segmenter.load()
    preds = seg.predict_batch(list(data.images))
    cfg = IntimaConfig(li_from_image=True)
    d: list[float] = []
    j: list[float] = []
    imt_model: list[float] = []
    imt_expert: list[float] = []
    band_gap: list[float] = []  # the intima-media band's thickness at the mask's centroid column minus the IMT
    for img, truth, pred in zip(data.images, data.masks, preds, strict=True):
        truth = np.asarray(truth, dtype=bool)
        d.append(dice(pred, truth))
        j.append(iou(pred, truth))
        for mask, out in ((pred, imt_model), (truth, imt_expert)):
            r = segment_intima_media(img, mask, mm_per_row=mm_per_px, mm_per_col=mm_per_px, config=cfg)
            out.append(float(r.imt_mm) if r.detected else float("nan"))
            if r.detected and mask is pred:
                col = round(float(np.nonzero(mask)[1].mean()))
                band_gap.append(float(r.im_mask[:, col].sum()) * mm_per_px - float(r.imt_mm))
    a, b = np.asarray(imt_model), np.asarray(imt_expert)
    both = np.isfinite(a) & np.isfinite(b)
    # As the analysis measures a sweep: each recording's frames in scan order, each measured on the mean
    # profile of it and its neighbours (AnalysisConfig.profile_frames; no probe poses here: frames only).
    sa, sb = np.full(len(a), np.nan), np.full(len(a), np.nan)
    frames_cfg = AnalysisConfig().profile_frames
    steps: list[np.ndarray] = []  # the segmenter's masks' IMT change between neighbouring frames of a recording
    for order in _recording_order(data.names, data.recordings):
        for masks_, out in (([preds[i] for i in order], sa), ([data.masks[i] for i in order], sb)):
            res = segment_sweep([data.images[i] for i in order], [np.asarray(m, dtype=bool) for m in masks_],
                                mm_per_row=mm_per_px, mm_per_col=mm_per_px, config=cfg, profile_frames=frames_cfg)
            out[order] = [r.imt_mm if r.detected else np.nan for r in res]
        steps.append(np.abs(np.diff(sa[order])))
    step = np.concatenate(steps) if steps else np.zeros(0)
    step = step[np.isfinite(step)]
    sboth = np.isfinite(sa) & np.isfinite(sb)
    # How far those two figures could move on another draw of sweeps like these (neighbouring slices are nearly
    # the same frame, so runs of 5 are resampled together): 95 % block-bootstrap intervals.
    from pipeline.train.evaluate import block_bootstrap, frame_blocks

    blocks = frame_blocks(_recording_order(data.names, data.recordings), 5)

    def gap_interval(x: np.ndarray, y: np.ndarray) -> list[float]:
        g = np.abs(x - y)
        if not np.isfinite(g).any():
            return []
        return list(block_bootstrap(lambda i: float(np.nanmean(g[i])) if np.isfinite(g[i]).any() else float("nan"),
                                    blocks, reps=2000))
    return {"set": f"real val ({len(set(data.recordings))} recordings)", "frames": len(data.images),
            "mm_per_px_assumed": mm_per_px,
            "dice_mean": float(np.nanmean(d)), "iou_mean": float(np.nanmean(j)),
            "imt_found_model_masks": float(np.mean(np.isfinite(a))),
            "imt_found_expert_masks": float(np.mean(np.isfinite(b))),
            "imt_median_mm": float(np.nanmedian(a)) if np.isfinite(a).any() else float("nan"),
            "imt_p10_p90_mm": [float(v) for v in np.nanpercentile(a, [10, 90])] if np.isfinite(a).any() else [],
            "imt_model_vs_expert_mask_mad_mm": float(np.mean(np.abs(a - b)[both])) if both.any() else float("nan"),
            "imt_model_vs_expert_mask_mad_95_mm": gap_interval(a, b),
            "frames_both": int(both.sum()),
            "band_vs_imt_mae_mm": float(np.mean(np.abs(band_gap))) if band_gap else float("nan"),
            "sweep": {"imt_found_model_masks": float(np.mean(np.isfinite(sa))),
                      "imt_found_expert_masks": float(np.mean(np.isfinite(sb))),
                      "imt_median_mm": float(np.nanmedian(sa)) if np.isfinite(sa).any() else float("nan"),
                      "imt_model_vs_expert_mask_mad_mm": float(np.mean(np.abs(sa - sb)[sboth])) if sboth.any()
                      else float("nan"), "imt_model_vs_expert_mask_mad_95_mm": gap_interval(sa, sb),
                      "frames_both": int(sboth.sum()), "profile_frames": frames_cfg,
                      # Neighbouring frames share profiles here, so part of this steadiness is by construction.
                      "imt_change_median_mm": float(np.median(step)) if step.size else float("nan"),
                      "imt_change_p90_mm": float(np.percentile(step, 90)) if step.size else float("nan")}}


def _interval(iv: list[float]) -> str:
    """``"95 % a-b, "`` for a printed figure's block-bootstrap interval, or nothing where there is none."""
    return f"95 % {iv[0]:.3f}-{iv[1]:.3f}, " if len(iv) == 2 and all(np.isfinite(iv)) else ""


def _recording_order(names: list[str], recordings: list[str]) -> list[list[int]]:
    """Indices of momot frames (file ``names``, their ``recordings``), per recording, in scan (slice) order."""
    key = [int(m.group(1)) if (m := re.search(r"slice_(\d+)", name)) else k for k, name in enumerate(names)]
    return [sorted((i for i, r in enumerate(recordings) if r == rec), key=lambda i: key[i])
            for rec in sorted(set(recordings))]


def thickness_bins(results: list[dict[str, Any]], width_mm: float = 0.1) -> list[dict[str, Any]]:
    """Recall and error of the truly positive frames by bins of their true IMT (``width_mm`` wide)."""
    truth = np.concatenate([np.asarray(r["positive"]["truth"], dtype=float) for r in results])
    found = np.concatenate([np.asarray(r["positive"]["found"], dtype=bool) for r in results])
    pred = np.concatenate([np.asarray(r["positive"]["pred"], dtype=float) for r in results])
    out: list[dict[str, Any]] = []
    if not np.isfinite(truth).any():
        return out
    k = np.floor(truth / width_mm + 1e-9)
    for b in np.unique(k[np.isfinite(k)]):
        sel = k == b
        err = (pred - truth)[sel & found]
        out.append({"from_mm": float(b * width_mm), "to_mm": float((b + 1) * width_mm), "frames": int(sel.sum()),
                    "recall": float(found[sel].mean()),
                    "mae_mm": float(np.mean(np.abs(err))) if err.size else float("nan"),
                    "max_abs_error_mm": float(np.max(np.abs(err))) if err.size else float("nan"),
                    "bias_mm": float(np.mean(err)) if err.size else float("nan")})
    return out


def _reasons(reasons: list[str], truth_pos: np.ndarray) -> dict[str, int]:
    out: dict[str, int] = {}
    for r, p in zip(reasons, truth_pos, strict=True):
        if r and p:
            name = re.sub(r"[-+]?\d+(\.\d+)?", "#", r)
            out[name] = out.get(name, 0) + 1
    return out


def _fmt(v: float, spec: str) -> str:
    return format(v, spec) if v is not None and np.isfinite(v) else "-"


def run(args: argparse.Namespace) -> int:
    from pipeline.metrics import bland_altman, bland_altman_plot, imt_stats, table

    check_imt_range(args.imt_mm)
    if args.frames < 32:
        raise ValueError(f"--frames must be >= 32 for the spectral measures, got {args.frames}")
    args.out.mkdir(parents=True, exist_ok=True)
    real: dict[str, Any] | None = None
    if not args.no_real:
        from console.paths import momot_dir

        momot = momot_dir()
        if momot is None:
            print("real frames: shared/data/momot not found; simulated subjects only")
        else:
            real = real_frames(momot, args.real_mm_per_px)
            print(f"real frames, {real['set']}: {real['frames']} frames (no IMT truth; pixel spacing assumed "
                  f"{args.real_mm_per_px} mm)")
            p10, p90 = real["imt_p10_p90_mm"] or [float("nan")] * 2
            print(f"  segmenter vs experts' CCA masks: Dice {real['dice_mean']:.3f}, IoU {real['iou_mean']:.3f}")
            print(f"  far-wall IMT found on {100 * real['imt_found_model_masks']:.0f} % of frames with the "
                  f"segmenter's masks ({100 * real['imt_found_expert_masks']:.0f} % with the experts'); median "
                  f"{_fmt(real['imt_median_mm'], '.2f')} mm (10-90 %: {_fmt(p10, '.2f')}-{_fmt(p90, '.2f')}); the "
                  f"two masks' IMTs differ by {_fmt(real['imt_model_vs_expert_mask_mad_mm'], '.3f')} mm on average "
                  f"({_interval(real['imt_model_vs_expert_mask_mad_95_mm'])}{real['frames_both']} frames); "
                  f"the intima-media band at the mask's centroid column against "
                  f"the IMT: {_fmt(real['band_vs_imt_mae_mm'], '.3f')} mm apart on average")
            sw = real["sweep"]
            print(f"  measured as the analysis measures a sweep (each frame on the mean profile of it and "
                  f"{sw['profile_frames']} frames either side): found on {100 * sw['imt_found_model_masks']:.0f} % / "
                  f"{100 * sw['imt_found_expert_masks']:.0f} %, median {_fmt(sw['imt_median_mm'], '.2f')} mm, the two "
                  f"masks' IMTs {_fmt(sw['imt_model_vs_expert_mask_mad_mm'], '.3f')} mm apart "
                  f"({_interval(sw['imt_model_vs_expert_mask_mad_95_mm'])}{sw['frames_both']} frames); "
                  f"IMT change between neighbouring frames median {_fmt(sw['imt_change_median_mm'], '.3f')} "
                  f"mm, 90th percentile {_fmt(sw['imt_change_p90_mm'], '.3f')} mm")
            print()
    results = []
    t0 = time.perf_counter()
    for seed in args.subjects:
        r = _evaluate_subject(seed, args)
        s = r["stats"]
        print(f"subject {seed}: {s['both_positive']}/{s['truth_positive']} positive frames found, IMT MAE "
              f"{_fmt(s['mae_mm'], '.3f')} mm (max {_fmt(s['max_abs_error_mm'], '.3f')}), cardiac power removed "
              f"{_fmt(r['cardiac_power_removed'] * 100, '.1f')} %, volume error {r['volume_error'] * 100:+.1f} % "
              f"({r['analyze_s']:.0f} s)", flush=True)
        results.append(r)
    pred = np.concatenate([np.asarray(r["pairs"]["pred"]) for r in results])
    truth = np.concatenate([np.asarray(r["pairs"]["truth"]) for r in results])
    n_frames = sum(r["stats"]["frames"] for r in results)
    n_tp = sum(r["stats"]["truth_positive"] for r in results)
    n_both = sum(r["stats"]["both_positive"] for r in results)
    total = imt_stats(pred, truth, np.ones(pred.size, bool), np.ones(truth.size, bool))
    rows = []
    for r in results:
        s = r["stats"]
        rows.append([str(r["subject"]), str(s["frames"]), str(s["truth_positive"]),
                     f"{_fmt(s['truth_mean_mm'], '.2f')}±{_fmt(s['truth_sd_mm'], '.2f')}",
                     f"{_fmt(s['pred_mean_mm'], '.2f')}±{_fmt(s['pred_sd_mm'], '.2f')}", _fmt(s["recall"], ".3f"),
                     _fmt(s["mse_mm2"], ".4f"), _fmt(s["mae_mm"], ".3f"), _fmt(s["max_abs_error_mm"], ".3f"),
                     _fmt(100 * s["share_below_0_1_mm"], ".0f") + " %",
                     _fmt(100 * r["cardiac_power_removed"], ".1f") + " %", f"{100 * r['volume_error']:+.1f} %"])
    removed_min = min(r["cardiac_power_removed"] for r in results)
    vol_max = max(abs(r["volume_error"]) for r in results)
    rows.append(["total", str(n_frames), str(n_tp), "/", "/", _fmt(n_both / n_tp if n_tp else float("nan"), ".3f"),
                 _fmt(total.mse_mm2, ".4f"), _fmt(total.mae_mm, ".3f"), _fmt(total.max_abs_error_mm, ".3f"),
                 _fmt(100 * total.share_below_0_1_mm, ".0f") + " %", f">= {100 * removed_min:.1f} %",
                 f"<= {100 * vol_max:.1f} %"])
    header = ["Subject", "Num. images", "Num. positive", "true IMT (mm)", "predicted IMT (mm)", "Recall",
              "MSE (mm^2)", "MAE (mm)", "max |err| (mm)", "err < 0.1 mm", "cardiac power removed",
              "volume error"]
    text = table(rows, header)
    ba = bland_altman(pred, truth)
    title = (f"IMT Bland-Altman, {len(results)} simulated subjects, masks: {args.masks}, flow: {args.flow} "
             f"(bias {ba.bias:+.3f} mm, LoA {ba.lower:+.3f}..{ba.upper:+.3f})")
    groups = {f"subject {r['subject']}": (np.asarray(r["pairs"]["pred"]), np.asarray(r["pairs"]["truth"]))
              for r in results}
    bland_altman_plot(groups, title=title, path=args.out / "bland_altman.png")
    criteria = {
        "imt_mae_le_0.05_mm": bool(total.mae_mm <= 0.05),
        "imt_every_error_le_0.2_mm": bool(total.max_abs_error_mm <= 0.2),
        "recall_ge_0.9": bool(n_tp and n_both / n_tp >= 0.9),
        "cardiac_power_removed_ge_90pct": bool(removed_min >= 0.9),
        "volume_within_5pct": bool(vol_max <= 0.05),
    }
    print()
    print(f"IMT measurement, simulated subjects {', '.join(str(s) for s in args.subjects)} (masks: {args.masks}, "
          f"flow: {args.flow}, {args.frames} frames over {args.length_mm:.0f} mm, heartbeat, breathing, a swallow)")
    print(text)
    print(f"Bland-Altman: bias {ba.bias:+.4f} mm, 95 % limits {ba.lower:+.4f} .. {ba.upper:+.4f} mm "
          f"({pred.size} pairs); MSE {total.mse_mm2:.4f} mm^2")
    raw = [r["stats_without_consistency_check"] for r in results]
    raw_both = sum(s["both_positive"] for s in raw)
    raw_mae = sum(s["mae_mm"] * s["both_positive"] for s in raw) / max(raw_both, 1)
    print(f"without the sweep consistency check (per-frame rule only): recall {raw_both / max(n_tp, 1):.3f}, "
          f"MAE {raw_mae:.3f} mm, max |err| {max(s['max_abs_error_mm'] for s in raw):.3f} mm")
    gap = np.array([r["imt_longitudinal_mm"] - r["imt_frames_mean_mm"] for r in results], dtype=float)
    if np.isfinite(gap).any():
        print(f"longitudinal view's band against the frames' mean IMT: mean {np.nanmean(gap):+.3f} mm, largest "
              f"{gap[np.nanargmax(np.abs(gap))]:+.3f} mm ({int(np.isfinite(gap).sum())} subjects)")
    bins = thickness_bins(results)
    print("by true IMT (frames truly positive):")
    print(table([[f"{b['from_mm']:.1f}-{b['to_mm']:.1f}", str(b["frames"]), _fmt(b["recall"], ".3f"),
                  _fmt(b["mae_mm"], ".3f"), _fmt(b["max_abs_error_mm"], ".3f"), _fmt(b["bias_mm"], "+.3f")]
                 for b in bins], ["true IMT (mm)", "frames", "recall", "MAE (mm)", "max |err| (mm)", "bias (mm)"]))
    print("criteria: " + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in criteria.items()))
    print(f"wrote {args.out / 'bland_altman.png'}, {args.out / 'evaluation.json'}, {args.out / 'table.md'} "
          f"({time.perf_counter() - t0:.0f} s)")
    (args.out / "table.md").write_text(text + "\n")
    doc = {"subjects": args.subjects, "masks": args.masks, "flow": args.flow, "frames": args.frames,
           "length_mm": args.length_mm, "criteria": criteria, "total": total.as_dict() | {"recall": n_both / n_tp},
           "bland_altman": {"bias": ba.bias, "lower": ba.lower, "upper": ba.upper}, "by_true_imt": bins,
           "imt_mm_range": args.imt_mm, "real_frames": real,
           "per_subject": [{k: v for k, v in r.items() if k not in ("pairs", "positive")} for r in results]}
    (args.out / "evaluation.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    return 0
