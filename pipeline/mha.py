"""MetaImage (``.mha``: header and data in one file) writer and reader, for volumes with mm geometry.

The header is ITK's MetaImage text header; the fields written are ``ObjectType``, ``NDims``, ``BinaryData``,
``BinaryDataByteOrderMSB``, ``CompressedData`` (and ``CompressedDataSize``), ``TransformMatrix`` (direction
cosines, row-major as ITK writes them), ``Offset`` (position of the first voxel's centre, mm),
``CenterOfRotation``, ``AnatomicalOrientation``, ``ElementSpacing`` (mm), ``DimSize``, ``ElementType`` and
``ElementDataFile = LOCAL``. Arrays are given in C order (z, y, x), i.e. x varies fastest, as MetaImage
stores them. 3D Slicer, ITK, VTK and PLUS read these files.

The reader also accepts ``.mhd`` headers with a separate raw data file, and keeps every header field (PLUS
sequence files carry per-frame fields such as ``Seq_Frame0000_ImageToReferenceTransform``) in
:attr:`MetaImage.header`.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.reconstruct import Volume

log = logging.getLogger(__name__)

_TYPES = {
    "MET_UCHAR": np.uint8, "MET_CHAR": np.int8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16,
    "MET_UINT": np.uint32, "MET_INT": np.int32, "MET_ULONG_LONG": np.uint64, "MET_LONG_LONG": np.int64,
    "MET_FLOAT": np.float32, "MET_DOUBLE": np.float64,
}
_NAMES = {np.dtype(v): k for k, v in _TYPES.items()}


class MetaImageError(ValueError):
    """A MetaImage file is unreadable or inconsistent; the message says which field."""


@dataclass
class MetaImage:
    """An n-D image with geometry.

    Attributes
    ----------
    data : array in C order (..., y, x): the last axis is MetaImage's x (``DimSize`` reversed).
    spacing_mm : per axis in MetaImage order (x, y, z, ...), mm.
    origin_mm : position of the first voxel's centre, mm (x, y, z, ...).
    direction : (ndim, ndim) direction cosines; column k is axis k's direction.
    header : every header field as read (strings), including ones this module does not interpret.
    """

    data: np.ndarray
    spacing_mm: tuple[float, ...]
    origin_mm: tuple[float, ...]
    direction: np.ndarray
    header: dict[str, str] = field(default_factory=dict)


def write_mha(
    path: str | Path, data: np.ndarray, *, spacing_mm: tuple[float, ...], origin_mm: tuple[float, ...] | None = None,
    direction: np.ndarray | None = None, compress: bool = False, extra: dict[str, str] | None = None,
) -> Path:
    """Write ``data`` (C order, (z, y, x) for 3-D) as a ``.mha`` file; returns the path.

    Parameters
    ----------
    spacing_mm, origin_mm : in MetaImage axis order (x, y, z), mm; origin is the first voxel's centre.
    direction : (ndim, ndim) direction cosines, column k = axis k's direction (default identity).
    compress : zlib-compress the data (``CompressedData = True``).
    extra : more header fields, written before ``ElementDataFile``.
    """
    arr = np.ascontiguousarray(data)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)
    if arr.dtype not in _NAMES:
        raise ValueError(f"MetaImage cannot store {arr.dtype}; use one of {sorted(str(d) for d in _NAMES)}")
    nd = arr.ndim
    if nd < 1 or nd > 6:
        raise ValueError(f"MetaImage needs 1..6 dimensions, got {nd}")
    spacing = tuple(float(s) for s in spacing_mm)
    origin = tuple(float(o) for o in (origin_mm if origin_mm is not None else (0.0,) * nd))
    if len(spacing) != nd or len(origin) != nd:
        raise ValueError(f"spacing_mm and origin_mm need {nd} values (x, y, z order)")
    if any(s <= 0 for s in spacing):
        raise ValueError(f"spacing must be > 0 mm, got {spacing}")
    rot = np.eye(nd) if direction is None else np.asarray(direction, dtype=np.float64)
    if rot.shape != (nd, nd):
        raise ValueError(f"direction must be {nd}x{nd}, got {rot.shape}")
    payload = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
    if compress:
        payload = zlib.compress(payload, 6)
    fields = [
        ("ObjectType", "Image"), ("NDims", str(nd)), ("BinaryData", "True"), ("BinaryDataByteOrderMSB", "False"),
        ("CompressedData", "True" if compress else "False"),
    ]
    if compress:
        fields.append(("CompressedDataSize", str(len(payload))))
    # ITK writes the direction matrix row by row of its transpose (each axis's direction in turn).
    fields += [
        ("TransformMatrix", " ".join(_num(v) for v in rot.T.ravel())), ("Offset", " ".join(_num(v) for v in origin)),
        ("CenterOfRotation", " ".join("0" for _ in range(nd))),
    ]
    if nd == 3:
        fields.append(("AnatomicalOrientation", "???"))
    fields += [
        ("ElementSpacing", " ".join(_num(v) for v in spacing)),
        ("DimSize", " ".join(str(s) for s in arr.shape[::-1])), ("ElementType", _NAMES[arr.dtype]),
    ]
    for k, v in (extra or {}).items():
        if "\n" in k or "\n" in str(v) or "=" in k:
            raise ValueError(f"bad extra header field {k!r}")
        fields.append((k, str(v)))
    fields.append(("ElementDataFile", "LOCAL"))
    header = "".join(f"{k} = {v}\n" for k, v in fields).encode("ascii")
    out = Path(path)
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "wb") as f:
        f.write(header)
        f.write(payload)
    tmp.replace(out)
    return out


def _num(v: float) -> str:
    return f"{float(v):.9g}"


def read_mha(path: str | Path) -> MetaImage:
    """Read a ``.mha`` (or ``.mhd`` + raw) file; raises :class:`MetaImageError` naming the problem."""
    p = Path(path)
    if not p.is_file():
        raise MetaImageError(f"{p} is missing")
    raw = p.read_bytes()
    header: dict[str, str] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise MetaImageError(f"{p}: header has no ElementDataFile line (not a MetaImage file?)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line:
            continue
        if "=" not in line:
            raise MetaImageError(f"{p}: header line {line[:60]!r} is not 'Key = Value'")
        key, value = (s.strip() for s in line.split("=", 1))
        header[key] = value
        if key == "ElementDataFile":
            break
    try:
        nd = int(header["NDims"])
        dims = [int(v) for v in header["DimSize"].split()]
        etype = header["ElementType"]
    except (KeyError, ValueError) as exc:
        raise MetaImageError(f"{p}: NDims, DimSize and ElementType are required ({exc})") from None
    if etype not in _TYPES:
        raise MetaImageError(f"{p}: ElementType {etype} is not supported")
    channels = int(header.get("ElementNumberOfChannels", "1"))
    if len(dims) != nd:
        raise MetaImageError(f"{p}: DimSize has {len(dims)} values for NDims {nd}")
    msb = header.get("BinaryDataByteOrderMSB", header.get("ElementByteOrderMSB", "False")).lower() == "true"
    dtype = np.dtype(_TYPES[etype]).newbyteorder(">" if msb else "<")
    if header["ElementDataFile"] == "LOCAL":
        payload = raw[pos:]
    else:
        data_path = p.parent / header["ElementDataFile"]
        if not data_path.is_file():
            raise MetaImageError(f"{p}: data file {data_path} is missing")
        payload = data_path.read_bytes()
    if header.get("CompressedData", "False").lower() == "true":
        try:
            payload = zlib.decompress(payload)
        except zlib.error as exc:
            raise MetaImageError(f"{p}: compressed data is corrupt ({exc})") from None
    count = int(np.prod(dims)) * channels
    if len(payload) < count * dtype.itemsize:
        raise MetaImageError(f"{p}: data holds {len(payload)} bytes, DimSize needs {count * dtype.itemsize} "
                             "(truncated file?)")
    arr = np.frombuffer(payload, dtype=dtype, count=count).astype(dtype.newbyteorder("="))
    shape = tuple(dims[::-1]) + ((channels,) if channels > 1 else ())
    arr = arr.reshape(shape)
    spacing = tuple(float(v) for v in header.get("ElementSpacing", " ".join(["1"] * nd)).split())
    origin_text = header.get("Offset", header.get("Origin", header.get("Position", " ".join(["0"] * nd))))
    origin = tuple(float(v) for v in origin_text.split())
    tm = header.get("TransformMatrix", header.get("Rotation", header.get("Orientation")))
    direction = np.eye(nd) if tm is None else np.asarray([float(v) for v in tm.split()]).reshape(nd, nd).T
    if len(spacing) != nd or len(origin) != nd:
        raise MetaImageError(f"{p}: ElementSpacing and Offset need {nd} values")
    return MetaImage(data=arr, spacing_mm=spacing, origin_mm=origin, direction=direction, header=header)


def write_volume_mha(path: str | Path, volume: Volume, *, compress: bool = False) -> Path:
    """Write a :class:`pipeline.reconstruct.Volume` (array (z, y, x), mm spacing, base-frame geometry)."""
    return write_mha(path, volume.data, spacing_mm=volume.spacing_mm, origin_mm=tuple(volume.origin_mm),
                     direction=volume.direction, compress=compress)
