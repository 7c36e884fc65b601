"""``carotid report``: one self-contained HTML page a physician reads in a minute (issue 17, ``docs/report.md``).

Input: a session recording (``.rrd`` from ``carotid demo`` / ``scan``, with its ``<recording>_analysis/``
folder beside it when the console analysed the scan), an ``analysis.rrd``, or a ``carotid analyze`` output
folder. Each source gives what it holds; a section whose data is in none of them says "not available because
...". Images and plots are embedded (PNG, base64): the page has no external resource and can be mailed, filed
or printed (``--pdf``: headless Chromium prints the same page).

Sections (their ``id`` in the page, which the tests look for): ``subject``, ``quality``, ``imt``,
``longitudinal``, ``area``, ``bland-altman``, ``volume``, ``versions``.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import datetime as dt
import html
import io
import json
import math
import pickle
import platform
import re
import shutil
import subprocess
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import recording as schema

SECTIONS = ("subject", "quality", "imt", "longitudinal", "area", "bland-altman", "volume", "versions")
"""The ``id`` of every section of the page, in order."""

SWALLOW_SHIFT_MM = 1.5
"""A frame whose CCA centroid lies this far from its low-passed course (the compensation's shift) is patient
motion beyond breathing and the pulse (about 1 mm in the simulator): a swallow or similar."""
PAUSE_SPEED_FRACTION = 0.25
PAUSE_MIN_S = 0.5
"""A pause: the probe moves along the scan at under this fraction of the scan's median speed for this long."""
SETTLE_S = 2.0
"""The scan's first seconds, when the probe settles its force before moving (``console.scan_report``'s)."""
CONSISTENT_MM = 0.05
"""A measured frame within this of the median IMT of its measured neighbours (3 frames either side) is
'consistent'; up to the analysis' own 0.12 mm check it is 'variable'."""


class ReportInputError(ValueError):
    """The input is not something a report can be made of; the message says what it is and what to pass."""


# ----------------------------------------------------------------------------------------------- reading
RRD_MESSAGE_HEADER_BYTES = 16
"""Rerun's .rrd frames each message with a 16-byte header (kind and length, u64 each)."""


def _table(path: Path, *, partial_ok: bool = False) -> dict[str, list[Any]]:
    """The recording's chunks as record batches by entity (``console.scan_report``'s reading). With
    ``partial_ok``, a recording still being written (the console's own, read for its report while the session
    goes on) is read up to its last complete message: Rerun's reader refuses a file whose last message is cut
    short, so a copy ending before that message is read instead."""
    import tempfile

    if not path.is_file():
        raise ReportInputError(f"{path}: no such recording")
    try:
        return _read_chunks(path)
    except Exception as exc:
        cut = re.search(r"Message payload \(start (\d+), length \d+\) exceeds file size", str(exc))
        if partial_ok and cut and int(cut.group(1)) > RRD_MESSAGE_HEADER_BYTES:
            with tempfile.TemporaryDirectory(prefix="carotid-report-") as tmp:
                prefix = Path(tmp) / path.name
                with path.open("rb") as src:
                    prefix.write_bytes(src.read(int(cut.group(1)) - RRD_MESSAGE_HEADER_BYTES))
                try:
                    return _read_chunks(prefix)
                except Exception:
                    pass
        raise ReportInputError(
            f"{path} is not a readable Rerun recording ({type(exc).__name__}: {exc}); if the session was "
            f"killed, repair it with: rerun rrd optimize --continue-on-error {path} -o repaired.rrd") from None


def _read_chunks(path: Path) -> dict[str, list[Any]]:
    import warnings
    from collections import defaultdict

    from rerun.chunk import RrdReader

    out: dict[str, list[Any]] = defaultdict(list)
    with warnings.catch_warnings():  # a recording without its footer (killed, or still open) is read all the same
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        for chunk in RrdReader(str(path)).stream():
            out[str(chunk.entity_path).lstrip("/")].append(chunk.to_record_batch())
    return out


def _col(batches: list[Any], name: str) -> list[Any]:
    from console.scan_report import _column

    return _column(batches, name)


def _scalar(v: Any) -> Any:
    while isinstance(v, list):
        if not v:
            return None
        v = v[0]
    return v


def _first_instance(v: Any) -> Any:
    """The first instance of a component batch (a list of instances; a vector instance is itself a list)."""
    return v[0] if isinstance(v, list) and v and isinstance(v[0], list) else v


def _per_frame(batches: list[Any], name: str, *, vector: bool = False) -> dict[int, Any]:
    """{frame: value} of a per-frame component (first instance; ``vector``: a list of numbers), rows without
    a frame left out."""
    out: dict[int, Any] = {}
    for f, v in zip(_col(batches, schema.TIMELINE_FRAME), _col(batches, name), strict=True):
        if f is not None and v is not None:
            val = _first_instance(v) if vector else _scalar(v)
            if val is not None and (not vector or isinstance(val, list)):
                out[int(f)] = val
    return out


def _texts(batches: list[Any]) -> list[tuple[float, int | None, str, str]]:
    """(time s, frame, level, text) of a TextLog entity, in time order."""
    rows = []
    for t, f, lvl, txt in zip(_col(batches, schema.TIMELINE_TIME), _col(batches, schema.TIMELINE_FRAME),
                              _col(batches, "TextLog:level"), _col(batches, "TextLog:text"), strict=True):
        text = _scalar(txt)
        if text is None:
            continue
        rows.append((float("nan") if t is None else float(t), None if f is None else int(f),
                     str(_scalar(lvl) or "INFO"), str(text)))
    return sorted(rows, key=lambda r: (math.isnan(r[0]), r[0]))


def _encoded_images(b: Any, *, static: bool) -> dict[int, np.ndarray]:
    """{frame: image} of the PNG ``EncodedImage`` rows of one record batch."""
    import cv2

    out: dict[int, np.ndarray] = {}
    names = b.schema.names
    frames = b.column(schema.TIMELINE_FRAME) if schema.TIMELINE_FRAME in names else None
    blobs = b.column("EncodedImage:blob")
    for r in range(b.num_rows):
        if not blobs[r].is_valid:
            continue
        f = frames[r].as_py() if frames is not None and frames[r].is_valid else None
        if (f is None) != static:
            continue
        inst = blobs[r].values
        if inst is None or len(inst) == 0:
            continue
        img = cv2.imdecode(np.asarray(inst[0].values.to_numpy(zero_copy_only=False), dtype=np.uint8),
                           cv2.IMREAD_UNCHANGED)
        if img is not None:
            out[-1 if f is None else int(f)] = img
    return out


def _images(batches: list[Any], prefix: str, *, static: bool = False) -> dict[int, np.ndarray]:
    """{frame: image} of an Image / SegmentationImage entity (raw L8 or RGB); static images under key -1."""
    out: dict[int, np.ndarray] = {}
    for b in batches:
        names = b.schema.names
        if prefix == "Image" and "EncodedImage:blob" in names:  # PNG frames (pipeline.recording._lossless_frame)
            out.update(_encoded_images(b, static=static))
            continue
        if f"{prefix}:buffer" not in names or f"{prefix}:format" not in names:
            continue
        frames = b.column(schema.TIMELINE_FRAME) if schema.TIMELINE_FRAME in names else None
        bufs, fmts = b.column(f"{prefix}:buffer"), b.column(f"{prefix}:format")
        for r in range(b.num_rows):
            if not bufs[r].is_valid or not fmts[r].is_valid:
                continue
            f = frames[r].as_py() if frames is not None and frames[r].is_valid else None
            if (f is None) != static:
                continue
            inst = bufs[r].values
            fmt = fmts[r].values
            if inst is None or len(inst) == 0 or fmt is None or len(fmt) == 0:
                continue
            data = np.asarray(inst[0].values.to_numpy(zero_copy_only=False), dtype=np.uint8)
            fm = fmt[0].as_py()
            h, w = int(fm["height"]), int(fm["width"])
            ch = data.size // max(h * w, 1)
            if ch not in (1, 3, 4) or data.size != h * w * ch:
                continue
            out[-1 if f is None else int(f)] = data.reshape(h, w) if ch == 1 else data.reshape(h, w, ch)
    return out


def _static_text(batches: list[Any]) -> str | None:
    vals = [_scalar(v) for v in _col(batches, "TextDocument:text")]
    vals = [v for v in vals if v is not None]
    return str(vals[-1]) if vals else None


def _weights_info(path: Path) -> dict[str, Any]:
    """The ``info`` of a carotid weights file read without torch (importing it costs seconds): the pickle is
    read with the tensors left out."""

    class _NoTensors(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            if module == "collections" and name == "OrderedDict":
                import collections

                return collections.OrderedDict
            if module.startswith("torch"):
                return lambda *a, **k: None
            raise pickle.UnpicklingError(f"unexpected {module}.{name}")

        def persistent_load(self, pid: Any) -> None:
            return None

    with zipfile.ZipFile(path) as z:
        name = next(n for n in z.namelist() if n.endswith("data.pkl"))
        with z.open(name) as fh:
            payload = _NoTensors(fh).load()
    return dict(payload.get("info", {}))


# ----------------------------------------------------------------------------------------------- the data
@dataclass
class ReportData:
    """What the page shows; ``missing[section or item]`` says why something is not there."""

    input: Path
    input_kind: str
    session_rrd: Path | None = None
    analysis_rrd: Path | None = None
    folder: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    recorded_at: str | None = None
    scan: Any = None  # console.scan_report.ScanReport
    scan_state: dict[str, Any] = field(default_factory=dict)
    faults: list[tuple[float, str]] = field(default_factory=list)
    estops: list[tuple[float, str]] = field(default_factory=list)
    in_scan: int = 0  # of the faults and e-stops, those during the automatic scan
    operator_pauses: int = 0
    pauses: list[tuple[float, float]] | None = None  # (start s from scan start, duration s)
    swallows: list[tuple[int, int, float]] | None = None  # (first frame, last frame, peak shift mm)
    coverage_mm: float | None = None
    frames: dict[str, np.ndarray] | None = None  # the frames.csv columns (index order)
    positions_mm: np.ndarray | None = None  # distance along the scan of each analysed frame
    times_s: np.ndarray | None = None  # each analysed frame's time from the scan's first, s
    truth_imt_mm: np.ndarray | None = None
    truth_label: str = ""
    longitudinal: np.ndarray | None = None  # BGR
    longitudinal_raw: np.ndarray | None = None  # BGR
    volume: tuple[np.ndarray, np.ndarray | None, tuple[float, float, float], str] | None = None
    versions: dict[str, str] = field(default_factory=dict)
    missing: dict[str, str] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)


def _resolve(path: Path) -> tuple[str, Path | None, Path | None, Path | None, dict[str, list[Any]] | None]:
    """(kind, session recording, analysis.rrd, analysis folder, the table of the .rrd read)."""
    if not path.exists():
        raise ReportInputError(f"{path} does not exist; pass a session recording (.rrd), an analysis.rrd or a "
                               "carotid analyze output folder")
    if path.is_dir():
        if not (path / "summary.json").is_file():
            raise ReportInputError(f"{path} is not a carotid analyze output folder (no summary.json); pass the "
                                   "folder that carotid analyze --out wrote, or a recording")
        arrd = path / "analysis.rrd"
        session = None
        try:
            inp = json.loads((path / "summary.json").read_text()).get("input")
        except ValueError as exc:
            raise ReportInputError(f"{path / 'summary.json'} is not JSON ({exc}); rerun carotid analyze") from None
        if isinstance(inp, str) and inp.endswith(".rrd") and Path(inp).is_file() and Path(inp).name != "analysis.rrd":
            session = Path(inp)
        return "analysis folder", session, arrd if arrd.is_file() else None, path, None
    if path.suffix != ".rrd":
        raise ReportInputError(f"{path} is neither a recording (.rrd) nor a carotid analyze output folder")
    table = _table(path)
    if schema.META not in table:
        raise ReportInputError(f"{path} is a Rerun recording but not a carotid one (no '{schema.META}' document)")
    if schema.SESSION_STATE in table or schema.SCAN in table:
        beside = path.with_name(path.stem + "_analysis")
        return ("session recording", path, None, beside if (beside / "summary.json").is_file() else None, table)
    parent = path.parent if (path.parent / "summary.json").is_file() else None
    return "analysis recording", None, path, parent, table


def gather(path: str | Path) -> ReportData:
    """Read everything the report shows from ``path`` and the files that belong with it."""
    t0 = time.perf_counter()
    path = Path(path)
    kind, session, arrd, folder, table = _resolve(path)
    d = ReportData(input=path, input_kind=kind, session_rrd=session, analysis_rrd=arrd, folder=folder)
    s_table = table if (session is not None and session == path) else None
    a_table = table if (arrd is not None and arrd == path) else None
    if session is not None and s_table is None:
        try:
            s_table = _table(session, partial_ok=True)
        except ReportInputError as exc:
            d.missing["session"] = f"the session recording could not be read ({exc})"
            session = d.session_rrd = None
    if arrd is not None and a_table is None:
        try:
            a_table = _table(arrd)
        except ReportInputError as exc:
            d.missing["analysis.rrd"] = f"{arrd} could not be read ({exc})"
            arrd = d.analysis_rrd = None
    d.timings_s["read"] = time.perf_counter() - t0
    # The analysis' summary: the folder's, else the one logged into a recording.
    if folder is not None:
        try:
            d.summary = json.loads((folder / "summary.json").read_text())
        except ValueError as exc:
            raise ReportInputError(f"{folder / 'summary.json'} is not JSON ({exc}); rerun carotid analyze") from None
    for t in (a_table, s_table):
        if d.summary is None and t is not None and schema.ANALYSIS_SUMMARY in t:
            text = _static_text(t[schema.ANALYSIS_SUMMARY])
            if text:
                try:
                    d.summary = json.loads(text)
                except ValueError:
                    d.missing["summary"] = "the analysis summary in the recording is not JSON"
    if d.summary is None and "summary" not in d.missing:
        d.missing["analysis"] = ("the recording holds no analysis (the scan was not analysed, or the session "
                                 f"stopped first): run carotid analyze {path} --out DIR, then carotid report DIR")
    for t in (s_table, a_table):
        if t is not None and schema.META in t and not d.meta:
            try:
                d.meta = json.loads(_static_text(t[schema.META]) or "{}")
            except ValueError:
                d.meta = {}
    _session_part(d, s_table)
    _frames_part(d, folder, a_table if a_table is not None else s_table)
    _poses_part(d, s_table if s_table is not None else a_table)
    _truth_part(d, a_table, s_table)
    _images_part(d, folder, a_table, s_table)
    _volume_part(d, folder, a_table if a_table is not None else s_table)
    _versions_part(d)
    d.timings_s["gather"] = time.perf_counter() - t0
    return d


def _session_part(d: ReportData, t: dict[str, list[Any]] | None) -> None:
    if t is None:
        d.missing["quality"] = ("no session recording: an analysis alone does not hold the robot's force, the "
                                "detections or the session's events (pass the session's .rrd, or keep it where "
                                "the analysis' summary.json names it)")
        return
    assert d.session_rrd is not None
    from console.scan_report import scan_report

    try:
        d.scan = scan_report(d.session_rrd, table=t)
    except ValueError as exc:
        d.missing["scan"] = f"{exc}"
    start = None
    if schema.SCAN in t:
        sc = t[schema.SCAN]
        start = _scalar(_col(sc, "start_frame")[-1])
        end = _scalar(_col(sc, "end_frame")[-1])
        d.scan_state = {"start_frame": start, "end_frame": end, "complete": end is not None and end >= 0,
                        "target_force_n": _scalar(_col(sc, "target_force_n")[-1])}
    states = _texts(t.get(schema.SESSION_STATE, []))
    events = _texts(t.get(schema.SESSION_EVENTS, []))
    t_first = min((r[0] for r in states + events if math.isfinite(r[0])), default=0.0)
    lo, hi = d.scan_state.get("start_frame"), d.scan_state.get("end_frame")
    for tt, fr, _lvl, text in states:
        m = re.match(r"(\w+) -> (\w+): (.*)", text)
        if not m:
            continue
        if m.group(1) == "AUTO_SCAN" or (isinstance(lo, int) and lo >= 0 and fr is not None and fr >= lo
                                        and (not isinstance(hi, int) or hi < 0 or fr <= hi)):
            d.in_scan += m.group(2) in ("FAULT", "ESTOP")
        if m.group(2) == "FAULT":
            d.faults.append((tt - t_first, m.group(3)))
        elif m.group(2) == "ESTOP":
            d.estops.append((tt - t_first, m.group(3)))
    d.operator_pauses = sum(1 for r in events if "paused" in r[3])
    last = re.match(r"(\w+) -> (\w+)", states[-1][3]) if states else None
    if last:
        d.scan_state["final_state"] = last.group(2)
    if d.recorded_at is None and "__properties" in t:
        v = _scalar(_col(t["__properties"], "RecordingInfo:start_time")[-1])
        if isinstance(v, int | float) and v > 1e17:  # ns since the epoch
            v = v * 1e-9
        if isinstance(v, int | float) and 1e9 < v < 1e11:
            d.recorded_at = dt.datetime.fromtimestamp(float(v), tz=dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def _read_frames_csv(p: Path) -> dict[str, np.ndarray]:
    with p.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{p} holds no frames")
    return {k: np.array([float(r[k]) if r[k] not in ("", None) else np.nan for r in rows]) for k in rows[0]}


def _frames_part(d: ReportData, folder: Path | None, t: dict[str, list[Any]] | None) -> None:
    if folder is not None and (folder / "frames.csv").is_file():
        try:
            d.frames = _read_frames_csv(folder / "frames.csv")
        except (ValueError, KeyError) as exc:
            d.missing["frames"] = f"{folder / 'frames.csv'} is unreadable ({exc})"
    elif t is not None and schema.ANALYSIS_AREA in t:
        area = _per_frame(t[schema.ANALYSIS_AREA], "Scalars:scalars")
        comp = _per_frame(t.get(schema.ANALYSIS_AREA_COMPENSATED, []), "Scalars:scalars")
        imt = _per_frame(t.get(schema.ANALYSIS_IMT, []), "Scalars:scalars")
        idx = sorted(area)
        d.frames = {"frame": np.array(idx, float), "cca_area_px": np.array([area[f] for f in idx], float),
                    "cca_area_compensated_px": np.array([comp.get(f, np.nan) for f in idx], float),
                    "imt_mm": np.array([imt.get(f, np.nan) for f in idx], float),
                    "im_identified": np.array([f in imt for f in idx], float),
                    "detected": np.array([area[f] > 0 for f in idx], float)}
    need = {"imt_mm", "im_identified", "cca_area_px"}
    if d.frames is not None and not need <= d.frames.keys():
        d.missing["frames"] = (f"frames.csv lacks the columns {', '.join(sorted(need - d.frames.keys()))} (written by "
                               "another version of carotid analyze? rerun it)")
        d.frames = None
    if d.frames is None:
        d.missing.setdefault("frames", "no per-frame analysis results (frames.csv or the recording's analysis/*)")
        return
    f = d.frames
    if {"cx_px", "cy_px", "cx_compensated_px", "cy_compensated_px"} <= f.keys():
        mm = float(d.meta.get("mm_per_col") or (d.summary or {}).get("pixel_spacing_mm", {}).get("col", 0.1))
        shift = np.hypot(f["cx_px"] - f["cx_compensated_px"], f["cy_px"] - f["cy_compensated_px"]) * mm
        d.frames["shift_mm"] = shift
        over = np.nan_to_num(shift) > SWALLOW_SHIFT_MM
        eps: list[tuple[int, int, float]] = []
        i = 0
        while i < len(over):
            if over[i]:
                j = i
                while j + 1 < len(over) and over[j + 1]:
                    j += 1
                eps.append((i, j, float(np.nanmax(shift[i:j + 1]))))
                i = j + 1
            else:
                i += 1
        d.swallows = eps
    else:
        d.missing["swallows"] = "the CCA centroids before and after compensation are only in frames.csv"


def _poses_part(d: ReportData, t: dict[str, list[Any]] | None) -> None:
    if d.summary and isinstance(d.summary.get("scan"), dict) and d.summary["scan"].get("length_mm") is not None:
        d.coverage_mm = float(d.summary["scan"]["length_mm"])
    if t is None or schema.PROBE not in t:
        return
    trans = _per_frame(t[schema.PROBE], "Transform3D:translation", vector=True)
    times = _per_frame(t.get(schema.BMODE, t[schema.PROBE]), schema.TIMELINE_TIME)
    frames = sorted(trans)
    lo, hi = d.scan_state.get("start_frame"), d.scan_state.get("end_frame")
    if isinstance(lo, int) and lo >= 0:
        frames = [f for f in frames if f >= lo and (not isinstance(hi, int) or hi < 0 or f <= hi)]
    if len(frames) < 2:
        return
    p = np.array([trans[f] for f in frames], float)
    # Along the probe's main direction of travel (a scan paused and resumed may go back and forth).
    centred = p - p.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0] if np.abs(centred).max() > 1e-9 else np.zeros(3)
    if float(axis @ (p[-1] - p[0])) < 0:
        axis = -axis
    along = (p - p[0]) @ axis
    d.coverage_mm = float(along.max() - along.min())
    if d.frames is not None and len(d.frames["frame"]) == len(frames):
        d.positions_mm = along - along.min()
    ts = np.array([times.get(f, np.nan) for f in frames], float)
    if d.frames is not None and len(d.frames["frame"]) == len(frames) and np.isfinite(ts).all():
        d.times_s = ts - ts[0]
    if np.isfinite(ts).sum() > 5:
        dt_s = np.diff(ts)
        speed = np.abs(np.diff(along)) / np.where(dt_s > 0, dt_s, np.nan)
        med = float(np.nanmedian(speed))
        slow = np.nan_to_num(speed, nan=med) < PAUSE_SPEED_FRACTION * med
        pauses, i = [], 0
        while i < len(slow):
            if slow[i]:
                j = i
                while j + 1 < len(slow) and slow[j + 1]:
                    j += 1
                dur = float(ts[j + 1] - ts[i])
                if dur >= PAUSE_MIN_S and ts[j + 1] - ts[0] > SETTLE_S:  # (the probe settles first)
                    pauses.append((float(ts[i] - ts[0]), dur))
                i = j + 1
            else:
                i += 1
        d.pauses = pauses


def _truth_part(d: ReportData, a_table: dict[str, list[Any]] | None, s_table: dict[str, list[Any]] | None) -> None:
    if d.frames is None:
        d.missing["bland-altman"] = "there are no IMT measurements"
        return
    n = len(d.frames["frame"])
    for t in (a_table, s_table):
        if t is not None and schema.TRUTH in t:
            imt = _per_frame(t[schema.TRUTH], "imt_mm")
            if len(imt) >= n:
                keys = sorted(imt)[-n:] if len(imt) > n else sorted(imt)
                d.truth_imt_mm = np.array([imt[k] for k in keys], float)
                d.truth_label = "the simulator's truth (far-wall IMT along the CCA centroid's column of each frame)"
                return
    src: dict[str, Any] = d.meta["source"] if isinstance(d.meta.get("source"), dict) else {}
    if src.get("kind") == "simulated" and d.positions_mm is not None and d.session_rrd is not None:
        try:
            from device.sim.anatomy import SubjectParams

            t = s_table or {}
            trans = _per_frame(t.get(schema.PROBE, []), "Transform3D:translation", vector=True)
            start = int(d.scan_state.get("start_frame") or 0)
            ys = np.array([trans[f][1] for f in sorted(trans) if f >= start][:n], float)
            if len(ys) == n:
                d.truth_imt_mm = np.asarray(SubjectParams.from_seed(int(src["subject"])).imt_at(ys), float)
                d.truth_label = (f"the simulated subject {src['subject']}'s anatomical IMT at the probe's position "
                                 "along the neck (diastolic, before the probe's compression and the pulse: a live "
                                 "session does not log the per-frame truth)")
                return
        except Exception as exc:  # the simulator is optional for a report
            d.missing["bland-altman"] = f"the simulator's truth could not be computed ({exc})"
            return
    d.missing.setdefault("bland-altman", "no truth is known for this recording (a real patient; or a recording "
                                         "without the simulator's truth)")


def _read_png(p: Path) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    return None if img is None else np.asarray(img)


def _images_part(d: ReportData, folder: Path | None, a_table: dict[str, list[Any]] | None,
                 s_table: dict[str, list[Any]] | None) -> None:
    if folder is not None:
        if (folder / "longitudinal_overlay.png").is_file():
            d.longitudinal = _read_png(folder / "longitudinal_overlay.png")
        if (folder / "longitudinal_uncompensated.png").is_file():
            d.longitudinal_raw = _read_png(folder / "longitudinal_uncompensated.png")
    for t in (a_table, s_table):
        if d.longitudinal is None and t is not None and schema.ANALYSIS_LONGITUDINAL_OVERLAY in t:
            imgs = _images(t[schema.ANALYSIS_LONGITUDINAL_OVERLAY], "Image", static=True)
            if -1 in imgs and imgs[-1].ndim == 3:
                d.longitudinal = np.ascontiguousarray(imgs[-1][..., 2::-1])  # logged RGB; shown as BGR
    if d.longitudinal is None:
        d.missing["longitudinal"] = ("the analysis' longitudinal view is not there (no longitudinal_overlay.png "
                                     "and no analysis/longitudinal_overlay in the recording)")
    if d.longitudinal_raw is None:
        d.missing["longitudinal_raw"] = (
            "the analysis folder holds no longitudinal_uncompensated.png (analysed without it, or removed)"
            if folder is not None else "the uncompensated view is written only into the analysis folder "
            "(longitudinal_uncompensated.png), which is not beside this input")


def _volume_part(d: ReportData, folder: Path | None, t: dict[str, list[Any]] | None) -> None:
    if folder is not None and (folder / "volume.mha").is_file():
        from pipeline.volumes import read_metaimage

        try:
            vol = read_metaimage(folder / "volume.mha")
            lab = read_metaimage(folder / "volume_mask.mha").data if (folder / "volume_mask.mha").is_file() else None
            sx, sy, sz = (float(v) for v in vol.spacing_mm)
            d.volume = (np.asarray(vol.data), None if lab is None else np.asarray(lab), (sx, sy, sz),
                        "the compensated volume (volume.mha)")
            return
        except Exception as exc:
            d.missing["volume"] = f"{folder / 'volume.mha'} could not be read ({exc})"
            return
    if t is not None and schema.ANALYSIS_COMPENSATED in t and d.summary:
        imgs = _images(t[schema.ANALYSIS_COMPENSATED], "Image")
        labs = _images(t.get(schema.ANALYSIS_COMPENSATED_LUMEN, []), "SegmentationImage")
        if imgs:
            keys = sorted(imgs)
            data = np.stack([imgs[k] for k in keys], axis=1)  # (z rows, y frames, x cols)
            lab = (np.stack([labs.get(k, np.zeros_like(imgs[k])) for k in keys], axis=1)
                   if labs else None)
            sp = d.summary.get("volume", {}).get("spacing_mm_xyz") or [0.1, 0.1, 0.1]
            d.volume = (data, lab, (float(sp[0]), float(sp[1]), float(sp[2])),
                        "the compensated frames stacked along the scan (from the recording; the reconstructed "
                        "volume itself is volume.mha in the analysis folder)")
            return
    d.missing["volume"] = "no volume: neither volume.mha (analysis folder) nor compensated frames in the recording"


def _versions_part(d: ReportData) -> None:
    from console.cli import _version

    v = d.versions
    v["carotid (this report)"] = _version()
    if d.meta.get("software_version"):
        v["carotid (the session)"] = str(d.meta["software_version"])
    import pipeline

    weights = Path(pipeline.__file__).parent / "models" / "weights"  # (pipeline.models would import torch)
    for kind in ("segmenter", "detector"):
        try:
            v[f"{kind} weights (shipped)"] = str(_weights_info(weights / f"{kind}.pt").get("version", "?"))
        except Exception as exc:
            v[f"{kind} weights (shipped)"] = f"unreadable ({type(exc).__name__})"
    if d.summary:
        v["CCA masks of the analysis"] = str(d.summary.get("mask_source", "?"))
        v["optical flow"] = str(d.summary.get("compensation", {}).get("flow", "?"))
        models = d.summary.get("models")
        if isinstance(models, dict):
            for k, val in models.items():
                v[f"{k} (the analysis)"] = str(val)
        else:
            v["note"] = ("the analysis' summary does not record which weights made its masks; the weights above "
                         "are those installed now")
    from importlib.metadata import PackageNotFoundError, version

    for pkg in ("rerun-sdk", "numpy", "opencv-contrib-python-headless", "matplotlib"):
        with contextlib.suppress(PackageNotFoundError):
            v[pkg] = version(pkg)
    v["python"] = platform.python_version()


# ----------------------------------------------------------------------------------------------- figures
def _mpl() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _fig_png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, pil_kwargs={"compress_level": 3})
    _mpl().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img_png(img: np.ndarray, max_width: int = 1100) -> str:
    import cv2

    if img.shape[1] > max_width:
        h = round(img.shape[0] * max_width / img.shape[1])
        img = cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("could not encode an image as PNG (report it)")
    return base64.b64encode(buf.tobytes()).decode("ascii")


def artery_rows(img: np.ndarray, mm_per_px: float, margin_mm: float = 4.0) -> tuple[int, int] | None:
    """The rows (first, end) of an overlay view (BGR) around its coloured outlines (lumen, intima-media, ROIs)
    with ``margin_mm`` above and below: the deep, dark half of the view says nothing. None without outlines."""
    if img.ndim != 3:
        return None
    c = img.astype(np.int16)
    coloured = (np.abs(c[..., 0] - c[..., 1]) + np.abs(c[..., 1] - c[..., 2])) > 60
    rows = np.flatnonzero(coloured.sum(axis=1) >= max(3, img.shape[1] // 50))
    if rows.size == 0:
        return None
    m = round(margin_mm / mm_per_px) if mm_per_px > 0 else 0
    return max(int(rows[0]) - m, 0), min(int(rows[-1]) + m + 1, img.shape[0])


def _imt_quality(f: dict[str, np.ndarray]) -> np.ndarray:
    """Per frame: 0 no CCA, 1 rejected (no identifiable intima-media), 2 variable, 3 consistent."""
    imt = np.where(f["im_identified"] > 0, f["imt_mm"], np.nan)
    q = np.where(np.nan_to_num(f.get("detected", np.ones(len(imt)))) > 0, 1, 0)
    for i in (int(k) for k in np.flatnonzero(np.isfinite(imt))):
        nb = np.delete(imt[max(i - 3, 0): i + 4], min(i, 3))  # its neighbours, itself left out
        nb = nb[np.isfinite(nb)]
        dev = abs(imt[i] - float(np.median(nb))) if nb.size else 0.0
        q[i] = 3 if dev <= CONSISTENT_MM else 2
    return q


QUALITY_NAMES = {3: "measured, consistent with its neighbours", 2: "measured, variable",
                 1: "rejected: intima-media not identifiable", 0: "no CCA found"}
QUALITY_COLOURS = {3: "#2a9d4b", 2: "#e09a1a", 1: "#c0392b", 0: "#888888"}


def _imt_figure(d: ReportData, q: np.ndarray) -> str:
    plt = _mpl()
    f = d.frames
    assert f is not None
    x = np.arange(len(q), dtype=float)  # (the probe's position need not grow monotonically: a resumed scan)
    imt = np.where(f["im_identified"] > 0, f["imt_mm"], np.nan)
    fig, ax = plt.subplots(figsize=(10.5, 3.6))
    ok = np.isfinite(imt)
    if ok.any():
        m, sd = float(np.nanmean(imt)), float(np.nanstd(imt))
        ax.axhspan(m - sd, m + sd, color="#2a9d4b", alpha=0.10, lw=0)
        ax.axhline(m, color="#2a9d4b", lw=1, ls="--", label=f"mean {m:.2f} mm")
    if d.truth_imt_mm is not None and len(d.truth_imt_mm) == len(q):
        ax.plot(x, d.truth_imt_mm, color="#555555", lw=1, label="truth")
    for k in (3, 2):
        sel = q == k
        if sel.any():
            ax.plot(x[sel], imt[sel], "o", ms=3.5, color=QUALITY_COLOURS[k], label=QUALITY_NAMES[k])
    lo = float(np.nanmin(imt)) if ok.any() else 0.0
    for k in (1, 0):
        sel = q == k
        if sel.any():
            ax.plot(x[sel], np.full(sel.sum(), lo - 0.08), "|", ms=9, color=QUALITY_COLOURS[k], label=QUALITY_NAMES[k])
    ax.set_xlabel("frame of the scan")
    ax.set_ylabel("IMT, mm")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    fig.subplots_adjust(left=0.065, right=0.99, top=0.97, bottom=0.3)  # (fixed: tight_layout draws twice)
    return _fig_png(fig)


def _area_figure(d: ReportData) -> str:
    plt = _mpl()
    f = d.frames
    assert f is not None
    mm2 = float(d.meta.get("mm_per_row") or 0.1) * float(d.meta.get("mm_per_col") or 0.1)
    if not d.meta and d.summary:
        ps = d.summary.get("pixel_spacing_mm", {})
        mm2 = float(ps.get("row", 0.1)) * float(ps.get("col", 0.1))
    rate = float(d.meta.get("frame_rate_hz") or 0.0)
    if d.times_s is not None:  # the frames' own times (a live scan's rate is not always the nominal one)
        x = d.times_s
    else:
        x = np.arange(len(f["frame"])) / rate if rate > 0 else np.arange(len(f["frame"]), dtype=float)
    fig, ax = plt.subplots(figsize=(10.5, 3.0))
    a0 = np.where(f["cca_area_px"] > 0, f["cca_area_px"], np.nan) * mm2
    ax.plot(x, a0, color="#d9534f", lw=1.2, label="before compensation (the segmented CCA)")
    if "cca_area_compensated_px" in f:
        ax.plot(x, f["cca_area_compensated_px"] * mm2, color="#1f77b4", lw=1.8, label="after compensation")
    for i, j, _peak in d.swallows or []:
        ax.axvspan(x[i] - 0.5 * (x[1] - x[0] if len(x) > 1 else 1), x[j], color="#f0ad4e", alpha=0.25, lw=0)
    ax.set_xlabel("time from the scan's start, s" if rate > 0 or d.times_s is not None else "frame of the scan")
    ax.set_ylabel("CCA area, mm²")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.subplots_adjust(left=0.065, right=0.99, top=0.96, bottom=0.16)
    return _fig_png(fig)


def _bland_altman_figure(d: ReportData) -> tuple[str, Any]:
    from pipeline.metrics import bland_altman, bland_altman_axes

    plt = _mpl()
    f = d.frames
    assert f is not None and d.truth_imt_mm is not None
    pred = np.where(f["im_identified"] > 0, f["imt_mm"], np.nan)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    bland_altman_axes(ax, {"measured frames": (pred, d.truth_imt_mm)}, title="IMT against the truth")
    fig.subplots_adjust(left=0.14, right=0.98, top=0.93, bottom=0.13)
    return _fig_png(fig), bland_altman(pred, d.truth_imt_mm)


def _volume_figure(d: ReportData) -> str:
    plt = _mpl()
    assert d.volume is not None
    data, lab, (sx, sy, sz), _what = d.volume
    nz, ny, nx = data.shape
    lumen = (lab == schema.CLASS_LUMEN) if lab is not None else None
    if lumen is not None and lumen.any():
        zz, yy, xx = (round(float(v)) for v in np.argwhere(lumen).mean(axis=0))
    else:
        zz, yy, xx = nz // 2, ny // 2, nx // 2
    views = [
        ("transverse (across the artery)", data[:, yy, :], None if lumen is None else lumen[:, yy, :],
         (0, nx * sx, nz * sz, 0), "lateral, mm", "depth, mm"),
        ("longitudinal (along the artery)", data[:, :, xx], None if lumen is None else lumen[:, :, xx],
         (0, ny * sy, nz * sz, 0), "along the scan, mm", "depth, mm"),
        ("coronal (at the artery's depth)", data[zz, :, :].T, None if lumen is None else lumen[zz, :, :].T,
         (0, ny * sy, nx * sx, 0), "along the scan, mm", "lateral, mm"),
    ]
    widths = [v[3][1] - v[3][0] for v in views]
    fig, axes = plt.subplots(1, 3, figsize=(10.5, 3.6), gridspec_kw={"width_ratios": widths})
    import cv2

    for ax, (title, img, mask, ext, xl, yl) in zip(axes, views, strict=True):
        # At most 320 px a side: the figure shows each slice at about that size (and drawing is 4x faster).
        k = min(1.0, 320.0 / max(img.shape))
        if k < 1.0:
            size = (max(round(img.shape[1] * k), 1), max(round(img.shape[0] * k), 1))
            img = cv2.resize(np.ascontiguousarray(img), size, interpolation=cv2.INTER_AREA)
            if mask is not None:
                mask = cv2.resize(np.ascontiguousarray(mask, dtype=np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        ax.imshow(img, cmap="gray", extent=ext, aspect="equal", vmin=0, vmax=255, interpolation="nearest")
        if mask is not None and mask.any():
            ax.contour(np.linspace(ext[0], ext[1], mask.shape[1]), np.linspace(ext[3], ext[2], mask.shape[0]),
                       mask.astype(float), levels=[0.5], colors=["#ff5a3c"], linewidths=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xl, fontsize=8)
        ax.set_ylabel(yl, fontsize=8)
        ax.tick_params(labelsize=7)
    fig.subplots_adjust(left=0.05, right=0.995, top=0.92, bottom=0.13, wspace=0.22)
    return _fig_png(fig)


# ----------------------------------------------------------------------------------------------- the page
CSS = """
body{font-family:'DejaVu Sans',Helvetica,Arial,sans-serif;max-width:1120px;margin:18px auto;color:#222;
font-size:14px;line-height:1.35;padding:0 12px}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;border-bottom:2px solid #6e46a0;padding-bottom:2px;margin:22px 0 8px}
.sub{color:#555}.glance{display:flex;gap:10px;flex-wrap:wrap;margin:12px 0}
.card{border:1px solid #ccc;border-radius:6px;padding:8px 12px;min-width:160px;background:#fafafa}
.card b{display:block;font-size:20px}.ok{color:#2a7a3b}.warn{color:#b5651d}.bad{color:#b02a2a}
table{border-collapse:collapse;margin:4px 0}td,th{border:1px solid #ddd;padding:3px 8px;text-align:left;font-size:13px}
th{background:#f2eef8}.na{color:#8a5a00;background:#fff7e6;border-left:4px solid #e0a030;padding:4px 8px;margin:6px 0}
img{max-width:100%;display:block}figure{margin:8px 0;break-inside:avoid}figcaption{font-size:12px;color:#555}
.pair{display:flex;gap:10px}.pair figure{flex:1}section{break-inside:auto}
@page{size:A4;margin:12mm}
@media print{body{margin:0;max-width:none;font-size:12px}h2{break-after:avoid}table,figure,section{break-inside:avoid}}
"""


def _na(what: str, why: str) -> str:
    return f'<p class="na">{html.escape(what)}: not available because {html.escape(why)}.</p>'


def _fmt(v: Any, spec: str = ".2f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:{spec}}{unit}"


def _rows(items: list[tuple[str, str]]) -> str:
    return "<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{v}</td></tr>" for k, v in items) + "</table>"


def _goal(v: float | None, goal: float) -> str:
    if v is None or not math.isfinite(v):
        return ""
    return ' <span class="ok">(goal met)</span>' if v <= goal else ' <span class="bad">(above the goal)</span>'


def render_html(d: ReportData) -> str:
    """The page (a str of HTML with every image inline)."""
    t0 = time.perf_counter()
    e = html.escape
    s = d.summary or {}
    parts: list[str] = []
    subject = d.meta.get("subject_id") or (s.get("input") and Path(str(s["input"])).stem) or d.input.stem
    src: dict[str, Any] = d.meta["source"] if isinstance(d.meta.get("source"), dict) else {}
    session_name = (d.session_rrd or d.input).name
    scan_info: dict[str, Any] = s["scan"] if isinstance(s.get("scan"), dict) else {}
    complete = d.scan_state.get("complete", scan_info.get("complete"))
    imt = s.get("imt_mm") or {}
    f = d.frames
    q = _imt_quality(f) if f is not None else None
    imt_vals = (np.where(f["im_identified"] > 0, f["imt_mm"], np.nan) if f is not None else np.array([]))
    imt_max = float(np.nanmax(imt_vals)) if np.isfinite(imt_vals).any() else None

    # ---- header and at a glance
    parts.append(f"<h1>Carotid ultrasound report: {e(str(subject))}</h1>")
    parts.append(f'<p class="sub">session {e(session_name)}'
                 f"{' · recorded ' + e(d.recorded_at) if d.recorded_at else ''}"
                 f" · report made {dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} from {e(d.input_kind)} "
                 f"<code>{e(str(d.input))}</code></p>")
    cards = []
    if imt.get("mean") is not None:
        cards.append(f'<div class="card">IMT (far wall)<b>{imt["mean"]:.2f} ± {_fmt(imt.get("sd"))} mm</b>'
                     f"max {_fmt(imt_max)} mm · {imt.get('count', 0)} of {s.get('frames', '?')} frames</div>")
    else:
        cards.append('<div class="card">IMT<b>–</b>not measured</div>')
    if d.scan is not None:
        good = d.scan.force_rms_n <= 0.5 and d.scan.centre_rms_mm <= 1.0
        cards.append(f'<div class="card">scan quality<b class="{"ok" if good else "warn"}">'
                     f"{'good' if good else 'check'}</b>force RMS {_fmt(d.scan.force_rms_n)} N · centring RMS "
                     f"{_fmt(d.scan.centre_rms_mm)} mm</div>")
    if complete is not None:
        cards.append(f'<div class="card">scan<b class="{"ok" if complete else "bad"}">'
                     f"{'complete' if complete else 'INCOMPLETE'}</b>{_fmt(d.coverage_mm, '.1f')} mm covered</div>")
    if d.session_rrd is not None:
        n_f = len(d.faults) + len(d.estops)
        cls = "bad" if d.in_scan else ("warn" if n_f else "ok")
        cards.append(f'<div class="card">faults / e-stops<b class="{cls}">{len(d.faults)} / {len(d.estops)}</b>'
                     f"in the session, {d.in_scan} during the scan</div>")
    parts.append('<div class="glance">' + "".join(cards) + "</div>")

    # ---- subject and session
    items = [("subject", e(str(subject))),
             ("source", e(f"simulated subject {src.get('subject')}" if src.get("kind") == "simulated"
                          else str(src.get("kind") or "not recorded")))]
    if d.session_rrd is not None:
        items.append(("session recording", f"<code>{e(str(d.session_rrd))}</code>"))
    if d.folder is not None:
        items.append(("analysis folder", f"<code>{e(str(d.folder))}</code>"))
    if d.scan_state.get("final_state"):
        items.append(("last state recorded", e(str(d.scan_state["final_state"]))
                      + (" (the session was still going on when the report was made)"
                         if d.scan_state["final_state"] == "ANALYZE" else "")))
    if d.meta.get("mm_per_row"):
        items.append(("image", e(f"{d.meta.get('cols')} x {d.meta.get('rows')} px, {d.meta['mm_per_col']} x "
                                 f"{d.meta['mm_per_row']} mm/px, {d.meta.get('frame_rate_hz', '?')} frames/s")))
    parts.append('<section id="subject"><h2>Subject and session</h2>' + _rows(items) + "</section>")

    # ---- scan quality
    sec = ['<section id="quality"><h2>Scan quality</h2>']
    items = []
    if d.scan is not None:
        sr = d.scan
        items += [
            ("contact force error", f"RMS {_fmt(sr.force_rms_n, '.2f')} N{_goal(sr.force_rms_n, 0.5)}, max "
                                    f"{_fmt(sr.force_max_n, '.2f')} N{_goal(sr.force_max_n, 1.0)} (target "
                                    f"{sr.target_force_n:.2f} N; {sr.force_samples} samples after "
                                    f"{sr.settle_s:.0f} s settling)"),
            ("CCA centring error", f"RMS {_fmt(sr.centre_rms_mm)} mm{_goal(sr.centre_rms_mm, 1.0)}, max "
                                   f"{_fmt(sr.centre_max_mm)} mm (horizontal, box centre to x_desire)"),
            ("CCA detected", f"{100 * sr.detected_fraction:.1f} % of the frames the detector ran on"),
        ]
    elif "quality" not in d.missing:
        items.append(("force and centring", _na("force and centring errors", d.missing.get("scan", "no scan"))))
    n_frames = s.get("frames", len(f["frame"]) if f is not None else None)
    items.append(("frames analysed", e(str(n_frames)) if n_frames is not None else "–"))
    if complete is not None:
        items.append(("scan", "complete" if complete else '<span class="bad">INCOMPLETE: the session stopped during '
                      "the scan; the results cover the part recorded</span>"))
    items.append(("coverage", f"{d.coverage_mm:.1f} mm of probe travel along the neck" if d.coverage_mm is not None
                  else _na("coverage", "no probe poses and no scan length in the summary")))
    if d.swallows is not None:
        sw = ", ".join(f"frames {i}–{j} (shift {p:.1f} mm)" for i, j, p in d.swallows) or "none"
        items.append(("swallows / patient motion", f"{len(d.swallows)}: {e(sw)} (CCA displaced more than "
                      f"{SWALLOW_SHIFT_MM} mm from its course; compensated)"))
    else:
        items.append(("swallows / patient motion", _na("swallow detection", d.missing.get("swallows", "no data"))))
    if d.session_rrd is not None:
        pauses = d.pauses or []
        txt = ", ".join(f"at {a:.1f} s for {b:.1f} s" for a, b in pauses) or "none"
        items.append(("pauses", e(f"{len(pauses)} (probe still for >= {PAUSE_MIN_S} s after the first {SETTLE_S:g} s "
                                  f"of settling: {txt}); {d.operator_pauses} by the operator")))
        if d.faults or d.estops:
            counts: dict[str, int] = {}
            for _t, r in d.faults + [(t, "E-STOP: " + r) for t, r in d.estops]:
                key = re.sub(r"/tmp/\S+", "…", r)[:240]
                counts[key] = counts.get(key, 0) + 1
            items.append((f"faults ({d.in_scan} during the scan)", "<ul style='margin:0;padding-left:18px'>" + "".join(
                f"<li>{e(k)}{f' (x{c})' if c > 1 else ''}</li>" for k, c in counts.items()) + "</ul>"))
        else:
            items.append(("faults", '<span class="ok">none</span>'))
    sec.append(_rows(items))
    if "quality" in d.missing:
        sec.append(_na("force, centring, pauses and faults", d.missing["quality"]))
    parts.append("".join(sec) + "</section>")

    # ---- IMT
    sec = ['<section id="imt"><h2>Intima-media thickness (far wall, transverse frames)</h2>']
    if f is not None and q is not None and d.summary is not None:
        measured = np.flatnonzero(q >= 2)
        if measured.size:
            a, b = int(measured[0]), int(measured[-1])
            if d.positions_mm is not None:
                seg = (f"frames {a}–{b} of the scan, {d.positions_mm[a]:.1f}–{d.positions_mm[b]:.1f} mm along it "
                       f"({abs(d.positions_mm[b] - d.positions_mm[a]):.1f} mm)")
            else:
                sy = (s.get("volume", {}).get("spacing_mm_xyz") or [0, 0, 0])[1]
                seg = f"frames {a}–{b} of the scan (about {(b - a) * sy:.1f} mm at the median frame step)"
        else:
            seg = "none"
        counts_q = {k: int((q == k).sum()) for k in (3, 2, 1, 0)}
        items = [("mean ± SD", f"<b>{_fmt(imt.get('mean'), '.3f')} ± {_fmt(imt.get('sd'), '.3f')} mm</b>"),
                 ("median / max", f"{_fmt(imt.get('median'), '.3f')} / {_fmt(imt_max, '.3f')} mm"),
                 ("longitudinal view", f"{_fmt(s.get('imt_longitudinal_mm'), '.3f')} mm (median thickness of "
                                       "the resliced band)"),
                 ("measured segment", e(seg)),
                 ("quality of each measurement", ", ".join(
                     f'<span style="color:{QUALITY_COLOURS[k]}">■</span> {e(QUALITY_NAMES[k])}: {counts_q[k]}'
                     for k in (3, 2, 1, 0)))]
        sec.append(_rows(items))
        summ = d.summary or {}
        cfg = summ.get("config") or {}
        pooled = ""
        frames_, window = cfg.get("profile_frames"), cfg.get("profile_window_mm")
        if (summ.get("mask_source") not in ("truth", "given", None) and isinstance(frames_, int) and frames_ > 0
                and isinstance(window, (int, float))):  # summaries before 2026-12-18 say nothing: per frame
            pooled = (f" Each frame was measured on its far-wall profile averaged with those of up to {frames_} "
                      f"frames either side within {float(window):g} mm of scan (its speckle averaged out; the wall "
                      "does not change over that distance).")
        sec.append(f'<figure><img alt="IMT per frame" src="data:image/png;base64,{_imt_figure(d, q)}">'
                   "<figcaption>IMT of every frame (mean ± SD shaded); rejected frames and frames without a CCA "
                   f"are ticks at the bottom. Consistent: within {CONSISTENT_MM} mm of the median of its measured "
                   f"neighbours (3 frames either side).{e(pooled)}</figcaption></figure>")
    else:
        sec.append(_na("IMT", d.missing.get("analysis", d.missing.get("frames", "there is no analysis"))))
    parts.append("".join(sec) + "</section>")

    # ---- longitudinal view
    sec = ['<section id="longitudinal"><h2>Longitudinal view (compensated, and without compensation)</h2>']
    figs = []
    row_mm = float((s.get("pixel_spacing_mm") or {}).get("row") or d.meta.get("mm_per_row") or 0.1)
    # The same rows of both views (they are reslices of the same grid), so that they compare line by line.
    found = [artery_rows(v, row_mm) for v in (d.longitudinal, d.longitudinal_raw) if v is not None]
    spans = [sp for sp in found if sp is not None]
    same = (d.longitudinal is None or d.longitudinal_raw is None
            or d.longitudinal.shape[0] == d.longitudinal_raw.shape[0])
    span = (min(a for a, _ in spans), max(b for _, b in spans)) if spans and same else None

    def crop(img: np.ndarray) -> np.ndarray:
        sp = span if span is not None else artery_rows(img, row_mm)
        return img if sp is None else img[sp[0]:sp[1]]

    for img, alt, caption in (
            (d.longitudinal, "longitudinal view with the intima-media",
             "motion-compensated, resliced through the CCA: intima-media green, lumen blue, the smoothed ROIs orange"),
            (d.longitudinal_raw, "longitudinal view without compensation",
             "the same reslice of the uncompensated frames (the paper's Fig. 6c against 6d)")):
        if img is not None:
            figs.append(f'<figure><img alt="{alt}" src="data:image/png;base64,'
                        f'{_img_png(crop(img), 560)}"><figcaption>{e(caption)}</figcaption></figure>')
    if figs:
        sec.append('<div class="pair">' + "".join(figs) + "</div>")
    if d.longitudinal is None:
        sec.append(_na("longitudinal view", d.missing["longitudinal"]))
    if d.longitudinal_raw is None:
        sec.append(_na("uncompensated longitudinal view", d.missing["longitudinal_raw"]))
    parts.append("".join(sec) + "</section>")

    # ---- CCA area
    sec = ['<section id="area"><h2>CCA area per frame, before and after compensation</h2>']
    if f is not None:
        comp = s.get("compensation", {})
        removed = comp.get("cardiac_power_removed")
        sec.append(f'<figure><img alt="CCA area" src="data:image/png;base64,{_area_figure(d)}"><figcaption>'
                   "the pulse, breathing and swallows (shaded) change the segmented area; the compensation keeps "
                   "the artery's slow course"
                   + (f"; {100 * removed:.1f} % of the cardiac-band power removed" if removed is not None else "")
                   + (f"; flow {e(str(comp.get('flow')))}, flow Dice {comp['flow_dice_median']:.3f}"
                      if comp.get("flow_dice_median") is not None else "") + "</figcaption></figure>")
    else:
        sec.append(_na("CCA area", d.missing.get("frames", d.missing.get("analysis", "no analysis"))))
    parts.append("".join(sec) + "</section>")

    # ---- Bland-Altman
    sec = ['<section id="bland-altman"><h2>Agreement with the truth (Bland-Altman)</h2>']
    if d.truth_imt_mm is not None and f is not None:
        png, ba = _bland_altman_figure(d)
        sec.append(f'<figure><img alt="Bland-Altman" style="max-width:640px" src="data:image/png;base64,{png}">'
                   f"<figcaption>measured IMT against {e(d.truth_label)}: bias {_fmt(ba.bias, '+.3f')} mm, 95 % "
                   f"limits {_fmt(ba.lower, '+.3f')} to {_fmt(ba.upper, '+.3f')} mm over {ba.diff.size} frames"
                   "</figcaption></figure>")
    else:
        sec.append(_na("Bland-Altman plot", d.missing.get("bland-altman", "no truth")))
    parts.append("".join(sec) + "</section>")

    # ---- volume
    sec = ['<section id="volume"><h2>3-D volume</h2>']
    if d.volume is not None:
        data, _lab, sp, what = d.volume
        vol = s.get("volume", {})
        sec.append(f'<figure><img alt="volume slices" src="data:image/png;base64,{_volume_figure(d)}">'
                   f"<figcaption>three orthogonal slices through the lumen's centre of {e(what)}; "
                   f"{data.shape[2]} x {data.shape[1]} x {data.shape[0]} voxels of {sp[0]:.2f} x {sp[1]:.2f} x "
                   f"{sp[2]:.2f} mm; the lumen outlined"
                   + (f"; compensated lumen volume {vol['lumen_volume_mm3']:.0f} mm³"
                      if vol.get("lumen_volume_mm3") is not None else "") + "</figcaption></figure>")
    else:
        sec.append(_na("volume view", d.missing.get("volume", "no volume")))
    parts.append("".join(sec) + "</section>")

    # ---- versions
    d.timings_s["render"] = time.perf_counter() - t0
    parts.append('<section id="versions"><h2>Software and models</h2>'
                 + _rows([(k, e(v)) for k, v in d.versions.items()]) + "</section>")
    body = "\n".join(parts)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>Carotid report: '
            f"{e(str(subject))}</title><style>{CSS}</style></head><body>\n{body}\n</body></html>\n")


def default_output(path: Path, data: ReportData) -> Path:
    """``report.html`` in the analysis folder (an analysis folder or a session's), else beside the input."""
    if data.folder is not None:
        return data.folder / "report.html"
    return path.with_name(path.stem + "_report.html")


def build_report(path: str | Path, out: str | Path | None = None) -> tuple[Path, ReportData]:
    """Gather, render and write the page atomically; returns (the page, its data with timings)."""
    path = Path(path)
    t0 = time.perf_counter()
    data = gather(path)
    text = render_html(data)
    target = Path(out) if out is not None else default_output(path, data)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(target)
    data.timings_s["total"] = time.perf_counter() - t0
    return target, data


# ----------------------------------------------------------------------------------------------- PDF
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


def find_chromium() -> str | None:
    """A headless-capable Chromium on PATH, or None."""
    for name in CHROMIUM_NAMES:
        exe = shutil.which(name)
        if exe:
            return exe
    return None


def chromium_command(exe: str, *args: str) -> list[str]:
    """Chromium headless with the flags a container needs (no sandbox as root, no GPU, no first-run)."""
    return [exe, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
            "--disable-dev-shm-usage", "--hide-scrollbars", *args]


def html_to_pdf(page: Path, pdf: Path, *, timeout_s: float = 60.0,
                runner: Callable[..., Any] = subprocess.run) -> Path:
    """Print ``page`` to ``pdf`` with headless Chromium (the same rendering as on screen)."""
    exe = find_chromium()
    if exe is None:
        raise RuntimeError("--pdf needs a Chromium browser on PATH (none of " + ", ".join(CHROMIUM_NAMES)
                           + " found): install one, e.g. `apt-get install chromium`, or print the HTML page from "
                           "any browser")
    pdf = pdf.resolve()
    tmp = pdf.with_name(f".{pdf.name}.tmp")
    cmd = chromium_command(exe, "--no-pdf-header-footer", f"--print-to-pdf={tmp}", page.resolve().as_uri())
    try:
        res = runner(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"{exe} did not print the page within {timeout_s:.0f} s") from None
    if res.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0 or tmp.read_bytes()[:5] != b"%PDF-":
        tail = (res.stderr or "").strip().splitlines()[-1:] or ["no output"]
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"{exe} could not print {page} to PDF (exit {res.returncode}: {tail[0]})")
    tmp.replace(pdf)
    return pdf
