"""DICOM in: files written here with pydicom (grey and RGB, single frames and cine loops, uncompressed and
JPEG baseline, PixelSpacing or ultrasound regions), read back as frames with their spacing, and refused with
one clear line where unsupported."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.dicom import DicomFormatError, is_dicom, read_dicom, read_dicom_sweep

US_IMAGE = "1.2.840.10008.5.1.4.1.1.6.1"  # Ultrasound Image Storage
US_MULTI = "1.2.840.10008.5.1.4.1.1.3.1"  # Ultrasound Multi-frame Image Storage
EXPLICIT_LE = "1.2.840.10008.1.2.1"
JPEG_BASELINE = "1.2.840.10008.1.2.4.50"


def write_dicom(path: Path, frames: np.ndarray, *, syntax: str = EXPLICIT_LE, pixel_spacing=None,
                regions=None, frame_time_ms: float | None = 40.0, photometric: str | None = None,
                jpeg_quality: int = 95) -> Path:
    """Write frames (uint8 (N, rows, cols) or (N, rows, cols, 3) RGB) as a DICOM ultrasound file."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.encaps import encapsulate
    from pydicom.uid import UID, generate_uid

    frames = np.asarray(frames)
    n, rows, cols = frames.shape[:3]
    rgb = frames.ndim == 4
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UID(US_MULTI if n > 1 else US_IMAGE)
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = UID(syntax)
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "US"
    ds.Manufacturer = "TestVendor"
    ds.PatientName = "Anonymous^Test"
    ds.Rows, ds.Columns = rows, cols
    ds.SamplesPerPixel = 3 if rgb else 1
    ds.BitsAllocated = ds.BitsStored = 8
    ds.HighBit = 7
    ds.PixelRepresentation = 0
    if rgb:
        ds.PlanarConfiguration = 0
    if n > 1:
        ds.NumberOfFrames = n
        if frame_time_ms is not None:
            ds.FrameTime = frame_time_ms
    if pixel_spacing is not None:
        ds.PixelSpacing = list(pixel_spacing)
    if regions is not None:
        items = []
        for r in regions:
            it = Dataset()
            for k, v in r.items():
                setattr(it, k, v)
            items.append(it)
        ds.SequenceOfUltrasoundRegions = items
    if syntax == JPEG_BASELINE:
        ds.PhotometricInterpretation = photometric or ("YBR_FULL_422" if rgb else "MONOCHROME2")
        enc = []
        for f in frames:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR) if rgb else f,
                                   [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            assert ok
            enc.append(buf.tobytes())
        ds.PixelData = encapsulate(enc)
        ds["PixelData"].VR = "OB"
        ds.LossyImageCompression = "01"
    else:
        ds.PhotometricInterpretation = photometric or ("RGB" if rgb else "MONOCHROME2")
        ds.PixelData = np.ascontiguousarray(frames).tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


def _frames(n: int, rgb: bool = False, rows: int = 48, cols: int = 64) -> np.ndarray:
    rng = np.random.default_rng(n)
    base = np.stack([cv2.GaussianBlur(rng.integers(0, 256, (rows, cols)).astype(np.uint8), (7, 7), 0)
                     for _ in range(n)])
    if not rgb:
        return base
    out = np.stack([base, base, base], -1)
    out[:, 2:6, 2:20] = (255, 255, 0)  # a coloured annotation
    return out


REGION = {"RegionSpatialFormat": 1, "RegionDataType": 1, "RegionLocationMinX0": 0, "RegionLocationMinY0": 0,
          "RegionLocationMaxX1": 63, "RegionLocationMaxY1": 47, "PhysicalUnitsXDirection": 3,
          "PhysicalUnitsYDirection": 3, "PhysicalDeltaX": 0.008, "PhysicalDeltaY": 0.0075}


@pytest.mark.parametrize("rgb", [False, True], ids=["grey", "rgb"])
@pytest.mark.parametrize("syntax", [EXPLICIT_LE, "1.2.840.10008.1.2", JPEG_BASELINE],
                         ids=["explicit", "implicit", "jpeg"])
def test_single_and_multi_frame_round_trip(tmp_path, rgb, syntax):
    for n in (1, 5):
        frames = _frames(n, rgb)
        p = write_dicom(tmp_path / f"x{n}.dcm", frames, syntax=syntax, pixel_spacing=(0.07, 0.09))
        img = read_dicom(p)
        assert img.frames.shape == frames.shape and img.frames.dtype == np.uint8
        err = np.abs(img.frames.astype(int) - frames.astype(int))
        if syntax == JPEG_BASELINE:
            assert err.mean() < 3.0  # lossy, but the same image
        else:
            assert err.max() == 0
        assert (img.mm_per_row, img.mm_per_col, img.spacing_source) == (0.07, 0.09, "PixelSpacing")
        assert img.is_rgb == rgb and img.grey().shape == frames.shape[:3]
        if n > 1:
            assert img.frame_interval_s == pytest.approx(0.04) and img.frame_timing == "FrameTime"
        assert "PatientName" not in str(img.meta) and img.meta["manufacturer"] == "TestVendor"


def test_spacing_from_ultrasound_regions_in_cm(tmp_path):
    small = dict(REGION, RegionLocationMaxX1=10, RegionLocationMaxY1=10, PhysicalDeltaX=0.5, PhysicalDeltaY=0.5)
    p = write_dicom(tmp_path / "r.dcm", _frames(1), regions=[small, REGION])  # the largest 2-D region counts
    img = read_dicom(p)
    assert img.spacing_source == "SequenceOfUltrasoundRegions"
    assert img.mm_per_row == pytest.approx(0.075) and img.mm_per_col == pytest.approx(0.08)
    none = read_dicom(write_dicom(tmp_path / "n.dcm", _frames(1)))
    assert none.mm_per_row is None and none.spacing_source == "none"
    with pytest.raises(DicomFormatError, match="no 2-D region in cm"):
        read_dicom(write_dicom(tmp_path / "s.dcm", _frames(1), regions=[dict(REGION, PhysicalUnitsXDirection=4,
                                                                               PhysicalUnitsYDirection=4)]))


@pytest.mark.expect_log(r"gives no frame timing")
def test_cine_loop_as_a_sweep_stacked_along_the_frame_index(tmp_path):
    p = write_dicom(tmp_path / "loop.dcm", _frames(6, rgb=True), regions=[REGION], frame_time_ms=None)
    sw = read_dicom_sweep(p, frame_spacing_mm=0.2)
    assert sw.frames.shape == (6, 48, 64) and sw.frames.dtype == np.uint8
    np.testing.assert_allclose(sw.base_from_probe[:, 1, 3], np.arange(6) * 0.2)
    assert sw.mm_per_row == pytest.approx(0.075) and sw.mm_per_col == pytest.approx(0.08)
    src = sw.meta["source"]
    assert src["kind"] == "dicom" and src["pose"].startswith("unknown") and "0.2 mm" in src["pose"]
    assert src["frame_timing_from"] == "assumed" and sw.meta["frame_rate_hz"] == pytest.approx(30.0)
    with pytest.raises(DicomFormatError, match="--frame-spacing-mm"):
        read_dicom_sweep(p)
    with pytest.raises(DicomFormatError, match="single frame"):
        read_dicom_sweep(write_dicom(tmp_path / "one.dcm", _frames(1), pixel_spacing=(0.1, 0.1)),
                         frame_spacing_mm=0.2)
    with pytest.raises(DicomFormatError, match="no pixel spacing"):
        read_dicom_sweep(write_dicom(tmp_path / "nosp.dcm", _frames(3)), frame_spacing_mm=0.2)


def test_unsupported_and_bad_files_get_one_clear_line(tmp_path):
    bad = tmp_path / "bad.dcm"
    bad.write_bytes(b"not a dicom file at all")
    with pytest.raises(DicomFormatError, match="not a DICOM file"):
        read_dicom(bad)
    p = write_dicom(tmp_path / "ls.dcm", _frames(1))
    import pydicom
    from pydicom.uid import UID

    ds = pydicom.dcmread(p)
    from pydicom.encaps import encapsulate

    ds.file_meta.TransferSyntaxUID = UID("1.2.840.10008.1.2.4.80")  # JPEG-LS lossless
    ds.PixelData = encapsulate([bytes(ds.PixelData)])  # not real JPEG-LS: refused before any decoding
    ds["PixelData"].VR = "OB"
    ds.save_as(tmp_path / "ls2.dcm")
    with pytest.raises(DicomFormatError, match=r"JPEG-LS Lossless.*not supported: export the images uncompressed"):
        read_dicom(tmp_path / "ls2.dcm")
    ds = pydicom.dcmread(p)
    ds.PhotometricInterpretation = "PALETTE COLOR"
    ds.save_as(tmp_path / "pal.dcm")
    with pytest.raises(DicomFormatError, match="PALETTE COLOR"):
        read_dicom(tmp_path / "pal.dcm")
    ds = pydicom.dcmread(p)
    del ds.PixelData
    ds.save_as(tmp_path / "nopix.dcm")
    with pytest.raises(DicomFormatError, match="holds no image"):
        read_dicom(tmp_path / "nopix.dcm")
    assert is_dicom(p) and not is_dicom(tmp_path / "missing.dcm")
    plain = tmp_path / "noext"
    plain.write_bytes(p.read_bytes())
    assert is_dicom(plain)


def test_monochrome1_is_inverted_and_16_bit_is_scaled(tmp_path):
    import pydicom

    f = _frames(1)
    p = write_dicom(tmp_path / "m1.dcm", f, photometric="MONOCHROME1")
    np.testing.assert_array_equal(read_dicom(p).frames, 255 - f)
    ds = pydicom.dcmread(p)
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 12, 11
    ds.PixelData = (f.astype(np.uint16) << 4).tobytes()
    ds.save_as(tmp_path / "m16.dcm")
    np.testing.assert_array_equal(read_dicom(tmp_path / "m16.dcm").frames, f)


def test_rle_lossless_is_read(tmp_path):
    import pydicom
    from pydicom.uid import RLELossless

    frames = _frames(3)
    p = write_dicom(tmp_path / "u.dcm", frames, pixel_spacing=(0.1, 0.1))
    ds = pydicom.dcmread(p)
    ds.compress(RLELossless)  # pydicom's own encoder
    ds.save_as(tmp_path / "rle.dcm")
    img = read_dicom(tmp_path / "rle.dcm")
    np.testing.assert_array_equal(img.frames, frames)
    assert img.meta["transfer_syntax"] == "RLE Lossless"


def test_a_truncated_file_gets_one_clear_line(tmp_path):
    whole = write_dicom(tmp_path / "whole.dcm", _frames(3), pixel_spacing=(0.1, 0.1)).read_bytes()
    cut = tmp_path / "cut.dcm"
    cut.write_bytes(whole[: len(whole) // 2])  # a copy that stopped inside the pixel data
    with pytest.raises(DicomFormatError, match="cannot be decoded"):
        read_dicom(cut)
    cut.write_bytes(whole[:300])  # one that stopped in the header, before any pixel data
    with pytest.raises(DicomFormatError, match="holds no image"):
        read_dicom(cut)
