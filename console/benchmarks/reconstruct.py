"""``carotid bench reconstruct``: PLUS-style volume reconstruction on PLUS's own test inputs and configurations.

For each configuration (default: all six that have a PLUS reference volume, see ``CONFIGS``) it reads the
sequence and the XML, reconstructs ``--repeat`` times and prints the median time, the split (read, paste, hole
filling), the output grid (dimensions, origin, spacing) against the dimensions of PLUS's reference volume, and
a checksum of the voxels and of the accumulation buffer, so a change in the result shows up beside a change in
speed.

PLUS's reference volumes were not all made by the same PLUS: four (its ``VolumeReconstructionOnly``
regression tests) have the grid of the ``nearest`` extent rule, the two older test configurations that of
``truncate`` (``pipeline.freehand.EXTENT_RULES``); each configuration is run with the rule of its reference.

``--baseline REV`` also runs the reconstruction code of git revision REV (``pipeline/freehand.py`` and, where it
has one, ``pipeline/freehand_mean.py``, loaded from ``git show``) on the same inputs in the same process,
alternating with the current code, and prints both times (wall and CPU) and whether the voxels and the
accumulation buffer are identical: before/after figures under the same machine state.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class PlusCase:
    """One of PLUS's volume-reconstruction tests: input, configuration, and its reference volume's grid."""

    name: str
    sequence: str
    config: str
    plus_dimensions: tuple[int, int, int]  # (x, y, z) of PLUS's reference volume
    extent_rule: str


CASES = (
    PlusCase("SpinePhantom_NN_MEAN", "SpinePhantomFreehand.igs.mha",
             "PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml", (147, 106, 105), "nearest"),
    PlusCase("SpinePhantom_LN_MAXI", "SpinePhantomFreehand.igs.mha",
             "PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_LN_MAXI.xml", (147, 106, 105), "nearest"),
    PlusCase("SonixRP_TRUS_D70mm_NN_LATE", "SpinePhantomFreehand.igs.mha",
             "PlusDeviceSet_VolumeReconstructionOnly_SonixRP_TRUS_D70mm_NN_LATE.xml", (80, 93, 98), "nearest"),
    PlusCase("SonixRP_TRUS_D70mm_LN_MEAN", "SpinePhantomFreehand.igs.mha",
             "PlusDeviceSet_VolumeReconstructionOnly_SonixRP_TRUS_D70mm_LN_MEAN.xml", (80, 93, 98), "nearest"),
    PlusCase("SpinePhantomFreehandReconstructionOnly", "SpinePhantomFreehand.igs.mha",
             "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml", (147, 106, 104), "truncate"),
    PlusCase("NwirePhantomFreehand_vtkVolumeReconstructorTest2", "NwirePhantomFreehand.igs.mha",
             "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml", (101, 104, 74), "truncate"),
)


def find_case(name: str) -> PlusCase:
    for c in CASES:
        if name in (c.name, c.config, Path(c.config).stem):
            return c
    raise ValueError(f"unknown configuration {name!r}; known: {', '.join(c.name for c in CASES)}")


def load_baseline(rev: str) -> object:
    """The ``pipeline.freehand`` module of git revision ``rev`` (with its own ``freehand_mean`` if it has one)."""
    root = Path(__file__).resolve().parents[2]

    def show(path: str) -> str | None:
        r = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=root, capture_output=True, text=True)
        if r.returncode != 0:
            if path.endswith("freehand.py"):
                raise ValueError(f"git show {rev}:{path} failed: {r.stderr.strip()}")
            return None
        return r.stdout

    tag = "".join(ch if ch.isalnum() else "_" for ch in rev)
    folder = Path(tempfile.mkdtemp(prefix="carotid-baseline-"))
    src = show("pipeline/freehand.py")
    assert src is not None
    mean = show("pipeline/freehand_mean.py")
    if mean is not None:
        (folder / f"freehand_mean_{tag}.py").write_text(mean)
        src = src.replace("from pipeline.freehand_mean import", f"from freehand_mean_{tag} import")
    (folder / f"freehand_{tag}.py").write_text(src)
    sys.path.insert(0, str(folder))
    spec = importlib.util.spec_from_file_location(f"freehand_{tag}", folder / f"freehand_{tag}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="carotid bench reconstruct", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, help="folder with the PLUS files (default ../shared/data/plus)")
    parser.add_argument("--config", nargs="+", default=["all"],
                        help=f"configuration names (default all: {' '.join(c.name for c in CASES)})")
    parser.add_argument("--repeat", type=int, default=3, help="runs per configuration (median reported)")
    parser.add_argument("--baseline", metavar="REV",
                        help="also run the reconstruction code of this git revision, alternating, and compare")
    args = parser.parse_args(argv)

    from console.paths import shared_data_dir
    from pipeline.freehand import reconstruct_sweep
    from pipeline.plus import read_plus_config, read_plus_sweep

    data = args.data
    if data is None:
        base = shared_data_dir()
        data = None if base is None else base / "plus"
    if data is None or not data.is_dir():
        raise FileNotFoundError("the PLUS test data (../shared/data/plus) was not found: pass --data FOLDER")
    cases = list(CASES) if args.config == ["all"] else [find_case(n) for n in args.config]
    baseline: Any = load_baseline(args.baseline) if args.baseline else None
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    print(f"PLUS-style reconstruction of PLUS's test inputs on {os.cpu_count()} cores (OMP_NUM_THREADS={threads}), "
          f"median of {args.repeat}")
    matched = 0
    summary: list[tuple[str, float, float, float, float, bool]] = []
    for case in cases:
        xml, seq = data / case.config, data / case.sequence
        for p in (xml, seq):
            if not p.is_file():
                raise FileNotFoundError(f"{p} not found")
        times, splits, cpus = [], [], []
        base_times, base_cpus = [], []
        result = base_result = None
        cfg = sweep = None
        for rep in range(max(1, args.repeat)):
            # with a baseline: it runs first on even runs and second on odd ones
            order = ["current"] if baseline is None else (["before", "current"] if rep % 2 == 0
                                                           else ["current", "before"])
            for step in order:
                t0, c0 = time.perf_counter(), time.process_time()
                cfg = read_plus_config(xml)
                if cfg.reconstruction is None:
                    raise ValueError(f"{xml} has no VolumeReconstruction element")
                sweep = read_plus_sweep(seq, cfg)
                t1 = time.perf_counter()
                rc = replace(cfg.reconstruction, extent_rule=case.extent_rule)
                if step == "before":
                    base_result = baseline.reconstruct_sweep(sweep, rc)
                    base_times.append(time.perf_counter() - t0)
                    base_cpus.append(time.process_time() - c0)
                    continue
                result = reconstruct_sweep(sweep, rc)
                t2 = time.perf_counter()
                times.append(t2 - t0)
                cpus.append(time.process_time() - c0)
                splits.append((t1 - t0, result.seconds["paste"], result.seconds["fill_holes"]))
        assert sweep is not None
        assert result is not None and cfg is not None and cfg.reconstruction is not None
        i = int(np.argsort(times)[len(times) // 2])
        vol = result.volume
        digest = hashlib.sha256(vol.data.tobytes()).hexdigest()[:12]
        acc_digest = hashlib.sha256(result.accumulation.tobytes()).hexdigest()[:12]
        r = cfg.reconstruction
        same = result.dimensions == case.plus_dimensions
        matched += same
        print(f"  {case.name} ({case.sequence}, {len(sweep)} frames): {times[i]:.2f} s (read {splits[i][0]:.2f}, "
              f"paste {splits[i][1]:.2f}, hole filling {splits[i][2]:.2f}); min {min(times):.2f} s, "
              f"CPU {float(np.median(cpus)):.2f} s")
        if baseline is not None and base_result is not None:
            same = (np.array_equal(base_result.volume.data, vol.data)
                    and np.array_equal(base_result.accumulation, result.accumulation)
                    and base_result.dimensions == result.dimensions)
            bt, bc = float(np.median(base_times)), float(np.median(base_cpus))
            summary.append((case.name, bt, float(np.median(times)), bc, float(np.median(cpus)), same))
            print(f"    baseline {args.baseline}: {bt:.2f} s (CPU {bc:.2f} s) -> {float(np.median(times)):.2f} s "
                  f"(CPU {float(np.median(cpus)):.2f} s); voxels and accumulation "
                  f"{'identical' if same else 'DIFFERENT'}")
        print(f"    {r.interpolation} {r.compounding} optimization {r.optimization} fill holes "
              f"{'ON' if r.fill_holes else 'OFF'}, extent {case.extent_rule}: dimensions "
              f"{' '.join(map(str, result.dimensions))} (PLUS reference {' '.join(map(str, case.plus_dimensions))}: "
              f"{'same' if same else 'DIFFERENT'}), origin {' '.join(f'{o:.6f}' for o in vol.origin_mm)} mm, "
              f"spacing {' '.join(f'{s:g}' for s in vol.spacing_mm)} mm, {np.count_nonzero(result.accumulation)} "
              f"voxels hit, {result.holes_filled} holes filled, voxel sha256 {digest}, accumulation {acc_digest}")
    print(f"{matched} of {len(cases)} grids as PLUS's reference volumes")
    if summary:
        print(f"before ({args.baseline}) -> after, median wall s (CPU s):")
        for name, bt, at, bc, ac, same in summary:
            verdict = "identical" if same else "DIFFERENT"
            print(f"  {name:50s} {bt:6.2f} ({bc:5.2f}) -> {at:6.2f} ({ac:5.2f})  {verdict}")
    ok = matched == len(cases) and all(row[-1] for row in summary)
    return 0 if ok else 1
