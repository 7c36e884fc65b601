"""PLUS toolkit interoperability: sequence files (``.igs.mha``, ``.mha``/``.mhd`` + ``.raw``, compressed or not)
and device-set configuration XML (``CoordinateDefinitions``, ``VolumeReconstruction``), read into a
:class:`~pipeline.sweep.Sweep` and a :class:`~pipeline.freehand.ReconstructionConfig`.

PLUS conventions (what the files mean; see ``docs/interop.md``):

* A sequence file is a MetaImage whose last axis lists the frames; per-frame header fields are
  ``Seq_FrameNNNN_<From>To<To>Transform`` (16 numbers, a row-major 4x4, mm), ``..._<From>To<To>TransformStatus``
  (``OK``/``INVALID``), ``..._Timestamp`` (s) and ``..._ImageStatus``.
* Pixel ``(u, v)``, u the column and v the row of the frame as held in memory in ``MF`` orientation (row 0
  nearest the transducer), is at ``ImageToReference @ (u, v, 0, 1)``; ImageToReference is composed from the
  per-frame transforms and the fixed ``CoordinateDefinitions`` ones, e.g.
  ``inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe``. ``ImageToProbe`` carries the pixel spacing.
* Frames stored in another ``UltrasoundImageOrientation`` (``MN``, ``UF``, ``UN``) are flipped to ``MF`` on
  reading, as PLUS does.

The Sweep's pose convention (probe frame, pixels centred on the probe axis in mm) is not PLUS's, so the reader
keeps PLUS's exact per-frame transform in ``sweep.meta["image_to_reference"]`` ((N, 4, 4), pixel units to mm)
and derives ``base_from_probe`` from it (:func:`base_from_probe_from_image_to_reference`). Frames whose
ImageToReference uses a transform with status INVALID, or whose image status is not OK, are left out and
counted in ``sweep.meta["plus_skipped"]``.
"""

from __future__ import annotations

import logging
import re
import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from device.frames import centre_col
from pipeline.freehand import HoleFillingElement, ReconstructionConfig
from pipeline.sweep import Sweep
from pipeline.volumes import VolumeFormatError, _met_dtype, read_metaimage_header, read_metaimage_pixels

log = logging.getLogger(__name__)

_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$", re.IGNORECASE)


class PlusFormatError(ValueError):
    """A PLUS sequence or configuration file is unusable; the message names the file and the problem."""


# ---------------------------------------------------------------------------------------------------------
# Transform names and chains
# ---------------------------------------------------------------------------------------------------------


def split_transform_name(name: str) -> tuple[str, str] | None:
    """``"ProbeToTracker"`` -> ``("Probe", "Tracker")``; None when the name is not ``<From>To<To>``.

    Like PLUS, the split is at a ``To`` followed by a capital letter; a name with several such places
    (ambiguous) is rejected.
    """
    if name.endswith("Transform"):
        name = name[: -len("Transform")]
    cuts = [m.start() for m in re.finditer("To", name) if m.start() > 0 and m.end() < len(name)
            and name[m.end()].isupper() and name[0].isupper()]
    if len(cuts) != 1:
        return None
    return name[: cuts[0]], name[cuts[0] + 2:]


def _parse_matrix(text: str, where: str) -> np.ndarray:
    try:
        vals = [float(t) for t in text.split()]
    except ValueError:
        raise PlusFormatError(f"{where}: {text[:80]!r} is not 16 numbers") from None
    if len(vals) != 16:
        raise PlusFormatError(f"{where}: a 4x4 transform needs 16 numbers, got {len(vals)}")
    m = np.array(vals, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(m)):
        raise PlusFormatError(f"{where}: the transform has non-finite values")
    return m


def find_transform_chain(available: list[str], source: str, target: str) -> list[tuple[str, bool]]:
    """The shortest chain of named transforms taking ``source`` coordinates to ``target`` coordinates.

    Parameters
    ----------
    available : transform names ``<From>To<To>`` (without the ``Transform`` suffix).
    source, target : coordinate frame names, e.g. ``"Image"`` and ``"Reference"``.

    Returns
    -------
    list of (name, inverted) in application order: ``target_from_source = M_k @ ... @ M_1`` where
    ``M_i = T[name]`` or its inverse.

    Raises
    ------
    LookupError
        No chain connects the two frames (the message lists what is available).
    """
    edges: dict[str, list[tuple[str, str, bool]]] = {}
    for name in available:
        parts = split_transform_name(name)
        if parts is None:
            continue
        a, b = parts
        edges.setdefault(a, []).append((b, name, False))
        edges.setdefault(b, []).append((a, name, True))
    if source == target:
        return []
    prev: dict[str, tuple[str, str, bool]] = {}
    queue = deque([source])
    seen = {source}
    while queue:
        node = queue.popleft()
        for nxt, name, inv in edges.get(node, []):
            if nxt in seen:
                continue
            seen.add(nxt)
            prev[nxt] = (node, name, inv)
            if nxt == target:
                chain = []
                cur = target
                while cur != source:
                    p, nm, iv = prev[cur]
                    chain.append((nm, iv))
                    cur = p
                return chain[::-1]
            queue.append(nxt)
    raise LookupError(
        f"no chain of transforms leads from {source} to {target}; available: {', '.join(sorted(available)) or 'none'}"
        f" (frames reachable from {source}: {', '.join(sorted(seen))})")


# ---------------------------------------------------------------------------------------------------------
# Device-set configuration
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlusConfig:
    """What this project uses of a PLUS device-set XML.

    Attributes
    ----------
    path : the XML file.
    transforms : fixed ``CoordinateDefinitions`` transforms by name (``"ImageToProbe"``: (4, 4), mm).
    reconstruction : the ``VolumeReconstruction`` element, or None when the file has none.
    """

    path: Path
    transforms: dict[str, np.ndarray] = field(default_factory=dict)
    reconstruction: ReconstructionConfig | None = None


def _attr_numbers(el: ET.Element, name: str, count: int, where: str) -> tuple[float, ...] | None:
    text = el.get(name)
    if text is None:
        return None
    try:
        vals = tuple(float(t) for t in text.split())
    except ValueError:
        raise PlusFormatError(f"{where}: {name}={text!r} is not a list of numbers") from None
    if len(vals) != count:
        raise PlusFormatError(f"{where}: {name} needs {count} numbers, got {len(vals)} ({text!r})")
    return vals


def _reconstruction_config(el: ET.Element, where: str) -> ReconstructionConfig:
    spacing = _attr_numbers(el, "OutputSpacing", 3, where)
    if spacing is None:
        raise PlusFormatError(f"{where}: VolumeReconstruction has no OutputSpacing (required by PLUS)")
    interp = (el.get("Interpolation") or "NEAREST_NEIGHBOR").upper()
    optim = (el.get("Optimization") or "FULL").upper()
    comp = el.get("CompoundingMode")
    if comp is None:
        # Deprecated attributes (PLUS 2014): Compounding ON/OFF and Calculation WEIGHTED_AVERAGE/MAXIMUM.
        calc = (el.get("Calculation") or "").upper()
        compounding_on = (el.get("Compounding") or "ON").upper() == "ON"
        comp = "MAXIMUM" if calc == "MAXIMUM" else ("MEAN" if compounding_on else "LATEST")
        log.warning("%s: CompoundingMode not set; assuming %s, as PLUS does", where, comp)
    comp = comp.upper()
    if comp == "IMPORTANCEMASK":
        comp = "IMPORTANCE_MASK"
    fill = (el.get("FillHoles") or "OFF").upper() == "ON"
    elements: list[HoleFillingElement] = []
    if fill:
        hf = el.find("HoleFilling")
        if hf is None:
            raise PlusFormatError(f"{where}: FillHoles is ON but there is no HoleFilling element")
        for i, e in enumerate(hf.findall("HoleFillingElement")):
            kind = (e.get("Type") or "").upper()
            w = f"{where}: HoleFillingElement {i}"

            def num(name: str, cast: type, *, required: bool, _e: ET.Element = e, _w: str = w) -> Any:
                v = _e.get(name)
                if v is None:
                    if required:
                        raise PlusFormatError(f"{_w} ({_e.get('Type')}) needs a {name} attribute")
                    return None
                try:
                    return cast(float(v)) if cast is int else cast(v)
                except ValueError:
                    raise PlusFormatError(f"{_w}: {name}={v!r} is not a number") from None

            if kind == "STICK":
                elements.append(HoleFillingElement(
                    type="STICK", stick_length_limit=num("StickLengthLimit", int, required=True),
                    number_of_sticks_to_use=num("NumberOfSticksToUse", int, required=True)))
            elif kind in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION", "NEAREST_NEIGHBOR", "DISTANCE_WEIGHT_INVERSE"):
                needs_stdev = kind.startswith("GAUSSIAN")
                elements.append(HoleFillingElement(
                    type=kind, size=num("Size", int, required=True),
                    stdev=num("Stdev", float, required=needs_stdev) or 0.0,
                    min_ratio=num("MinimumKnownVoxelsRatio", float, required=True)))
            else:
                raise PlusFormatError(f"{w}: unknown Type {e.get('Type')!r}; PLUS knows GAUSSIAN, "
                                      "GAUSSIAN_ACCUMULATION, STICK, NEAREST_NEIGHBOR, DISTANCE_WEIGHT_INVERSE")
    clip_o = _attr_numbers(el, "ClipRectangleOrigin", 2, where)
    clip_s = _attr_numbers(el, "ClipRectangleSize", 2, where)
    fan_angles = _attr_numbers(el, "FanAnglesDeg", 2, where) or _attr_numbers(el, "FanAngles", 2, where)
    fan_origin = _attr_numbers(el, "FanOriginPixel", 2, where) or _attr_numbers(el, "FanOrigin", 2, where)

    def scalar(name: str) -> float | None:
        v = el.get(name)
        if v is None:
            return None
        try:
            return float(v)
        except ValueError:
            raise PlusFormatError(f"{where}: {name}={v!r} is not a number") from None

    if (el.get("EnableFanAnglesAutoDetect") or "FALSE").upper() == "TRUE":
        raise PlusFormatError(f"{where}: EnableFanAnglesAutoDetect is not supported; give FanAnglesDeg instead")
    threads = scalar("NumberOfThreads")
    radius_stop = scalar("FanRadiusStopPixel")
    if radius_stop is None:
        radius_stop = scalar("FanDepth")
    try:
        return ReconstructionConfig(
            output_spacing_mm=(spacing[0], spacing[1], spacing[2]),
            interpolation=interp, optimization=optim, compounding=comp, fill_holes=fill,
            hole_filling=tuple(elements),
            clip_rectangle_origin=None if clip_o is None else (int(clip_o[0]), int(clip_o[1])),
            clip_rectangle_size=None if clip_s is None else (int(clip_s[0]), int(clip_s[1])),
            fan_angles_deg=None if fan_angles is None else (fan_angles[0], fan_angles[1]),
            fan_origin_pixel=None if fan_origin is None else (fan_origin[0], fan_origin[1]),
            fan_radius_start_pixel=scalar("FanRadiusStartPixel") or 0.0,
            fan_radius_stop_pixel=500.0 if radius_stop is None else radius_stop,
            pixel_rejection_threshold=scalar("PixelRejectionThreshold"),
            skip_interval=int(scalar("SkipInterval") or 1),
            image_frame=el.get("ImageCoordinateFrame") or "Image",
            reference_frame=el.get("ReferenceCoordinateFrame") or "Reference",
            number_of_threads=None if threads is None else int(threads),
            importance_mask_file=el.get("ImportanceMaskFilename"),
        )
    except ValueError as exc:
        raise PlusFormatError(f"{where}: VolumeReconstruction: {exc}") from exc


def read_plus_config(path: str | Path) -> PlusConfig:
    """Read a PLUS device-set XML: the fixed transforms and the volume reconstruction settings.

    Raises
    ------
    PlusFormatError
        The file is missing, not XML, or an element is malformed (named in the message).
    """
    path = Path(path)
    if not path.is_file():
        raise PlusFormatError(f"{path} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise PlusFormatError(f"{path} is not valid XML: {exc}") from exc
    transforms: dict[str, np.ndarray] = {}
    coord = root.find(".//CoordinateDefinitions")
    if coord is not None:
        for i, t in enumerate(coord.findall("Transform")):
            src, dst, mat = t.get("From"), t.get("To"), t.get("Matrix")
            if not src or not dst or mat is None:
                raise PlusFormatError(f"{path}: CoordinateDefinitions Transform {i} needs From, To and Matrix")
            transforms[f"{src}To{dst}"] = _parse_matrix(mat, f"{path}: transform {src}To{dst}")
    recon_el = root.find(".//VolumeReconstruction")
    recon = None if recon_el is None else _reconstruction_config(recon_el, str(path))
    log.debug("%s: transforms %s, reconstruction %s", path, sorted(transforms), recon)
    return PlusConfig(path=path, transforms=transforms, reconstruction=recon)


# ---------------------------------------------------------------------------------------------------------
# Sequence files
# ---------------------------------------------------------------------------------------------------------


@dataclass
class PlusSequence:
    """A PLUS sequence file as stored: every frame, every per-frame field.

    Attributes
    ----------
    path : the file.
    frames : uint8 (N, rows, cols) in MF orientation (row 0 nearest the transducer).
    timestamps_s : (N,) ``Seq_FrameNNNN_Timestamp``, NaN where absent.
    transforms : name (``"ProbeToTracker"``) -> (N, 4, 4); NaN where a frame lacks it.
    transform_ok : name -> bool (N,): status OK (frames without a status field count as OK).
    image_ok : bool (N,): ``ImageStatus`` OK (or absent).
    fields : the header's non-frame fields, in file order.
    frame_fields : other per-frame fields (name -> list of N strings, "" where absent).
    orientation : ``UltrasoundImageOrientation`` as stored in the file.
    """

    path: Path
    frames: np.ndarray
    timestamps_s: np.ndarray
    transforms: dict[str, np.ndarray]
    transform_ok: dict[str, np.ndarray]
    image_ok: np.ndarray
    fields: list[tuple[str, str]]
    frame_fields: dict[str, list[str]]
    orientation: str

    @property
    def transform_names(self) -> list[str]:
        return sorted(self.transforms)


def read_plus_sequence_file(path: str | Path) -> PlusSequence:
    """Read a PLUS sequence file (MetaImage ``.igs.mha``/``.mha``, or ``.mhd`` + ``.raw``/``.zraw``).

    Raises
    ------
    PlusFormatError
        Not a sequence of 2-D single-channel 8-bit frames, a corrupt header, a missing or short data file
        (the message says which and what to do).
    """
    path = Path(path)
    try:
        header = read_metaimage_header(path)
    except VolumeFormatError as exc:
        raise PlusFormatError(str(exc)) from exc
    plain: list[tuple[str, str]] = []
    per_frame: dict[int, dict[str, str]] = {}
    for key, value in header.fields:
        m = _FRAME_FIELD.match(key)
        if m:
            per_frame.setdefault(int(m.group(1)), {})[m.group(2)] = value
        else:
            plain.append((key, value))
    dims_text = header.get("DimSize")
    if dims_text is None:
        raise PlusFormatError(f"{path}: the header has no DimSize")
    try:
        dims = [int(float(t)) for t in dims_text.split()]
    except ValueError:
        raise PlusFormatError(f"{path}: DimSize = {dims_text!r} is not a list of integers") from None
    kinds_text = header.get("Kinds")
    kinds = kinds_text.split() if kinds_text else ["domain"] * (len(dims) - 1) + ["list"]
    if len(kinds) != len(dims):
        raise PlusFormatError(f"{path}: Kinds ({kinds_text}) and DimSize ({dims_text}) differ in length")
    spatial = [d for d, k in zip(dims, kinds, strict=True) if k.lower() == "domain"]
    listed = [d for d, k in zip(dims, kinds, strict=True) if k.lower() in ("list", "time")]
    n_frames = listed[0] if listed else 1
    if len(spatial) < 2 or any(s != 1 for s in spatial[2:]):
        raise PlusFormatError(f"{path}: frames of size {spatial} are not 2-D images; volumetric sequences are "
                              "not supported")
    cols, rows = spatial[0], spatial[1]
    nchan = int(header.get("ElementNumberOfChannels") or 1)
    try:
        dtype = _met_dtype(header)
    except VolumeFormatError as exc:
        raise PlusFormatError(str(exc)) from exc
    if nchan != 1 or dtype.kind != "u" or dtype.itemsize != 1:
        raise PlusFormatError(f"{path}: frames are {header.get('ElementType')} with {nchan} channel(s); only "
                              "single-channel 8-bit (MET_UCHAR) B-mode sequences are supported")
    try:
        flat = read_metaimage_pixels(header, n_frames * rows * cols, dtype)
    except VolumeFormatError as exc:
        raise PlusFormatError(str(exc)) from exc
    frames = flat.reshape(n_frames, rows, cols).copy()
    spacing = header.numbers("ElementSpacing")
    if spacing is not None and np.any(spacing[:2] != 1):
        log.info("%s: ElementSpacing %s is ignored: PLUS images are in pixels, ImageToProbe carries the spacing",
                 path, header.get("ElementSpacing"))
    orientation = (header.get("UltrasoundImageOrientation") or "MF").upper()
    frames = _to_mf(frames, orientation, path)
    transforms: dict[str, np.ndarray] = {}
    transform_ok: dict[str, np.ndarray] = {}
    timestamps = np.full(n_frames, np.nan)
    image_ok = np.ones(n_frames, dtype=bool)
    other: dict[str, list[str]] = {}
    stray = sorted(i for i in per_frame if i >= n_frames)
    if stray:
        log.warning("%s: per-frame fields for frame(s) %s beyond the %d frames of pixel data are ignored",
                    path, stray[:5], n_frames)
    for i in range(n_frames):
        ff = per_frame.get(i, {})
        for key, value in ff.items():
            if key.endswith("TransformStatus"):
                name = key[: -len("TransformStatus")]
                transform_ok.setdefault(name, np.ones(n_frames, dtype=bool))[i] = value.strip().upper() == "OK"
            elif key.endswith("Transform"):
                name = key[: -len("Transform")]
                arr = transforms.setdefault(name, np.full((n_frames, 4, 4), np.nan))
                arr[i] = _parse_matrix(value, f"{path}: Seq_Frame{i:04d}_{key}")
            elif key.lower() == "timestamp":
                try:
                    timestamps[i] = float(value)
                except ValueError:
                    raise PlusFormatError(f"{path}: Seq_Frame{i:04d}_Timestamp = {value!r} is not a number") from None
            elif key.lower() == "imagestatus":
                image_ok[i] = value.strip().upper() == "OK"
            else:
                other.setdefault(key, [""] * n_frames)[i] = value
    for name in transforms:
        transform_ok.setdefault(name, np.ones(n_frames, dtype=bool))
        missing = ~np.all(np.isfinite(transforms[name]), axis=(1, 2))
        transform_ok[name] &= ~missing
    for name in list(transform_ok):
        if name not in transforms:
            log.debug("%s: %sTransformStatus without the transform; ignored", path, name)
            del transform_ok[name]
    log.info("%s: %d frames %dx%d, orientation %s, transforms %s", path, n_frames, rows, cols, orientation,
             ", ".join(sorted(transforms)) or "none")
    return PlusSequence(path=path, frames=frames, timestamps_s=timestamps, transforms=transforms,
                        transform_ok=transform_ok, image_ok=image_ok, fields=plain, frame_fields=other,
                        orientation=orientation)


def _to_mf(frames: np.ndarray, orientation: str, path: Path) -> np.ndarray:
    """Flip frames from the file's orientation to MF (PLUS's in-memory B-mode orientation)."""
    o = orientation[:2]
    if o not in ("MF", "MN", "UF", "UN"):
        raise PlusFormatError(f"{path}: UltrasoundImageOrientation {orientation} is not supported "
                              "(MF, MN, UF, UN are)")
    if o[0] == "U":
        frames = frames[:, :, ::-1]
    if o[1] == "N":
        frames = frames[:, ::-1, :]
    return np.ascontiguousarray(frames)


def image_to_reference(sequence: PlusSequence, config: PlusConfig | None = None, *, image_frame: str = "Image",
                       reference_frame: str = "Reference") -> tuple[np.ndarray, np.ndarray, list[tuple[str, bool]]]:
    """Per-frame ImageToReference (pixel (u, v, 0, 1) to reference mm) from the sequence and config transforms.

    Returns
    -------
    matrices : (N, 4, 4); NaN for frames where a needed transform is missing.
    valid : bool (N,): every per-frame transform in the chain has status OK.
    chain : the (name, inverted) chain used (see :func:`find_transform_chain`).

    Raises
    ------
    PlusFormatError
        No chain of transforms connects the two frames; the message lists the transforms each file has.
    """
    fixed = dict(config.transforms) if config else {}
    name = f"{image_frame}To{reference_frame}"
    n = len(sequence.frames)
    available = sorted(set(sequence.transforms) | set(fixed))
    try:
        chain = [(name, False)] if name in sequence.transforms else find_transform_chain(
            available, image_frame, reference_frame)
    except LookupError as exc:
        where = f" and {config.path} defines {', '.join(sorted(fixed)) or 'none'}" if config else \
            " (no --plus-config given: an ImageToProbe calibration usually lives there)"
        raise PlusFormatError(
            f"cannot compute {name}: {sequence.path} has {', '.join(sequence.transform_names) or 'no transforms'}"
            f"{where}. {exc}") from exc
    out = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    valid = np.ones(n, dtype=bool)
    for tname, inverted in chain:
        if tname in sequence.transforms:
            m = sequence.transforms[tname]
            valid &= sequence.transform_ok[tname]
            good = np.all(np.isfinite(m), axis=(1, 2))
            mm = np.where(good[:, None, None], m, np.eye(4))
            if inverted:
                mm = np.linalg.inv(mm)
            mm[~good] = np.nan
        else:
            mm = np.broadcast_to(np.linalg.inv(fixed[tname]) if inverted else fixed[tname], (n, 4, 4))
        out = mm @ out
    return out, valid, chain


def base_from_probe_from_image_to_reference(m: np.ndarray, cols: int) -> tuple[np.ndarray, float, float, float]:
    """The Sweep pose for PLUS ImageToReference matrices, and the pixel spacing.

    The Sweep puts pixel (row, col) at ``base_from_probe @ ((col - (cols-1)/2) * mm_per_col, 0,
    row * mm_per_row, 1)``; PLUS at ``M @ (col, row, 0, 1)``. Their x axis is ``M[:, 0] / mm_per_col``, their z
    axis ``M[:, 1] / mm_per_row``, their origin ``M @ ((cols-1)/2, 0, 0, 1)``, and y completes a right-handed
    frame. When ``M``'s pixel axes are not exactly orthogonal (calibrations often carry a little shear) the
    rotation is the nearest one (SVD); the largest resulting position error over the image is returned.

    Parameters
    ----------
    m : (N, 4, 4) ImageToReference.
    cols : image width in pixels.

    Returns
    -------
    base_from_probe : (N, 4, 4) rigid.
    mm_per_row, mm_per_col : median pixel spacing, mm.
    max_error_mm : the largest distance, at the image's corners, between the two conventions' pixel positions
        (0 for orthogonal calibrations; the row count is taken as ``cols`` for this bound).
    """
    m = np.asarray(m, dtype=np.float64)
    ax = m[:, :3, 0]
    az = m[:, :3, 1]
    sx = np.linalg.norm(ax, axis=1)
    sz = np.linalg.norm(az, axis=1)
    if np.any(sx <= 0) or np.any(sz <= 0):
        raise ValueError("an ImageToReference matrix has a zero pixel axis")
    mm_col, mm_row = float(np.median(sx)), float(np.median(sz))
    x = ax / sx[:, None]
    z = az / sz[:, None]
    y = np.cross(z, x)
    r = np.stack([x, y, z], axis=-1)
    u, _, vt = np.linalg.svd(r)
    rot = u @ vt
    det = np.linalg.det(rot)
    if np.any(det < 0):  # cannot happen for y = z x x, but keep the frame proper
        u[det < 0, :, -1] *= -1
        rot = u @ vt
    out = np.broadcast_to(np.eye(4), m.shape).copy()
    out[:, :3, :3] = rot
    c0 = centre_col(cols)  # the column on the probe's axis z_E (device.frames)
    out[:, :3, 3] = m[:, :3, 3] + c0 * m[:, :3, 0]
    # error at corners (col 0 / cols-1, row 0 / cols-1)
    err = 0.0
    for col in (0.0, cols - 1.0):
        for row in (0.0, cols - 1.0):
            p_plus = m[:, :3, 0] * col + m[:, :3, 1] * row + m[:, :3, 3]
            pe = np.array([(col - c0) * mm_col, 0.0, row * mm_row])
            p_sweep = out[:, :3, :3] @ pe + out[:, :3, 3]
            err = max(err, float(np.max(np.linalg.norm(p_plus - p_sweep, axis=1))))
    return out, mm_row, mm_col, err


def read_plus_sweep(path: str | Path, config: PlusConfig | str | Path | None = None, *,
                    image_frame: str | None = None, reference_frame: str | None = None) -> Sweep:
    """Read a PLUS sequence into a :class:`Sweep` (valid frames only), with PLUS's transforms in ``meta``.

    Parameters
    ----------
    path : the sequence file.
    config : a :class:`PlusConfig` or the device-set XML path (its CoordinateDefinitions complete the chain).
    image_frame, reference_frame : coordinate frames; default from the config's VolumeReconstruction
        (``ImageCoordinateFrame``/``ReferenceCoordinateFrame``), else ``Image`` and ``Reference``.

    Returns
    -------
    Sweep whose ``meta`` holds ``image_to_reference`` (N, 4, 4), ``plus_frame_index`` (N,) (index in the file),
    ``plus_transforms`` (names in the file), ``plus_config_transforms``, ``plus_chain``,
    ``plus_skipped`` ({"invalid_transform": n, "invalid_image": n}), ``plus_frame_count`` and
    ``calibration_shear_mm`` (see :func:`base_from_probe_from_image_to_reference`).

    Raises
    ------
    PlusFormatError
        Unreadable file, no chain to the reference frame, or no valid frame at all.
    """
    if config is not None and not isinstance(config, PlusConfig):
        config = read_plus_config(config)
    seq = read_plus_sequence_file(path)
    recon = config.reconstruction if config else None
    img = image_frame or (recon.image_frame if recon else "Image")
    ref = reference_frame or (recon.reference_frame if recon else "Reference")
    mats, valid, chain = image_to_reference(seq, config, image_frame=img, reference_frame=ref)
    ok_tf = valid & np.all(np.isfinite(mats), axis=(1, 2))
    keep = ok_tf & seq.image_ok
    skipped = {"invalid_transform": int(np.sum(~ok_tf)), "invalid_image": int(np.sum(ok_tf & ~seq.image_ok))}
    if skipped["invalid_transform"] or skipped["invalid_image"]:
        log.warning("%s: %d of %d frames left out (%d with an INVALID or missing transform in %s, %d with an "
                    "invalid image)", seq.path, int(np.sum(~keep)), len(keep), skipped["invalid_transform"],
                    " @ ".join(n for n, _ in chain), skipped["invalid_image"])
    if not np.any(keep):
        raise PlusFormatError(f"{seq.path}: no frame has a valid {img}To{ref} transform")
    idx = np.flatnonzero(keep)
    times = seq.timestamps_s[idx]
    if not np.all(np.isfinite(times)):
        log.warning("%s: some frames have no Timestamp; using the frame index / 30 Hz", seq.path)
        times = np.where(np.isfinite(times), times, idx / 30.0)
    if len(times) > 1 and np.any(np.diff(times) <= 0):
        raise PlusFormatError(f"{seq.path}: frame timestamps are not strictly increasing")
    cols = seq.frames.shape[2]
    pose, mm_row, mm_col, err = base_from_probe_from_image_to_reference(mats[idx], cols)
    if err > 0.05:
        log.info("%s: the calibration is not a pure scaled rotation; the Sweep pose differs from PLUS's pixel "
                 "positions by up to %.2f mm (reconstruction uses PLUS's exact transforms)", seq.path, err)
    meta: dict[str, Any] = {
        "source": {"kind": "plus", "file": str(seq.path), "orientation": seq.orientation,
                   "config": str(config.path) if config else None},
        "frame_rate_hz": float(1.0 / np.median(np.diff(times))) if len(times) > 1 else 0.0,
        "image_to_reference": mats[idx],
        "plus_frame_index": idx,
        "plus_frame_count": len(seq.frames),
        "plus_transforms": seq.transform_names,
        "plus_config_transforms": sorted(config.transforms) if config else [],
        "plus_chain": [f"{'inv ' if inv else ''}{n}" for n, inv in chain],
        "plus_skipped": skipped,
        "plus_image_frame": img,
        "plus_reference_frame": ref,
        "calibration_shear_mm": err,
    }
    return Sweep(frames=seq.frames[idx], times_s=times, base_from_probe=pose, mm_per_row=mm_row, mm_per_col=mm_col,
                 meta=meta)
