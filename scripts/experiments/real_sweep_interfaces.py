"""Real frames, before and after: the sweep-level lumen-intima placement (``AnalysisConfig.sweep_interface_frames``).

The held-out momot recordings (frames in slice order), the shipped segmenter's masks, 0.055 mm/px assumed (momot
gives no spacing), no IMT truth. For window 0 (each frame on its own, the default) and 7 it prints the frames with
an IMT, the median and 90th percentile of the frame-to-frame IMT change, and the median IMT over all frames.

Run: ``.venv/bin/python scripts/experiments/real_sweep_interfaces.py`` (needs ../shared/data/momot).
"""

from __future__ import annotations

import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from console.paths import momot_dir
from pipeline.intima import IntimaConfig, segment_intima_media, sweep_interfaces
from pipeline.segment import Segmenter
from pipeline.train.realdata import load_momot

MM = 0.055


def main() -> int:
    momot = momot_dir()
    if momot is None:
        print("real frames not found: ../shared/data/momot is absent")
        return 1
    f = load_momot(Path(momot), split="val")
    seg = Segmenter.load()
    cfg = IntimaConfig(li_from_image=True)
    recordings = sorted(set(f.recordings))
    for window in (0, 7):
        all_imt: list[float] = []
        changes: list[float] = []
        for rec in recordings:
            idx = sorted((i for i, r in enumerate(f.recordings) if r == rec),
                         key=lambda i: int(re.search(r"slice_(\d+)", f.names[i]).group(1)))  # type: ignore[union-attr]
            imgs = [f.images[i] for i in idx]
            masks = seg.predict_batch(imgs)
            res = [segment_intima_media(im, m, mm_per_row=MM, mm_per_col=MM, config=cfg)
                   for im, m in zip(imgs, masks, strict=True)]
            imt = np.array([r.imt_mm if r.detected else np.nan for r in res])
            if window:
                steady = sweep_interfaces(res, window=window)
                for i, r in enumerate(res):
                    if np.isfinite(steady[i]) and abs(steady[i] - r.interface_mm) > 0.005:
                        r2 = segment_intima_media(imgs[i], masks[i], mm_per_row=MM, mm_per_col=MM,
                                                  config=replace(cfg, li_fixed_mm=float(steady[i])))
                        imt[i] = r2.imt_mm if r2.detected else np.nan
            d = np.abs(np.diff(imt))
            changes += list(d[np.isfinite(d)])
            all_imt += list(imt)
        a = np.asarray(all_imt)
        print(f"window {window}: IMT on {int(np.isfinite(a).sum())} of {a.size} frames; frame-to-frame change median "
              f"{np.median(changes):.3f} mm, 90th percentile {np.percentile(changes, 90):.3f} mm; median IMT "
              f"{np.nanmedian(a):.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
