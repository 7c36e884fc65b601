"""2-D and 3-D images with physical geometry, and their files: MetaImage (``.mha``, ``.mhd`` + ``.raw``/``.zraw``)
and NRRD (``.nrrd``, ``.nhdr`` + data file), the formats 3D Slicer, ITK and PLUS read and write.

Geometry (the ITK / 3D Slicer convention, in the file's world frame, mm):

* ``Volume.data`` is indexed ``[k, j, i]`` for 3-D (``[j, i]`` for 2-D), i.e. C order with the file's first
  axis ``i`` (x) fastest, exactly the byte order of both formats; a trailing axis holds the components of a
  multi-component image (``components > 1``).
* voxel ``(i, j, k)`` lies at ``origin_mm + direction @ (spacing_mm * (i, j, k))``; ``spacing_mm`` and
  ``origin_mm`` are in (i, j, k) = (x, y, z) order and ``direction``'s columns are the unit world directions
  of the i, j, k axes.
* MetaImage's world frame is LPS (what ITK writes as ``AnatomicalOrientation = RAI``); NRRD files written here
  say ``space: left-posterior-superior``, so Slicer places both the same way. PLUS's reference frame is
  written the same way (PLUS itself labels its volumes RAI).

Readers validate what they parse and raise :class:`VolumeFormatError` (a ``ValueError``) naming the file and
the problem: a corrupt or incomplete header, a missing data file, a data size that does not match the header.
:func:`read_metaimage_header` and :func:`read_metaimage_pixels` are the low-level pieces the PLUS sequence
reader (``pipeline.plus``) builds on.
"""

from __future__ import annotations

import gzip
import logging
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class VolumeFormatError(ValueError):
    """A MetaImage or NRRD file is unreadable: the message names the file and what is wrong."""


# MetaIO element types <-> numpy (MetaIO "long" is 4 bytes, see metaTypes.h).
_MET_TO_NUMPY = {
    "MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2", "MET_UINT": "u4",
    "MET_INT": "i4", "MET_ULONG": "u4", "MET_LONG": "i4", "MET_ULONG_LONG": "u8", "MET_LONG_LONG": "i8",
    "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}
_NUMPY_TO_MET = {"u1": "MET_UCHAR", "i1": "MET_CHAR", "u2": "MET_USHORT", "i2": "MET_SHORT", "u4": "MET_UINT",
                 "i4": "MET_INT", "u8": "MET_ULONG_LONG", "i8": "MET_LONG_LONG", "f4": "MET_FLOAT",
                 "f8": "MET_DOUBLE"}
_NRRD_TO_NUMPY = {
    "signed char": "i1", "int8": "i1", "int8_t": "i1", "uchar": "u1", "unsigned char": "u1", "uint8": "u1",
    "uint8_t": "u1", "short": "i2", "short int": "i2", "signed short": "i2", "signed short int": "i2",
    "int16": "i2", "int16_t": "i2", "ushort": "u2", "unsigned short": "u2", "unsigned short int": "u2",
    "uint16": "u2", "uint16_t": "u2", "int": "i4", "signed int": "i4", "int32": "i4", "int32_t": "i4",
    "uint": "u4", "unsigned int": "u4", "uint32": "u4", "uint32_t": "u4", "longlong": "i8", "long long": "i8",
    "long long int": "i8", "signed long long": "i8", "signed long long int": "i8", "int64": "i8",
    "int64_t": "i8", "ulonglong": "u8", "unsigned long long": "u8", "unsigned long long int": "u8",
    "uint64": "u8", "uint64_t": "u8", "float": "f4", "double": "f8",
}
_NUMPY_TO_NRRD = {"i1": "int8", "u1": "uint8", "i2": "int16", "u2": "uint16", "i4": "int32", "u4": "uint32",
                  "i8": "int64", "u8": "uint64", "f4": "float", "f8": "double"}


@dataclass
class Volume:
    """An image with physical geometry (see the module docstring for the conventions).

    Attributes
    ----------
    data : (k, j, i) or (j, i) array, optionally with a trailing component axis; any numeric dtype.
    spacing_mm : (ndim,) voxel size along i, j(, k), mm, > 0.
    origin_mm : (ndim,) world position of voxel 0, mm.
    direction : (ndim, ndim) orthonormal; column a is the world direction of index axis a.
    components : values per voxel (1 for a scalar image).
    meta : other header fields (read: everything not used for geometry; write: extra MetaImage keys or NRRD
        ``key:=value`` pairs).
    """

    data: np.ndarray
    spacing_mm: np.ndarray
    origin_mm: np.ndarray
    direction: np.ndarray
    components: int = 1
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.data = np.asarray(self.data)
        if self.components < 1:
            raise ValueError(f"components must be >= 1, got {self.components}")
        ndim = self.data.ndim - (1 if self.components > 1 else 0)
        if ndim not in (2, 3):
            raise ValueError(f"a volume has 2 or 3 spatial axes, got data of shape {self.data.shape}")
        if self.components > 1 and self.data.shape[-1] != self.components:
            raise ValueError(f"{self.components} components but the last axis has {self.data.shape[-1]}")
        if self.data.dtype.str[1:] not in _NUMPY_TO_NRRD and self.data.dtype != np.bool_:
            raise ValueError(f"unsupported voxel type {self.data.dtype}")
        self.spacing_mm = np.asarray(self.spacing_mm, dtype=np.float64).reshape(-1)
        self.origin_mm = np.asarray(self.origin_mm, dtype=np.float64).reshape(-1)
        self.direction = np.asarray(self.direction, dtype=np.float64)
        if self.spacing_mm.shape != (ndim,) or self.origin_mm.shape != (ndim,):
            raise ValueError(f"spacing and origin need {ndim} values for data of shape {self.data.shape}")
        if self.direction.shape != (ndim, ndim):
            raise ValueError(f"direction must be {ndim}x{ndim}, got {self.direction.shape}")
        if not np.all(self.spacing_mm > 0) or not np.all(np.isfinite(self.spacing_mm)):
            raise ValueError(f"spacing must be finite and > 0 mm, got {self.spacing_mm}")
        if not np.all(np.isfinite(self.origin_mm)) or not np.all(np.isfinite(self.direction)):
            raise ValueError("origin and direction must be finite")

    @property
    def ndim(self) -> int:
        """Number of spatial axes (2 or 3)."""
        return int(self.spacing_mm.shape[0])

    @property
    def size(self) -> tuple[int, ...]:
        """Voxel counts in (i, j, k) order (the files' DimSize / sizes)."""
        shape = self.data.shape[: self.ndim]
        return tuple(int(s) for s in reversed(shape))

    def index_to_world(self) -> np.ndarray:
        """(ndim+1, ndim+1) homogeneous matrix mapping (i, j, k, 1) to world mm."""
        n = self.ndim
        m = np.eye(n + 1)
        m[:n, :n] = self.direction * self.spacing_mm[None, :]
        m[:n, n] = self.origin_mm
        return m


def make_volume(data: np.ndarray, spacing_mm: Any, origin_mm: Any = None, direction: Any = None,
                **meta: Any) -> Volume:
    """A :class:`Volume` with identity direction and zero origin unless given (3-D or 2-D scalar data)."""
    data = np.asarray(data)
    n = data.ndim
    return Volume(data=data, spacing_mm=np.broadcast_to(np.asarray(spacing_mm, float), (n,)),
                  origin_mm=np.zeros(n) if origin_mm is None else origin_mm,
                  direction=np.eye(n) if direction is None else direction, meta=dict(meta))


# ---------------------------------------------------------------------------------------------------------
# MetaImage
# ---------------------------------------------------------------------------------------------------------


@dataclass
class MetaImageHeader:
    """A parsed MetaImage header: fields in file order (case kept) and where the pixels are.

    Attributes
    ----------
    path : the header file.
    fields : list of (key, value) strings, in file order, ``ElementDataFile`` last.
    data_offset : byte offset of the pixel data in ``data_path`` (after the header for ``LOCAL``).
    data_path : file holding the pixel data (the header file itself for ``LOCAL``).
    """

    path: Path
    fields: list[tuple[str, str]]
    data_offset: int
    data_path: Path

    def get(self, key: str, default: str | None = None) -> str | None:
        """The first value of ``key`` (case-insensitive), or ``default``."""
        low = key.lower()
        for k, v in self.fields:
            if k.lower() == low:
                return v
        return default

    def numbers(self, key: str, count: int | None = None, *, required: bool = False) -> np.ndarray | None:
        """The whitespace-separated numbers of ``key`` as float64 (checked against ``count`` when given)."""
        value = self.get(key)
        if value is None:
            if required:
                raise VolumeFormatError(f"{self.path}: the header has no {key} field")
            return None
        try:
            nums = np.array([float(t) for t in value.split()], dtype=np.float64)
        except ValueError:
            raise VolumeFormatError(f"{self.path}: {key} = {value!r} is not a list of numbers") from None
        if count is not None and nums.size != count:
            raise VolumeFormatError(f"{self.path}: {key} has {nums.size} values, expected {count}")
        return nums


def read_metaimage_header(path: str | Path) -> MetaImageHeader:
    """Parse a MetaImage header (``.mha`` or ``.mhd``) up to and including ``ElementDataFile``.

    Raises
    ------
    VolumeFormatError
        The file is missing, has no ``ElementDataFile`` line, or a line is not ``key = value``.
    """
    path = Path(path)
    if not path.is_file():
        raise VolumeFormatError(f"{path} does not exist")
    fields: list[tuple[str, str]] = []
    offset = 0
    found = False
    with open(path, "rb") as f:
        for raw in f:
            offset += len(raw)
            line = raw.decode("latin-1").strip()
            if not line:
                continue
            if "=" not in line:
                raise VolumeFormatError(
                    f"{path}: header line {len(fields) + 1} ({line[:60]!r}) is not 'key = value': "
                    "corrupt header, or not a MetaImage file")
            key, _, value = line.partition("=")
            fields.append((key.strip(), value.strip()))
            if key.strip().lower() == "elementdatafile":
                found = True
                break
            if len(fields) > 2_000_000:
                break
    if not found:
        raise VolumeFormatError(f"{path}: no ElementDataFile line: the header is incomplete or not MetaImage")
    data_file = fields[-1][1]
    if data_file.upper() == "LOCAL":
        data_path, data_offset = path, offset
    elif data_file.upper().startswith("LIST") or "%" in data_file:
        raise VolumeFormatError(f"{path}: ElementDataFile = {data_file} (one file per slice) is not supported; "
                                "convert the image to a single .mha")
    else:
        data_path, data_offset = path.parent / data_file, 0
        if not data_path.is_file():
            raise VolumeFormatError(f"{path}: its pixel data file {data_path} is missing")
    header = MetaImageHeader(path=path, fields=fields, data_offset=data_offset, data_path=data_path)
    header_size = header.get("HeaderSize")
    if header_size is not None and data_path != path:
        try:
            hs = int(header_size)
        except ValueError:
            raise VolumeFormatError(f"{path}: HeaderSize = {header_size!r} is not an integer") from None
        header.data_offset = hs if hs >= 0 else -1  # -1: the data is at the end of the file
    return header


def _met_dtype(header: MetaImageHeader) -> np.dtype:
    etype = header.get("ElementType")
    if etype is None:
        raise VolumeFormatError(f"{header.path}: the header has no ElementType")
    code = _MET_TO_NUMPY.get(etype.upper())
    if code is None:
        raise VolumeFormatError(f"{header.path}: ElementType {etype} is not supported "
                                f"(known: {', '.join(sorted(_MET_TO_NUMPY))})")
    msb = (header.get("BinaryDataByteOrderMSB") or header.get("ElementByteOrderMSB") or "False").lower()
    return np.dtype((">" if msb == "true" else "<") + code)


def read_metaimage_pixels(header: MetaImageHeader, count: int, dtype: np.dtype) -> np.ndarray:
    """The first ``count`` elements of ``dtype`` of the header's pixel data, decompressed if needed (1-D).

    Raises
    ------
    VolumeFormatError
        The data is ASCII, truncated, or does not decompress (the message gives the expected sizes).
    """
    if (header.get("BinaryData") or "True").lower() != "true":
        raise VolumeFormatError(f"{header.path}: BinaryData = False (ASCII pixels) is not supported")
    nbytes = count * dtype.itemsize
    compressed = (header.get("CompressedData") or "False").lower() == "true"
    try:
        with open(header.data_path, "rb") as f:
            if header.data_offset < 0:
                f.seek(0, 2)
                f.seek(max(f.tell() - nbytes, 0))
            else:
                f.seek(header.data_offset)
            if compressed:
                size = header.get("CompressedDataSize")
                blob = f.read(int(float(size))) if size else f.read()
            else:
                blob = f.read(nbytes)
    except OSError as exc:
        raise VolumeFormatError(f"{header.data_path}: cannot read pixel data: {exc}") from exc
    if compressed:
        try:
            d = zlib.decompressobj()
            blob = d.decompress(blob, nbytes)
        except zlib.error as exc:
            raise VolumeFormatError(f"{header.data_path}: compressed pixel data is corrupt ({exc})") from exc
    if len(blob) < nbytes:
        raise VolumeFormatError(
            f"{header.data_path}: pixel data has {len(blob)} bytes, the header's DimSize and ElementType need "
            f"{nbytes}: the file is truncated or the header is wrong")
    return np.frombuffer(blob, dtype=dtype, count=count)


def _met_direction(header: MetaImageHeader, ndim: int) -> np.ndarray:
    for key in ("TransformMatrix", "Rotation", "Orientation"):
        m = header.numbers(key)
        if m is not None:
            if m.size != ndim * ndim:
                raise VolumeFormatError(f"{header.path}: {key} has {m.size} values for NDims = {ndim}")
            # MetaIO lists axis 0's direction first: the matrix is stored column by column.
            return m.reshape(ndim, ndim).T.copy()
    return np.eye(ndim)


def read_metaimage(path: str | Path) -> Volume:
    """Read a MetaImage (``.mha``, or ``.mhd`` with its ``.raw``/``.zraw``) into a :class:`Volume`.

    Raises
    ------
    VolumeFormatError
        Corrupt header, unsupported element type, missing data file, or wrong data size.
    """
    header = read_metaimage_header(path)
    dims = header.numbers("DimSize", required=True)
    assert dims is not None
    nd_text = header.get("NDims")
    ndim = int(nd_text) if nd_text and nd_text.strip().isdigit() else dims.size
    if dims.size != ndim or np.any(dims < 1) or np.any(dims != np.round(dims)):
        raise VolumeFormatError(f"{header.path}: DimSize {header.get('DimSize')} does not fit NDims = {ndim}")
    size = [int(d) for d in dims]
    while ndim > 3 and size[-1] == 1:  # 4-D with a single time point
        size.pop()
        ndim -= 1
    if ndim not in (2, 3):
        raise VolumeFormatError(f"{header.path}: {ndim}-D images are not supported (2-D and 3-D are)")
    nchan = int(header.get("ElementNumberOfChannels") or 1)
    dtype = _met_dtype(header)
    count = int(np.prod(size)) * nchan
    flat = read_metaimage_pixels(header, count, dtype)
    shape = tuple(reversed(size)) + ((nchan,) if nchan > 1 else ())
    data = flat.reshape(shape).astype(dtype.newbyteorder("="), copy=True)
    spacing = header.numbers("ElementSpacing") if header.get("ElementSpacing") else header.numbers("ElementSize")
    spacing = np.ones(ndim) if spacing is None else spacing[:ndim]
    origin = None
    for key in ("Offset", "Origin", "Position"):
        origin = header.numbers(key)
        if origin is not None:
            break
    origin = np.zeros(ndim) if origin is None else origin[:ndim]
    direction = _met_direction(header, int(dims.size))[:ndim, :ndim]
    used = {"objecttype", "ndims", "dimsize", "elementtype", "elementspacing", "elementsize", "offset", "origin",
            "position", "transformmatrix", "rotation", "orientation", "elementdatafile", "binarydata",
            "binarydatabyteordermsb", "elementbyteordermsb", "compresseddata", "compresseddatasize",
            "elementnumberofchannels", "headersize"}
    meta = {k: v for k, v in header.fields if k.lower() not in used}
    try:
        return Volume(data=data, spacing_mm=spacing, origin_mm=origin, direction=direction, components=nchan,
                      meta=meta)
    except ValueError as exc:
        raise VolumeFormatError(f"{header.path}: {exc}") from exc


def _fmt_num(x: float) -> str:
    return format(float(x), ".17g") if np.isfinite(x) else "nan"


def write_metaimage(path: str | Path, volume: Volume, *, compress: bool = False) -> Path:
    """Write ``volume`` as MetaImage: ``.mha`` (one file) or ``.mhd`` (+ ``.raw``, or ``.zraw`` compressed).

    The header matches what ITK and PLUS write (``TransformMatrix`` axis by axis, ``Offset``,
    ``ElementSpacing``, ``AnatomicalOrientation = RAI`` i.e. LPS). Returns the header path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mha", ".mhd"):
        raise ValueError(f"{path}: a MetaImage file name ends in .mha or .mhd")
    data = _file_data(volume)
    blob: bytes | memoryview = _le_bytes(data)
    if compress:
        blob = zlib.compress(blob, 6)
    n = volume.ndim
    lines = [
        ("ObjectType", "Image"), ("NDims", str(n)), ("BinaryData", "True"), ("BinaryDataByteOrderMSB", "False"),
        ("CompressedData", "True" if compress else "False"),
    ]
    if compress:
        lines.append(("CompressedDataSize", str(len(blob))))
    lines += [
        ("TransformMatrix", " ".join(_fmt_num(v) for v in volume.direction.T.ravel())),
        ("Offset", " ".join(_fmt_num(v) for v in volume.origin_mm)),
        ("CenterOfRotation", " ".join(["0"] * n)),
        ("AnatomicalOrientation", str(volume.meta.get("AnatomicalOrientation", "RAI"))),
        ("ElementSpacing", " ".join(_fmt_num(v) for v in volume.spacing_mm)),
        ("DimSize", " ".join(str(s) for s in volume.size)),
    ]
    if volume.components > 1:
        lines.append(("ElementNumberOfChannels", str(volume.components)))
    lines.append(("ElementType", _NUMPY_TO_MET[data.dtype.str[1:]]))
    reserved = {k.lower() for k, _ in lines} | {"elementdatafile"}
    for k, v in volume.meta.items():
        if k.lower() not in reserved and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", str(k)):
            lines.append((str(k), str(v).replace("\n", " ")))
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mha":
        lines.append(("ElementDataFile", "LOCAL"))
        with open(path, "wb") as f:
            f.write("".join(f"{k} = {v}\n" for k, v in lines).encode("latin-1"))
            f.write(blob)
    else:
        raw = path.with_suffix(".zraw" if compress else ".raw")
        lines.append(("ElementDataFile", raw.name))
        raw.write_bytes(blob)
        path.write_text("".join(f"{k} = {v}\n" for k, v in lines), encoding="latin-1")
    log.debug("wrote %s (%s, %s)", path, "x".join(map(str, volume.size)), data.dtype)
    return path


def _le_bytes(data: np.ndarray) -> memoryview:
    """The voxels as little-endian bytes, C order: a view of the array where it already is that (uint8, or a
    contiguous little-endian one), not a copy of a whole volume."""
    arr = np.ascontiguousarray(data).astype(data.dtype.newbyteorder("<"), copy=False)
    return arr.data.cast("B")


def _file_data(volume: Volume) -> np.ndarray:
    data = volume.data
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    return data


# ---------------------------------------------------------------------------------------------------------
# NRRD
# ---------------------------------------------------------------------------------------------------------


def _nrrd_vectors(text: str, path: Path, key: str) -> list[np.ndarray | None]:
    out: list[np.ndarray | None] = []
    for tok in re.findall(r"\([^)]*\)|none", text):
        if tok == "none":
            out.append(None)
            continue
        try:
            out.append(np.array([float(t) for t in tok.strip("()").split(",")], dtype=np.float64))
        except ValueError:
            raise VolumeFormatError(f"{path}: {key} has a malformed vector {tok!r}") from None
    return out


def read_nrrd(path: str | Path) -> Volume:
    """Read a NRRD file (``.nrrd`` attached, or ``.nhdr`` with a data file; raw or gzip encoding).

    Raises
    ------
    VolumeFormatError
        Not NRRD, missing fields, unsupported type or encoding, missing data file, or wrong data size.
    """
    path = Path(path)
    if not path.is_file():
        raise VolumeFormatError(f"{path} does not exist")
    with open(path, "rb") as f:
        magic = f.readline()
        if not magic.startswith(b"NRRD000"):
            raise VolumeFormatError(f"{path} is not a NRRD file (no NRRD000x magic line)")
        fields: dict[str, str] = {}
        keyvals: dict[str, str] = {}
        while True:
            raw = f.readline()
            if not raw:
                raise VolumeFormatError(f"{path}: the header ends without the blank line before the data")
            line = raw.decode("latin-1").rstrip("\r\n")
            if line == "":
                break
            if line.startswith("#"):
                continue
            if ":=" in line:
                k, _, v = line.partition(":=")
                keyvals[k] = v
            elif ": " in line:
                k, _, v = line.partition(": ")
                fields[k.strip().lower()] = v.strip()
            else:
                raise VolumeFormatError(f"{path}: header line {line[:60]!r} is neither 'field: value' nor 'key:=value'")
        offset = f.tell()
    for req in ("type", "dimension", "sizes", "encoding"):
        if req not in fields:
            raise VolumeFormatError(f"{path}: the header has no '{req}' field")
    code = _NRRD_TO_NUMPY.get(fields["type"].lower())
    if code is None:
        raise VolumeFormatError(f"{path}: NRRD type {fields['type']!r} is not supported")
    dim = int(fields["dimension"])
    sizes = [int(s) for s in fields["sizes"].split()]
    if len(sizes) != dim:
        raise VolumeFormatError(f"{path}: dimension {dim} but {len(sizes)} sizes")
    endian = fields.get("endian", "little").lower()
    dtype = np.dtype((">" if endian == "big" else "<") + code)
    encoding = fields["encoding"].lower()
    if encoding not in ("raw", "gzip", "gz"):
        raise VolumeFormatError(f"{path}: NRRD encoding {encoding!r} is not supported (raw and gzip are)")
    data_file = fields.get("data file") or fields.get("datafile")
    if data_file:
        dpath = path.parent / data_file
        if not dpath.is_file():
            raise VolumeFormatError(f"{path}: its data file {dpath} is missing")
        blob = dpath.read_bytes()
    else:
        with open(path, "rb") as f:
            f.seek(offset)
            blob = f.read()
    if encoding in ("gzip", "gz"):
        try:
            blob = gzip.decompress(blob)
        except (OSError, EOFError, zlib.error) as exc:
            raise VolumeFormatError(f"{path}: gzip data is corrupt ({exc})") from exc
    count = int(np.prod(sizes))
    if len(blob) < count * dtype.itemsize:
        raise VolumeFormatError(f"{path}: data has {len(blob)} bytes, sizes {sizes} of {fields['type']} need "
                                f"{count * dtype.itemsize}: truncated file or wrong header")
    flat = np.frombuffer(blob, dtype=dtype, count=count)
    kinds = fields.get("kinds", " ".join(["domain"] * dim)).split()
    directions = _nrrd_vectors(fields.get("space directions", ""), path, "space directions")
    spatial = [a for a in range(dim) if (directions[a] is not None if len(directions) == dim
                                          else kinds[a].lower() in ("domain", "space"))]
    comp_axes = [a for a in range(dim) if a not in spatial]
    if len(comp_axes) > 1 or (comp_axes and comp_axes[0] != 0):
        raise VolumeFormatError(f"{path}: only a leading component axis is supported (kinds: {kinds})")
    nd = len(spatial)
    if nd not in (2, 3):
        raise VolumeFormatError(f"{path}: {nd} spatial axes; 2-D and 3-D images are supported")
    ncomp = sizes[0] if comp_axes else 1
    shape = tuple(reversed([sizes[a] for a in spatial])) + ((ncomp,) if comp_axes else ())
    data = flat.reshape(shape).astype(dtype.newbyteorder("="), copy=True)
    if len(directions) == dim:
        vecs = [directions[a] for a in spatial]
        mat = np.stack([v for v in vecs if v is not None], axis=1)
        if mat.shape[0] != nd:
            raise VolumeFormatError(f"{path}: space directions have {mat.shape[0]} coordinates for {nd} axes")
        spacing = np.linalg.norm(mat, axis=0)
        if np.any(spacing == 0):
            raise VolumeFormatError(f"{path}: a space direction is the zero vector")
        direction = mat / spacing
    else:
        sp = fields.get("spacings")
        spacing = np.array([float(s) for s in sp.split()])[spatial] if sp else np.ones(nd)
        direction = np.eye(nd)
    so = fields.get("space origin")
    if so:
        vec = _nrrd_vectors(so, path, "space origin")
        origin = vec[0] if vec and vec[0] is not None else np.zeros(nd)
    else:
        origin = np.zeros(nd)
    space = fields.get("space", "left-posterior-superior").lower()
    if space in ("right-anterior-superior", "ras"):
        flip = np.diag([-1.0, -1.0, 1.0])[:nd, :nd]
        direction, origin = flip @ direction, flip @ origin
    meta: dict[str, Any] = dict(keyvals)
    meta["space"] = space
    try:
        return Volume(data=data, spacing_mm=spacing, origin_mm=origin, direction=direction, components=ncomp,
                      meta=meta)
    except ValueError as exc:
        raise VolumeFormatError(f"{path}: {exc}") from exc


NRRD_GZIP_LEVEL = 1
"""gzip level of ``write_nrrd``: level 1 compresses an analysis' 75 MB volume in 0.85 s against 2.4 s at level 6,
for a file 10 % larger (26.0 against 23.6 MB); the volume is written while the analysis waits for it."""


_GZIP_CHUNK = 8 << 20
"""Bytes of voxels compressed at a time by :func:`_write_data`."""


def _write_data(f: Any, data: memoryview, compress: bool, level: int) -> None:
    """The voxels into the open binary file ``f``: raw, or gzip-compressed a piece at a time (the same bytes as
    ``gzip.compress(data, level, mtime=0)``, zlib's own gzip wrapping, without holding the whole compressed
    volume in memory beside the volume itself)."""
    if not compress:
        f.write(data)
        return
    comp = zlib.compressobj(level, zlib.DEFLATED, 31)
    for start in range(0, len(data), _GZIP_CHUNK):
        f.write(comp.compress(data[start:start + _GZIP_CHUNK]))
    f.write(comp.flush())


def write_nrrd(path: str | Path, volume: Volume, *, compress: bool = True, level: int = NRRD_GZIP_LEVEL) -> Path:
    """Write ``volume`` as NRRD (``.nrrd`` with attached data, or ``.nhdr`` + ``.raw``/``.raw.gz``).

    Geometry goes into ``space: left-posterior-superior``, ``space directions`` (direction times spacing per
    axis) and ``space origin``; ``compress`` selects gzip encoding. Returns the header path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".nrrd", ".nhdr"):
        raise ValueError(f"{path}: a NRRD file name ends in .nrrd or .nhdr")
    if compress and not 0 <= level <= 9:
        raise ValueError(f"gzip level must be 0..9, got {level}")
    data = _file_data(volume)
    n = volume.ndim
    sizes = list(volume.size)
    dirs = [volume.direction[:, a] * volume.spacing_mm[a] for a in range(n)]
    vec = ["(" + ",".join(_fmt_num(x) for x in d) + ")" for d in dirs]
    kinds = ["domain"] * n
    if volume.components > 1:
        sizes = [volume.components, *sizes]
        vec = ["none", *vec]
        kinds = ["vector", *kinds]
    space = "left-posterior-superior" if n == 3 else "left-posterior"
    header = [
        "NRRD0004",
        "# Complete NRRD file format specification at http://teem.sourceforge.net/nrrd/format.html",
        f"type: {_NUMPY_TO_NRRD[data.dtype.str[1:]]}",
        f"dimension: {len(sizes)}",
        f"space: {space}",
        "sizes: " + " ".join(str(s) for s in sizes),
        "space directions: " + " ".join(vec),
        "kinds: " + " ".join(kinds),
        "endian: little",
        f"encoding: {'gzip' if compress else 'raw'}",
        "space origin: (" + ",".join(_fmt_num(x) for x in volume.origin_mm) + ")",
    ]
    for k, v in volume.meta.items():
        if k.lower() != "space" and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_ ]*", str(k)):
            header.append(f"{k}:={str(v).replace(chr(10), ' ')}")
    blob = _le_bytes(data)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".nrrd":
        with open(path, "wb") as f:
            f.write(("\n".join(header) + "\n\n").encode("latin-1"))
            _write_data(f, blob, compress, level)
    else:
        dpath = path.with_suffix(".raw.gz" if compress else ".raw")
        header.append(f"data file: {dpath.name}")
        with open(dpath, "wb") as f:
            _write_data(f, blob, compress, level)
        path.write_text("\n".join(header) + "\n\n", encoding="latin-1")
    log.debug("wrote %s (%s, %s)", path, "x".join(map(str, volume.size)), data.dtype)
    return path


# ---------------------------------------------------------------------------------------------------------
# By extension
# ---------------------------------------------------------------------------------------------------------

VOLUME_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")


def write_volume(path: str | Path, volume: Volume, *, compress: bool | None = None) -> Path:
    """Write by extension: ``.mha``/``.mhd`` (MetaImage, uncompressed by default) or ``.nrrd``/``.nhdr``
    (NRRD, gzip by default)."""
    suffix = Path(path).suffix.lower()
    if suffix in (".mha", ".mhd"):
        return write_metaimage(path, volume, compress=bool(compress))
    if suffix in (".nrrd", ".nhdr"):
        return write_nrrd(path, volume, compress=True if compress is None else compress)
    raise ValueError(f"{path}: unknown volume format; use one of {', '.join(VOLUME_SUFFIXES)}")


def read_volume(path: str | Path) -> Volume:
    """Read by extension (``.mha``, ``.mhd``, ``.nrrd``, ``.nhdr``)."""
    suffix = Path(path).suffix.lower()
    if suffix in (".mha", ".mhd"):
        return read_metaimage(path)
    if suffix in (".nrrd", ".nhdr"):
        return read_nrrd(path)
    raise VolumeFormatError(f"{path}: unknown volume format; expected one of {', '.join(VOLUME_SUFFIXES)}")
