"""Train the detector or segmenter on simulated frames whose scanner settings span the presets (issue 12).

    .venv/bin/python scripts/experiments/train_on_presets.py segmenter [--out DIR] [carotid train options]

Exactly ``carotid -v train TASK`` (the shipped settings, or the options given), except that each simulated
training and validation subject's scanner draws the ranges of ``device.sim.views.random_scanner`` (the presets
``carotid evaluate analysis --presets`` and ``carotid evaluate-imt --hard`` measure on): gain, dynamic range,
TGC, speckle reduction, lateral resolution 0.5-1.1 mm, noise, 6-12 MHz, axial pulse 0.25-0.5 mm and 0.055-0.09 mm
rows, besides the depth and width ``pipeline.train.simdata.scanner_settings`` draws. ``CACHE_VERSION`` 2 gives
these frames draws and a cache of their own (``$CAROTID_TRAIN_CACHE``, default a temp folder). The weights go to
``--out``/TASK.pt; they replace the shipped ones only by hand, and only if they beat them on the held-out real
frames (``carotid evaluate-models --segmenter ...``). The 2026-12-18 segmenter run and its figures:
docs/analysis.md, "The whole retraining, done". Not part of the product.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import pipeline.train.simdata as simdata

PRESETS_CACHE_VERSION = 2


def preset_scanner_settings(subject: int) -> dict[str, Any]:
    """``ImageConfig`` keywords for one training subject, over the presets' ranges."""
    rng = np.random.default_rng([PRESETS_CACHE_VERSION, int(subject), 0x1CF6])
    return {
        "gain_db": float(rng.uniform(-26.0, -14.0)),
        "dynamic_range_db": float(rng.uniform(40.0, 62.0)),
        "tgc_fraction": float(rng.uniform(0.3, 0.9)),
        "speckle_reduction": float(rng.uniform(0.1, 0.8)),
        "depth_mm": float(rng.uniform(32.0, 46.0)),
        "width_mm": float(rng.uniform(32.0, 44.0)),
        "lateral_fwhm_mm": float(rng.uniform(0.5, 1.1)),
        "noise_db": float(rng.uniform(-52.0, -38.0)),
        "frequency_mhz": float(rng.uniform(6.0, 12.0)),
        "axial_fwhm_mm": float(rng.uniform(0.25, 0.5)),
        "mm_per_row": float(rng.uniform(0.055, 0.09)),
    }


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("detector", "segmenter"):
        print(__doc__)
        return 2
    task, rest = argv[0], argv[1:]
    out = "runs_presets"
    if "--out" in rest:
        out = rest[rest.index("--out") + 1]
        rest = rest[:rest.index("--out")] + rest[rest.index("--out") + 2:]
    simdata.CACHE_VERSION = PRESETS_CACHE_VERSION
    simdata.scanner_settings = preset_scanner_settings
    from console.cli import main as carotid

    return carotid(["-v", "train", task, "--out", f"{out}/{task}", "--weights", f"{out}/{task}.pt", *rest])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
