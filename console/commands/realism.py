"""``carotid realism``: simulated versus real transverse B-mode image statistics, side by side.

Real images: ``shared/data/momot`` (transverse CCA frames with expert lumen masks; their pixel spacing is not
given, ``--real-mm-per-px`` assumes one). Simulated: frames of several subjects at random scan positions,
lateral offsets and times, with their exact lumen masks. Both are resampled to 0.1 mm pixels before the
statistics of ``pipeline.image_stats`` are taken; the table shows the median and interquartile half-range.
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


def _real(folder: Path, count: int, mm: float) -> tuple[list[Any], list[np.ndarray]]:
    import cv2

    from pipeline.image_stats import image_stats

    files = sorted((folder / "images").glob("*.png"))
    if not files:
        raise FileNotFoundError(f"no PNG images in {folder / 'images'}")
    pick = [files[i] for i in np.linspace(0, len(files) - 1, min(count, len(files))).astype(int)]
    stats, images = [], []
    for f in pick:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        mask = cv2.imread(str(folder / "masks" / f.name), cv2.IMREAD_GRAYSCALE)
        if img is None or mask is None:
            raise ValueError(f"cannot read {f} or its mask {folder / 'masks' / f.name}")
        stats.append(image_stats(img, mask > 127, mm_per_row=mm, mm_per_col=mm))
        images.append(img)
    return stats, images


def _simulated(first: int, subjects: int, per_subject: int) -> tuple[list[Any], list[np.ndarray], list[np.ndarray]]:
    from device.sim.neck import SimNeck
    from pipeline.image_stats import image_stats

    stats, images, masks = [], [], []
    for subject in range(first, first + subjects):
        neck = SimNeck(subject)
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
    return stats, images, masks


def _montage(real: list[np.ndarray], real_mm: float, sim: list[np.ndarray], sim_mm: float, path: Path) -> None:
    import cv2

    def tile(img: np.ndarray, mm: float, label: str) -> np.ndarray:
        h_mm = 40.0
        w_mm = 38.0
        px = 0.1
        crop = img[: round(h_mm / mm), : round(w_mm / mm)]
        out = cv2.resize(crop, (int(w_mm / px), int(crop.shape[0] * mm / px)), interpolation=cv2.INTER_AREA)
        canvas = np.zeros((int(h_mm / px), int(w_mm / px)), np.uint8)
        canvas[: out.shape[0], : out.shape[1]] = out[: canvas.shape[0], : canvas.shape[1]]
        color = cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR)
        cv2.putText(color, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 220, 255), 1, cv2.LINE_AA)
        return color

    n = min(4, len(real), len(sim))
    top = [tile(real[i * len(real) // n], real_mm, "real") for i in range(n)]
    bottom = [tile(sim[i * len(sim) // n], sim_mm, "simulated") for i in range(n)]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack([np.hstack(top), np.hstack(bottom)]))


def run(args: argparse.Namespace) -> int:
    from console.paths import momot_dir
    from pipeline.image_stats import histogram, histogram_intersection, summarise

    real_dir = args.real_dir or momot_dir()
    sim_stats, sim_images, _ = _simulated(args.first_subject, args.subjects, args.per_subject)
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
        real_stats, real_images = _real(real_dir, args.real_count, args.real_mm_per_px)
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
    result = {"real": R, "real_p10_p90": R_range, "simulated": S, "simulated_inside_real_p10_p90": inside,
              "real_images": len(real_images), "simulated_images": len(sim_images)}
    if real_images:
        import cv2

        def common(imgs: list[np.ndarray], mm: float) -> list[np.ndarray]:
            return [cv2.resize(i, (int(i.shape[1] * mm / 0.1), int(i.shape[0] * mm / 0.1)),
                               interpolation=cv2.INTER_AREA) for i in imgs]

        from device.sim.bmode import ImageConfig

        sim_mm = ImageConfig().mm_per_row
        inter = histogram_intersection(histogram(common(real_images, args.real_mm_per_px)),
                                       histogram(common(sim_images, sim_mm)))
        print(f"{'histogram intersection':24s} {inter:13.3f}   (1 = identical grey-level distributions)")
        result["histogram_intersection"] = inter
        _montage(real_images, args.real_mm_per_px, sim_images, sim_mm, args.png)
        print(f"side by side: {args.png}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0
