"""Scan quality from a recording itself: force tracking and CCA centring during the automatic scan.

Reads an ``.rrd`` (schema ``pipeline.recording``): the scan's frames and targets (``session/scan``), the
measured force at 100 Hz (``robot/force_n``, ``time`` timeline) and the detection box of every frame
(``us/bmode/detection``). "After settling" means from ``settle_s`` after the scan's first frame on.
"""

from __future__ import annotations

import json
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import recording as schema


def _table(path: Path) -> dict[str, list[Any]]:
    from rerun.chunk import RrdReader

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    out: dict[str, list[Any]] = defaultdict(list)
    try:
        with schema.readable_rrd(path) as readable:  # (a killed session's last message may be cut short)
            with warnings.catch_warnings():  # a recording without its footer (killed) is read all the same
                warnings.filterwarnings("ignore", message="RRD file has no footer")
                reader = RrdReader(str(readable))
            for chunk in reader.stream():
                out[str(chunk.entity_path).lstrip("/")].append(chunk.to_record_batch())
    except Exception as exc:
        raise ValueError(
            f"{path} is not a readable Rerun recording ({exc}); if the session was killed, repair it "
            f"with: rerun rrd optimize --continue-on-error {path} -o repaired.rrd"
        ) from exc
    return out


def _column(batches: list[Any], name: str) -> list[Any]:
    import pyarrow as pa

    vals: list[Any] = []
    for b in batches:
        if name in b.schema.names:
            col = b.column(name)
            if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
                vals += [None if v is None else v * 1e-9 for v in col.cast(pa.int64()).to_pylist()]
            else:
                vals += col.to_pylist()
        else:
            vals += [None] * b.num_rows
    return vals


def _seconds(v: Any) -> float:
    if v is None:
        return float("nan")
    if hasattr(v, "total_seconds"):
        return float(v.total_seconds())
    return float(v) * 1e-9 if isinstance(v, int) else float(v)


@dataclass
class ScanReport:
    path: Path
    frames: int
    scan_frames: int
    target_force_n: float
    x_desire_px: float
    mm_per_col: float
    settle_s: float
    force_rms_n: float
    force_max_n: float
    force_samples: int
    centre_rms_mm: float
    centre_max_mm: float
    centre_rms_px: float
    detected_fraction: float
    complete: bool = True
    """The scan reached its end (an end marker); False: the session stopped during it."""

    def text(self) -> str:
        status = ("complete" if self.complete else
                  "INCOMPLETE (the session stopped during it: no end marker; figures cover the part recorded)")
        return (
            f"scan {status}: {self.scan_frames} frames (of {self.frames}), target force {self.target_force_n:.2f} N, "
            f"x_desire {self.x_desire_px:.1f} px; after {self.settle_s:.1f} s settling:\n"
            f"  force error: RMS {self.force_rms_n:.3f} N, max {self.force_max_n:.3f} N "
            f"({self.force_samples} samples at the control rate)   goal RMS <= 0.5 N, max <= 1 N\n"
            f"  CCA box centre horizontal error: RMS {self.centre_rms_mm:.3f} mm ({self.centre_rms_px:.1f} px), "
            f"max {self.centre_max_mm:.3f} mm   goal RMS <= 1 mm\n"
            f"  frames with a detection, of those the detector ran on: {100 * self.detected_fraction:.1f} %"
        )

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["path"] = str(self.path)
        return d


def scan_report(path: str | Path, *, settle_s: float = 2.0, table: dict[str, list[Any]] | None = None) -> ScanReport:
    """The scan's figures from the recording at ``path`` (``table``: its entities already read by ``_table``,
    so that a caller reading the recording for more, as ``carotid report``, reads it once). A recording cut
    short (a killed session) that lacks what the figures need gets the repair command in the error."""
    try:
        return _scan_report(Path(path), settle_s=settle_s, table=table)
    except ValueError as exc:
        p = Path(path)
        if p.is_file() and schema.whole_messages_length(p) is not None and "rrd optimize" not in str(exc):
            raise ValueError(f"{exc}; {p} ends in a message cut short (a killed session?): repair it with: rerun rrd "
                             f"optimize --continue-on-error {p} -o repaired.rrd") from None
        raise


def _scan_report(path: Path, *, settle_s: float, table: dict[str, list[Any]] | None) -> ScanReport:
    t = _table(path) if table is None else table
    if schema.SCAN not in t:
        raise ValueError(f"{path} holds no automatic scan ({schema.SCAN} missing)")
    scan = t[schema.SCAN][-1]
    start = int(
        _column([scan], "start_frame")[-1][0]
        if isinstance(_column([scan], "start_frame")[-1], list)
        else _column([scan], "start_frame")[-1]
    )

    def scalar(name: str) -> float:
        v = _column([scan], name)[-1]
        return float(v[0] if isinstance(v, list) else v)

    end = int(scalar("end_frame"))
    target = scalar("target_force_n")
    x_desire = scalar("x_desire_px")
    meta_text = _column(t[schema.META], "TextDocument:text")[-1] if schema.META in t else "{}"
    meta = json.loads(meta_text[0] if isinstance(meta_text, list) else meta_text)
    mm_per_col = float(meta.get("mm_per_col", float("nan")))
    frames = _column(t[schema.BMODE], schema.TIMELINE_FRAME)
    ftimes = [_seconds(v) for v in _column(t[schema.BMODE], schema.TIMELINE_TIME)]
    time_of = {int(f): tt for f, tt in zip(frames, ftimes, strict=True) if f is not None}
    complete = end >= 0
    if end < 0:
        end = max(time_of) if time_of else start
    if start not in time_of:
        raise ValueError(f"{path}: the scan's first frame {start} is not in the recording")
    t_start, t_end = time_of[start] + settle_s, time_of.get(end, max(time_of.values()))
    # Force at the control rate.
    ft = np.array([_seconds(v) for v in _column(t.get(schema.ROBOT_FORCE, []), schema.TIMELINE_TIME)])
    fv = np.array(
        [v[0] if isinstance(v, list) else v for v in _column(t.get(schema.ROBOT_FORCE, []), "Scalars:scalars")],
        dtype=float,
    )
    sel = (ft >= t_start) & (ft <= t_end)
    err = fv[sel] - target
    # Box centres per frame.
    det_frames = _column(t.get(schema.DETECTION, []), schema.TIMELINE_FRAME)
    centres = _column(t.get(schema.DETECTION, []), "Boxes2D:centers")
    cx: dict[int, float] = {}
    for f, c in zip(det_frames, centres, strict=True):
        if f is not None and c:
            cx[int(f)] = float(c[0][0])
    ran = {int(f) for f in det_frames if f is not None}  # frames the detector ran on (a box or a clear)
    scan_frames = [f for f in range(start, end + 1) if f in time_of and t_start <= time_of[f] <= t_end]
    errs_px = np.array([cx[f] - x_desire for f in scan_frames if f in cx])
    detected = len(errs_px) / max(len([f for f in scan_frames if f in ran]), 1)
    return ScanReport(
        path=path,
        frames=len(time_of),
        scan_frames=end - start + 1,
        target_force_n=target,
        x_desire_px=x_desire,
        mm_per_col=mm_per_col,
        settle_s=settle_s,
        force_rms_n=float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
        force_max_n=float(np.abs(err).max()) if err.size else float("nan"),
        force_samples=int(err.size),
        centre_rms_mm=float(np.sqrt(np.mean(errs_px**2)) * mm_per_col) if errs_px.size else float("nan"),
        centre_max_mm=float(np.abs(errs_px).max() * mm_per_col) if errs_px.size else float("nan"),
        centre_rms_px=float(np.sqrt(np.mean(errs_px**2))) if errs_px.size else float("nan"),
        detected_fraction=detected,
        complete=complete,
    )
