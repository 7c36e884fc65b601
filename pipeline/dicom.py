"""DICOM in: single ultrasound frames and multi-frame cine loops, as scanners export them.

:func:`read_dicom` reads one file into 8-bit frames and their pixel spacing; :func:`read_dicom_sweep` turns a
cine loop into a :class:`~pipeline.sweep.Sweep` for ``carotid analyze``. Nothing is written back as DICOM.

What is read (and refused with a :class:`DicomFormatError` whose message names what is unsupported):

* **Transfer syntaxes**: the uncompressed ones (implicit and explicit VR little endian, explicit big endian,
  deflated) and RLE lossless, decoded by pydicom; JPEG baseline (``1.2.840.10008.1.2.4.50``, the lossy syntax
  ultrasound machines use most), each frame decoded with OpenCV's libjpeg. Other compressed syntaxes
  (JPEG-LS, JPEG 2000, JPEG lossless, MPEG/H.264 video...) are refused: export uncompressed or JPEG baseline.
* **Pixels**: 1 sample (``MONOCHROME2``; ``MONOCHROME1`` is inverted) or 3 samples (``RGB``, ``YBR_FULL``,
  ``YBR_FULL_422``), 8 bits; 16-bit grey is scaled to 8 bits from ``BitsStored``. ``PALETTE COLOR`` is
  refused.
* **Pixel spacing**, in this order: ``PixelSpacing`` (row, column; mm), else the ultrasound regions sequence
  (``SequenceOfUltrasoundRegions``): the largest 2-D region (``RegionSpatialFormat`` 1) whose
  ``PhysicalUnitsX/YDirection`` are 3 (cm), ``PhysicalDeltaX/Y`` converted to mm. A file with neither has no
  spacing (``None``): the caller asks for one (``carotid imt --pixel-mm``) or refuses.
* **Timing**: ``FrameTime`` (ms), else ``FrameTimeVector``, ``CineRate`` or ``RecommendedDisplayFrameRate``;
  without any, frames are assumed 1/30 s apart (said in ``meta``).

Patient identification is not copied into the outputs: only the modality, the manufacturer and model, the
SOP class and the transfer syntax go into ``meta``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

DICOM_SUFFIXES = (".dcm", ".dicom", ".dic")
JPEG_BASELINE = "1.2.840.10008.1.2.4.50"
DEFAULT_FRAME_RATE_HZ = 30.0
_UNCOMPRESSED = {
    "1.2.840.10008.1.2": "Implicit VR Little Endian",
    "1.2.840.10008.1.2.1": "Explicit VR Little Endian",
    "1.2.840.10008.1.2.2": "Explicit VR Big Endian",
    "1.2.840.10008.1.2.1.99": "Deflated Explicit VR Little Endian",
    "1.2.840.10008.1.2.5": "RLE Lossless",
}
_REFUSED_HINT = "export the images uncompressed or as JPEG baseline (1.2.840.10008.1.2.4.50)"


class DicomFormatError(ValueError):
    """A DICOM file this reader cannot use; the message names the file and what is unsupported."""


@dataclass
class DicomImage:
    """The frames of one DICOM file.

    Attributes
    ----------
    path : the file.
    frames : uint8 (N, rows, cols) grey, or (N, rows, cols, 3) RGB; N = 1 for a single frame.
    mm_per_row, mm_per_col : pixel spacing, or None when the file gives none.
    spacing_source : where the spacing came from (``"PixelSpacing"``, ``"SequenceOfUltrasoundRegions"``) or
        ``"none"``.
    frame_interval_s : seconds between frames (from the file, else 1/30: see ``frame_timing``).
    frame_timing : where ``frame_interval_s`` came from (``"FrameTime"``, ... or ``"assumed"``).
    meta : modality, manufacturer, model, SOP class, transfer syntax, photometric interpretation.
    """

    path: Path
    frames: np.ndarray
    mm_per_row: float | None
    mm_per_col: float | None
    spacing_source: str
    frame_interval_s: float
    frame_timing: str
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def is_rgb(self) -> bool:
        return self.frames.ndim == 4

    def grey(self) -> np.ndarray:
        """uint8 (N, rows, cols): RGB frames converted to luminance (ITU-R BT.601, as OpenCV does)."""
        if not self.is_rgb:
            return self.frames
        import cv2

        return np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in self.frames])


def is_dicom(path: str | Path) -> bool:
    """A ``.dcm``/``.dicom`` file, or any file with the DICOM preamble (``DICM`` at byte 128)."""
    p = Path(path)
    if not p.is_file():
        return False
    if p.suffix.lower() in DICOM_SUFFIXES:
        return True
    try:
        with open(p, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _number(ds: Any, name: str) -> float | None:
    v = getattr(ds, name, None)
    if v is None or v == "":
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


def _spacing(ds: Any, where: str) -> tuple[float | None, float | None, str]:
    ps = getattr(ds, "PixelSpacing", None)
    if ps is not None and len(ps) == 2:
        try:
            r, c = float(ps[0]), float(ps[1])
        except (TypeError, ValueError):
            raise DicomFormatError(f"{where}: PixelSpacing {list(ps)} is not two numbers") from None
        if r > 0 and c > 0:
            return r, c, "PixelSpacing"
    regions = getattr(ds, "SequenceOfUltrasoundRegions", None)
    if regions:
        best = None
        units_seen = set()
        for reg in regions:
            if int(getattr(reg, "RegionSpatialFormat", 0) or 0) != 1:  # 1 = 2-D (tissue or flow image)
                continue
            ux, uy = getattr(reg, "PhysicalUnitsXDirection", None), getattr(reg, "PhysicalUnitsYDirection", None)
            dx, dy = _number(reg, "PhysicalDeltaX"), _number(reg, "PhysicalDeltaY")
            units_seen.add((ux, uy))
            if ux != 3 or uy != 3 or not dx or not dy or dx <= 0 or dy <= 0:
                continue
            x0, x1 = getattr(reg, "RegionLocationMinX0", 0) or 0, getattr(reg, "RegionLocationMaxX1", 0) or 0
            y0, y1 = getattr(reg, "RegionLocationMinY0", 0) or 0, getattr(reg, "RegionLocationMaxY1", 0) or 0
            area = max(int(x1) - int(x0), 0) * max(int(y1) - int(y0), 0)
            if best is None or area > best[0]:
                best = (area, dy * 10.0, dx * 10.0)  # cm -> mm
        if best is not None:
            return best[1], best[2], "SequenceOfUltrasoundRegions"
        if units_seen:
            raise DicomFormatError(
                f"{where}: the ultrasound regions give no 2-D region in cm (units code 3); found unit codes "
                f"{sorted(units_seen, key=str)}: pass the pixel spacing yourself")
    return None, None, "none"


def _timing(ds: Any, n: int) -> tuple[float, str]:
    ft = _number(ds, "FrameTime")
    if ft and ft > 0:
        return ft / 1000.0, "FrameTime"
    vec = getattr(ds, "FrameTimeVector", None)
    if vec is not None and len(vec) > 1:
        try:
            steps = np.array([float(x) for x in vec[1:]])
        except (TypeError, ValueError):
            steps = np.array([])
        if steps.size and np.all(steps > 0):
            return float(np.median(steps)) / 1000.0, "FrameTimeVector"
    for name in ("CineRate", "RecommendedDisplayFrameRate"):
        rate = _number(ds, name)
        if rate and rate > 0:
            return 1.0 / rate, name
    return 1.0 / DEFAULT_FRAME_RATE_HZ, "assumed"


def _decode_jpeg_frames(ds: Any, n: int, where: str) -> list[np.ndarray]:
    import cv2
    from pydicom.encaps import generate_fragmented_frames

    out = []
    try:
        for k, fragments in enumerate(generate_fragmented_frames(ds.PixelData, number_of_frames=n)):
            buf = np.frombuffer(b"".join(fragments), dtype=np.uint8)
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DicomFormatError(f"{where}: JPEG frame {k + 1} of {n} cannot be decoded (damaged)")
            if img.ndim == 3:
                img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
            out.append(img)
    except DicomFormatError:
        raise
    except Exception as exc:  # malformed encapsulation
        raise DicomFormatError(f"{where}: the JPEG pixel data is malformed ({exc})") from exc
    if len(out) != n:
        raise DicomFormatError(f"{where}: {len(out)} JPEG frames for NumberOfFrames {n}")
    return out


def read_dicom(path: str | Path) -> DicomImage:
    """Read a DICOM image or cine loop (see the module docstring for what is supported).

    Raises
    ------
    FileNotFoundError
        No such file.
    DicomFormatError
        Not DICOM, no pixel data, or an unsupported transfer syntax, photometric interpretation or bit depth
        (the message names it).
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p} does not exist")
    where = str(p)
    try:
        ds = pydicom.dcmread(p)
    except InvalidDicomError as exc:
        raise DicomFormatError(f"{where} is not a DICOM file (no 'DICM' preamble and no file meta header)") from exc
    except Exception as exc:  # truncated or corrupt data elements
        raise DicomFormatError(f"{where}: the DICOM file is damaged ({type(exc).__name__}: {exc})") from exc
    if "PixelData" not in ds:
        kind = getattr(ds, "SOPClassUID", None)
        name = getattr(kind, "name", str(kind)) if kind is not None else "unknown"
        raise DicomFormatError(f"{where} holds no image (no PixelData; SOP class {name})")
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    ts_uid = str(ts) if ts is not None else "1.2.840.10008.1.2"
    ts_name = getattr(ts, "name", ts_uid) if ts is not None else _UNCOMPRESSED[ts_uid]
    if ts_uid not in _UNCOMPRESSED and ts_uid != JPEG_BASELINE:
        raise DicomFormatError(f"{where}: transfer syntax {ts_name} ({ts_uid}) is not supported: {_REFUSED_HINT}")
    spp = int(getattr(ds, "SamplesPerPixel", 1) or 1)
    photometric = str(getattr(ds, "PhotometricInterpretation", "MONOCHROME2")).strip().upper()
    bits = int(getattr(ds, "BitsAllocated", 8) or 8)
    stored = int(getattr(ds, "BitsStored", bits) or bits)
    n = int(getattr(ds, "NumberOfFrames", 1) or 1)
    if photometric == "PALETTE COLOR":
        raise DicomFormatError(f"{where}: PALETTE COLOR images are not supported; export grey or RGB")
    if spp == 1 and photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise DicomFormatError(f"{where}: photometric interpretation {photometric} with 1 sample is not supported")
    if spp == 3 and not (photometric == "RGB" or photometric.startswith("YBR_FULL")):
        raise DicomFormatError(f"{where}: photometric interpretation {photometric} is not supported; "
                               "export RGB, YBR_FULL or YBR_FULL_422")
    if spp not in (1, 3):
        raise DicomFormatError(f"{where}: {spp} samples per pixel are not supported (1: grey, 3: colour)")
    if bits not in (8, 16) or (bits == 16 and spp != 1):
        raise DicomFormatError(f"{where}: {bits}-bit {'colour' if spp == 3 else 'grey'} pixels are not supported "
                               "(8-bit grey or colour, or 16-bit grey)")
    if ts_uid == JPEG_BASELINE:
        frames = np.stack(_decode_jpeg_frames(ds, n, where))
        if spp == 1 and frames.ndim == 4:
            frames = frames[..., 0]
    else:
        try:
            arr = ds.pixel_array  # converts YBR_FULL to RGB
        except Exception as exc:
            raise DicomFormatError(f"{where}: the pixel data cannot be decoded ({type(exc).__name__}: {exc})") \
                from exc
        frames = np.asarray(arr)
        if n == 1:
            frames = frames[None]
    if frames.ndim not in (3, 4) or len(frames) != n:
        raise DicomFormatError(f"{where}: pixel data of shape {frames.shape} for {n} frame(s)")
    if frames.dtype != np.uint8:
        if not np.issubdtype(frames.dtype, np.integer):
            raise DicomFormatError(f"{where}: {frames.dtype} pixels are not supported")
        shift = max(int(stored) - 8, 0)
        frames = np.clip(frames.astype(np.int64) >> shift, 0, 255).astype(np.uint8)
    if photometric == "MONOCHROME1":
        frames = 255 - frames
    if frames.ndim == 4 and frames.shape[-1] != 3:
        raise DicomFormatError(f"{where}: colour frames with {frames.shape[-1]} channels")
    mm_row, mm_col, source = _spacing(ds, where)
    dt, timing = _timing(ds, n)
    sop = getattr(ds, "SOPClassUID", None)
    meta = {
        "modality": str(getattr(ds, "Modality", "")),
        "manufacturer": str(getattr(ds, "Manufacturer", "")),
        "model": str(getattr(ds, "ManufacturerModelName", "")),
        "sop_class": getattr(sop, "name", str(sop)) if sop is not None else "",
        "transfer_syntax": ts_name,
        "photometric": photometric,
    }
    return DicomImage(path=p, frames=np.ascontiguousarray(frames), mm_per_row=mm_row, mm_per_col=mm_col,
                      spacing_source=source, frame_interval_s=dt, frame_timing=timing, meta=meta)


def read_dicom_sweep(path: str | Path, *, frame_spacing_mm: float | None = None) -> Any:
    """A DICOM cine loop as a :class:`~pipeline.sweep.Sweep` whose pose is unknown.

    The frames are stacked along the frame index: frame ``i`` lies ``i * frame_spacing_mm`` along the probe's
    elevation (y) axis, image planes parallel, which is what a steady freehand or robotic sweep gives
    approximately. ``meta["source"]`` says so (``pose: "unknown..."``), and ``carotid analyze`` repeats it in
    its summary.

    Raises
    ------
    DicomFormatError
        As :func:`read_dicom`; also when the file has no pixel spacing, a single frame, or no
        ``frame_spacing_mm`` is given.
    """
    from pipeline.sweep import Sweep

    img = read_dicom(path)
    where = str(img.path)
    if frame_spacing_mm is None:
        raise DicomFormatError(f"{where}: a DICOM cine loop carries no probe pose: give the distance between "
                               "frames with --frame-spacing-mm (e.g. 0.1)")
    if not (np.isfinite(frame_spacing_mm) and 0 < frame_spacing_mm <= 10):
        raise DicomFormatError(f"--frame-spacing-mm must be within (0, 10] mm, got {frame_spacing_mm}")
    if img.mm_per_row is None or img.mm_per_col is None:
        raise DicomFormatError(f"{where} gives no pixel spacing (PixelSpacing or SequenceOfUltrasoundRegions); "
                               "the analysis needs mm")
    n = len(img.frames)
    if n < 2:
        raise DicomFormatError(f"{where} holds a single frame; the analysis needs a cine loop (for one image use "
                               "carotid imt)")
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 1, 3] = np.arange(n) * float(frame_spacing_mm)
    times = np.arange(n) * img.frame_interval_s
    source = {
        "kind": "dicom",
        "path": str(img.path),
        "pose": f"unknown: frames stacked along the frame index, {frame_spacing_mm:g} mm apart "
                "(--frame-spacing-mm), image planes parallel",
        "pixel_spacing_from": img.spacing_source,
        "frame_timing_from": img.frame_timing,
        "colour": "RGB converted to grey" if img.is_rgb else "grey",
        **img.meta,
    }
    if img.frame_timing == "assumed":
        log.warning("%s gives no frame timing: frames assumed %.0f Hz", where, DEFAULT_FRAME_RATE_HZ)
    return Sweep(frames=img.grey(), times_s=times, base_from_probe=poses, mm_per_row=float(img.mm_per_row),
                 mm_per_col=float(img.mm_per_col),
                 meta={"frame_rate_hz": 1.0 / img.frame_interval_s, "source": source, "pose_known": False})
