"""The files ``carotid analyze`` writes from an :class:`pipeline.analyze.AnalysisResult` (``docs/analysis.md``,
"Outputs of carotid analyze"): ``summary.json``, ``frames.csv``, the volumes as MetaImage and NRRD, the
longitudinal views as PNG and ``analysis.rrd``, all written atomically (``pipeline.atomic``).
"""

from __future__ import annotations

import csv
import errno
import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import cv2

from pipeline.sweep import Sweep

if TYPE_CHECKING:
    from pipeline.analyze import AnalysisResult, ProgressFn

FRAME_COLUMNS = (
    "frame", "detected", "x0", "y0", "x1", "y1", "cca_area_px", "cca_area_compensated_px", "cx_px", "cy_px",
    "cx_compensated_px", "cy_compensated_px", "imt_mm", "im_identified",
)
"""Columns of ``frames.csv`` (``docs/analysis.md``)."""

OUTPUT_FILES = ("summary.json", "frames.csv", "volume.mha", "volume_mask.mha", "volume.nrrd", "volume_mask.nrrd",
                "longitudinal.png",
                "longitudinal_overlay.png", "analysis.rrd")


def write_frames_csv(result: AnalysisResult, path: str | Path) -> Path:
    """``frames.csv``: one row per frame, ``FRAME_COLUMNS``; empty cells where a value does not exist."""
    table = result.frame_table()
    ints = {"frame", "detected", "im_identified"}
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FRAME_COLUMNS)
        for i in range(len(result)):
            row = []
            for c in FRAME_COLUMNS:
                v = float(table[c][i])
                if not math.isfinite(v):
                    row.append("")
                elif c in ints or c in ("x0", "y0", "x1", "y1", "cca_area_px", "cca_area_compensated_px"):
                    row.append(str(int(v)))
                else:
                    row.append(f"{v:.4f}")
            w.writerow(row)
    return Path(path)


def check_out_dir(out_dir: str | Path, *, overwrite: bool = False) -> Path:
    """Refuse an ``--out`` that is not a folder or already holds results (before any work is done). A folder
    left by a failed run holds none: its outputs never reached their names (``pipeline.atomic``)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.exists() and not overwrite and any((out / name).exists() for name in OUTPUT_FILES):
        raise FileExistsError(f"{out} already holds analysis results; choose another --out or pass --overwrite")
    return out


def write_results(
    result: AnalysisResult, sweep: Sweep, out_dir: str | Path, *, overwrite: bool = False, rrd: bool = True,
    recording_id: str | None = None, input_name: str | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, Path]:
    """Write the outputs of ``carotid analyze`` into ``out_dir`` (see ``docs/analysis.md``); returns the paths.

    ``summary.json``, ``frames.csv``, ``volume.mha`` and ``volume_mask.mha`` (MetaImage, mm spacing and origin
    in the base frame; the same as ``.nrrd`` for 3D Slicer), ``longitudinal.png``, ``longitudinal_overlay.png`` (and
    ``longitudinal_uncompensated.png`` when computed), and with ``rrd`` ``analysis.rrd``: the sweep and the
    results for review in the Rerun viewer.

    Written atomically (``pipeline.atomic``): into a staging folder inside ``out_dir`` first, then renamed into
    place, ``summary.json`` last; a failure (a full disk, a kill) leaves none of them under its name.
    """
    from pipeline.atomic import staged_outputs

    out = check_out_dir(out_dir, overwrite=overwrite)
    with staged_outputs(out, last=("summary.json",)) as stage:
        staged = _write_results(result, sweep, stage, rrd=rrd, recording_id=recording_id, input_name=input_name,
                                progress=progress)
        if overwrite:  # a previous run's output this run does not write again must not pass for this run's
            for name in (*OUTPUT_FILES, "longitudinal_uncompensated.png"):
                if name not in staged and (out / name).exists():
                    (out / name).unlink()
    return {name: out / name for name in staged}


def _write_results(
    result: AnalysisResult, sweep: Sweep, out: Path, *, rrd: bool, recording_id: str | None,
    input_name: str | None, progress: ProgressFn | None,
) -> dict[str, Path]:
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.recording import log_analysis, log_sweep, open_recording
    from pipeline.volumes import write_metaimage, write_nrrd

    t0 = time.perf_counter()
    paths: dict[str, Path] = {}
    paths["frames.csv"] = write_frames_csv(result, out / "frames.csv")

    def volume_files() -> dict[str, Path]:
        written: dict[str, Path] = {}
        for stem, vol in (("volume", result.volume), ("volume_mask", result.labels)):
            # The same voxels as MetaImage and NRRD, with spacing, origin and direction in the base frame.
            v = vol.as_image()
            written[f"{stem}.mha"] = write_metaimage(out / f"{stem}.mha", v)
            written[f"{stem}.nrrd"] = write_nrrd(out / f"{stem}.nrrd", v)
        return written

    # The volume files are written beside the rest: their gzip lets go of the GIL, so the second core
    # compresses them while this one logs analysis.rrd. A failure of either is raised here all the same.
    with ThreadPoolExecutor(1, thread_name_prefix="volumes") as pool:
        volumes_written = pool.submit(volume_files)
        for name, img in (("longitudinal.png", result.longitudinal.image_smoothed),
                          ("longitudinal_overlay.png", result.longitudinal.overlay)):
            if not cv2.imwrite(str(out / name), img):
                raise OSError(errno.EIO, "could not write the image", str(out / name))
            paths[name] = out / name
        if result.longitudinal_uncompensated is not None:
            p = out / "longitudinal_uncompensated.png"
            if not cv2.imwrite(str(p), result.longitudinal_uncompensated.overlay):
                raise OSError(errno.EIO, "could not write the image", str(p))
            paths[p.name] = p
        if rrd:
            rec = open_recording(out / "analysis.rrd", recording_id=recording_id)
            try:
                log_sweep(rec, sweep, progress=None if progress is None else (lambda d, t: progress("rrd", d, t)))
                log_analysis(rec, result)
                try:
                    rec.flush()
                except Exception as exc:  # Rerun's file writer stopped on a write error (a full disk)
                    raise OSError(errno.EIO, str(exc), str(out / "analysis.rrd")) from exc
            finally:
                rec.disconnect()
            paths["analysis.rrd"] = out / "analysis.rrd"
        paths.update(volumes_written.result())
    result.timings_s["write"] = time.perf_counter() - t0
    summary = result.summary()
    summary["input"] = input_name
    if isinstance(sweep.meta.get("source"), dict):  # where the frames came from (a DICOM loop's unknown pose)
        summary["source"] = sweep.meta["source"]
    summary["pose_known"] = bool(sweep.meta.get("pose_known", True))
    if isinstance(sweep.meta.get("scan"), dict):  # whether the scan finished, and how much of it there is
        summary["scan"] = sweep.meta["scan"]
    summary["outputs"] = sorted([*paths, "summary.json"])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    paths["summary.json"] = out / "summary.json"
    return paths
