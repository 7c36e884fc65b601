"""How the transverse IMT on the real held-out frames moves when the display is set otherwise (no truth needed).

    .venv/bin/python scripts/experiments/real_display.py [--grid "{'name': {IntimaConfig overrides}}"]

Each held-out momot frame (0.055 mm/px assumed) is measured as shown and after a monotone change of its grey
levels that a scanner's settings make: a haze added to the dark end (grey g -> g + h (1 - g/255): a higher gain
or a lower dynamic range lifts the lumen), a gamma, a contrast change about the middle grey. The segmenter's masks
are made once on the frames as shown (the IMT rules are what is measured, not the segmenter; ``--segment-each``
remakes them on each display, the whole product path). Printed per
setting: the mean |IMT change| over the frames measured both ways, and the share still measured. ``--segmenter W
--compare`` (with ``--segment-each``) measures other weights and prints, per display, their Dice beside the shipped
segmenter's with the paired block-bootstrap interval of the difference (the gate for weights trained for other
displays, ``docs/models.md``). A wall does not
change with the display, so an IMT rule that moves less is more trustworthy on other scanners. Not part of the
product (``docs/analysis.md``, "The lumen's own grey").
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

DISPLAYS = {
    "haze +15": lambda g: g + 15.0 * (1.0 - g / 255.0),
    "haze +30": lambda g: g + 30.0 * (1.0 - g / 255.0),
    "gamma 0.8": lambda g: 255.0 * (g / 255.0) ** 0.8,
    "gamma 1.25": lambda g: 255.0 * (g / 255.0) ** 1.25,
    "contrast 0.8": lambda g: 128.0 + 0.8 * (g - 128.0),
}


def main() -> None:
    from console.paths import momot_dir
    from pipeline.intima import IntimaConfig, segment_intima_media
    from pipeline.segment import Segmenter
    from pipeline.train.realdata import load_momot

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", default="", help="python dict literal: name -> IntimaConfig overrides")
    p.add_argument("--mm", type=float, default=0.055)
    p.add_argument("--segment-each", action="store_true",
                   help="remake the segmenter's masks on each display too (the whole product path), and print "
                        "their Dice against the experts'")
    p.add_argument("--normalise", action="store_true",
                   help="with --segment-each: the segmenter's grey normalisation on (pipeline.segment."
                        "normalise_grey: each frame's 5th and 99.5th grey percentiles mapped affinely onto the real "
                        "training frames' medians; off in the product)")
    p.add_argument("--segmenter", default=None, metavar="WEIGHTS",
                   help="a weights file to measure instead of the shipped segmenter")
    p.add_argument("--compare", action="store_true",
                   help="with --segment-each and --segmenter: also run the shipped segmenter on each display and "
                        "print the paired 95 %% block-bootstrap interval of the Dice difference, new minus shipped")
    args = p.parse_args()
    if args.compare and not (args.segment_each and args.segmenter):
        p.error("--compare needs --segment-each and --segmenter")
    momot = momot_dir()
    if momot is None:
        print("real frames not found: ../shared/data/momot is absent")
        return
    f = load_momot(Path(momot), split="val")
    images = [np.asarray(im) for im in f.images]
    seg = Segmenter.load(args.segmenter)
    seg.normalise = args.normalise
    masks = [np.asarray(m, dtype=bool) for m in seg.predict_batch(images)]
    masks_by: dict[str, list[np.ndarray]] = {}
    if args.segment_each:
        from console.commands.evaluate import _recording_order
        from pipeline.metrics_detect import dice
        from pipeline.train.evaluate import block_bootstrap, frame_blocks

        truth = [np.asarray(t, dtype=bool) for t in f.masks]
        shipped = None
        if args.compare:
            shipped = Segmenter.load()
            shipped.normalise = args.normalise
            blocks = frame_blocks(_recording_order(list(f.names), list(f.recordings)), 5)
        for label, fn in {"as shown": lambda g: g, **DISPLAYS}.items():
            shown = [np.clip(np.rint(fn(im.astype(np.float64))), 0, 255).astype(np.uint8) for im in images]
            got = masks if label == "as shown" else [np.asarray(m, dtype=bool) for m in seg.predict_batch(shown)]
            if label != "as shown":
                masks_by[label] = got
            d = np.array([dice(m, t) for m, t in zip(got, truth, strict=True)])
            line = f"segmenter on {label}: Dice {d.mean():.4f} against the experts' masks"
            if shipped is not None:
                d0 = np.array([dice(np.asarray(m, dtype=bool), t)
                               for m, t in zip(shipped.predict_batch(shown), truth, strict=True)])
                lo, hi = block_bootstrap(lambda i: float((d[i] - d0[i]).mean()), blocks)  # noqa: B023
                verdict = "better" if lo > 0 else "worse" if hi < 0 else "not shown different"
                line += (f"; shipped {d0.mean():.4f}; new minus shipped {d.mean() - d0.mean():+.4f} "
                         f"[{lo:+.4f} .. {hi:+.4f}] ({verdict})")
            print(line, flush=True)
    configs = {"defaults": {}, **(ast.literal_eval(args.grid) if args.grid else {})}

    def imts(imgs: list[np.ndarray], cfg: IntimaConfig, ms: list[np.ndarray] | None = None) -> np.ndarray:
        out = [segment_intima_media(im, m, mm_per_row=args.mm, mm_per_col=args.mm, config=cfg)
               for im, m in zip(imgs, masks if ms is None else ms, strict=True)]
        return np.array([r.imt_mm if r.detected else np.nan for r in out])

    print(f"{len(images)} real held-out frames, {args.mm} mm/px assumed; mean |IMT change| mm (share measured)")
    print("| config | as shown: median | " + " | ".join(DISPLAYS) + " |")
    print("|---|---|" + "---|" * len(DISPLAYS))
    for name, over in configs.items():
        cfg = IntimaConfig(li_from_image=True, **over)
        base = imts(images, cfg)
        cells = []
        for label, fn in DISPLAYS.items():
            shown = [np.clip(np.rint(fn(im.astype(np.float64))), 0, 255).astype(np.uint8) for im in images]
            x = imts(shown, cfg, masks_by.get(label))
            both = np.isfinite(x) & np.isfinite(base)
            cells.append(f"{np.mean(np.abs(x - base)[both]):.3f} ({np.isfinite(x).mean():.2f})")
        print(f"| {name} | {np.nanmedian(base):.3f} mm ({np.isfinite(base).mean():.2f}) | " + " | ".join(cells) + " |",
              flush=True)


if __name__ == "__main__":
    main()
