"""Batch re-analysis of a study on Dask distributed (``carotid batch analyze`` / ``compare``; ``docs/batch.md``).

Each input (a recording, a sweep folder, a PLUS sequence, a DICOM cine loop) is one task. A task runs
``carotid analyze`` itself (``console.commands.analyze.run``: the same argument parser, the same code) into a
temporary folder ``DIR/.batch-tmp-<name>-<random>/`` and, when every output is written, adds ``batch.json``
(what made it: software, model and settings, seconds, peak memory) and renames the folder to ``DIR/<name>/``:
a half-written folder never carries the name that marks it done. Tasks run on the workers; where the inputs
and DIR lie on a file system every worker sees, nothing but the task's description and a small result dict
travel through the scheduler.

The client (this process) expands the inputs, skips those already complete with the same identity, submits
the rest, retries a task whose worker was lost (up to ``retries`` times; never one whose input failed: a
corrupt file fails again), cancels a task past its time limit and restarts its worker, and rewrites
``DIR/study.csv`` (and ``study.parquet`` where pyarrow is importable) after every finished task.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import hashlib
import io
import json
import logging
import math
import os
import shutil
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

RECORD = "batch.json"
SCAN_QUALITY = "scan_quality.json"
"""Beside a session recording's results: ``carotid scan-report``'s figures (force and centring errors)."""
"""Written into each finished output folder, last, before the rename: what made it (see :func:`identity`)."""
TMP_PREFIX = ".batch-tmp-"
OLD_PREFIX = ".batch-old-"
LOCK = ".batch.lock"
STUDY_CSV = "study.csv"
STUDY_PARQUET = "study.parquet"
INPUT_SUFFIXES = (".rrd", ".mha", ".mhd", ".dcm")
"""Files taken as inputs when a folder of inputs is given (a sweep folder is one with ``meta.json``)."""

STUDY_COLUMNS = (
    "name", "input", "subject", "status", "error", "reused", "imt_mean_mm", "imt_sd_mm", "imt_max_mm",
    "imt_frames", "lumen_volume_mm3", "frames", "cca_frames", "coverage", "positive_share", "flow_dice_median",
    "compensation_frames_used", "cardiac_power_removed", "scan_complete", "force_rms_n", "force_max_n",
    "centre_rms_mm", "centre_max_mm", "mask_source", "software_version", "pipeline_digest",
    "models", "attempts", "worker", "seconds", "peak_mb",
)
"""Columns of ``study.csv`` (``docs/batch.md``)."""

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_TIMEOUT = "timed out"
STATUS_LOST = "lost worker"
STATUS_NOT_RUN = "not run"


class BatchError(ValueError):
    """A problem with the batch's inputs or output folder that the user can fix (one clear line)."""


# --- inputs -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BatchInput:
    path: Path
    name: str
    plus_config: Path | None = None


def _is_sweep_folder(p: Path) -> bool:
    return p.is_dir() and (p / "meta.json").is_file()


def _inputs_in(folder: Path, skip: Path | None) -> list[Path]:
    found: list[Path] = []
    for child in sorted(folder.iterdir()):
        if child.name.startswith(".") or (skip is not None and child.resolve() == skip):
            continue
        if _is_sweep_folder(child):
            found.append(child)
        elif child.is_dir():
            if (child / RECORD).exists() or (child / "summary.json").exists():
                continue  # an analysis output folder, not an input
            found.extend(_inputs_in(child, skip))
        elif child.suffix.lower() in INPUT_SUFFIXES:
            found.append(child)
    return found


def expand_inputs(items: Sequence[str | Path], *, out_dir: Path | None = None,
                  plus_config: Path | None = None) -> list[BatchInput]:
    """The inputs named by ``items`` (files, sweep folders, folders of them, glob patterns), each once, with
    unique output names (the file or folder stem; the parent folder's name joined in where two collide).
    A PLUS ``.mha`` gets ``plus_config`` or, without one, an ``.xml`` of the same stem beside it."""
    skip = out_dir.resolve() if out_dir is not None else None
    paths: list[Path] = []
    for item in items:
        text = str(item)
        p = Path(text)
        if p.exists():
            if p.is_dir() and not _is_sweep_folder(p):
                inside = _inputs_in(p, skip)
                if not inside:
                    raise BatchError(f"{p} is neither a sweep folder (no meta.json) nor a folder holding sweeps, "
                                     f"recordings or PLUS files ({', '.join(INPUT_SUFFIXES)})")
                paths.extend(inside)
            else:
                paths.append(p)
        elif glob.has_magic(text):
            matches = sorted(Path(m) for m in glob.glob(text, recursive=True))
            if not matches:
                raise BatchError(f"{text} matches no file or folder")
            for m in matches:
                if m.is_dir() and not _is_sweep_folder(m):
                    paths.extend(_inputs_in(m, skip))
                else:
                    paths.append(m)
        else:
            raise BatchError(f"{text} does not exist; give recordings (.rrd), sweep folders, PLUS .mha files or "
                             "folders or globs of them")
    unique: list[Path] = []
    seen: set[Path] = set()
    for p in paths:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            unique.append(p)
    if not unique:
        raise BatchError("no inputs to analyse")
    stems = [p.stem if p.is_file() else p.name for p in unique]
    names = list(stems)
    for i, p in enumerate(unique):
        if stems.count(stems[i]) > 1:
            names[i] = f"{p.resolve().parent.name}_{stems[i]}"
    for i in range(len(names)):  # still equal (same parent name too): number them
        if names.count(names[i]) > 1:
            dup = [j for j in range(len(names)) if names[j] == names[i]]
            for k, j in enumerate(dup):
                names[j] = f"{names[j]}_{k + 1}"
    out = []
    for p, name in zip(unique, names, strict=True):
        cfg = plus_config
        if cfg is None and p.suffix.lower() in (".mha", ".mhd") and p.with_suffix(".xml").is_file():
            cfg = p.with_suffix(".xml")
        out.append(BatchInput(p, name, cfg if p.suffix.lower() in (".mha", ".mhd") else None))
    return out


# --- what made an output ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class AnalyzeSettings:
    """The ``carotid analyze`` options a batch passes to every task (the same names and meanings)."""

    masks: str = "model"
    flow: str = "dis"
    cutoff_hz: float | None = None
    slice_mm: float | None = None
    paper_roi: bool = False
    rrd: bool = True
    frame_spacing_mm: float | None = None

    def argv(self, inp: BatchInput, out: Path) -> list[str]:
        """``carotid analyze`` arguments for one input."""
        a = [str(inp.path), "--out", str(out), "--masks", self.masks, "--flow", self.flow]
        if self.cutoff_hz is not None:
            a += ["--cutoff-hz", repr(self.cutoff_hz)]
        if self.slice_mm is not None:
            a += ["--slice-mm", repr(self.slice_mm)]
        if self.paper_roi:
            a.append("--paper-roi")
        if not self.rrd:
            a.append("--no-rrd")
        if inp.plus_config is not None:
            a += ["--plus-config", str(inp.plus_config)]
        if self.frame_spacing_mm is not None:
            a += ["--frame-spacing-mm", repr(self.frame_spacing_mm)]
        return a

    def as_dict(self, inp: BatchInput) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("masks", "flow", "cutoff_hz", "slice_mm", "paper_roi", "rrd",
                                            "frame_spacing_mm")}
        d["plus_config"] = _file_digest(inp.plus_config) if inp.plus_config is not None else None
        return d


def _file_digest(p: Path) -> str:
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()[:16]
    except OSError:
        return f"unreadable:{p}"


_DIGEST: dict[str, str] = {}


def pipeline_digest() -> str:
    """SHA-256 (16 hex) of the analysis code (``pipeline/*.py`` and ``console/commands/analyze.py``): the
    package version alone does not change with every edit, this does."""
    if "d" not in _DIGEST:
        import console.commands.analyze as analyze_cmd
        import pipeline

        h = hashlib.sha256()
        root = Path(pipeline.__file__).parent
        for f in sorted([*root.rglob("*.py"), Path(analyze_cmd.__file__)]):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        _DIGEST["d"] = h.hexdigest()[:16]
    return _DIGEST["d"]


def software_version() -> str:
    from console.cli import _version

    return str(_version())


def model_versions(masks: str) -> dict[str, Any]:
    """The versions of the models the analysis uses (the segmenter's with ``--masks model``; none otherwise)."""
    if masks != "model":
        return {}
    try:
        from pipeline.models.weights import load_weights

        info = load_weights(None, "segmenter")["info"]
        return {"segmenter": {"version": info.get("version"), "checksum": info.get("checksum")}}
    except Exception as exc:  # no weights: the task fails with analyze's own message; record the fact
        return {"segmenter": {"error": f"{type(exc).__name__}: {exc}"}}


def identity(settings: AnalyzeSettings, inp: BatchInput) -> dict[str, Any]:
    """What makes an output reusable: the software (version and code digest), the models and the settings."""
    return {"software": {"version": software_version(), "pipeline_digest": pipeline_digest()},
            "models": model_versions(settings.masks), "settings": settings.as_dict(inp)}


def read_record(folder: Path) -> dict[str, Any] | None:
    try:
        rec = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def is_complete(folder: Path, expected: dict[str, Any]) -> bool:
    """Whether ``folder`` holds a finished analysis made with ``expected`` (:func:`identity`)."""
    rec = read_record(folder)
    if rec is None or rec.get("status") != STATUS_OK or rec.get("identity") != expected:
        return False
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return all((folder / name).is_file() for name in summary.get("outputs", ["summary.json"]))


# --- one task (runs on a worker) --------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskSpec:
    inp: BatchInput
    out_dir: Path
    settings: AnalyzeSettings
    expected: dict[str, Any]
    attempt: int = 1


class _PeakRSS:
    """Peak resident memory of this process while a task runs, sampled every 20 ms (psutil)."""

    def __init__(self) -> None:
        import psutil

        self._proc = psutil.Process()
        self.peak = self._proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="peak-rss", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, self._proc.memory_info().rss)

    def __enter__(self) -> _PeakRSS:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._proc.memory_info().rss)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, ValueError | OSError) else f"{type(exc).__name__}: {text}"


def _limit_threads(threads: int) -> None:
    """One torch (and OpenCV) thread per task slot: the workers share the cores, not each task all of them."""
    import cv2
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def analyze_task(spec: TaskSpec, threads: int = 1) -> dict[str, Any]:
    """Analyse one input with ``carotid analyze`` into ``out_dir/<name>/`` atomically; a result dict, never an
    exception for a bad input (so the engine never retries what cannot succeed)."""
    from console.commands import analyze as analyze_cmd

    t0 = time.perf_counter()
    final = spec.out_dir / spec.inp.name
    tmp = spec.out_dir / f"{TMP_PREFIX}{spec.inp.name}-{uuid.uuid4().hex[:8]}"
    worker = f"{socket.gethostname()}:{os.getpid()}"
    result: dict[str, Any] = {"name": spec.inp.name, "input": str(spec.inp.path), "worker": worker,
                              "attempts": spec.attempt}
    log_text = io.StringIO()
    try:
        _limit_threads(threads)
        import argparse

        parser = argparse.ArgumentParser(prog="carotid analyze")
        analyze_cmd.add_arguments(parser)
        args = parser.parse_args(spec.settings.argv(spec.inp, tmp))
        with _PeakRSS() as mem, contextlib.redirect_stdout(log_text):
            rc = analyze_cmd.run(args)
        if rc:
            raise RuntimeError(f"carotid analyze returned {rc}")
        seconds = time.perf_counter() - t0
        (tmp / "analyze.log").write_text(log_text.getvalue())
        quality = scan_quality(spec.inp.path)
        if quality is not None:
            (tmp / SCAN_QUALITY).write_text(json.dumps(quality, indent=2) + "\n")
        # The identity the client asked for (what a rerun compares), and the one this worker has: they differ
        # only where the workers run other software or models than the client (warned about there).
        mine = identity(spec.settings, spec.inp)
        record = {"status": STATUS_OK, "input": str(spec.inp.path), "identity": spec.expected,
                  "worker_identity": mine, "worker": worker,
                  "attempts": spec.attempt, "seconds": round(seconds, 3), "peak_mb": round(mem.peak / 2**20, 1),
                  "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        (tmp / RECORD).write_text(json.dumps(record, indent=2) + "\n")
        _put_in_place(tmp, final)
        result.update(status=STATUS_OK, error="", seconds=seconds, peak_mb=record["peak_mb"],
                      identity_matches=mine == spec.expected)
    except Exception as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        result.update(status=STATUS_FAILED, error=_one_line(exc), seconds=time.perf_counter() - t0)
    return result


def _put_in_place(tmp: Path, final: Path) -> None:
    """Rename the finished ``tmp`` to ``final``; an old ``final`` (incomplete, or made otherwise) goes first."""
    old = None
    if final.exists():
        old = final.with_name(f"{OLD_PREFIX}{final.name}-{uuid.uuid4().hex[:8]}")
        final.rename(old)
    tmp.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# --- the study table --------------------------------------------------------------------------------------
def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def scan_quality(path: Path) -> dict[str, Any] | None:
    """``carotid scan-report``'s figures for a session recording (None for other inputs, or a recording
    without an automatic scan, such as an ``analysis.rrd``)."""
    if path.suffix.lower() != ".rrd":
        return None
    from console.scan_report import scan_report

    try:
        r = scan_report(path)
    except Exception as exc:  # no scan in it, or unreadable: the analysis said so already where it matters
        log.debug("%s: no scan quality (%s)", path, exc)
        return None
    return {"complete": bool(r.complete), "scan_frames": r.scan_frames, "force_rms_n": r.force_rms_n,
            "force_max_n": r.force_max_n, "centre_rms_mm": r.centre_rms_mm, "centre_max_mm": r.centre_max_mm}


def study_row(inp: BatchInput, out_dir: Path, outcome: dict[str, Any] | None, *, reused: bool) -> dict[str, Any]:
    """One row of ``study.csv`` for an input: its figures from ``DIR/<name>/`` where it is done, else the reason."""
    row: dict[str, Any] = dict.fromkeys(STUDY_COLUMNS, "")
    row.update(name=inp.name, input=str(inp.path), subject=_subject(inp.path), reused=int(reused))
    status = (outcome or {}).get("status", STATUS_OK if reused else STATUS_NOT_RUN)
    row.update(status=status, error=(outcome or {}).get("error", ""))
    if outcome is not None:
        row.update(attempts=outcome.get("attempts", ""), worker=outcome.get("worker", ""),
                   seconds=_fmt(outcome.get("seconds"), 2), peak_mb=_fmt(outcome.get("peak_mb"), 1))
    if status != STATUS_OK:
        return row
    folder = out_dir / inp.name
    rec = read_record(folder) or {}
    try:
        s = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        row.update(status=STATUS_FAILED, error=f"{folder}/summary.json unreadable ({exc})")
        return row
    imt = s.get("imt_mm", {})
    frames = int(s.get("frames", 0))
    comp = s.get("compensation", {})
    ident = rec.get("identity", {})
    row.update(
        imt_mean_mm=_fmt(imt.get("mean"), 4), imt_sd_mm=_fmt(imt.get("sd"), 4), imt_max_mm=_fmt(_imt_max(folder), 4),
        imt_frames=imt.get("count", ""), lumen_volume_mm3=_fmt(s.get("volume", {}).get("lumen_volume_mm3"), 1),
        frames=frames, cca_frames=s.get("cca_frames", ""),
        coverage=_fmt(s.get("cca_frames", 0) / frames if frames else None, 3),
        positive_share=_fmt(s.get("positive_frames", 0) / frames if frames else None, 3),
        flow_dice_median=_fmt(comp.get("flow_dice_median"), 4), compensation_frames_used=comp.get("frames_used", ""),
        cardiac_power_removed=_fmt(comp.get("cardiac_power_removed"), 4), mask_source=s.get("mask_source", ""),
        software_version=ident.get("software", {}).get("version", ""),
        pipeline_digest=ident.get("software", {}).get("pipeline_digest", ""),
        models=json.dumps(ident.get("models", {}), sort_keys=True) if ident.get("models") else "",
        attempts=rec.get("attempts", row["attempts"]), worker=rec.get("worker", row["worker"]),
        seconds=_fmt(rec.get("seconds"), 2), peak_mb=_fmt(rec.get("peak_mb"), 1),
    )
    try:
        q = json.loads((folder / SCAN_QUALITY).read_text())
    except (OSError, ValueError):
        q = None
    if isinstance(q, dict):
        row.update(scan_complete=int(bool(q.get("complete"))), force_rms_n=_fmt(q.get("force_rms_n"), 3),
                   force_max_n=_fmt(q.get("force_max_n"), 3), centre_rms_mm=_fmt(q.get("centre_rms_mm"), 3),
                   centre_max_mm=_fmt(q.get("centre_max_mm"), 3))
    return row


def _fmt(v: Any, digits: int) -> str:
    f = _num(v)
    return "" if f is None else f"{f:.{digits}f}"


def _imt_max(folder: Path) -> float | None:
    try:
        with open(folder / "frames.csv", newline="") as f:
            vals = [_num(r.get("imt_mm")) for r in csv.DictReader(f)]
    except OSError:
        return None
    finite = [v for v in vals if v is not None]
    return max(finite) if finite else None


def _subject(p: Path) -> str:
    """The subject named in a sweep folder's ``meta.json`` (``source.subject``), else the input's stem."""
    if _is_sweep_folder(p):
        try:
            meta = json.loads((p / "meta.json").read_text())
            src = meta.get("source", {})
            for key in ("subject", "patient", "patient_id"):
                if isinstance(src, dict) and src.get(key) is not None:
                    return str(src[key])
                if meta.get(key) is not None:
                    return str(meta[key])
        except (OSError, ValueError, AttributeError):
            pass
        return p.name
    return p.stem


def write_study(rows: Iterable[dict[str, Any]], out_dir: Path) -> list[Path]:
    """``study.csv`` (and ``study.parquet`` where pyarrow is importable, else an old one is removed), replaced
    atomically."""
    rows = list(rows)
    tmp = out_dir / f".{STUDY_CSV}.tmp-{uuid.uuid4().hex[:8]}"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=STUDY_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out_dir / STUDY_CSV)
    written = [out_dir / STUDY_CSV]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # an older run's study.parquet would disagree with this study.csv: it goes
        (out_dir / STUDY_PARQUET).unlink(missing_ok=True)
        return written
    numeric = {"imt_mean_mm", "imt_sd_mm", "imt_max_mm", "lumen_volume_mm3", "coverage", "positive_share",
               "force_rms_n", "force_max_n", "centre_rms_mm", "centre_max_mm",
               "flow_dice_median", "cardiac_power_removed", "seconds", "peak_mb", "imt_frames", "frames",
               "cca_frames", "compensation_frames_used", "attempts", "reused"}
    cols = {c: ([_num(r[c]) for r in rows] if c in numeric else [str(r[c]) for r in rows]) for c in STUDY_COLUMNS}
    ptmp = out_dir / f".{STUDY_PARQUET}.tmp-{uuid.uuid4().hex[:8]}"
    pq.write_table(pa.table(cols), ptmp)
    os.replace(ptmp, out_dir / STUDY_PARQUET)
    written.append(out_dir / STUDY_PARQUET)
    return written


def read_study(out_dir: Path) -> list[dict[str, str]]:
    p = Path(out_dir) / STUDY_CSV
    if not p.is_file():
        raise BatchError(f"{out_dir} has no {STUDY_CSV}; give a folder written by carotid batch analyze")
    try:
        with open(p, newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            fields = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise BatchError(f"{p} cannot be read as a study table ({exc})") from exc
    if "name" not in fields:
        raise BatchError(f"{p} has no 'name' column; give a folder written by carotid batch analyze")
    return rows


# --- the run ----------------------------------------------------------------------------------------------
@dataclass
class BatchReport:
    rows: list[dict[str, Any]]
    seconds: float
    skipped: int
    ran: int
    counts: dict[str, int] = field(default_factory=dict)
    scheduler: str = ""
    dashboard: str | None = None


@contextlib.contextmanager
def _lock(out_dir: Path) -> Any:
    """One batch run into a folder at a time (a second would rename folders under the first's feet)."""
    p = out_dir / LOCK
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            host, _, pid = p.read_text().partition(" ")
            alive = True
            if host == socket.gethostname():
                try:
                    os.kill(int(pid), 0)
                except (ProcessLookupError, ValueError):
                    alive = False
                except PermissionError:
                    pass
            if alive:
                raise BatchError(f"{out_dir} is in use by another carotid batch run ({host} pid {pid}); wait for "
                                 f"it, or remove {p} if that run is gone") from None
            p.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        break
    try:
        yield
    finally:
        p.unlink(missing_ok=True)


def local_cluster(workers: int, *, memory_limit: str | int | None = None) -> tuple[Any, Any]:
    """A Dask cluster on this machine: ``workers`` processes of one thread, scheduler and dashboard (where bokeh is
    installed) on 127.0.0.1 only, each worker within ``memory_limit`` (default the machine's memory divided by
    the workers). Returns (cluster, client)."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    # The scheduler's HTTP server (the dashboard where bokeh is installed, health and metrics otherwise) on a
    # free port of 127.0.0.1, as the scheduler, the nannies and the workers: nothing listens beyond this machine.
    with dask.config.set(ENGINE_CONFIG):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", memory_limit=memory_limit or "auto",
                               silence_logs=logging.ERROR)
        client = Client(cluster)
    return cluster, client


ENGINE_CONFIG = {
    # A lost worker fails its task at once; this client retries it (``retries``), so the count is ours.
    "distributed.scheduler.allowed-failures": 0,
    # Tasks are assigned to a worker only when it has a free thread: with scans of tens of seconds, none waits
    # behind another on one worker while a second worker is idle.
    "distributed.scheduler.worker-saturation": 1.0,
    # Tasks are whole scans: never move one that waits to another worker mid-way.
    "distributed.scheduler.work-stealing": False,
    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its workers; glibc then no longer adapts its mmap
    # threshold, and every large numpy array is mapped and unmapped afresh: the analysis ran 2.0-2.4x slower
    # (3 sweeps: 6.8-8.2 s in a plain process, 16.6 s with the variable). Unset for our workers.
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}


TaskFn = Callable[[TaskSpec, int], dict[str, Any]]


def run_batch(
    inputs: Sequence[BatchInput], out_dir: Path, settings: AnalyzeSettings, *, client: Any,
    retries: int = 2, timeout_s: float | None = None, task_fn: TaskFn = analyze_task,
    echo: Callable[[str], None] = print, poll_s: float = 0.2,
) -> BatchReport:
    """Analyse ``inputs`` into ``out_dir`` on the Dask ``client``'s cluster (see the module docstring)."""
    from distributed import KilledWorker

    t_start = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    with _lock(out_dir):
        for stale in out_dir.iterdir():  # a killed run's temporary folders (never done: they lack the name)
            if stale.is_dir() and stale.name.startswith((TMP_PREFIX, OLD_PREFIX)):
                shutil.rmtree(stale, ignore_errors=True)
        outcomes: dict[str, dict[str, Any] | None] = {}
        reused: set[str] = set()
        todo: list[TaskSpec] = []
        identities: dict[str, dict[str, Any]] = {}
        for inp in inputs:
            key = json.dumps(settings.as_dict(inp), sort_keys=True)
            if key not in identities:
                identities[key] = identity(settings, inp)
            exp = identities[key]
            if is_complete(out_dir / inp.name, exp):
                reused.add(inp.name)
                outcomes[inp.name] = None
            else:
                todo.append(TaskSpec(inp, out_dir.resolve(), settings, exp))

        def table() -> list[dict[str, Any]]:
            return [study_row(i, out_dir, outcomes.get(i.name), reused=i.name in reused) for i in inputs]

        if reused:
            echo(f"{len(reused)} of {len(inputs)} inputs already analysed with this software, model and settings: "
                 "skipped")
        write_study(table(), out_dir)
        threads = 1
        active: dict[Any, TaskSpec] = {}
        started: dict[str, tuple[float, str]] = {}
        total = len(todo)
        finished = 0
        for spec in todo:
            active[_submit(client, task_fn, spec, threads)] = spec
        warned_identity = False
        try:
            while active:
                now = time.monotonic()
                if timeout_s is not None:
                    # When each task began on its worker (its own event; queued time does not count).
                    for _, msg in client.get_events(START_TOPIC):
                        started.setdefault(msg["key"], (now, msg["worker"]))
                    for fut, spec in list(active.items()):
                        t, addr = started.get(str(fut.key), (None, None))
                        if t is not None and now - t > timeout_s and not fut.done():
                            fut.cancel()
                            del active[fut]
                            # A thread cannot be stopped: end the worker process (its event loop still answers);
                            # its nanny starts a fresh one, as after a crash.
                            with contextlib.suppress(Exception):
                                client.run(_exit_worker, workers=[addr], wait=False)
                            finished += 1
                            res_t = {"status": STATUS_TIMEOUT, "attempts": spec.attempt,
                                     "error": f"ran past --timeout-s {timeout_s:g} s; its worker was restarted",
                                     "seconds": now - t, "worker": addr or ""}
                            outcomes[spec.inp.name] = res_t
                            echo(_progress_line(finished, total, spec.inp.name, res_t))
                            write_study(table(), out_dir)
                done = [f for f in active if f.done()]
                if not done:
                    time.sleep(poll_s)
                    continue
                for fut in done:
                    spec = active.pop(fut)
                    if fut.status == "finished":
                        res = fut.result()
                        if res.get("status") == STATUS_OK and not res.get("identity_matches", True) \
                                and not warned_identity:
                            warned_identity = True
                            echo(f"warning: worker {res.get('worker')} runs other software or models than this "
                                 "client (its batch.json differs): its outputs will be redone on the next run")
                    else:
                        exc = fut.exception() if fut.status == "error" else None
                        lost = isinstance(exc, KilledWorker) or fut.status == "lost"
                        if lost and spec.attempt <= retries:
                            nxt = TaskSpec(spec.inp, spec.out_dir, spec.settings, spec.expected, spec.attempt + 1)
                            echo(f"{spec.inp.name}: its worker was lost; retrying (attempt {nxt.attempt} of "
                                 f"{retries + 1})")
                            active[_submit(client, task_fn, nxt, threads)] = nxt
                            continue
                        reason = (f"its worker was lost {spec.attempt} times (killed, or out of memory)" if lost else
                                  _one_line(exc) if exc is not None else f"task {fut.status}")
                        res = {"status": STATUS_LOST if lost else STATUS_FAILED, "error": reason,
                               "attempts": spec.attempt}
                    finished += 1
                    outcomes[spec.inp.name] = res
                    echo(_progress_line(finished, total, spec.inp.name, res))
                    write_study(table(), out_dir)
        finally:
            for fut in active:
                fut.cancel()
            for stale in out_dir.iterdir():  # what killed or timed-out tasks left (their workers are gone)
                if stale.is_dir() and stale.name.startswith((TMP_PREFIX, OLD_PREFIX)):
                    shutil.rmtree(stale, ignore_errors=True)
        rows = table()
        write_study(rows, out_dir)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return BatchReport(rows=rows, seconds=time.perf_counter() - t_start, skipped=len(reused), ran=len(todo),
                       counts=counts)


START_TOPIC = "carotid-batch-start"


def _run_task(fn: TaskFn, spec: TaskSpec, threads: int, key: str) -> dict[str, Any]:
    """On the worker: say the task started (for the time limit), then run it."""
    from distributed import get_worker

    w = get_worker()
    w.log_event(START_TOPIC, {"key": key, "worker": w.address})
    return fn(spec, threads)


async def _exit_worker() -> None:
    os._exit(75)


def _submit(client: Any, fn: TaskFn, spec: TaskSpec, threads: int) -> Any:
    key = f"analyze-{spec.inp.name}-{spec.attempt}-{uuid.uuid4().hex[:8]}"
    return client.submit(_run_task, fn, spec, threads, key, key=key, pure=False)


def _progress_line(done: int, total: int, name: str, res: dict[str, Any]) -> str:
    head = f"[{done}/{total}] {name}: {res.get('status')}"
    if res.get("status") == STATUS_OK:
        extra = [f"{res['seconds']:.1f} s" if res.get("seconds") is not None else "",
                 f"peak {res['peak_mb']:.0f} MB" if res.get("peak_mb") is not None else "",
                 f"attempt {res['attempts']}" if int(res.get("attempts", 1)) > 1 else ""]
        return f"{head} ({', '.join(e for e in extra if e)})"
    return f"{head}: {res.get('error')}"


# --- compare two runs -------------------------------------------------------------------------------------
@dataclass
class Comparison:
    rows: list[dict[str, Any]]
    n: int
    bias_mm: float | None
    sd_mm: float | None
    loa_mm: tuple[float, float] | None
    only_old: list[str]
    only_new: list[str]


def compare_studies(old_dir: Path, new_dir: Path) -> Comparison:
    """Per-input IMT and lumen-volume differences (new - old) of two batch runs, and the Bland-Altman summary of
    IMT (bias = mean difference, limits of agreement = bias ± 1.96 SD of the differences)."""
    old = {r["name"]: r for r in read_study(old_dir)}
    new = {r["name"]: r for r in read_study(new_dir)}
    rows = []
    diffs = []
    for name in [n for n in new if n in old]:
        o, w = old[name], new[name]
        io_, in_ = _num(o.get("imt_mean_mm")), _num(w.get("imt_mean_mm"))
        vo, vn = _num(o.get("lumen_volume_mm3")), _num(w.get("lumen_volume_mm3"))
        d = in_ - io_ if io_ is not None and in_ is not None else None
        if d is not None:
            diffs.append(d)
        rows.append({"name": name, "subject": w.get("subject") or o.get("subject", ""),
                     "status_old": o.get("status", ""), "status_new": w.get("status", ""),
                     "imt_old_mm": io_, "imt_new_mm": in_, "imt_diff_mm": d,
                     "volume_old_mm3": vo, "volume_new_mm3": vn,
                     "volume_diff_mm3": vn - vo if vo is not None and vn is not None else None,
                     "volume_diff_pct": 100 * (vn - vo) / vo if vo and vn is not None else None})
    bias = sd = None
    loa = None
    if diffs:
        bias = sum(diffs) / len(diffs)
        if len(diffs) > 1:
            sd = math.sqrt(sum((d - bias) ** 2 for d in diffs) / (len(diffs) - 1))
            loa = (bias - 1.96 * sd, bias + 1.96 * sd)
    return Comparison(rows, len(diffs), bias, sd, loa, sorted(set(old) - set(new)), sorted(set(new) - set(old)))


def format_comparison(c: Comparison, old_dir: Path, new_dir: Path) -> str:
    def f(v: float | None, d: int = 3) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    out = io.StringIO()
    out.write(f"{'name':<24} {'subject':<10} {'IMT old':>8} {'IMT new':>8} {'diff mm':>8} {'vol old':>9} "
              f"{'vol new':>9} {'diff %':>7}\n")
    for r in c.rows:
        d = "-" if r["imt_diff_mm"] is None else f"{r['imt_diff_mm']:+.3f}"
        dp = "-" if r["volume_diff_pct"] is None else f"{r['volume_diff_pct']:+.1f}"
        note = "" if r["status_old"] == r["status_new"] == STATUS_OK else f"  ({r['status_old']} -> {r['status_new']})"
        out.write(f"{r['name']:<24} {r['subject']:<10} {f(r['imt_old_mm']):>8} {f(r['imt_new_mm']):>8} {d:>8} "
                  f"{f(r['volume_old_mm3'], 0):>9} {f(r['volume_new_mm3'], 0):>9} {dp:>7}{note}\n")
    if c.n == 0:
        out.write(f"no input has an IMT in both {old_dir} and {new_dir}: no Bland-Altman summary\n")
    else:
        text = (f"Bland-Altman of the mean IMT ({new_dir} - {old_dir}), {c.n} inputs: bias {c.bias_mm:+.4f} mm")
        if c.loa_mm is not None and c.sd_mm is not None:
            text += f", SD {c.sd_mm:.4f} mm, limits of agreement {c.loa_mm[0]:+.4f} to {c.loa_mm[1]:+.4f} mm"
        else:
            text += " (one input: no limits of agreement)"
        out.write(text + "\n")
    if c.only_old:
        out.write(f"only in {old_dir}: {', '.join(c.only_old)}\n")
    if c.only_new:
        out.write(f"only in {new_dir}: {', '.join(c.only_new)}\n")
    return out.getvalue()

