"""The recording: the writer and readers of carotid ``.rrd`` files, on the schema of ``pipeline.schema``.

The schema (entity paths, archetypes, units, timelines, version) is data in ``pipeline.schema``, and
``docs/recording.md``'s tables are generated from it; this module re-exports its names, so that the writer
(``console.stream``), the readers here (``carotid analyze``, review) and the layouts cannot drift apart.
``write_sweep_rrd`` / ``read_sweep_rrd`` write and read a sweep, ``read_recorded_masks`` the masks a recording
holds, ``log_analysis`` the results of ``carotid analyze``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import struct
import tempfile
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from device.frames import interpolate_pose, quat_from_rotation, rotation_from_quat
from pipeline.masks import MaskStack, mask_areas

# The schema's names (data in pipeline.schema), re-exported for `from pipeline import recording as schema`:
from pipeline.schema import (
    ANALYSIS,
    ANALYSIS_AREA,
    ANALYSIS_AREA_COMPENSATED,
    ANALYSIS_COMPENSATED,
    ANALYSIS_COMPENSATED_INTIMA_MEDIA,
    ANALYSIS_COMPENSATED_LUMEN,
    ANALYSIS_IMT,
    ANALYSIS_LONGITUDINAL,
    ANALYSIS_LONGITUDINAL_LABELS,
    ANALYSIS_LONGITUDINAL_OVERLAY,
    ANALYSIS_SUMMARY,
    ANALYSIS_VOLUME_LUMEN,
    APPLICATION_ID,
    BMODE,
    FRAME_FORCE,
    INTIMA_MEDIA,
    LUMEN,
    META,
    PROBE,
    SCAN,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    SESSION_STATE,
    TIMELINE_FRAME,
    TIMELINE_TIME,
    TRUTH,
    TRUTH_INTIMA_MEDIA,
    TRUTH_LUMEN,
)
from pipeline.schema import DETECTION as DETECTION
from pipeline.schema import PROBE_PLANE as PROBE_PLANE
from pipeline.schema import PROBE_PLANE_IMAGE as PROBE_PLANE_IMAGE
from pipeline.schema import ROBOT_FORCE as ROBOT_FORCE
from pipeline.schema import ROBOT_FORCE_TARGET as ROBOT_FORCE_TARGET
from pipeline.schema import ROBOT_IMU as ROBOT_IMU
from pipeline.schema import ROBOT_MOTORS as ROBOT_MOTORS
from pipeline.schema import SESSION_EVENTS as SESSION_EVENTS
from pipeline.schema import VOLUME as VOLUME
from pipeline.sweep import Sweep

if TYPE_CHECKING:
    from pipeline.analyze import AnalysisResult

log = logging.getLogger(__name__)

CLASS_LUMEN = 1
CLASS_INTIMA_MEDIA = 2


class RecordingFormatError(ValueError):
    """An ``.rrd`` file is unreadable or does not follow this schema; the message says what is wrong."""


def _rr() -> Any:
    import rerun as rr

    return rr


def sweep_meta(sweep: Sweep) -> dict[str, Any]:
    """The ``meta`` document of a sweep: schema, version, pixel spacing, image size, frame rate, source."""
    rows, cols = sweep.shape
    rate = sweep.meta.get("frame_rate_hz")
    if rate is None:
        rate = 1.0 / float(np.median(np.diff(sweep.times_s))) if len(sweep) > 1 else 0.0
    skip = ("format", "version", "frames", "rows", "cols", "frame_numbers")
    extra = {k: v for k, v in sweep.meta.items() if k not in skip}
    return dict(extra, schema=SCHEMA_NAME, schema_version=SCHEMA_VERSION, mm_per_row=float(sweep.mm_per_row),
                mm_per_col=float(sweep.mm_per_col), rows=rows, cols=cols, frame_rate_hz=float(rate))


def open_recording(path: str | Path, *, recording_id: str | None = None) -> Any:
    """A Rerun recording stream (application ``carotid``) saving to ``path``."""
    rr = _rr()
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()))
    rec.save(str(path))
    return rec


def _annotations(rec: Any, entity: str) -> None:
    rr = _rr()
    # Class 0 explicitly transparent: left out, the viewer gives the background a colour of its own.
    rec.log(entity, rr.AnnotationContext([(0, "background", (0, 0, 0, 0)), (CLASS_LUMEN, "CCA lumen", (255, 90, 60)),
                                          (CLASS_INTIMA_MEDIA, "intima-media", (60, 230, 60))]), static=True)


FLUSH_EVERY = 32
"""Frames logged between flushes of a whole sweep's logging: Rerun buffers what is logged until its writer
has it on disk, and a sweep logged in one go would otherwise be held in memory (tens of MB per 100 frames)."""


def _flush_now_and_then(rec: Any, i: int) -> None:
    if i % FLUSH_EVERY == FLUSH_EVERY - 1:
        rec.flush()


def log_sweep(rec: Any, sweep: Sweep, *, truth: bool = True, first_frame: int = 0,
              progress: Callable[[int, int], None] | None = None) -> None:
    """Log a sweep onto an open recording stream, following the schema (``docs/recording.md``).

    Per frame: ``us/bmode`` (raw L8 Image), ``world/probe`` (Transform3D: translation mm, quaternion xyzw),
    ``us/force_n`` (Scalars, where known); with ``truth`` and a sweep that has it, ``truth`` (AnyValues) and
    the truth masks. Static: ``meta`` (TextDocument, JSON). Frame i is logged at ``frame`` = first_frame + its
    number (``sweep.meta["frame_numbers"]`` when a recording was read, else i).
    """
    rr = _rr()
    rec.log(META, rr.TextDocument(json.dumps(sweep_meta(sweep), indent=2, default=_json_default),
                                  media_type="text/plain"), static=True)
    rec.log(FRAME_FORCE, rr.SeriesLines(names="force at frame (N)"), static=True)
    with_truth = truth and sweep.truth is not None and sweep.lumen_masks is not None and sweep.im_masks is not None
    _annotations(rec, BMODE)
    if with_truth:
        _annotations(rec, TRUTH)
    quats = quat_from_rotation(sweep.base_from_probe[:, :3, :3])
    numbers = list(sweep.meta.get("frame_numbers", range(len(sweep))))
    if len(numbers) != len(sweep):
        numbers = list(range(len(sweep)))
    for i in range(len(sweep)):
        rec.set_time(TIMELINE_FRAME, sequence=first_frame + int(numbers[i]))
        rec.set_time(TIMELINE_TIME, duration=float(sweep.times_s[i]))
        rec.log(BMODE, rr.Image(sweep.frames[i], color_model="L"))
        rec.log(PROBE, rr.Transform3D(translation=sweep.base_from_probe[i, :3, 3],
                                      quaternion=rr.Quaternion(xyzw=quats[i])))
        if sweep.force_n is not None and np.isfinite(sweep.force_n[i]):
            rec.log(FRAME_FORCE, rr.Scalars(float(sweep.force_n[i])))
        if with_truth:
            assert sweep.truth is not None and sweep.lumen_masks is not None and sweep.im_masks is not None
            values = {k: float(v[i]) for k, v in sweep.truth.items() if k not in ("frame", "time_s")}
            rec.log(TRUTH, rr.AnyValues(**values))
            rec.log(TRUTH_LUMEN, rr.SegmentationImage(sweep.lumen_masks[i].astype(np.uint8) * CLASS_LUMEN))
            rec.log(TRUTH_INTIMA_MEDIA,
                    rr.SegmentationImage(sweep.im_masks[i].astype(np.uint8) * CLASS_INTIMA_MEDIA))
        _flush_now_and_then(rec, i)
        if progress is not None:
            progress(i + 1, len(sweep))


def write_sweep_rrd(sweep: Sweep, path: str | Path, *, recording_id: str | None = None, truth: bool = True,
                    overwrite: bool = False) -> Path:
    """Write a :class:`Sweep` as an ``.rrd`` recording that :func:`read_sweep_rrd` reads back exactly."""
    out = Path(path)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; choose another name or pass overwrite")
    rec = open_recording(out, recording_id=recording_id)
    try:
        log_sweep(rec, sweep, truth=truth)
        rec.flush()
    finally:
        rec.disconnect()
    return out


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


@dataclass
class _Rows:
    """Rows of one entity, by frame index: {component column: value}; plus times (ns) by frame."""

    by_frame: dict[int, dict[str, Any]] = field(default_factory=dict)
    times_ns: dict[int, int] = field(default_factory=dict)
    static: dict[str, Any] = field(default_factory=dict)
    timed: list[tuple[int, dict[str, Any]]] = field(default_factory=list)


_RRD_HEADER = 12  # "RRF2", the encoder's version (4 bytes), its options (4 bytes)
_MESSAGE_HEADER = struct.Struct("<QQ")  # each message: kind, payload length (bytes), then the payload


def whole_messages_length(path: str | Path) -> int | None:
    """For an ``.rrd`` whose last message is cut short (a session killed while Rerun's writer had half a message
    on disk), the length of its whole messages; None when the file is whole (or not an ``.rrd``). Rerun's reader
    refuses such a file outright, although every message before the cut is intact."""
    size = Path(path).stat().st_size
    with open(path, "rb") as f:  # message headers only (16 bytes each): an hour's recording is gigabytes
        if size < _RRD_HEADER or f.read(4) != b"RRF2":
            return None
        pos = _RRD_HEADER
        while pos + _MESSAGE_HEADER.size <= size:
            f.seek(pos)
            kind, length = _MESSAGE_HEADER.unpack(f.read(_MESSAGE_HEADER.size))
            end = pos + _MESSAGE_HEADER.size + length
            if end > size:
                return pos  # this message is cut short: what comes before it is whole
            if kind == 0:  # the end marker (a footer follows): a whole file
                return None
            pos = end
    return pos if pos < size else None


@contextlib.contextmanager
def readable_rrd(path: Path) -> Iterator[Path]:
    """``path``, or a temporary copy of its whole messages when its last one is cut short (a killed session),
    said with a warning: what was recorded before the cut is read, nothing after it is invented."""
    cut = whole_messages_length(path)
    if cut is None:
        yield path
        return
    log.warning("%s ends in a message cut short (the session was killed?): reading its first %d of %d bytes, "
                "every whole message; `rerun rrd optimize --continue-on-error` repairs the file itself", path, cut,
                path.stat().st_size)
    with tempfile.TemporaryDirectory(prefix="carotid-rrd-") as tmp:
        copy = Path(tmp) / path.name
        with open(path, "rb") as src, open(copy, "wb") as dst:
            left = cut
            while left > 0:  # in 16 MB pieces, never the whole file in memory
                piece = src.read(min(left, 1 << 24))
                if not piece:
                    break
                dst.write(piece)
                left -= len(piece)
        yield copy


def _scan(path: Path, wanted: set[str]) -> dict[str, _Rows]:
    """Read the rows of the ``wanted`` entities (paths without the leading '/') from an .rrd file."""
    if not path.is_file():
        raise RecordingFormatError(f"{path} is missing")
    with readable_rrd(path) as readable:
        return _scan_whole(path, readable, wanted)


def _scan_whole(path: Path, readable: Path, wanted: set[str]) -> dict[str, _Rows]:
    from rerun.chunk import RrdReader

    out: dict[str, _Rows] = {}
    try:
        with warnings.catch_warnings():  # a recording without its footer (killed) is read all the same
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            stream = RrdReader(str(readable)).stream()
        for chunk in stream:
            entity = str(chunk.entity_path).lstrip("/")
            if entity not in wanted:
                continue
            batch = chunk.to_record_batch()
            rows = out.setdefault(entity, _Rows())
            skip = ("rerun.controls.RowId", "log_time", TIMELINE_FRAME, TIMELINE_TIME)
            names = [n for n in batch.schema.names if n not in skip]
            frames = batch.column(TIMELINE_FRAME) if TIMELINE_FRAME in batch.schema.names else None
            times = batch.column(TIMELINE_TIME) if TIMELINE_TIME in batch.schema.names else None
            cols = {n: batch.column(n) for n in names}
            for r in range(batch.num_rows):
                values = {n: c[r] for n, c in cols.items() if c[r].is_valid}
                if not values:
                    continue
                f = frames[r].as_py() if frames is not None and frames[r].is_valid else None
                t = times[r].value if times is not None and times[r].is_valid else None
                if chunk.is_static:
                    rows.static.update(values)
                elif f is not None:
                    rows.by_frame.setdefault(int(f), {}).update(values)
                    if t is not None:
                        rows.times_ns[int(f)] = int(t)
                elif t is not None:
                    rows.timed.append((int(t), values))
    except RecordingFormatError:
        raise
    except Exception as exc:  # the reader raises its own types for damaged or foreign files
        raise RecordingFormatError(
            f"{path} is not a readable Rerun recording ({type(exc).__name__}: {exc}); if the session was killed or "
            f"the disk filled up, repair it with: rerun rrd optimize --continue-on-error {path} -o repaired.rrd"
        ) from exc
    return out


def _first(value: Any) -> Any:
    """The first instance of a component batch (a list scalar)."""
    items = value.values
    if items is None or len(items) == 0:
        return None
    return items[0]


def _image(value: dict[str, Any], prefix: str, where: str) -> np.ndarray:
    buf = _first(value[f"{prefix}:buffer"])
    fmt = _first(value[f"{prefix}:format"])
    if buf is None or fmt is None:
        raise RecordingFormatError(f"{where}: empty image")
    f = fmt.as_py()
    if (f.get("channel_datatype") not in (None, _U8) or f.get("pixel_format") is not None
            or f.get("color_model") not in (None, _L)):
        raise RecordingFormatError(f"{where}: image is not 8-bit single-channel (format {f}); the schema "
                                   "requires raw L8 B-mode images")
    data = np.asarray(buf.values.to_numpy(zero_copy_only=False), dtype=np.uint8)
    h, w = int(f["height"]), int(f["width"])
    if data.size != h * w:
        raise RecordingFormatError(f"{where}: {data.size} bytes for a {h}x{w} single-channel image")
    return data.reshape(h, w)


def _lossless_frame(rr: Any, image: np.ndarray) -> Any:
    """An 8-bit single-channel frame as a PNG ``EncodedImage`` (lossless; a quarter of what Rerun's own
    compression leaves of a raw B-mode frame), or a raw ``Image`` where it does not encode."""
    import cv2

    img = np.ascontiguousarray(image)
    if img.dtype == np.uint8 and img.ndim == 2:
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
                                             cv2.IMWRITE_PNG_STRATEGY_RLE])
        if ok:
            return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")
    return rr.Image(img, color_model="L")


def _has_frame(value: dict[str, Any]) -> bool:
    """Whether a ``us/bmode`` row holds a frame: a raw image, or an encoded one (PNG, or a lossy one refused)."""
    return "Image:buffer" in value or "EncodedImage:blob" in value


FRAME_MEDIA_TYPES = ("image/png",)
"""Encoded B-mode frames the analysis reads: lossless only (the console records PNG, ``console.stream``)."""


def _frame(value: dict[str, Any], where: str) -> np.ndarray:
    """A ``us/bmode`` frame as uint8 (rows, cols): a raw L8 ``Image`` or a PNG ``EncodedImage`` (bit-exact)."""
    if "Image:buffer" in value:
        return _image(value, "Image", where)
    import cv2

    media = value.get("EncodedImage:media_type")
    first = _first(media) if media is not None else None
    kind = first.as_py() if first is not None else None
    if kind not in FRAME_MEDIA_TYPES:
        raise RecordingFormatError(f"{where}: the frame is encoded as {kind or 'an unnamed type'}, not lossless; the "
                                   "analysis reads raw L8 or PNG frames only (see docs/recording.md)")
    blob = _first(value["EncodedImage:blob"])
    if blob is None:
        raise RecordingFormatError(f"{where}: empty image")
    data = np.asarray(blob.values.to_numpy(zero_copy_only=False), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint8:
        raise RecordingFormatError(f"{where}: the PNG frame does not decode to an 8-bit single-channel image "
                                   "(damaged, or not a B-mode frame)")
    return img


_U8 = 6  # rerun ChannelDatatype.U8
_L = 1  # rerun ColorModel.L


QUAT_NORM_TOLERANCE = 0.01
"""A stored quaternion may differ from unit length by float32 rounding (~1e-7), not by this much."""


def _pose(value: dict[str, Any], where: str) -> np.ndarray:
    pose = np.eye(4)
    t = value.get("Transform3D:translation")
    if t is not None and _first(t) is not None:
        pose[:3, 3] = np.asarray(_first(t).as_py(), dtype=np.float64)
    q = value.get("Transform3D:quaternion")
    m = value.get("Transform3D:mat3x3")
    if not np.all(np.isfinite(pose[:3, 3])):
        raise RecordingFormatError(f"{where}: the translation is not finite ({pose[:3, 3].tolist()})")
    if q is not None and _first(q) is not None:
        quat = np.asarray(_first(q).as_py(), dtype=np.float64)
        norm = float(np.linalg.norm(quat))
        if not np.all(np.isfinite(quat)):
            raise RecordingFormatError(f"{where}: the quaternion is not finite ({quat.tolist()})")
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:  # a writer's bug, not rounding: refuse rather than guess
            raise RecordingFormatError(f"{where}: the quaternion's norm is {norm:.4g}, not 1 (a rotation needs a unit "
                                       "quaternion; the writer of this file has a bug)")
        try:
            pose[:3, :3] = rotation_from_quat(quat)
        except ValueError as exc:
            raise RecordingFormatError(f"{where}: {exc}") from None
    elif m is not None and _first(m) is not None:
        pose[:3, :3] = np.asarray(_first(m).as_py(), dtype=np.float64).reshape(3, 3).T  # column-major
        if not np.all(np.isfinite(pose[:3, :3])):
            raise RecordingFormatError(f"{where}: the rotation matrix is not finite")
    if t is None and q is None and m is None:
        raise RecordingFormatError(f"{where}: Transform3D without translation or rotation")
    return pose


def read_sweep_rrd(path: str | Path, *, with_truth: bool = True, scan_only: bool = True,
                   teleop: bool = False) -> Sweep:
    """Read the sweep in an ``.rrd`` recording (``us/bmode``, ``world/probe``, ``us/force_n``, ``meta``).

    Frames are the ``us/bmode`` rows on the ``frame`` timeline, in frame order; each must have a
    ``world/probe`` pose on the same frame (a recording with poses only on ``time`` has them interpolated
    to the frame times). A console session's recording marks its automatic scan (``session/scan``); with
    ``scan_only`` only the scan's frames are read (the teleoperation before it is not a sweep). A session
    recording without a scan (stopped before one started) holds only teleoperation: it is refused unless
    ``teleop`` (then all its frames are read). ``meta["scan"]`` says what was read: ``complete`` (the scan
    reached its end marker), ``frames``, ``length_mm`` (probe travel) and ``kind`` ("automatic scan",
    "teleoperation" or "sweep": a recording without session markers, read whole). Frames whose
    time does not increase are dropped with a warning. Truth (``truth``, ``truth/lumen``,
    ``truth/intima_media``) is read when present. Raises :class:`RecordingFormatError` naming what is missing
    or inconsistent.
    """
    p = Path(path)
    wanted = {META, BMODE, PROBE, FRAME_FORCE, SCAN, SESSION_STATE}
    if with_truth:
        wanted |= {TRUTH, TRUTH_LUMEN, TRUTH_INTIMA_MEDIA}
    data = _scan(p, wanted)
    meta_rows = data.get(META)
    if meta_rows is None or "TextDocument:text" not in meta_rows.static:
        if whole_messages_length(p) is not None:  # what the cut left holds no meta: only a repair can tell more
            raise RecordingFormatError(f"{p} ends in a message cut short (a killed session?) and what comes before "
                                       f"the cut holds no '{META}' document; repair it with: rerun rrd optimize "
                                       f"--continue-on-error {p} -o repaired.rrd")
        raise RecordingFormatError(f"{p} has no static '{META}' document: not a carotid recording "
                                   "(see docs/recording.md)")
    try:
        meta = json.loads(_first(meta_rows.static["TextDocument:text"]).as_py())
    except (ValueError, AttributeError) as exc:
        raise RecordingFormatError(f"{p}: the '{META}' document is not JSON ({exc})") from None
    if meta.get("schema") != SCHEMA_NAME:
        raise RecordingFormatError(f"{p}: meta.schema is {meta.get('schema')!r}, expected {SCHEMA_NAME!r}")
    if int(meta.get("schema_version", 0)) > SCHEMA_VERSION:
        raise RecordingFormatError(f"{p}: schema version {meta.get('schema_version')} is newer than this reader "
                                   f"({SCHEMA_VERSION}); update carotid")
    for key in ("mm_per_row", "mm_per_col"):
        if not isinstance(meta.get(key), int | float) or meta[key] <= 0:
            raise RecordingFormatError(f"{p}: meta.{key} must be a positive number of mm, got {meta.get(key)!r}")
    bmode = data.get(BMODE)
    if bmode is None or not bmode.by_frame:
        raise RecordingFormatError(f"{p} has no '{BMODE}' frames on the '{TIMELINE_FRAME}' timeline")
    idx = sorted(f for f, v in bmode.by_frame.items() if _has_frame(v))
    if not idx:
        raise RecordingFormatError(f"{p}: '{BMODE}' holds no images; the analysis needs lossless frames (raw L8 or "
                                   "PNG)")
    scan = data.get(SCAN)
    scan_range = None
    session = SESSION_STATE in data  # a console session's recording (not a sweep written by write_sweep_rrd)
    start = int(_first(scan.static["start_frame"]).as_py()) if scan is not None and "start_frame" in scan.static \
        else -1
    scan_info: dict[str, Any] = {"kind": "sweep", "complete": True}
    if scan_only and scan is not None and start >= 0:
        end = int(_first(scan.static["end_frame"]).as_py()) if "end_frame" in scan.static else -1
        complete = end >= 0
        end = idx[-1] if end < 0 else end
        idx = [f for f in idx if start <= f <= end]
        scan_range = [start, end]
        scan_info = {"kind": "automatic scan", "complete": complete, "start_frame": start,
                     "end_frame": end if complete else None}
        log.info("%s: reading the automatic scan, frames %d..%d", p, start, end)
        if not complete:
            log.warning("%s: the automatic scan did not finish (no end marker: the session was stopped during "
                        "it); reading its frames %d..%d", p, start, end)
        if not idx:
            raise RecordingFormatError(f"{p}: the scan (frames {start}..{end}) holds no '{BMODE}' images")
    elif scan_only and session:
        if not teleop:
            raise RecordingFormatError(
                f"{p} holds no automatic scan (the session ended before one started): its {len(idx)} frames are "
                "teleoperation, not a scan; pass --teleop to analyse them anyway")
        scan_info = {"kind": "teleoperation", "complete": False}
        log.warning("%s: no automatic scan; analysing %d teleoperation frames as asked", p, len(idx))
    if bmode.times_ns:
        kept, last = [], None
        for f in idx:
            t_ns = bmode.times_ns.get(f)
            if t_ns is not None and last is not None and t_ns <= last:
                continue
            kept.append(f)
            last = t_ns if t_ns is not None else last
        if len(kept) < len(idx):
            log.warning("%s: %d frame(s) whose time does not increase were dropped", p, len(idx) - len(kept))
        idx = kept
    gaps = int(idx[-1] - idx[0] + 1 - len(idx))
    if gaps:
        log.warning("%s: %d frame numbers between %d and %d have no image (dropped frames)", p, gaps, idx[0], idx[-1])
    frames = [_frame(bmode.by_frame[f], f"{p} frame {f}") for f in idx]
    shape = frames[0].shape
    for f, img in zip(idx, frames, strict=True):
        if img.shape != shape:
            raise RecordingFormatError(f"{p}: frame {f} is {img.shape[0]}x{img.shape[1]}, frame {idx[0]} "
                                       f"{shape[0]}x{shape[1]}")
    rate = float(meta.get("frame_rate_hz") or 0.0)
    times = []
    for f in idx:
        if f in bmode.times_ns:
            times.append(bmode.times_ns[f] * 1e-9)
        elif rate > 0:
            times.append(f / rate)
        else:
            raise RecordingFormatError(f"{p}: frame {f} has no time and meta has no frame_rate_hz")
    times_s = np.asarray(times)
    probe = data.get(PROBE)
    poses = np.zeros((len(idx), 4, 4))
    missing = [f for f in idx if probe is None or f not in probe.by_frame]
    if missing and probe is not None and probe.timed and len(missing) == len(idx):
        poses = _interpolate_poses(probe.timed, times_s, p)
    elif missing:
        shown = ", ".join(str(f) for f in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise RecordingFormatError(f"{p}: {len(missing)} frame(s) ({shown}) have a '{BMODE}' image but no "
                                   f"'{PROBE}' pose on the same frame")
    else:
        assert probe is not None
        for k, f in enumerate(idx):
            poses[k] = _pose(probe.by_frame[f], f"{p} frame {f} '{PROBE}'")
    force = np.full(len(idx), np.nan)
    fr = data.get(FRAME_FORCE)
    if fr is not None:
        for k, f in enumerate(idx):
            v = fr.by_frame.get(f, {}).get("Scalars:scalars")
            if v is not None and _first(v) is not None:
                force[k] = float(_first(v).as_py())
    lumen = im = truth = None
    tr = data.get(TRUTH)
    if with_truth and tr is not None and TRUTH_LUMEN in data and TRUTH_INTIMA_MEDIA in data:
        lum_rows, im_rows = data[TRUTH_LUMEN].by_frame, data[TRUTH_INTIMA_MEDIA].by_frame
        if all(f in tr.by_frame and f in lum_rows and f in im_rows for f in idx):
            names = sorted({n for f in idx for n in tr.by_frame[f]})
            truth = {"frame": np.arange(len(idx), dtype=float), "time_s": times_s.copy()}
            for n in names:
                truth[n] = np.array([float(_first(tr.by_frame[f][n]).as_py()) if n in tr.by_frame[f] else np.nan
                                     for f in idx])
            # Kept as each frame's box (pipeline.masks): the truth is a small region of every frame.
            lumen = MaskStack.from_masks((_seg(lum_rows[f], f"{p} frame {f} '{TRUTH_LUMEN}'", shape) > 0 for f in idx),
                                         shape)
            im = MaskStack.from_masks((_seg(im_rows[f], f"{p} frame {f} '{TRUTH_INTIMA_MEDIA}'", shape) > 0
                                       for f in idx), shape)
        else:
            log.warning("%s: truth is incomplete (not every frame has it); reading without truth", p)
    extra = {k: v for k, v in meta.items() if k not in ("mm_per_row", "mm_per_col", "schema", "schema_version")}
    extra["frame_numbers"] = [int(f) for f in idx]
    if scan_range is not None:
        extra["scan_frames"] = scan_range
    travel = float(np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3])) if len(idx) else 0.0
    extra["scan"] = dict(scan_info, frames=len(idx), length_mm=round(travel, 2))
    try:
        return Sweep(frames=np.stack(frames), times_s=times_s, base_from_probe=poses,
                     mm_per_row=float(meta["mm_per_row"]), mm_per_col=float(meta["mm_per_col"]), force_n=force,
                     lumen_masks=lumen, im_masks=im, truth=truth, meta=extra)
    except ValueError as exc:
        raise RecordingFormatError(f"{p}: {exc}") from exc


def _seg(value: dict[str, Any], where: str, shape: tuple[int, ...]) -> np.ndarray:
    img = _image(value, "SegmentationImage", where)
    if img.shape != shape:
        raise RecordingFormatError(f"{where}: mask is {img.shape}, the frames {shape}")
    return img


def read_recorded_masks(path: str | Path, entity: str = LUMEN, *,
                        frame_numbers: list[int] | None = None) -> np.ndarray | None:
    """Masks logged per frame at ``entity`` (default the segmenter's ``us/bmode/lumen``), bool (N, rows, cols)
    for the given frame numbers (default every frame with a B-mode image; pass a sweep's
    ``meta["frame_numbers"]`` to match :func:`read_sweep_rrd`); None when the recording has none. Frames
    without a mask come back empty."""
    p = Path(path)
    data = _scan(p, {BMODE, entity})
    rows = data.get(entity)
    bmode = data.get(BMODE)
    if rows is None or bmode is None or not rows.by_frame:
        return None
    idx = (sorted(f for f, v in bmode.by_frame.items() if _has_frame(v)) if frame_numbers is None
           else [int(f) for f in frame_numbers])
    if not idx or idx[0] not in bmode.by_frame:
        raise RecordingFormatError(f"{p}: frame {idx[0] if idx else '?'} has no '{BMODE}' image")
    shape = _frame(bmode.by_frame[idx[0]], f"{p} frame {idx[0]}").shape
    out = np.zeros((len(idx), *shape), dtype=bool)
    for k, f in enumerate(idx):
        v = rows.by_frame.get(f)
        if v is not None and "SegmentationImage:buffer" in v:
            out[k] = _seg(v, f"{p} frame {f} '{entity}'", shape) > 0
    return out


def _interpolate_poses(timed: list[tuple[int, dict[str, Any]]], times_s: np.ndarray, path: Path) -> np.ndarray:
    """Poses logged on ``time`` only, interpolated at the frame times (translation linear, rotation SLERP, as
    ``device.timesync`` does live); a frame up to 0.5 s outside the poses takes the nearest one."""
    timed = sorted(timed, key=lambda r: r[0])
    t = np.array([r[0] * 1e-9 for r in timed])
    poses = np.stack([_pose(r[1], f"{path} '{PROBE}' at {r[0] * 1e-9:.3f} s") for r in timed])
    if t.size < 1 or times_s[0] < t[0] - 0.5 or times_s[-1] > t[-1] + 0.5:
        raise RecordingFormatError(f"{path}: '{PROBE}' poses (on '{TIMELINE_TIME}' only) do not cover the frames")
    if t.size == 1:
        return np.repeat(poses, len(times_s), axis=0)
    i = np.clip(np.searchsorted(t, times_s, side="right"), 1, t.size - 1)
    t0, t1 = t[i - 1], t[i]
    u = np.clip(np.divide(times_s - t0, t1 - t0, out=np.zeros(len(times_s)), where=t1 > t0), 0.0, 1.0)
    return interpolate_pose(poses[i - 1], poses[i], u)


def log_analysis(rec: Any, result: AnalysisResult, *, first_frame: int = 0, voxel_mm: float = 0.4) -> None:
    """Log the results of ``pipeline.analyze.analyze_sweep`` onto an open recording stream.

    Frame i of the result is logged at ``frame`` = first_frame + ``result.frame_numbers[i]`` (a live session
    passes the recording frame where the scan started). Per frame: ``us/bmode/lumen`` (the CCA masks used,
    class 1), ``us/bmode/intima_media`` (class 2), ``analysis/imt_mm`` on positive frames, the areas before
    and after compensation, the compensated B-mode and masks. Static: the summary, the longitudinal view
    (image, labels, overlay) and the compensated lumen as voxels of about ``voxel_mm`` in the base frame.
    """
    rr = _rr()
    summary = result.summary()
    rec.log(ANALYSIS_SUMMARY, rr.TextDocument(json.dumps(summary, indent=2, default=_json_default),
                                              media_type="text/plain"), static=True)
    _annotations(rec, ANALYSIS)
    _annotations(rec, BMODE)
    rec.log(ANALYSIS_IMT, rr.SeriesPoints(names="IMT (mm)", colors=[60, 230, 60]), static=True)
    rec.log(ANALYSIS_AREA, rr.SeriesLines(names="CCA area (px)", colors=[255, 90, 60]), static=True)
    rec.log(ANALYSIS_AREA_COMPENSATED, rr.SeriesLines(names="CCA area, compensated (px)", colors=[60, 160, 255]),
            static=True)
    view = result.longitudinal
    rec.log(ANALYSIS_LONGITUDINAL, rr.Image(view.image_smoothed, color_model="L"), static=True)
    labels = np.where(view.lumen_mask, CLASS_LUMEN, np.where(view.im_mask, CLASS_INTIMA_MEDIA, 0)).astype(np.uint8)
    rec.log(ANALYSIS_LONGITUDINAL_LABELS, rr.SegmentationImage(labels), static=True)
    rec.log(ANALYSIS_LONGITUDINAL_OVERLAY, rr.Image(view.overlay[..., ::-1].copy(), color_model="RGB"), static=True)
    _log_lumen_voxels(rec, result, voxel_mm)
    comp = result.compensation
    areas = mask_areas(result.cca_masks)
    areas_c = comp.areas_compensated_px
    for i in range(len(result)):
        rec.set_time(TIMELINE_FRAME, sequence=int(first_frame + result.frame_numbers[i]))
        rec.set_time(TIMELINE_TIME, duration=float(result.times_s[i]))
        rec.log(LUMEN, rr.SegmentationImage(result.cca_masks[i].astype(np.uint8) * CLASS_LUMEN))
        rec.log(INTIMA_MEDIA, rr.SegmentationImage(result.im_masks[i].astype(np.uint8) * CLASS_INTIMA_MEDIA))
        if result.im_identified[i] and np.isfinite(result.imt_mm[i]):
            rec.log(ANALYSIS_IMT, rr.Scalars(float(result.imt_mm[i])))
        rec.log(ANALYSIS_AREA, rr.Scalars(float(areas[i])))
        rec.log(ANALYSIS_AREA_COMPENSATED, rr.Scalars(float(areas_c[i])))
        rec.log(ANALYSIS_COMPENSATED, _lossless_frame(rr, comp.images[i]))
        rec.log(ANALYSIS_COMPENSATED_LUMEN, rr.SegmentationImage(comp.masks[i].astype(np.uint8) * CLASS_LUMEN))
        if comp.im_masks is not None:
            rec.log(ANALYSIS_COMPENSATED_INTIMA_MEDIA,
                    rr.SegmentationImage(comp.im_masks[i].astype(np.uint8) * CLASS_INTIMA_MEDIA))
        _flush_now_and_then(rec, i)


def _log_lumen_voxels(rec: Any, result: AnalysisResult, voxel_mm: float) -> None:
    """The compensated lumen as a VoxelGridMap of about ``voxel_mm`` cubes (a voxel is on where most of the
    fine voxels it covers are lumen), placed in the base frame by the volume's pose."""
    rr = _rr()
    vol = result.labels
    sx, sy, sz = vol.spacing_mm
    fx, fy, fz = (max(round(voxel_mm / s), 1) for s in (sx, sy, sz))
    nz, ny, nx = (d // f for d, f in zip(vol.data.shape, (fz, fy, fx), strict=True))
    if min(nz, ny, nx) == 0:
        return
    coarse = np.zeros((nz, ny, nx), dtype=bool)
    for a in range(nz):  # a slab of fz rows at a time, not a bool copy of the whole volume
        slab = vol.data[a * fz:(a + 1) * fz, : ny * fy, : nx * fx] == CLASS_LUMEN
        coarse[a] = slab.reshape(fz, ny, fy, nx, fx).mean(axis=(0, 2, 4)) > 0.5
    kz, ky, kx = np.nonzero(coarse)
    if kz.size == 0:
        return
    size = np.array([fx * sx, fy * sy, fz * sz])
    # The grid's voxel [0, 0, 0] starts at the corner of the fine voxel (0, 0, 0) (half a fine voxel before
    # its centre, which is the volume's origin).
    corner = vol.base_from_volume[:3, :3] @ (-0.5 * np.array([sx, sy, sz])) + vol.base_from_volume[:3, 3]
    quat = quat_from_rotation(vol.base_from_volume[:3, :3])
    rec.log(ANALYSIS_VOLUME_LUMEN, rr.VoxelGridMap(
        voxel_indices=np.stack([kx, ky, kz], -1).astype(np.int32), voxel_size=size, translation=corner,
        quaternion=rr.Quaternion(xyzw=quat), colors=[(255, 90, 60, 255)], opacity=0.6), static=True)
