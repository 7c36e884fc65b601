"""The lateral walls of a transverse view: how bright they are, and where the segmenter's outline lies there.

    .venv/bin/python scripts/experiments/lateral_walls.py                  # real momot and subjects 1000-1004
    .venv/bin/python scripts/experiments/lateral_walls.py --frames 6       # fewer simulated frames per subject

From the lumen's centroid, rays every 4 degrees (image smoothed with a 1.5 px Gaussian): per sector (far: within 45
degrees of straight below; near: of straight above; lateral: the rest), the median contrast of the band 0-12 % of
the radius outside the lumen's edge over the lumen (median of the ray inside 0.6 radius), and the median offset of
the segmenter's edge from the truth's (the experts' masks on real frames), px. Then per simulated subject, the
segmenter's lumen area over the truth's. On momot per recording as well (train and held-out recordings; the
segmenter has seen the training ones). Prints the figures of ``docs/simulator.md``, *The lateral walls*. Not part
of the product.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from device import frames
from device.sim.neck import NeckConfig, SimNeck
from pipeline.segment import Segmenter
from pipeline.train.realdata import VAL_RECORDINGS, load_momot

SECTORS = ("far", "near", "lateral")


def _edge_radius(mask: np.ndarray, cy: float, cx: float, th: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Per ray, the radius where the mask is first left (from the centroid)."""
    ys, xs = cy + np.sin(th)[:, None] * r[None], cx + np.cos(th)[:, None] * r[None]
    out = map_coordinates(mask.astype(np.float32), [ys, xs], order=1, mode="constant") <= 0.5
    first = np.where(out.any(1), out.argmax(1), len(r) - 1)
    return r[first] - (r[1] - r[0]) / 2


def rays(image: np.ndarray, truth: np.ndarray, model: np.ndarray | None, n: int = 90) -> dict[str, list]:
    """Per sector: (band contrast over the lumen, model edge - truth edge in px) for each ray."""
    out: dict[str, list] = {k: [] for k in SECTORS}
    ys, xs = np.nonzero(truth)
    cy, cx = ys.mean(), xs.mean()
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.arange(0, 1.6 * max(np.ptp(ys), np.ptp(xs)) / 2 + 5, 0.5)
    rt = _edge_radius(truth, cy, cx, th, r)
    rm = _edge_radius(model, cy, cx, th, r) if model is not None and model.any() else np.full(n, np.nan)
    g = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.5)
    prof = map_coordinates(g, [cy + np.sin(th)[:, None] * r[None], cx + np.cos(th)[:, None] * r[None]], order=1,
                           mode="nearest")
    for i in range(n):
        lumen = np.median(prof[i, r < 0.6 * rt[i]])
        band = prof[i, (r >= rt[i]) & (r <= 1.12 * rt[i])].mean()
        deg = np.degrees(th[i])  # image rows grow downward: 90 is straight below
        sector = "far" if 45 <= deg <= 135 else ("near" if 225 <= deg <= 315 else "lateral")
        out[sector].append((band - lumen, rm[i] - rt[i]))
    return out


def summary(images: list[np.ndarray], truths: list[np.ndarray], models: list[np.ndarray]) -> str:
    acc: dict[str, list] = {k: [] for k in SECTORS}
    for im, t, m in zip(images, truths, models, strict=True):
        if t.any():
            for k, v in rays(im, t, m).items():
                acc[k] += v
    a = {k: np.array(v) for k, v in acc.items()}
    c = {k: float(np.median(v[:, 0])) for k, v in a.items()}
    off = {k: float(np.nanmedian(v[:, 1])) for k, v in a.items()}
    return (f"contrast far {c['far']:.1f} near {c['near']:.1f} lateral {c['lateral']:.1f} (lateral/far "
            f"{c['lateral'] / c['far']:.2f}); segmenter edge - truth, px: far {off['far']:+.1f} near "
            f"{off['near']:+.1f} lateral {off['lateral']:+.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--momot", type=Path, default=Path(__file__).resolve().parents[3] / "shared/data/momot")
    ap.add_argument("--subjects", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    ap.add_argument("--frames", type=int, default=24)
    args = ap.parse_args()
    seg = Segmenter.load()
    if args.momot.is_dir():
        real = load_momot(args.momot, split="all")
        pred = seg.predict_batch(real.images)
        for name, keep in (("held out", lambda rec: rec in VAL_RECORDINGS),
                           ("train", lambda rec: rec not in VAL_RECORDINGS)):
            idx = [i for i, rec in enumerate(real.recordings) if keep(rec)]
            area = np.median([pred[i].sum() / real.masks[i].sum() for i in idx])
            print(f"real {name} ({len(idx)} frames): " + summary([real.images[i] for i in idx],
                                                                [real.masks[i] for i in idx],
                                                                [pred[i] for i in idx]) + f"; area {area:.3f}")
        ratios = []
        for rec in sorted(set(real.recordings)):
            idx = [i for i, r in enumerate(real.recordings) if r == rec]
            line = summary([real.images[i] for i in idx], [real.masks[i] for i in idx], [pred[i] for i in idx])
            ratios.append(float(line.split("lateral/far ")[1].split(")")[0]))
            print(f"  {rec} ({len(idx)}): {line}")
        print(f"real recordings: lateral/far {min(ratios):.2f}-{max(ratios):.2f}, median {np.median(ratios):.2f}")
    else:
        print(f"{args.momot}: not found, real frames skipped")
    for s in args.subjects:
        neck = SimNeck(s, NeckConfig(render_threads=2))
        home = neck.home_pose(5.0)
        rendered = [neck.render(home @ frames.translation(0.0, float(y), 0.0), 8.0 + k / 15)
                    for k, y in enumerate(np.linspace(-14, 14, args.frames))]
        images = [f.image for f in rendered]
        truths = [f.truth.lumen_mask for f in rendered]
        models = seg.predict_sequence(images)
        area = sum(int(m.sum()) for m in models) / sum(int(t.sum()) for t in truths)
        print(f"subject {s} (lumen radius {neck.subject.lumen_radius_mm:.2f} mm): {summary(images, truths, models)}; "
              f"area {area:.3f}")


if __name__ == "__main__":
    main()
