"""Sweeps: B-mode frames with their probe poses, times, pixel spacing, force and (optionally) masks and truth.

The on-disk folder format is public and documented in ``docs/sweep-format.md``:

    meta.json           pixel spacing, frame rate, image size, source
    frames/000000.png   8-bit grayscale B-mode, one file per frame
    poses.csv           frame,time_s,tx_mm,ty_mm,tz_mm,qx,qy,qz,qw,force_n   (base_from_probe, mm)
    truth/              simulated sweeps only: lumen/ and im/ masks (PNG 0/255) and truth.csv

:class:`SweepWriter` writes frame by frame and flushes each row, so an interrupted writer leaves a readable
sweep of the frames written so far.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np

from device.frames import pose_from_quat, quat_from_rotation
from pipeline.masks import MaskStack

log = logging.getLogger(__name__)

FORMAT_NAME = "carotid-sweep"
FORMAT_VERSION = 1
POSE_COLUMNS = ("frame", "time_s", "tx_mm", "ty_mm", "tz_mm", "qx", "qy", "qz", "qw", "force_n")
TRUTH_COLUMNS = (
    "frame", "time_s", "visible", "imt_mm", "imt_anatomical_mm", "centroid_row", "centroid_col",
    "area_px", "area_mm2", "x0", "y0", "x1", "y1", "cardiac_phase", "distension",
    "disp_x_mm", "disp_y_mm", "disp_z_mm", "force_n", "indentation_mm", "lumen_diameter_mm", "slice_y_mm",
)


class SweepFormatError(ValueError):
    """A sweep folder or file is missing, incomplete or inconsistent; the message says which file and why."""


@dataclass
class Sweep:
    """A sequence of B-mode frames and the probe poses at their times.

    Attributes
    ----------
    frames : uint8 (N, rows, cols).
    times_s : float64 (N,), strictly increasing, seconds.
    base_from_probe : float64 (N, 4, 4), mm; the image lies in the probe frame's x-z plane, pixel (row, col)
        at x = (col - (cols - 1) / 2) * mm_per_col, y = 0, z = row * mm_per_row.
    mm_per_row, mm_per_col : pixel spacing, mm.
    force_n : float64 (N,) contact force, NaN where unknown.
    lumen_masks, im_masks : bool (N, rows, cols) or None: CCA lumen and far-wall intima-media masks (a dense
        array, or a :class:`pipeline.masks.MaskStack` as :func:`read_sweep` gives them: each frame's box).
    truth : per-frame ground-truth columns (``TRUTH_COLUMNS``) or None.
    meta : everything else of ``meta.json`` (source, frame rate, ...).
    """

    frames: np.ndarray
    times_s: np.ndarray
    base_from_probe: np.ndarray
    mm_per_row: float
    mm_per_col: float
    force_n: np.ndarray | None = None
    lumen_masks: np.ndarray | MaskStack | None = None
    im_masks: np.ndarray | MaskStack | None = None
    truth: dict[str, np.ndarray] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames)
        if self.frames.ndim != 3 or self.frames.dtype != np.uint8:
            raise ValueError(f"frames must be uint8 (N, rows, cols), got {self.frames.dtype} {self.frames.shape}")
        n = len(self.frames)
        self.times_s = np.asarray(self.times_s, dtype=np.float64)
        self.base_from_probe = np.asarray(self.base_from_probe, dtype=np.float64)
        if self.times_s.shape != (n,):
            raise ValueError(f"{n} frames but {self.times_s.shape[0]} times")
        if self.base_from_probe.shape != (n, 4, 4):
            raise ValueError(f"{n} frames but poses of shape {self.base_from_probe.shape}")
        if n > 1 and np.any(np.diff(self.times_s) <= 0):
            raise ValueError("frame times must be strictly increasing")
        if not (self.mm_per_row > 0 and self.mm_per_col > 0):
            raise ValueError("pixel spacing must be > 0 mm")
        self.force_n = np.full(n, np.nan) if self.force_n is None else np.asarray(self.force_n, dtype=np.float64)
        for name in ("lumen_masks", "im_masks"):
            m = getattr(self, name)
            if m is not None and tuple(m.shape if hasattr(m, "shape") else np.shape(m)) != self.frames.shape:
                raise ValueError(f"{name} shape {tuple(np.shape(m))} differs from frames {self.frames.shape}")

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])


def _fmt(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    if isinstance(v, int | np.integer):
        return str(int(v))
    f = float(v)
    return "" if math.isnan(f) else f"{f:.6f}".rstrip("0").rstrip(".") if abs(f) < 1e7 else repr(f)


class SweepWriter:
    """Writes a sweep folder frame by frame (a context manager; ``close`` finalises ``meta.json``)."""

    def __init__(
        self, out_dir: str | Path, *, mm_per_row: float, mm_per_col: float, frame_rate_hz: float,
        source: Mapping[str, Any], with_truth: bool = False, overwrite: bool = False,
    ) -> None:
        self.root = Path(out_dir)
        if self.root.exists() and any(self.root.iterdir()) and not overwrite:
            raise FileExistsError(f"output folder {self.root} is not empty; choose another or pass --overwrite")
        (self.root / "frames").mkdir(parents=True, exist_ok=True)
        self.with_truth = with_truth
        if with_truth:
            (self.root / "truth" / "lumen").mkdir(parents=True, exist_ok=True)
            (self.root / "truth" / "im").mkdir(parents=True, exist_ok=True)
        self.meta: dict[str, Any] = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "mm_per_row": float(mm_per_row),
            "mm_per_col": float(mm_per_col), "frame_rate_hz": float(frame_rate_hz), "source": dict(source),
        }
        self.count = 0
        self._shape: tuple[int, int] | None = None
        self._poses: IO[str] = open(self.root / "poses.csv", "w", newline="")  # noqa: SIM115 (closed in close())
        self._pose_csv = csv.writer(self._poses)
        self._pose_csv.writerow(POSE_COLUMNS)
        self._truth_file: IO[str] | None = None
        if with_truth:
            self._truth_file = open(self.root / "truth" / "truth.csv", "w", newline="")  # noqa: SIM115
            self._truth_csv = csv.writer(self._truth_file)
            self._truth_csv.writerow(TRUTH_COLUMNS)
        self._write_meta()

    def _write_meta(self) -> None:
        meta = dict(self.meta, frames=self.count)
        if self._shape:
            meta["rows"], meta["cols"] = self._shape
        tmp = self.root / "meta.json.tmp"
        tmp.write_text(json.dumps(meta, indent=2) + "\n")
        tmp.replace(self.root / "meta.json")

    def add(
        self, image: np.ndarray, *, time_s: float, base_from_probe: np.ndarray, force_n: float = float("nan"),
        lumen_mask: np.ndarray | None = None, im_mask: np.ndarray | None = None,
        truth: Mapping[str, Any] | None = None,
    ) -> None:
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError(f"frame must be uint8 (rows, cols), got {image.dtype} {image.shape}")
        if self._shape is None:
            self._shape = (int(image.shape[0]), int(image.shape[1]))
            self._write_meta()
        elif image.shape != self._shape:
            raise ValueError(f"frame {self.count} has shape {image.shape}, the sweep {self._shape}")
        name = f"{self.count:06d}.png"
        if not cv2.imwrite(str(self.root / "frames" / name), image):
            raise OSError(f"could not write {self.root / 'frames' / name}")
        pose = np.asarray(base_from_probe, dtype=np.float64)
        q = quat_from_rotation(pose[:3, :3])
        row = [self.count, time_s, *pose[:3, 3], *q, force_n]
        self._pose_csv.writerow([_fmt(v) if i else str(v) for i, v in enumerate(row)])
        self._poses.flush()
        if self.with_truth:
            if lumen_mask is None or im_mask is None or truth is None:
                raise ValueError("a sweep with truth needs lumen_mask, im_mask and truth for every frame")
            cv2.imwrite(str(self.root / "truth" / "lumen" / name), lumen_mask.astype(np.uint8) * 255)
            cv2.imwrite(str(self.root / "truth" / "im" / name), im_mask.astype(np.uint8) * 255)
            values = dict(truth, frame=self.count, time_s=time_s)
            self._truth_csv.writerow([_fmt(values.get(c, float("nan"))) for c in TRUTH_COLUMNS])
            assert self._truth_file is not None
            self._truth_file.flush()
        self.count += 1
        if self.count % 50 == 0:
            self._write_meta()

    def close(self) -> None:
        self._poses.close()
        if self._truth_file:
            self._truth_file.close()
        self._write_meta()

    def __enter__(self) -> SweepWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_sweep(sweep: Sweep, out_dir: str | Path, *, overwrite: bool = False) -> Path:
    """Write a :class:`Sweep` as a sweep folder; returns the folder."""
    with_truth = sweep.lumen_masks is not None and sweep.im_masks is not None and sweep.truth is not None
    meta = dict(sweep.meta)
    with SweepWriter(
        out_dir, mm_per_row=sweep.mm_per_row, mm_per_col=sweep.mm_per_col,
        frame_rate_hz=float(meta.pop("frame_rate_hz", _rate(sweep.times_s))),
        source=meta.pop("source", {"kind": "unknown"}), with_truth=with_truth, overwrite=overwrite,
    ) as w:
        for i in range(len(sweep)):
            truth = None
            if with_truth:
                assert sweep.truth is not None
                truth = {k: v[i] for k, v in sweep.truth.items()}
            w.add(
                sweep.frames[i], time_s=float(sweep.times_s[i]), base_from_probe=sweep.base_from_probe[i],
                force_n=float(sweep.force_n[i]) if sweep.force_n is not None else float("nan"),
                lumen_mask=None if sweep.lumen_masks is None else sweep.lumen_masks[i],
                im_mask=None if sweep.im_masks is None else sweep.im_masks[i], truth=truth,
            )
    return Path(out_dir)


def _rate(times_s: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(times_s))) if len(times_s) > 1 else 0.0


def _read_csv(path: Path, required: Iterable[str]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise SweepFormatError(f"{path} is missing")
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepFormatError(f"cannot read {path}: {exc}") from exc
    if not rows:
        raise SweepFormatError(f"{path} is empty (no header)")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise SweepFormatError(f"{path} lacks column(s) {', '.join(missing)}; header is {','.join(header)}")
    body = [r for r in rows[1:] if r]
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        vals = []
        for i, r in enumerate(body):
            try:
                vals.append(float(r[j]) if j < len(r) and r[j].strip() != "" else float("nan"))
            except ValueError:
                raise SweepFormatError(f"{path} line {i + 2}: {name}={r[j]!r} is not a number") from None
        cols[name] = np.asarray(vals, dtype=np.float64)
    return cols


def _read_png(path: Path, shape: tuple[int, int] | None) -> np.ndarray:
    if not path.is_file():
        raise SweepFormatError(f"{path} is missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SweepFormatError(f"{path} is not a readable image (corrupt or not a PNG)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        raise SweepFormatError(f"{path} is {img.dtype}; frames must be 8-bit grayscale")
    if shape is not None and img.shape != shape:
        raise SweepFormatError(f"{path} is {img.shape[0]}x{img.shape[1]}, the sweep's frames {shape[0]}x{shape[1]}")
    return img


def _read_masks(folder: Path, n: int, shape: tuple[int, int]) -> MaskStack:
    """``folder/NNNNNN.png`` (0/255) for frames 0..n-1, kept as each frame's box (:class:`MaskStack`: a truth
    mask is a small region of its frame); two decoders side by side."""
    out = MaskStack(n, shape)

    def one(i: int) -> None:
        out[i] = _read_png(folder / f"{i:06d}.png", shape) > 127

    with ThreadPoolExecutor(2, thread_name_prefix="read") as pool:
        list(pool.map(one, range(n)))
    return out


def read_sweep(folder: str | Path, *, with_truth: bool = True) -> Sweep:
    """Read a sweep folder (see ``docs/sweep-format.md``); raises :class:`SweepFormatError` naming the problem."""
    root = Path(folder)
    if not root.is_dir():
        raise SweepFormatError(f"{root} is not a folder; a sweep is a folder with meta.json, frames/ and poses.csv")
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise SweepFormatError(f"{meta_path} is missing: is {root} a sweep folder?")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SweepFormatError(f"{meta_path} is not valid JSON: {exc}") from exc
    for key in ("mm_per_row", "mm_per_col"):
        if not isinstance(meta.get(key), int | float) or meta[key] <= 0:
            raise SweepFormatError(f"{meta_path}: {key} must be a positive number of mm, got {meta.get(key)!r}")
    poses = _read_csv(root / "poses.csv", POSE_COLUMNS[:9])
    n = len(poses["frame"])
    if n == 0:
        raise SweepFormatError(f"{root / 'poses.csv'} has no frames")
    idx = poses["frame"].astype(int)
    if not np.array_equal(idx, np.arange(n)):
        raise SweepFormatError(f"{root / 'poses.csv'}: frame numbers must run 0..{n - 1} in order")
    frame_files = sorted((root / "frames").glob("*.png")) if (root / "frames").is_dir() else []
    if len(frame_files) < n:
        raise SweepFormatError(f"{root / 'frames'} holds {len(frame_files)} PNG files but poses.csv lists {n} frames")
    shape = (int(meta["rows"]), int(meta["cols"])) if "rows" in meta and "cols" in meta else None
    first = _read_png(root / "frames" / f"{0:06d}.png", shape)
    shape = (int(first.shape[0]), int(first.shape[1]))
    frames = np.empty((n, *shape), dtype=np.uint8)  # filled in place: the sweep's frames once, not twice
    frames[0] = first

    def one(i: int) -> None:
        frames[i] = _read_png(root / "frames" / f"{i:06d}.png", shape)

    # Two decoders side by side (OpenCV lets go of the GIL); map raises the first bad frame's error, in order.
    with ThreadPoolExecutor(2, thread_name_prefix="read") as pool:
        list(pool.map(one, range(1, n)))
    trans = np.stack([poses["tx_mm"], poses["ty_mm"], poses["tz_mm"]], -1)
    quats = np.stack([poses["qx"], poses["qy"], poses["qz"], poses["qw"]], -1)
    if not np.all(np.isfinite(trans)) or not np.all(np.isfinite(quats)):
        bad = int(np.flatnonzero(~(np.isfinite(trans).all(-1) & np.isfinite(quats).all(-1)))[0])
        raise SweepFormatError(f"{root / 'poses.csv'} has empty or non-finite pose values (first at frame {bad})")
    norms = np.linalg.norm(quats, axis=-1)
    off = np.flatnonzero(np.abs(norms - 1.0) > 0.01)  # rounding to 6 decimals is ~1e-6, not this
    if off.size:
        raise SweepFormatError(f"{root / 'poses.csv'}: frame {int(off[0])}'s quaternion has norm {norms[off[0]]:.4g}, "
                               f"not 1 ({off.size} frame(s)); a rotation needs a unit quaternion: fix the writer")
    try:
        base_from_probe = pose_from_quat(trans, quats)
    except ValueError as exc:
        raise SweepFormatError(f"{root / 'poses.csv'}: {exc}") from exc
    lumen = im = truth = None
    if with_truth and (root / "truth" / "truth.csv").is_file():
        truth = _read_csv(root / "truth" / "truth.csv", ("frame",))
        if len(truth["frame"]) != n:
            raise SweepFormatError(f"{root / 'truth' / 'truth.csv'} has {len(truth['frame'])} rows for {n} frames")
        lumen = _read_masks(root / "truth" / "lumen", n, shape)
        im = _read_masks(root / "truth" / "im", n, shape)
    force = poses.get("force_n")
    extra = {k: v for k, v in meta.items() if k not in ("mm_per_row", "mm_per_col")}
    try:
        return Sweep(
            frames=frames, times_s=poses["time_s"], base_from_probe=base_from_probe,
            mm_per_row=float(meta["mm_per_row"]), mm_per_col=float(meta["mm_per_col"]), force_n=force,
            lumen_masks=lumen, im_masks=im, truth=truth, meta=extra,
        )
    except ValueError as exc:
        raise SweepFormatError(f"{root}: {exc}") from exc
