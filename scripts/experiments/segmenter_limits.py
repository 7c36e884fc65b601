"""Probes of what limits the segmenter's simulated IoU (docs/models.md, "Accuracy"). Not part of the product.

    .venv/bin/python scripts/experiments/segmenter_limits.py finetune --real-fraction 0.3 --out /tmp/ft.pt
    .venv/bin/python scripts/experiments/segmenter_limits.py finetune --iterations 900 --imt-mm 0.25 1.3 --out ft.pt
    .venv/bin/python scripts/experiments/segmenter_limits.py evaluate /tmp/ft.pt      # or: evaluate shipped
    .venv/bin/python scripts/experiments/segmenter_limits.py resolution               # lateral PSF width
    .venv/bin/python scripts/experiments/segmenter_limits.py window                   # the zoomed pass's input
    .venv/bin/python scripts/experiments/segmenter_limits.py sequence                 # TRACK_EVERY on real sweeps

``finetune`` continues the shipped segmenter's training for ``--iterations`` more batches (cosine from
``--lr``, seed 7, 1 thread, the shipped configuration otherwise), optionally adding a Lovasz hinge (a
surrogate of IoU itself) to the loss, and writes the averaged weights (a plain state dict, and beside it
``<out>.weights.pt``, a weights file ``carotid evaluate-models --segmenter`` and ``Segmenter.load`` read).
``--imt-mm LO HI`` draws each simulated training subject's wall thickness uniformly in LO..HI (the subjects'
own draw is 0.4-1.3 mm, so without it no wall under 0.4 mm is ever seen in training), on frames of their own
(``CACHE_VERSION`` 3). ``evaluate``
prints Dice and IoU on the held-out real session and the simulated validation and test sets through the
same wrapper as ``carotid evaluate-models``. ``resolution`` re-renders held-out test subjects with the
scanner's lateral resolution coarser and finer than the default and prints the shipped model's IoU on each.
``window`` prints the shipped model's real held-out Dice and simulated test IoU with the zoomed pass's input
at 192, 160, 144 and 128 px (the lumen at the same scale, so a window 2.6, 2.17, 1.95 and 1.73 times its side),
and with the zoomed pass alone in the detector's boxes (``Segmenter.predict_in_boxes``).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F  # noqa: N812

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.models.nets import UNet, fuse_conv_bn
from pipeline.models.weights import load_weights
from pipeline.segment import Segmenter


def lovasz_hinge(logits: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Mean over images of the Lovasz hinge (Berman et al. 2018) of (N, H, W) logits against 0/1 masks."""
    losses = []
    for lg, m in zip(logits.flatten(1), masks.flatten(1), strict=True):
        if not m.any():
            losses.append(F.softplus(lg).mean())
            continue
        errors = 1.0 - lg * (2.0 * m - 1.0)
        errors, order = torch.sort(errors, descending=True)
        gt = m[order]
        inter = gt.sum() - gt.cumsum(0)
        union = gt.sum() + (1.0 - gt).cumsum(0)
        jac = 1.0 - inter / union
        grad = torch.cat([jac[:1], jac[1:] - jac[:-1]])
        losses.append(torch.dot(F.relu(errors), grad))
    return torch.stack(losses).mean()


def thin_wall_subjects(lo: float, hi: float) -> None:
    """Every simulated training subject drawn with a wall of LO..HI mm (its own stream), on frames of their own."""
    import dataclasses

    import pipeline.train.simdata as simdata

    own = simdata._neck

    def neck_with_wall(subject: int, default_scanner: bool, threads: int, imt_mm=None):  # type: ignore[no-untyped-def]
        neck = own(subject, default_scanner, threads)  # its own draw below, not the product's imt_mm
        imt = float(np.random.default_rng([3, int(subject), 0x1417]).uniform(lo, hi))
        neck.subject = dataclasses.replace(neck.subject, imt_mm=imt)
        return neck

    simdata.CACHE_VERSION = 3
    simdata._neck = neck_with_wall


def finetune(args: argparse.Namespace) -> None:
    from pipeline.models.weights import state_checksum
    from pipeline.train.loop import TrainConfig, _ema_update, draw_batch, load_data
    from pipeline.train.losses import mask_loss

    torch.set_num_threads(1)
    if args.imt_mm:
        thin_wall_subjects(*args.imt_mm)
    payload = load_weights(None, "segmenter")
    cfg_dict = dict(payload["info"]["config"])
    extra = {k: float(v) for k, v in (kv.split("=", 1) for kv in args.augment)}
    cfg_dict.update(sim_store=tuple(cfg_dict["sim_store"]), real_fraction=args.real_fraction, seed=args.seed,
                    iterations=args.iterations, augment={**cfg_dict.get("augment", {}), **extra})
    cfg = TrainConfig(**cfg_dict)
    data = load_data(cfg, Path(args.momot) if args.momot and Path(args.momot).is_dir() else None)
    net = UNet(base=int(payload["arch"]["base"]))
    net.load_state_dict(payload["state_dict"])
    net = net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    ema = copy.deepcopy(net).eval()
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=cfg.weight_decay)
    t0 = time.process_time()
    for it in range(args.iterations):
        for g in opt.param_groups:
            g["lr"] = args.lr * 0.5 * (1.0 + math.cos(math.pi * it / args.iterations))
        batch = draw_batch(data, cfg, it)
        x = torch.from_numpy(np.stack([s.image for s in batch]))[:, None].contiguous(
            memory_format=torch.channels_last)
        y = torch.from_numpy(np.stack([s.mask for s in batch]).astype(np.float32))[:, None]
        out = net(x)
        loss, _ = mask_loss(out, y)
        if args.lovasz:
            loss = loss + lovasz_hinge(out[:, 0], y[:, 0])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        _ema_update(ema, net, min(cfg.ema_decay, (1.0 + it) / (10.0 + it)))
        if it % 100 == 0:
            print(f"iteration {it}: loss {loss.item():.4f}, {time.process_time() - t0:.0f} CPU-s", flush=True)
    state = {k: v.detach().contiguous() for k, v in ema.state_dict().items()}
    torch.save(state, args.out)
    checksum = state_checksum(state)
    info = {**payload["info"], "checksum": checksum, "version": f"segmenter-finetune-seed{args.seed}-{checksum[:12]}",
            "note": f"segmenter_limits.py finetune: {args.iterations} iterations, real fraction {args.real_fraction}, "
                    f"lr {args.lr}, walls {args.imt_mm or 'the subjects own'}, augment {args.augment or 'shipped'}, "
                    f"seed {args.seed} (an experiment, not shipped)"}
    torch.save({**payload, "state_dict": state, "info": info}, f"{args.out}.weights.pt")
    print(f"wrote {args.out} and {args.out}.weights.pt ({time.process_time() - t0:.0f} CPU-s)")


def _segmenter(weights: str) -> Segmenter:
    payload = load_weights(None, "segmenter")
    net = UNet(base=int(payload["arch"]["base"]))
    net.load_state_dict(payload["state_dict"] if weights == "shipped" else torch.load(weights, weights_only=True))
    net.eval()
    fuse_conv_bn(net)
    return Segmenter(net, size=int(payload["arch"]["size"]), refine=True)


def evaluate(args: argparse.Namespace) -> None:
    from pipeline.train.evaluate import evaluate_segmenter, real_eval_set, sim_eval_set
    from pipeline.train.simdata import TEST_SEEDS, VAL_SEEDS

    torch.set_num_threads(2)
    seg = _segmenter(args.weights)
    sets = {"sim-val": sim_eval_set(VAL_SEEDS, 20, default_scanner=False, name="sim val"),
            "sim-test": sim_eval_set(TEST_SEEDS, 20, default_scanner=True, name="sim test")}
    if args.momot and Path(args.momot).is_dir():
        sets = {"real-val": real_eval_set(args.momot, "val"), **sets}
    for name, data in sets.items():
        m = evaluate_segmenter(seg, data)
        print(f"{args.weights} {name}: Dice {m['dice']:.4f} IoU {m['iou']:.4f}", flush=True)


def resolution(args: argparse.Namespace) -> None:
    from device.sim.bmode import ImageConfig
    from device.sim.neck import NeckConfig, SimNeck
    from pipeline.metrics_detect import iou
    from pipeline.train.simdata import TEST_SEEDS, draw_specs, pose_for

    torch.set_num_threads(2)
    seg = _segmenter("shipped")
    variants = {"lateral FWHM 1.0 mm": {"lateral_fwhm_mm": 1.0},
                "lateral FWHM 0.7 mm (default)": {},
                "lateral FWHM 0.45 mm, 320 lines": {"lateral_fwhm_mm": 0.45, "n_lines": 320}}
    for name, kw in variants.items():
        ious = []
        for s in list(TEST_SEEDS)[: args.subjects]:
            neck = SimNeck(s, NeckConfig(image=ImageConfig(**kw), noise_seed=s, render_threads=2))
            for spec in draw_specs(s, 12):
                t = (frame := neck.render(pose_for(neck, spec), spec.t_s)).truth
                m = t.lumen_mask
                if t.visible and m.any() and not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()):
                    ious.append(iou(seg(frame.image), m))
        print(f"{name}: {len(ious)} whole-lumen frames, IoU {np.mean(ious):.4f} (median {np.median(ious):.4f})",
              flush=True)


def window(args: argparse.Namespace) -> None:
    from pipeline.detect import Detector
    from pipeline.train.evaluate import detect_all, evaluate_segmenter, real_eval_set, sim_eval_set
    from pipeline.train.simdata import TEST_SEEDS

    torch.set_num_threads(2)
    seg = Segmenter.load()
    det = Detector.load()
    sets = {"sim-test": sim_eval_set(TEST_SEEDS, 20, default_scanner=True, name="sim test")}
    if args.momot and Path(args.momot).is_dir():
        sets = {"real-val": real_eval_set(args.momot, "val"), **sets}
    shipped = seg.refine_size
    for name, data in sets.items():
        for px in (192, 160, 144, 128):
            seg.refine_size = px
            t0 = time.perf_counter()
            m = evaluate_segmenter(seg, data)
            print(f"{name}: zoomed pass {px} px (window {2.6 * px / seg.size:.2f} x the mask): Dice {m['dice']:.4f} "
                  f"IoU {m['iou']:.4f} whole {m['iou_whole']:.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
        seg.refine_size = shipped
        boxes = [d.box() if d.score >= det.threshold else None for d in detect_all(det, data)]
        m = evaluate_segmenter(seg, data, boxes=boxes)
        print(f"{name}: zoomed pass alone ({shipped} px) in the detector's boxes: Dice {m['dice']:.4f} "
              f"IoU {m['iou']:.4f} whole {m['iou_whole']:.4f}", flush=True)


def sequence(args: argparse.Namespace) -> None:
    """The real momot sweeps in slice order, Dice against the experts: every frame on its own
    (``predict_batch``) and ``predict_sequence`` with the whole-frame pass on every 6th and every 12th frame."""
    import re

    from pipeline.metrics_detect import dice
    from pipeline.train.realdata import load_momot

    seg = Segmenter.load()
    for split in ("val", "train"):
        f = load_momot(Path(args.momot), split=split)
        res: dict[str, list[float]] = {}
        for rec in sorted(set(f.recordings)):
            idx = sorted((i for i, r in enumerate(f.recordings) if r == rec),
                         key=lambda i: int(re.search(r"slice_(\d+)", f.names[i]).group(1)))  # type: ignore[union-attr]
            imgs = [f.images[i] for i in idx]
            truth = [np.asarray(f.masks[i], dtype=bool) for i in idx]
            for name, masks in (("each frame", seg.predict_batch(imgs)),
                                ("every 6th", seg.predict_sequence(imgs, every=6)),
                                ("every 12th", seg.predict_sequence(imgs, every=12))):
                res.setdefault(name, []).extend(dice(m, t) for m, t in zip(masks, truth, strict=True))
        print(f"real {split} ({len(res['each frame'])} frames): "
              + ", ".join(f"{k} Dice {np.mean(v):.4f}" for k, v in res.items()), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    from console.paths import momot_dir

    found = momot_dir()
    p.add_argument("--momot", default=str(found) if found else "", help="momot folder (default: ../shared/data/momot)")
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("finetune")
    f.add_argument("--real-fraction", type=float, default=0.3)
    f.add_argument("--iterations", type=int, default=600)
    f.add_argument("--lr", type=float, default=1e-3)
    f.add_argument("--lovasz", action="store_true")
    f.add_argument("--imt-mm", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="draw each simulated training subject's wall thickness in LO..HI mm")
    f.add_argument("--augment", nargs="*", default=[], metavar="NAME=VALUE",
                   help="AugmentConfig overrides on top of the shipped ones, e.g. haze=35")
    f.add_argument("--seed", type=int, default=7, help="batch stream (7: the earlier finetune runs)")
    f.add_argument("--out", required=True)
    e = sub.add_parser("evaluate")
    e.add_argument("weights", help="a state dict written by finetune, or 'shipped'")
    r = sub.add_parser("resolution")
    r.add_argument("--subjects", type=int, default=12)
    sub.add_parser("window")
    sub.add_parser("sequence")
    args = p.parse_args()
    {"finetune": finetune, "evaluate": evaluate, "resolution": resolution, "window": window,
     "sequence": sequence}[args.cmd](args)


if __name__ == "__main__":
    main()
