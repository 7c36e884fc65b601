"""MetaImage and NRRD writers/readers: geometry and voxels checked with small independent parsers written here
(not with the module's own reader), round trips, and clear errors for broken files."""

from __future__ import annotations

import gzip
import re
import zlib
from pathlib import Path

import numpy as np
import pytest

from pipeline.volumes import (
    Volume,
    VolumeFormatError,
    make_volume,
    read_metaimage,
    read_nrrd,
    read_volume,
    write_metaimage,
    write_nrrd,
    write_volume,
)

# ---------------------------------------------------------------------------------------------------------
# Independent readers: the file formats as their specifications describe them
# ---------------------------------------------------------------------------------------------------------

MET_TYPES = {"MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2", "MET_INT": "i4",
             "MET_UINT": "u4", "MET_FLOAT": "f4", "MET_DOUBLE": "f8", "MET_LONG_LONG": "i8"}


def independent_mha(path: Path) -> dict:
    raw = path.read_bytes()
    fields = {}
    pos = 0
    while True:
        end = raw.index(b"\n", pos)
        key, value = raw[pos:end].decode().split("=", 1)
        fields[key.strip()] = value.strip()
        pos = end + 1
        if key.strip() == "ElementDataFile":
            break
    local = fields["ElementDataFile"] == "LOCAL"
    blob = raw[pos:] if local else (path.parent / fields["ElementDataFile"]).read_bytes()
    if fields.get("CompressedData") == "True":
        blob = zlib.decompress(blob)
    dims = [int(t) for t in fields["DimSize"].split()]
    nchan = int(fields.get("ElementNumberOfChannels", "1"))
    dt = np.dtype("<" + MET_TYPES[fields["ElementType"]])
    data = np.frombuffer(blob, dtype=dt).reshape(tuple(reversed(dims)) + ((nchan,) if nchan > 1 else ()))
    n = len(dims)
    tm = np.array([float(t) for t in fields["TransformMatrix"].split()]).reshape(n, n)
    return {
        "dims": dims, "data": data,
        "spacing": np.array([float(t) for t in fields["ElementSpacing"].split()]),
        "origin": np.array([float(t) for t in fields["Offset"].split()]),
        "axes": tm,  # row a = world direction of index axis a (MetaIO stores the matrix axis by axis)
        "fields": fields,
    }


NRRD_TYPES = {"uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2", "int32": "i4", "uint32": "u4",
              "float": "f4", "double": "f8", "int64": "i8", "uint64": "u8"}


def independent_nrrd(path: Path) -> dict:
    raw = path.read_bytes()
    head, _, body = raw.partition(b"\n\n")
    lines = head.decode().split("\n")
    assert lines[0].startswith("NRRD000")
    f = {}
    for line in lines[1:]:
        if line.startswith("#") or ":=" in line:
            continue
        k, v = line.split(": ", 1)
        f[k] = v
    if "data file" in f:
        body = (path.parent / f["data file"]).read_bytes()
    if f["encoding"] == "gzip":
        body = gzip.decompress(body)
    sizes = [int(t) for t in f["sizes"].split()]
    data = np.frombuffer(body, dtype=np.dtype("<" + NRRD_TYPES[f["type"]])).reshape(tuple(reversed(sizes)))
    vecs = re.findall(r"\(([^)]*)\)|none", f["space directions"])
    dirs = [np.array([float(t) for t in v.split(",")]) if v else None for v in vecs]
    origin = np.array([float(t) for t in f["space origin"].strip("()").split(",")])
    return {"sizes": sizes, "data": data, "dirs": dirs, "origin": origin, "fields": f}


def rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.fixture
def volume():
    rng = np.random.default_rng(0)
    data = rng.integers(0, 255, (4, 5, 6), dtype=np.uint8)  # (k, j, i): 6 x 5 x 4 voxels
    return Volume(data=data, spacing_mm=[0.5, 0.25, 2.0], origin_mm=[-10.0, 3.5, 7.25], direction=rotation(rng))


@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("suffix", [".mha", ".mhd"])
def test_metaimage_written_geometry_read_independently(tmp_path, volume, suffix, compress):
    path = write_metaimage(tmp_path / f"v{suffix}", volume, compress=compress)
    got = independent_mha(path)
    assert got["dims"] == [6, 5, 4]
    np.testing.assert_array_equal(got["data"], volume.data)
    np.testing.assert_allclose(got["spacing"], [0.5, 0.25, 2.0])
    np.testing.assert_allclose(got["origin"], [-10.0, 3.5, 7.25])
    np.testing.assert_allclose(got["axes"].T, volume.direction, atol=1e-15)
    assert got["fields"]["AnatomicalOrientation"] == "RAI"
    # voxel (i, j, k) = (5, 1, 3) lies at origin + sum_a index_a * spacing_a * axis_a
    ijk = np.array([5, 1, 3])
    world = got["origin"] + (ijk * got["spacing"]) @ got["axes"]
    np.testing.assert_allclose(volume.index_to_world() @ [*ijk, 1], [*world, 1])
    if suffix == ".mhd":
        assert (tmp_path / ("v.zraw" if compress else "v.raw")).is_file()


@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("suffix", [".nrrd", ".nhdr"])
def test_nrrd_written_geometry_read_independently(tmp_path, volume, suffix, compress):
    path = write_nrrd(tmp_path / f"v{suffix}", volume, compress=compress)
    got = independent_nrrd(path)
    assert got["sizes"] == [6, 5, 4]
    assert got["fields"]["space"] == "left-posterior-superior"
    assert got["fields"]["kinds"] == "domain domain domain"
    np.testing.assert_array_equal(got["data"], volume.data)
    for a in range(3):
        np.testing.assert_allclose(got["dirs"][a], volume.direction[:, a] * volume.spacing_mm[a], atol=1e-15)
    np.testing.assert_allclose(got["origin"], volume.origin_mm)


@pytest.mark.parametrize("suffix", [".mha", ".mhd", ".nrrd", ".nhdr"])
@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16, np.float32, np.float64, np.int32, bool])
def test_round_trip(tmp_path, suffix, dtype):
    rng = np.random.default_rng(1)
    data = (rng.random((3, 4, 5)) * 100).astype(dtype)
    vol = make_volume(data, (0.1, 0.2, 0.3), (1.0, 2.0, 3.0), rotation(rng))
    path = write_volume(tmp_path / f"r{suffix}", vol)
    back = read_volume(path)
    expect = data.astype(np.uint8) if dtype is bool else data
    np.testing.assert_array_equal(back.data, expect)
    assert back.data.dtype == expect.dtype
    np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm)
    np.testing.assert_allclose(back.origin_mm, vol.origin_mm)
    np.testing.assert_allclose(back.direction, vol.direction, atol=1e-15)


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_two_d_and_multicomponent(tmp_path, suffix):
    img = make_volume(np.arange(12, dtype=np.uint8).reshape(3, 4), (0.08, 0.1))
    back = read_volume(write_volume(tmp_path / f"img{suffix}", img))
    assert back.ndim == 2 and back.size == (4, 3)
    np.testing.assert_array_equal(back.data, img.data)
    rgb = Volume(data=np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3), spacing_mm=[1, 1, 1],
                 origin_mm=[0, 0, 0], direction=np.eye(3), components=3)
    back = read_volume(write_volume(tmp_path / f"rgb{suffix}", rgb))
    assert back.components == 3
    np.testing.assert_array_equal(back.data, rgb.data)


def test_reads_external_layouts(tmp_path):
    # A big-endian MetaImage written by hand, with ElementSize instead of ElementSpacing and no TransformMatrix.
    data = np.arange(24, dtype=">i2").reshape(2, 3, 4)
    hdr = ("ObjectType = Image\nNDims = 3\nDimSize = 4 3 2\nElementType = MET_SHORT\nElementSize = 1 2 3\n"
           "BinaryDataByteOrderMSB = True\nElementDataFile = x.raw\n")
    (tmp_path / "x.mhd").write_text(hdr)
    (tmp_path / "x.raw").write_bytes(data.tobytes())
    v = read_metaimage(tmp_path / "x.mhd")
    np.testing.assert_array_equal(v.data, data.astype("<i2"))
    np.testing.assert_allclose(v.spacing_mm, [1, 2, 3])
    # A NRRD in RAS with spacings (no directions): converted to LPS.
    body = np.arange(8, dtype=np.uint8).tobytes()
    txt = ("NRRD0004\ntype: uchar\ndimension: 3\nspace: right-anterior-superior\nsizes: 2 2 2\n"
           "space directions: (1,0,0) (0,1,0) (0,0,1)\nencoding: raw\nspace origin: (10,20,30)\n\n")
    (tmp_path / "ras.nrrd").write_bytes(txt.encode() + body)
    v = read_nrrd(tmp_path / "ras.nrrd")
    np.testing.assert_allclose(v.origin_mm, [-10, -20, 30])
    np.testing.assert_allclose(v.direction, np.diag([-1, -1, 1]))


def test_plus_sequence_reads_as_a_plain_metaimage():
    from console.paths import shared_data_dir

    base = shared_data_dir()
    path = None if base is None else base / "plus" / "SpinePhantomFreehand.igs.mha"
    if path is None or not path.is_file():
        pytest.skip("PLUS data not available: ../shared/data/plus is absent")
    v = read_metaimage(path)
    assert v.data.shape == (21, 616, 820) and v.data.dtype == np.uint8


def test_errors_name_the_file_and_problem(tmp_path, volume):
    path = write_metaimage(tmp_path / "v.mha", volume)
    raw = path.read_bytes()
    (tmp_path / "short.mha").write_bytes(raw[:-10])
    with pytest.raises(VolumeFormatError, match=r"short\.mha.*truncated"):
        read_metaimage(tmp_path / "short.mha")
    (tmp_path / "nohdr.mha").write_bytes(b"ObjectType = Image\nNDims = 3\n")
    with pytest.raises(VolumeFormatError, match="no ElementDataFile"):
        read_metaimage(tmp_path / "nohdr.mha")
    (tmp_path / "garbage.mha").write_bytes(b"\x89PNG\x00\x01binary stuff without equals\n")
    with pytest.raises(VolumeFormatError, match="not 'key = value'"):
        read_metaimage(tmp_path / "garbage.mha")
    write_metaimage(tmp_path / "d.mhd", volume)
    (tmp_path / "d.raw").unlink()
    with pytest.raises(VolumeFormatError, match=r"d\.raw is missing"):
        read_metaimage(tmp_path / "d.mhd")
    bad = raw.replace(b"MET_UCHAR", b"MET_WEIRD")
    (tmp_path / "type.mha").write_bytes(bad)
    with pytest.raises(VolumeFormatError, match="MET_WEIRD"):
        read_metaimage(tmp_path / "type.mha")
    comp = write_metaimage(tmp_path / "c.mha", volume, compress=True).read_bytes()
    (tmp_path / "c.mha").write_bytes(comp[:-40] + b"\x00" * 40)
    with pytest.raises(VolumeFormatError, match=r"c\.mha"):
        read_metaimage(tmp_path / "c.mha")
    nr = write_nrrd(tmp_path / "n.nrrd", volume, compress=False).read_bytes()
    (tmp_path / "n2.nrrd").write_bytes(nr[:-5])
    with pytest.raises(VolumeFormatError, match="truncated"):
        read_nrrd(tmp_path / "n2.nrrd")
    (tmp_path / "x.nrrd").write_bytes(b"hello\n")
    with pytest.raises(VolumeFormatError, match="not a NRRD"):
        read_nrrd(tmp_path / "x.nrrd")
    with pytest.raises(VolumeFormatError, match="does not exist"):
        read_volume(tmp_path / "absent.nrrd")
    with pytest.raises(VolumeFormatError, match="unknown volume format"):
        read_volume(tmp_path / "v.png")
    with pytest.raises(ValueError, match="spacing"):
        make_volume(np.zeros((2, 2, 2)), (0.0, 1.0, 1.0))


def test_nrrd_gzip_is_written_in_pieces_with_the_bytes_of_gzip_compress(tmp_path, monkeypatch):
    """write_nrrd compresses a piece at a time (no whole compressed copy in memory) and writes exactly what
    gzip.compress(data, level, mtime=0) gives, pieces smaller than the volume included."""
    import pipeline.volumes as volumes

    data = (np.arange(7 * 9 * 11, dtype=np.uint8) % 17).reshape(7, 9, 11)
    monkeypatch.setattr(volumes, "_GZIP_CHUNK", 100)
    for suffix in (".nrrd", ".nhdr"):
        path = write_nrrd(tmp_path / f"v{suffix}", make_volume(data, (0.1, 0.2, 0.3)))
        raw = path.read_bytes() if suffix == ".nrrd" else (tmp_path / "v.raw.gz").read_bytes()
        blob = raw[raw.index(b"\n\n") + 2:] if suffix == ".nrrd" else raw
        assert blob == gzip.compress(data.tobytes(), volumes.NRRD_GZIP_LEVEL, mtime=0)
        assert np.array_equal(read_volume(path).data, data)
    with pytest.raises(ValueError, match="gzip level"):
        write_nrrd(tmp_path / "bad.nrrd", make_volume(data, (0.1, 0.2, 0.3)), level=12)
