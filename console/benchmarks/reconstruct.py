"""``carotid bench reconstruct``: PLUS-style volume reconstruction time on PLUS's SpinePhantomFreehand test input.

For each configuration (default: the two the PLUS comparison uses, SpinePhantom_NN_MEAN and
SpinePhantom_LN_MAXI) it reads the sequence and the XML, reconstructs ``--repeat`` times and prints the median
time, the split (read, paste, hole filling), the output grid (dimensions, origin, spacing) and a checksum of
the voxels, so a change in the result shows up beside a change in speed.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from pathlib import Path

import numpy as np

CONFIGS = ("SpinePhantom_NN_MEAN", "SpinePhantom_LN_MAXI")
ALL_CONFIGS = ("SpinePhantom_NN_MEAN", "SpinePhantom_NN_MAXI", "SpinePhantom_LN_MAXI", "SpinePhantom_LN_LATE")


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench reconstruct", description=__doc__, allow_abbrev=False)
    parser.add_argument("--data", type=Path, help="folder with the PLUS files (default ../shared/data/plus)")
    parser.add_argument("--config", nargs="+", default=list(CONFIGS),
                        help=f"configuration names (default {' '.join(CONFIGS)}; 'all': {' '.join(ALL_CONFIGS)})")
    parser.add_argument("--repeat", type=int, default=3, help="runs per configuration (median reported)")
    args = parser.parse_args(argv)

    from console.paths import shared_data_dir
    from pipeline.freehand import reconstruct_sweep
    from pipeline.plus import read_plus_config, read_plus_sweep

    data = args.data
    if data is None:
        base = shared_data_dir()
        data = None if base is None else base / "plus"
    seq_path = None if data is None else data / "SpinePhantomFreehand.igs.mha"
    if seq_path is None or not seq_path.is_file():
        raise FileNotFoundError("SpinePhantomFreehand.igs.mha not found: pass --data FOLDER with the PLUS test data")
    names = list(ALL_CONFIGS) if args.config == ["all"] else args.config
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    print(f"PLUS-style reconstruction of {seq_path.name} (21 frames, 820x616 px) on {os.cpu_count()} cores "
          f"(OMP_NUM_THREADS={threads}), median of {args.repeat}")
    for name in names:
        xml = data / f"PlusDeviceSet_VolumeReconstructionOnly_{name}.xml"
        if not xml.is_file():
            raise FileNotFoundError(f"{xml} not found")
        times, splits = [], []
        result = None
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            cfg = read_plus_config(xml)
            assert cfg.reconstruction is not None
            sweep = read_plus_sweep(seq_path, cfg)
            t1 = time.perf_counter()
            result = reconstruct_sweep(sweep, cfg.reconstruction)
            t2 = time.perf_counter()
            times.append(t2 - t0)
            splits.append((t1 - t0, result.seconds["paste"], result.seconds["fill_holes"]))
        assert result is not None
        i = int(np.argsort(times)[len(times) // 2])
        vol = result.volume
        digest = hashlib.sha256(vol.data.tobytes()).hexdigest()[:12]
        r = cfg.reconstruction
        assert r is not None
        print(f"  {name}: {times[i]:.2f} s (read {splits[i][0]:.2f}, paste {splits[i][1]:.2f}, hole filling "
              f"{splits[i][2]:.2f}); min {min(times):.2f} s")
        print(f"    {r.interpolation} {r.compounding} fill holes {'ON' if r.fill_holes else 'OFF'}: dimensions "
              f"{' '.join(map(str, result.dimensions))}, origin {' '.join(f'{o:.6f}' for o in vol.origin_mm)} mm, "
              f"spacing {' '.join(f'{s:g}' for s in vol.spacing_mm)} mm, {np.count_nonzero(result.accumulation)} "
              f"voxels hit, {result.holes_filled} holes filled, voxel sha256 {digest}")
    return 0
