"""``carotid realism``: simulated versus real transverse B-mode image statistics, side by side.

Real images: ``shared/data/momot`` (transverse CCA frames with expert lumen masks; their pixel spacing is not
given, ``--real-mm-per-px`` assumes one). Simulated: frames of several subjects at random scan positions,
lateral offsets and times, with their exact lumen masks. Both are resampled to 0.1 mm pixels before the
statistics of ``pipeline.image_stats`` are taken; the table shows the median and interquartile half-range.
``--presets`` draws each simulated subject with the scanner preset the benches give it
(``console.commands.evaluate.subject_scanner``). ``--profiles-png`` plots the far wall's mean profile
(``pipeline.image_stats.far_wall_step``) of every real and simulated frame, aligned where it rises out of the
lumen.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

HELP = "compare simulated and real B-mode image statistics"

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--real-dir", type=Path, default=None, help="folder with images/ and masks/ (default: "
                        "shared/data/momot)")
    parser.add_argument("--real-mm-per-px", type=float, default=0.055,
                        help="assumed pixel spacing of the real images (default 0.055: a 6.5 mm CCA is ~120 px)")
    parser.add_argument("--real-count", type=int, default=80, help="real images to use (spread over all)")
    parser.add_argument("--subjects", type=int, default=10, help="simulated subjects (default 10)")
    parser.add_argument("--per-subject", type=int, default=6, help="simulated frames per subject")
    parser.add_argument("--first-subject", type=int, default=1000, help="first subject seed (held-out range)")
    parser.add_argument("--png", type=Path, default=Path("docs/img/realism.png"),
                        help="side-by-side image of real and simulated frames")
    parser.add_argument("--json", type=Path, default=None, help="also write the table as JSON")
    parser.add_argument("--presets", action="store_true",
                        help="simulated subjects on the benches' scanner presets (default: the default scanner)")
    parser.add_argument("--imt-mm", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="draw each simulated subject's wall thickness within LO..HI mm, as the benches do "
                             "(default: the subjects' own)")
    parser.add_argument("--profiles-png", type=Path, default=None,
                        help="also plot the real and simulated frames' far-wall mean profiles, aligned at their "
                             "rise out of the lumen")


def _real(folder: Path, count: int, mm: float) -> tuple[list[Any], list[np.ndarray], list[np.ndarray]]:
    import cv2

    from pipeline.image_stats import image_stats

    files = sorted((folder / "images").glob("*.png"))
    if not files:
        raise FileNotFoundError(f"no PNG images in {folder / 'images'}")
    pick = [files[i] for i in np.linspace(0, len(files) - 1, min(count, len(files))).astype(int)]
    stats, images, masks = [], [], []
    for f in pick:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        mask = cv2.imread(str(folder / "masks" / f.name), cv2.IMREAD_GRAYSCALE)
        if img is None or mask is None:
            raise ValueError(f"cannot read {f} or its mask {folder / 'masks' / f.name}")
        stats.append(image_stats(img, mask > 127, mm_per_row=mm, mm_per_col=mm))
        images.append(img)
        masks.append(mask > 127)
    return stats, images, masks


def _simulated(first: int, subjects: int, per_subject: int, presets: bool = False,
               imt_mm: tuple[float, float] | None = None
               ) -> tuple[list[Any], list[np.ndarray], list[np.ndarray], list[tuple[float, float]]]:
    import dataclasses

    from console.commands.evaluate import subject_imt_mm, subject_scanner
    from device.sim.bmode import ImageConfig
    from device.sim.neck import NeckConfig, SimNeck
    from pipeline.image_stats import image_stats

    stats, images, masks, spacing = [], [], [], []
    for subject in range(first, first + subjects):
        scanner = subject_scanner(subject, presets)
        neck = SimNeck(subject, NeckConfig(image=ImageConfig(**scanner))) if scanner else SimNeck(subject)
        wall = subject_imt_mm(subject, imt_mm)
        if wall is not None:
            neck.subject = dataclasses.replace(neck.subject, imt_mm=wall)
        rng = np.random.default_rng(subject)
        for _ in range(per_subject):
            y = rng.uniform(-20, 20)
            cx, _ = neck.subject.cca_centre(y)
            pose = neck.home_pose(rng.uniform(3.5, 6.5))
            pose[:3, 3] += [cx + rng.uniform(-7, 7), y, 0.0]
            frame = neck.render(pose, rng.uniform(0, 30))
            if not frame.truth.visible:
                continue
            stats.append(image_stats(frame.image, frame.truth.lumen_mask, mm_per_row=neck.mm_per_row,
                                     mm_per_col=neck.mm_per_col))
            images.append(frame.image)
            masks.append(frame.truth.lumen_mask)
            spacing.append((neck.mm_per_row, neck.mm_per_col))
    return stats, images, masks, spacing


def _montage(real: list[np.ndarray], real_mm: float, sim: list[np.ndarray], sim_mm: list[tuple[float, float]],
             path: Path) -> None:
    import cv2

    def tile(img: np.ndarray, mm: tuple[float, float], label: str) -> np.ndarray:
        h_mm = 40.0
        w_mm = 38.0
        px = 0.1
        crop = img[: round(h_mm / mm[0]), : round(w_mm / mm[1])]
        out = cv2.resize(crop, (int(crop.shape[1] * mm[1] / px), int(crop.shape[0] * mm[0] / px)),
                         interpolation=cv2.INTER_AREA)
        canvas = np.zeros((int(h_mm / px), int(w_mm / px)), np.uint8)
        h, w = min(out.shape[0], canvas.shape[0]), min(out.shape[1], canvas.shape[1])
        canvas[:h, :w] = out[:h, :w]
        color = cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR)
        cv2.putText(color, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 220, 255), 1, cv2.LINE_AA)
        return color

    n = min(4, len(real), len(sim))
    top = [tile(real[i * len(real) // n], (real_mm, real_mm), "real") for i in range(n)]
    bottom = [tile(sim[k], sim_mm[k], "simulated") for k in (i * len(sim) // n for i in range(n))]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack([np.hstack(top), np.hstack(bottom)]))


def _profiles_png(real: list[tuple[np.ndarray, np.ndarray]], real_mm: float,
                  sim: list[tuple[np.ndarray, np.ndarray]], sim_mm: list[tuple[float, float]], sim_label: str,
                  path: Path) -> dict[str, list[float]]:
    """Each frame's far-wall mean profile, shifted so that its rise out of the lumen is 50 % of the way up at 0
    mm; thin lines per frame and the median bold, real and simulated side by side. Returns the medians."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from pipeline.image_stats import far_wall_step

    grid = np.arange(-0.8, 1.2 + 1e-9, 0.02)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    medians: dict[str, list[float]] = {}
    for ax, frames, spacing, label, colour in ((axes[0], real, [(real_mm, real_mm)] * len(real), "real", "C0"),
                                               (axes[1], sim, sim_mm, sim_label, "C1")):
        curves = []
        for (img, mask), (mr, mc) in zip(frames, spacing, strict=True):
            st = far_wall_step(img, mask, mm_per_row=mr, mm_per_col=mc)
            if st is None:
                continue
            mid = float(np.interp(0.5 * (st.foot_level + st.top_level), np.maximum.accumulate(st.profile), st.s_mm))
            x = st.s_mm - mid
            curve = np.interp(grid, x, st.profile, left=np.nan, right=np.nan)
            curves.append(curve)
            ax.plot(grid, curve, color=colour, alpha=0.25, lw=0.7)
        if curves:
            med = np.nanmedian(np.array(curves), axis=0)
            ax.plot(grid, med, color="k", lw=2.0, label="median")
            medians[label] = [float(v) for v in med]
        ax.set_title(f"{label}: {len(curves)} frames")
        ax.set_xlabel("mm from the middle of the far wall's rise (+ into the wall)")
        ax.axvline(0.0, color="grey", lw=0.5)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("far-wall mean profile, grey level")
    axes[1].legend(loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return medians


def run(args: argparse.Namespace) -> int:
    from console.commands.evaluate import check_imt_range
    from console.paths import momot_dir
    from pipeline.image_stats import histogram, histogram_intersection, summarise

    check_imt_range(args.imt_mm)
    real_dir = args.real_dir or momot_dir()
    sim_stats, sim_images, sim_masks, sim_mm = _simulated(args.first_subject, args.subjects, args.per_subject,
                                                          args.presets, args.imt_mm)
    if not sim_stats:
        raise RuntimeError("no simulated frame showed the CCA; try more subjects")
    S = summarise(sim_stats)
    nan2 = (float("nan"), float("nan"))
    if real_dir is None:
        print("real images not found (shared/data/momot absent; pass --real-dir): simulated statistics only")
        R = {k: nan2 for k in S}
        R_range = dict(R)
        real_images: list[np.ndarray] = []
    else:
        real_stats, real_images, real_masks = _real(real_dir, args.real_count, args.real_mm_per_px)
        R = summarise(real_stats)
        R_range = summarise(real_stats, spread="p10_p90")
    print(f"{'statistic':24s} {'real (median ± IQR/2)':>24s} {'real 10-90 %':>17s} {'simulated':>20s}  inside")
    inside: dict[str, bool] = {}
    for k in S:
        r, s, q = R.get(k, nan2), S[k], R_range.get(k, nan2)
        ok = bool(q[0] <= s[0] <= q[1])
        inside[k] = ok
        print(f"{k:24s} {r[0]:13.2f} ± {r[1]:6.2f} {q[0]:8.2f} .. {q[1]:6.2f}   {s[0]:10.2f} ± {s[1]:6.2f}  "
              f"{'yes' if ok else 'NO' if np.isfinite(q[0]) else '-'}")
    if real_images:
        print(f"simulated medians inside the real frames' 10-90 % range: {sum(inside.values())} of {len(inside)}")
    result = {"simulated_scanner": "presets" if args.presets else "default", "simulated_imt_mm": args.imt_mm,
              "real": R, "real_p10_p90": R_range, "simulated": S, "simulated_inside_real_p10_p90": inside,
              "real_images": len(real_images), "simulated_images": len(sim_images)}
    if real_images:
        import cv2

        def common(imgs: list[np.ndarray], mm: list[tuple[float, float]]) -> list[np.ndarray]:
            return [cv2.resize(i, (int(i.shape[1] * mc / 0.1), int(i.shape[0] * mr / 0.1)),
                               interpolation=cv2.INTER_AREA) for i, (mr, mc) in zip(imgs, mm, strict=True)]

        real_mm = [(args.real_mm_per_px, args.real_mm_per_px)] * len(real_images)
        inter = histogram_intersection(histogram(common(real_images, real_mm)), histogram(common(sim_images, sim_mm)))
        print(f"{'histogram intersection':24s} {inter:13.3f}   (1 = identical grey-level distributions)")
        result["histogram_intersection"] = inter
        _montage(real_images, args.real_mm_per_px, sim_images, sim_mm, args.png)
        print(f"side by side: {args.png}")
        if args.profiles_png is not None:
            label = "simulated, scanner presets" if args.presets else "simulated, default scanner"
            if args.imt_mm:
                label += f", walls {args.imt_mm[0]:g}-{args.imt_mm[1]:g} mm"
            result["far_wall_profile_median"] = _profiles_png(
                list(zip(real_images, real_masks, strict=True)), args.real_mm_per_px,
                list(zip(sim_images, sim_masks, strict=True)), sim_mm, label, args.profiles_png)
            print(f"far-wall profiles: {args.profiles_png}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0
