"""``carotid train detector|segmenter``: train the CCA detector or segmenter on simulated and real frames.

Simulated subjects are rendered once and cached (``$CAROTID_TRAIN_CACHE``, default a temp folder outside the
repository); the real momot recordings are used when ``../shared/data/momot`` is present (else simulated data
alone). Runs are reproducible from ``--seed``, checkpointed in ``--out`` (rerun the same command to resume),
and write ``curves.png`` there. The defaults are the settings of the shipped weights; to replace them, pass
``--weights pipeline/models/weights/<task>.pt``.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from console.progress import Progress

if TYPE_CHECKING:
    from pipeline.train.loop import TrainConfig

HELP = "train the CCA detector or segmenter (simulated + real data)"

log = logging.getLogger(__name__)

# Shipped settings per task (see docs/models.md for the CPU time they take).
DEFAULTS = {
    "detector": {"iterations": 3600, "batch": 24, "lr": 3e-3, "size": 192, "width": 16, "crop": 0,
                 "real_fraction": 0.5, "real_full_res": True, "sim_store": (384, 368), "augment": {"focus_p": 0.5}},
    "segmenter": {"iterations": 3000, "batch": 12, "lr": 3e-3, "size": 192, "width": 16, "crop": 128,
                  "real_fraction": 0.3, "real_full_res": True, "sim_store": (512, 488), "augment": {"focus_p": 0.5}},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", choices=("detector", "segmenter"), help="which model to train")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder: checkpoint, curves, weights (default: <cache>/runs/<task>_seed<N>)")
    parser.add_argument("--weights", type=Path, default=None,
                        help="where to write the weights (default: OUT/<task>.pt)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--iterations", type=int, default=None, help="optimiser steps (default: shipped setting)")
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--size", type=int, default=None, help="network input size, px")
    parser.add_argument("--width", type=int, default=None, help="detector width or UNet base channels")
    parser.add_argument("--crop", type=int, default=None, help="segmenter: train on crops of this size (0: off)")
    parser.add_argument("--sim-subjects", type=int, default=200, help="simulated training subjects (seeds 0..N-1)")
    parser.add_argument("--sim-frames", type=int, default=20, help="frames per simulated subject")
    parser.add_argument("--val-sim-subjects", type=int, default=20, help="simulated validation subjects (seeds 200..)")
    parser.add_argument("--real-fraction", type=float, default=None,
                        help="share of real frames in a batch (default: shipped setting)")
    parser.add_argument("--focus-p", type=float, default=None,
                        help="share of samples zoomed onto the lumen, as the second pass sees it (default: shipped)")
    parser.add_argument("--augment", nargs="+", default=[], metavar="NAME=VALUE",
                        help="augmentation overrides on top of the shipped ones (pipeline.train.augment."
                             "AugmentConfig), e.g. haze=35: a grey haze of up to 35 levels lifted into the dark end")
    parser.add_argument("--imt-mm", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                        help="draw every simulated subject's wall uniformly in LO..HI mm (default: the subjects' own, "
                             "0.4-1.3 mm); rendered and cached apart")
    parser.add_argument("--no-real", action="store_true", help="simulated data only, even where momot is present")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: on a shared 2-core machine 2 threads ran 5x slower per step)")
    parser.add_argument("--eval-every", type=int, default=200)
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in --out")


def build_config(args: argparse.Namespace) -> TrainConfig:
    """The training configuration of parsed arguments: the shipped settings of the task, with any overrides."""
    from pipeline.train.loop import TrainConfig

    d = DEFAULTS[args.task]

    def pick(name: str) -> float:
        v = getattr(args, name)
        return float(d[name] if v is None else v)  # type: ignore[arg-type]

    augment = dict(d["augment"])  # type: ignore[call-overload]
    if args.focus_p is not None:
        augment["focus_p"] = args.focus_p
    for item in args.augment:
        name, sep, value = item.partition("=")
        try:
            augment[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError(f"--augment takes NAME=VALUE with a number, got {item!r} (e.g. haze=35)")
    return TrainConfig(task=args.task, iterations=int(pick("iterations")), batch=int(pick("batch")),
                       lr=pick("lr"), size=int(pick("size")), width=int(pick("width")),
                       crop=int(pick("crop")), real_fraction=0.0 if args.no_real else pick("real_fraction"),
                       sim_subjects=args.sim_subjects, sim_frames_per_subject=args.sim_frames,
                       val_sim_subjects=args.val_sim_subjects, seed=args.seed, threads=args.threads,
                       eval_every=args.eval_every, checkpoint_every=args.checkpoint_every,
                       real_full_res=bool(d["real_full_res"]), sim_store=tuple(d["sim_store"]),  # type: ignore[arg-type]
                       augment=augment,
                       sim_imt_mm=None if args.imt_mm is None else (float(args.imt_mm[0]), float(args.imt_mm[1])))


def run(args: argparse.Namespace) -> int:
    from console.paths import momot_dir
    from pipeline.train.loop import train
    from pipeline.train.simdata import cache_dir

    cfg = build_config(args)
    real = None if args.no_real else momot_dir()
    if real is None and not args.no_real:
        print("note: ../shared/data/momot is absent: training on simulated data alone")
    out = args.out or cache_dir() / "runs" / f"{args.task}_seed{args.seed}"
    bars: dict[str, Progress] = {}

    def progress(label: str, done: int, total: int) -> None:
        key = label.split(" (")[0]
        bar = bars.setdefault(key, Progress(total, key))
        bar.label = label
        bar.update(done)

    result = train(cfg, out, momot_dir=real, weights_path=args.weights, progress=progress, resume=not args.fresh)
    info = result["info"]
    print(f"wrote {result['weights']} ({info['version']}), curves {result['curves']}")
    print(f"  CPU time {info['cpu_s']:.0f} s, wall {info['wall_s']:.0f} s this session, {cfg.iterations} iterations")
    print("  validation at network size: " + json.dumps({k: round(v, 4) for k, v in
                                                          info["validation_at_network_size"].items()}))
    return 0
