"""A small learned model that reads the IMT off a sweep's far-wall mean profile, against the interface rules.

    .venv/bin/python scripts/experiments/wall_profile_model.py data --subjects 5000-5599 --out /tmp/wall.npz
    .venv/bin/python scripts/experiments/wall_profile_model.py fit --data /tmp/wall.npz [--aug 2]

``data`` simulates each subject (its wall drawn in 0.25-1.3 mm; on a scanner preset for 65 % of them, else the
default scanner) as 14 frames over 9 mm of scan, takes the segmenter's masks, samples each frame's far wall
from 1.2 mm inside the lumen (``IntimaConfig.lumen_profile_mm``) and averages the profiles of neighbouring
frames as ``carotid analyze`` does (``pipeline.intima.sweep_profiles``). It keeps, per truly positive frame,
the profile from 1.2 mm before to 0.5 mm past the media-adventitia edge the rules find
(``pipeline.intima.wall_echo_edge``), the true IMT and the rules' IMT. ``fit`` trains a two-layer MLP (64
units; inputs the profile in grey levels and min-max normalised) on four fifths of the subjects, prints its
error and the rules' on the other fifth, by scanner and by wall thickness, and then measures the held-out momot
recordings as sweeps with the segmenter's and with the experts' masks (0.055 mm/px assumed; no IMT truth
there): how far the two masks' IMTs lie apart, and the median, for the model and for the rules. ``--aug N``
adds N monotone grey-level transforms of each training profile. Not part of the product: the result, and why
the model is not used, are in ``docs/analysis.md`` ("A learned far-wall profile model").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

BEFORE_MM, AFTER_MM, LUMEN_MM = 1.2, 0.5, 1.2
OFFSETS = np.arange(-BEFORE_MM, AFTER_MM + 1e-9, 0.02)


def crop(profile: np.ndarray, s: np.ndarray, hits: np.ndarray, cfg) -> np.ndarray | None:
    """The profile around its media-adventitia edge, or None where the rules find no edge."""
    from pipeline.intima import wall_echo_edge

    edge = wall_echo_edge(profile, s, hits, cfg)
    if isinstance(edge, str):
        return None
    return np.interp(edge[0] + OFFSETS, s, np.asarray(profile, dtype=np.float64)).astype(np.float32)


def features(crops: np.ndarray) -> np.ndarray:
    lo, hi = crops.min(axis=1, keepdims=True), crops.max(axis=1, keepdims=True)
    return np.concatenate([crops / 255.0, (crops - lo) / np.maximum(hi - lo, 1.0)], axis=1).astype(np.float32)


def make_data(subjects: range, out: Path) -> None:
    import torch

    from console.commands.evaluate import _simulate
    from console.progress import Progress
    from device.sim.views import random_scanner
    from pipeline.analyze import cca_masks_for
    from pipeline.intima import FarWall, IntimaConfig, measure_far_wall, sample_far_wall, sweep_profiles, truly_positive

    torch.set_num_threads(1)
    cfg = IntimaConfig(li_from_image=True, lumen_profile_mm=LUMEN_MM)
    rows: dict[str, list] = {"crop": [], "truth": [], "rules": [], "seed": [], "presets": []}
    for seed in subjects:
        rng = np.random.default_rng([seed, 77])
        wall_mm = float(rng.uniform(0.25, 1.3))
        scanner = random_scanner(np.random.default_rng([seed, 0x5CA7])) if rng.random() < 0.65 else None
        sweep = _simulate(seed, 14, 9.0, 1e6, Progress(14, f"subject {seed}"), imt_mm=wall_mm, scanner=scanner)
        cca, _ = cca_masks_for(sweep, "model")
        truth = sweep.truth
        positive = truly_positive(truth["visible"], sweep.im_masks, truth["centroid_col"])
        walls = [sample_far_wall(sweep.frames[i], np.asarray(cca[i], bool), mm_per_row=sweep.mm_per_row,
                                 mm_per_col=sweep.mm_per_col, config=cfg) for i in range(len(sweep))]
        walls = [w if isinstance(w, FarWall) else None for w in walls]
        profiles = sweep_profiles(walls, sweep.base_from_probe[:, :3, 3], frames=3, window_mm=1.5)
        for i, w in enumerate(walls):
            if w is None or not positive[i] or not np.isfinite(truth["imt_mm"][i]):
                continue
            c = crop(profiles[i], w.s, w.hits, cfg)
            if c is None:
                continue
            r = measure_far_wall(w, cfg, profile=profiles[i])
            rows["crop"].append(c)
            rows["truth"].append(float(truth["imt_mm"][i]))
            rows["rules"].append(r.imt_mm if r.detected else np.nan)
            rows["seed"].append(seed)
            rows["presets"].append(scanner is not None)
        print(f"subject {seed}: {len(rows['seed'])} frames so far", flush=True)
    np.savez_compressed(out, **{k: np.asarray(v) for k, v in rows.items()})


def augment(crops: np.ndarray, copies: int, rng: np.random.Generator) -> np.ndarray:
    out = [crops]
    for _ in range(copies):
        g = rng.uniform(0.7, 1.4, (len(crops), 1))
        k = rng.uniform(0.75, 1.25, (len(crops), 1))
        o = rng.uniform(-10.0, 10.0, (len(crops), 1))
        out.append(np.clip(255.0 * k * (np.clip(crops, 0, 255) / 255.0) ** g + o, 0, 255).astype(np.float32))
    return np.concatenate(out)


def fit(x: np.ndarray, y: np.ndarray, epochs: int = 100, seed: int = 0):
    import torch

    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, 1))
    opt = torch.optim.AdamW(net.parameters(), 2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    xt, yt = torch.tensor(x), torch.tensor(y, dtype=torch.float32)[:, None]
    for _ in range(epochs):
        perm = torch.randperm(len(xt))
        for k in range(0, len(xt), 256):
            idx = perm[k:k + 256]
            loss = torch.nn.functional.smooth_l1_loss(net(xt[idx]), yt[idx], beta=0.05)
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
    net.eval()

    def predict(crops: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.tensor(features(crops)))[:, 0].numpy()
    return predict


def report(label: str, err: np.ndarray, truth: np.ndarray) -> str:
    line = f"{label}: MAE {np.mean(np.abs(err)):.3f} bias {np.mean(err):+.3f} max {np.max(np.abs(err)):.3f} |"
    for lo, hi in ((0.25, 0.4), (0.4, 0.6), (0.6, 0.9), (0.9, 1.4)):
        m = (truth >= lo) & (truth < hi)
        if m.any():
            line += f" {lo}-{hi}: {np.mean(err[m]):+.3f}"
    return line


def real_sweeps(predict) -> None:
    from console.commands.evaluate import _recording_order
    from console.paths import momot_dir
    from pipeline.intima import FarWall, IntimaConfig, measure_far_wall, sample_far_wall, sweep_profiles
    from pipeline.segment import Segmenter
    from pipeline.train.realdata import load_momot

    folder = momot_dir()
    if folder is None:
        print("real: skipped (../shared/data/momot is absent)")
        return
    data = load_momot(Path(folder), split="val")
    images = list(data.images)
    masks = {"segmenter": [np.asarray(m, bool) for m in Segmenter.load().predict_batch(images)],
             "experts": [np.asarray(m, bool) for m in data.masks]}
    order = _recording_order(data.names, data.recordings)
    cfg = IntimaConfig(li_from_image=True, lumen_profile_mm=LUMEN_MM)
    out = {}
    for name, ms in masks.items():
        model, rules = np.full(len(images), np.nan), np.full(len(images), np.nan)
        for seq in order:
            walls = [sample_far_wall(images[i], ms[i], mm_per_row=0.055, mm_per_col=0.055, config=cfg) for i in seq]
            walls = [w if isinstance(w, FarWall) else None for w in walls]
            profiles = sweep_profiles(walls, None, frames=3)
            for k, i in enumerate(seq):
                if walls[k] is None:
                    continue
                r = measure_far_wall(walls[k], cfg, profile=profiles[k])
                if not r.detected:
                    continue
                rules[i] = r.imt_mm
                c = crop(profiles[k], walls[k].s, walls[k].hits, cfg)
                if c is not None:
                    model[i] = float(predict(c[None])[0])
        out[name] = (model, rules)
    for j, label in ((0, "model"), (1, "rules")):
        a, b = out["segmenter"][j], out["experts"][j]
        both = np.isfinite(a) & np.isfinite(b)
        print(f"real, {label}: median {np.nanmedian(a):.3f} (experts' masks {np.nanmedian(b):.3f}), 10-90 % "
              f"{np.nanpercentile(a, 10):.2f}-{np.nanpercentile(a, 90):.2f} mm; the two masks' IMTs "
              f"{np.mean(np.abs(a - b)[both]):.3f} mm apart ({both.sum()} frames)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("data")
    d.add_argument("--subjects", default="5000-5599")
    d.add_argument("--out", type=Path, required=True)
    f = sub.add_parser("fit")
    f.add_argument("--data", type=Path, nargs="+", required=True)
    f.add_argument("--aug", type=int, default=0)
    f.add_argument("--no-real", action="store_true")
    args = p.parse_args()
    if args.cmd == "data":
        a, b = (int(v) for v in args.subjects.split("-"))
        make_data(range(a, b + 1), args.out)
        return 0
    import torch

    torch.set_num_threads(2)
    parts = [np.load(f) for f in args.data]
    z = {k: np.concatenate([q[k] for q in parts]) for k in parts[0].files}
    held = z["seed"] % 5 == 0
    rng = np.random.default_rng(0)
    train_crops = augment(z["crop"][~held], args.aug, rng)
    predict = fit(features(train_crops), np.tile(z["truth"][~held], 1 + args.aug))
    pred = predict(z["crop"][held])
    t, rules, presets = z["truth"][held], z["rules"][held], z["presets"][held]
    print(f"{int(held.sum())} held-out frames of {len(set(z['seed'][held]))} subjects")
    for name, m in (("presets", presets), ("default scanner", ~presets)):
        ok = m & np.isfinite(rules)
        print(report(f"model, {name}", pred[m] - t[m], t[m]))
        print(report(f"rules, {name} ({ok.sum()} of {m.sum()} measured)", rules[ok] - t[ok], t[ok]))
    if not args.no_real:
        real_sweeps(predict)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
