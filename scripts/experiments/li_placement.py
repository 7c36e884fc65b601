"""Where the lumen-intima interface is placed with the segmenter's masks, against the simulator's truth.

    .venv/bin/python scripts/experiments/li_placement.py --subjects 0-11 --frames 40 --out /tmp/li.npz
    .venv/bin/python scripts/experiments/li_placement.py --load /tmp/li.npz          # the tables again
    .venv/bin/python scripts/experiments/li_placement.py --real [--grid ...]         # the held-out real frames
    .venv/bin/python scripts/experiments/li_placement.py --subjects 0-19 --presets  # each on a scanner preset

For each frame of tuning subjects (seeds < 1000; their wall thickness drawn uniformly in ``--imt-mm``), the
far-wall normals of ``pipeline.intima`` are followed from the segmenter's mask boundary and from the truth
lumen's boundary. Printed per 0.1 mm bin of true IMT: how far the truth interface lies from the model mask's
boundary (``li_true``), where ``li_from_image`` placed it (``li_pred``), by which rule, and the IMT error split
into its interface part and its media-adventitia part. ``--grid`` also prints the IMT error of each named set of
``IntimaConfig`` overrides. ``--real`` prints, for the held-out momot frames (0.055 mm/px assumed, no IMT truth),
three figures that need no truth: the share of frames measured (with the segmenter's and the experts' masks),
how far the IMTs inside the two masks differ, and the IMT change between neighbouring frames of each sweep.
Not part of the product (``docs/analysis.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def far_wall_exit_mm(mask: np.ndarray, centre: np.ndarray, dirs: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Per normal, the distance (mm) from ``centre`` at which ``mask`` (smoothed as pipeline.intima does) is left."""
    import cv2

    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0)
    pts = centre[None, None, :] + rho[None, :, None] * dirs[:, None, :]
    v = ndi.map_coordinates(soft, [pts[..., 0], pts[..., 1]], order=1, cval=0.0)
    out = np.full(len(dirs), np.nan)
    for k in range(len(dirs)):
        inside = v[k] >= 0.5
        run = np.flatnonzero(inside)
        if run.size == 0:
            continue
        after = np.flatnonzero(~inside[run[0]:])
        if after.size == 0:
            continue
        j = run[0] + int(after[0])
        v0, v1 = v[k, j - 1], v[k, j]
        frac = (v0 - 0.5) / (v0 - v1) if v0 != v1 else 0.5
        out[k] = rho[j - 1] + float(np.clip(frac, 0, 1)) * (rho[1] - rho[0])
    return out


def collect(args: argparse.Namespace, keep: list | None = None) -> dict[str, np.ndarray]:
    from console.commands.evaluate import _simulate, _subjects, subject_scanner
    from console.progress import Progress
    from pipeline.cca_masks import segment_cca
    from pipeline.intima import IntimaConfig, segment_intima_media

    rows: dict[str, list[float]] = {k: [] for k in ("subject", "imt_true", "imt_pred", "imt_exact", "li_true",
                                                     "li_pred", "rule", "detected", "profile")}
    rules = {"": 0, "intima peak": 1, "wall rise": 2, "sweep": 3}
    cfg = IntimaConfig(li_from_image=True)
    s_mm = np.arange(-cfg.lumen_profile_mm, cfg.max_imt_mm + 0.6 + 1e-9, 0.02)
    for seed in _subjects(args.subjects):
        imt = float(np.random.default_rng([seed, 0x1417]).uniform(*args.imt_mm))
        sweep = _simulate(seed, args.frames, 40.0, args.frames / 90.0, Progress(args.frames, f"subject {seed}"),
                          imt_mm=imt, scanner=subject_scanner(seed, args.presets))
        masks = segment_cca(sweep.frames)
        for i in range(len(sweep)):
            m = np.asarray(masks[i]).astype(bool)
            truth = sweep.lumen_masks[i].astype(bool)
            t_imt = float(sweep.truth["imt_mm"][i])
            if not (m.any() and truth.any() and np.isfinite(t_imt)):
                continue
            r = segment_intima_media(sweep.frames[i], m, mm_per_row=sweep.mm_per_row, mm_per_col=sweep.mm_per_col,
                                     config=cfg)
            ex = segment_intima_media(sweep.frames[i], truth, mm_per_row=sweep.mm_per_row,
                                      mm_per_col=sweep.mm_per_col)
            rr, cc = np.nonzero(m)
            centre = np.array([rr.mean(), cc.mean()])
            theta = np.radians(np.arange(-cfg.sector_deg, cfg.sector_deg + 1e-9, cfg.ray_step_deg))
            dirs = np.stack([np.cos(theta) / sweep.mm_per_row, np.sin(theta) / sweep.mm_per_col], -1)
            rho = np.arange(0.0, 2.0 * np.sqrt(m.sum() * sweep.mm_per_row * sweep.mm_per_col / np.pi) + 1.0, 0.02)
            d = far_wall_exit_mm(truth, centre, dirs, rho) - far_wall_exit_mm(m, centre, dirs, rho)
            if keep is not None:
                keep.append((sweep.frames[i], m, t_imt, sweep.mm_per_row, sweep.mm_per_col, truth))
            rows["subject"].append(seed)
            rows["imt_true"].append(t_imt)
            rows["imt_pred"].append(r.imt_mm)
            rows["imt_exact"].append(ex.imt_mm)
            rows["li_true"].append(float(np.nanmean(d)))
            rows["li_pred"].append(r.interface_mm)
            rows["rule"].append(rules.get(r.interface_rule, 0))
            rows["detected"].append(float(r.detected))
            rows["profile"].append(r.profile if r.profile is not None else np.full(len(s_mm), np.nan))
    return {k: np.asarray(v, dtype=float) for k, v in rows.items()}


def report(d: dict[str, np.ndarray]) -> None:
    names = {0: "mask", 1: "peak", 2: "rise"}
    print(f"{len(d['imt_true'])} frames")
    print("| true IMT | frames | found | IMT err | exact-mask err | li_true | li_pred | li err | MA part "
          "| peak/rise/mask |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for lo in np.arange(0.2, 1.1, 0.1):
        sel = (d["imt_true"] >= lo) & (d["imt_true"] < lo + 0.1)
        if not sel.any():
            continue
        det = sel & (d["detected"] > 0)
        err = d["imt_pred"][det] - d["imt_true"][det]
        li_err = d["li_pred"][det] - d["li_true"][det]
        ex = d["imt_exact"][sel] - d["imt_true"][sel]
        counts = "/".join(str(int(((d["rule"][det]) == k).sum())) for k in (1, 2, 0))
        print(f"| {lo:.1f}-{lo + 0.1:.1f} | {int(sel.sum())} | {det.sum() / sel.sum():.2f} | {np.nanmean(err):+.3f} "
              f"(MAE {np.nanmean(np.abs(err)):.3f}) | {np.nanmean(ex):+.3f} | {np.nanmean(d['li_true'][sel]):+.3f} "
              f"| {np.nanmean(d['li_pred'][det]):+.3f} | {np.nanmean(li_err):+.3f} | {np.nanmean(err + li_err):+.3f} "
              f"| {counts} |")
    for k in (1, 2):
        sel = (d["rule"] == k) & (d["detected"] > 0)
        if sel.any():
            e = d["li_pred"][sel] - d["li_true"][sel]
            print(f"rule {names[k]}: {int(sel.sum())} frames, li err {np.mean(e):+.3f} sd {np.std(e):.3f} mm")


def grid(keep: list, configs: dict[str, dict[str, float]]) -> None:
    """IMT error over the kept frames for each named set of ``IntimaConfig`` overrides: with the segmenter's
    masks and ``li_from_image``, or with ``"exact": True`` the truth masks and the interface on their edge."""
    from pipeline.intima import IntimaConfig, segment_intima_media

    print("| config | found | bias | MAE | p95 |err| | max |err| |")
    print("|---|---|---|---|---|---|")
    for name, over in configs.items():
        over = dict(over)
        exact = bool(over.pop("exact", False))
        cfg = IntimaConfig(li_from_image=not exact, **over)
        err = []
        for frame, m, t_imt, mr, mc, truth in keep:
            r = segment_intima_media(frame, truth if exact else m, mm_per_row=mr, mm_per_col=mc, config=cfg)
            err.append(r.imt_mm - t_imt if r.detected else np.nan)
        e = np.asarray(err)
        f = np.isfinite(e)
        print(f"| {name} | {f.mean():.3f} | {np.mean(e[f]):+.3f} | {np.mean(np.abs(e[f])):.3f} "
              f"| {np.percentile(np.abs(e[f]), 95):.3f} | {np.max(np.abs(e[f])):.3f} |", flush=True)


def real(configs: dict[str, dict[str, float]], mm: float = 0.055) -> None:
    """Truth-free figures on the held-out real frames for the defaults and each named set of overrides."""

    from console.commands.evaluate import _recording_order
    from console.paths import momot_dir
    from pipeline.intima import IntimaConfig, segment_intima_media
    from pipeline.segment import Segmenter
    from pipeline.train.realdata import load_momot

    momot = momot_dir()
    if momot is None:
        print("real frames not found: ../shared/data/momot is absent")
        return
    f = load_momot(Path(momot), split="val")
    images = list(f.images)
    preds = Segmenter.load().predict_batch(images)
    order = _recording_order(list(f.names), list(f.recordings))

    def imts(masks: list, cfg: IntimaConfig) -> np.ndarray:
        out = []
        for img, m in zip(images, masks, strict=True):
            r = segment_intima_media(img, np.asarray(m, dtype=bool), mm_per_row=mm, mm_per_col=mm, config=cfg)
            out.append(r.imt_mm if r.detected else np.nan)
        return np.asarray(out)

    from pipeline.train.evaluate import block_bootstrap, frame_blocks

    blocks = frame_blocks(order, 5)
    print(f"{len(images)} real frames, {mm} mm/px assumed; [..]: 95 % block-bootstrap interval of the masks' "
          "IMTs apart minus the defaults' (the same frames resampled, blocks of 5 slices)")
    base_gap = None
    for name, over in {"defaults": {}, **configs}.items():
        cfg = IntimaConfig(li_from_image=True, **over)
        a, b = imts(list(preds), cfg), imts(list(f.masks), cfg)
        both = np.isfinite(a) & np.isfinite(b)
        gap = np.where(both, np.abs(a - b), np.nan)
        paired = ""
        if base_gap is None:
            base_gap = gap
        else:
            g0 = base_gap

            def diff(i: np.ndarray, g: np.ndarray = gap, g0: np.ndarray = g0) -> float:
                ok = np.isfinite(g[i]) & np.isfinite(g0[i])
                return float(np.mean(g[i][ok]) - np.mean(g0[i][ok])) if ok.any() else float("nan")

            lo, hi = block_bootstrap(diff, blocks, reps=2000)
            paired = f" [{lo:+.3f}..{hi:+.3f}]"
        change = [abs(a[o[k + 1]] - a[o[k]]) for o in order for k in range(len(o) - 1)
                  if np.isfinite(a[o[k]]) and np.isfinite(a[o[k + 1]])]
        print(f"{name}: found {np.isfinite(a).mean():.2f} (experts' masks {np.isfinite(b).mean():.2f}), median "
              f"{np.nanmedian(a):.3f} mm, masks' IMTs {np.mean(np.abs(a - b)[both]):.3f} mm apart{paired} "
              f"({both.sum()} frames), neighbour change median {np.median(change):.3f} "
              f"p90 {np.percentile(change, 90):.3f} mm")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--subjects", default="0-11")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--imt-mm", type=float, nargs=2, default=(0.3, 1.0))
    p.add_argument("--presets", action="store_true", help="each subject on its own scanner preset "
                   "(carotid evaluate analysis --presets)")
    p.add_argument("--out", default="")
    p.add_argument("--load", default="")
    p.add_argument("--grid", default="", help="python dict literal: name -> IntimaConfig overrides")
    p.add_argument("--real", action="store_true", help="the held-out real frames (truth-free figures) instead")
    args = p.parse_args()
    if args.real:
        import ast

        real(ast.literal_eval(args.grid) if args.grid else {})
        return
    if args.load:
        d = dict(np.load(args.load))
    else:
        keep: list = []
        d = collect(args, keep if args.grid else None)
        if args.grid:
            import ast

            grid(keep, ast.literal_eval(args.grid))
        if args.out:
            np.savez(args.out, **d)
    report(d)


if __name__ == "__main__":
    _ = dataclasses
    main()
