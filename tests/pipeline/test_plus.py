"""PLUS sequence files and device-set XML: synthetic files written here, and the real PLUS test data in
../shared/data/plus when present."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest

from pipeline.freehand import image_to_reference_from_sweep
from pipeline.plus import (
    PlusFormatError,
    base_from_probe_from_image_to_reference,
    find_transform_chain,
    read_plus_config,
    read_plus_sequence_file,
    read_plus_sweep,
    split_transform_name,
)


def plus_dir() -> Path:
    from console.paths import shared_data_dir

    base = shared_data_dir()
    if base is None or not (base / "plus" / "SpinePhantomFreehand.igs.mha").is_file():
        pytest.skip("PLUS data not available: ../shared/data/plus is absent")
    return base / "plus"


def fmt(m: np.ndarray) -> str:
    return " ".join(f"{v:.10g}" for v in np.asarray(m).ravel())


def write_sequence(path: Path, frames: np.ndarray, transforms: dict[str, np.ndarray], *,
                   status: dict[str, list[str]] | None = None, compress: bool = False, orientation: str = "MF",
                   detached: bool = False, kinds: bool = True) -> Path:
    n, rows, cols = frames.shape
    blob = frames.tobytes()
    if compress:
        blob = zlib.compress(blob)
    lines = ["ObjectType = Image", "NDims = 3", "BinaryData = True", "BinaryDataByteOrderMSB = False",
             f"CompressedData = {'True' if compress else 'False'}"]
    if compress:
        lines.append(f"CompressedDataSize = {len(blob)}")
    lines += [f"DimSize = {cols} {rows} {n}", "ElementSpacing = 1 1 1", "ElementType = MET_UCHAR",
              f"UltrasoundImageOrientation = {orientation}"]
    if kinds:
        lines.append("Kinds = domain domain list")
    for i in range(n):
        for name, mats in transforms.items():
            lines.append(f"Seq_Frame{i:04d}_{name}Transform = {fmt(mats[i])}")
            st = (status or {}).get(name, ["OK"] * n)[i]
            lines.append(f"Seq_Frame{i:04d}_{name}TransformStatus = {st}")
        lines.append(f"Seq_Frame{i:04d}_Timestamp = {10 + 0.1 * i:.3f}")
        lines.append(f"Seq_Frame{i:04d}_ImageStatus = OK")
    if detached:
        raw = path.with_suffix(".zraw" if compress else ".raw")
        raw.write_bytes(blob)
        lines.append(f"ElementDataFile = {raw.name}")
        path.write_text("\n".join(lines) + "\n")
    else:
        lines.append("ElementDataFile = LOCAL")
        path.write_bytes(("\n".join(lines) + "\n").encode() + blob)
    return path


CONFIG = """<PlusConfiguration version="2.1">
  <CoordinateDefinitions>
    <Transform From="Image" To="Probe" Matrix="0.2 0 0 1  0 0 0.2 2  0 0.25 0 3  0 0 0 1" />
  </CoordinateDefinitions>
  <VolumeReconstruction OutputSpacing="0.5 0.6 0.7" ClipRectangleOrigin="1 2" ClipRectangleSize="5 4"
    Interpolation="LINEAR" Optimization="PARTIAL" CompoundingMode="MAXIMUM" FillHoles="ON" SkipInterval="2"
    PixelRejectionThreshold="3" FanAnglesDeg="-20 25" FanOriginPixel="4 -1" FanRadiusStartPixel="2"
    FanRadiusStopPixel="30">
    <HoleFilling>
      <HoleFillingElement Type="GAUSSIAN" Size="5" Stdev="1.5" MinimumKnownVoxelsRatio="0.1" />
      <HoleFillingElement Type="STICK" StickLengthLimit="9" NumberOfSticksToUse="2" />
    </HoleFilling>
  </VolumeReconstruction>
</PlusConfiguration>
"""


def probe_poses(n: int) -> np.ndarray:
    m = np.tile(np.eye(4), (n, 1, 1))
    m[:, 1, 3] = np.arange(n) * 0.5
    return m


def test_config_is_read_completely(tmp_path):
    path = tmp_path / "cfg.xml"
    path.write_text(CONFIG)
    cfg = read_plus_config(path)
    assert set(cfg.transforms) == {"ImageToProbe"}
    np.testing.assert_allclose(cfg.transforms["ImageToProbe"][2, 1], 0.25)
    r = cfg.reconstruction
    assert r is not None
    assert r.output_spacing_mm == (0.5, 0.6, 0.7)
    assert (r.interpolation, r.optimization, r.compounding) == ("LINEAR", "PARTIAL", "MAXIMUM")
    assert r.clip_rectangle_origin == (1, 2) and r.clip_rectangle_size == (5, 4)
    assert r.fill_holes and [e.type for e in r.hole_filling] == ["GAUSSIAN", "STICK"]
    assert r.hole_filling[1].number_of_sticks_to_use == 2 and r.hole_filling[0].size == 5
    assert r.skip_interval == 2 and r.pixel_rejection_threshold == 3
    assert r.fan_angles_deg == (-20.0, 25.0) and r.fan_origin_pixel == (4.0, -1.0)
    assert r.fan_radius_start_pixel == 2 and r.fan_radius_stop_pixel == 30


@pytest.mark.parametrize("edit, match", [
    (("OutputSpacing=\"0.5 0.6 0.7\"", "OutputSpacing=\"0.5 0.6\""), "OutputSpacing needs 3"),
    (("Interpolation=\"LINEAR\"", "Interpolation=\"CUBIC\""), "Interpolation"),
    (("Type=\"GAUSSIAN\"", "Type=\"BLUR\""), "unknown Type"),
    (("StickLengthLimit=\"9\" ", ""), "StickLengthLimit"),
    (("Matrix=\"0.2 0 0 1  0 0 0.2 2  0 0.25 0 3  0 0 0 1\"", "Matrix=\"1 2 3\""), "16 numbers"),
    (("</PlusConfiguration>", ""), "not valid XML"),
])
def test_config_errors(tmp_path, edit, match):
    path = tmp_path / "bad.xml"
    path.write_text(CONFIG.replace(*edit))
    with pytest.raises(PlusFormatError, match=match):
        read_plus_config(path)


def test_transform_names_and_chains():
    assert split_transform_name("ProbeToTrackerTransform") == ("Probe", "Tracker")
    assert split_transform_name("ToolToTracker") == ("Tool", "Tracker")
    assert split_transform_name("StylusTipToStylus") == ("StylusTip", "Stylus")
    assert split_transform_name("Probe") is None
    chain = find_transform_chain(["ProbeToTracker", "ReferenceToTracker", "ImageToProbe", "StylusToTracker"],
                                 "Image", "Reference")
    assert chain == [("ImageToProbe", False), ("ProbeToTracker", False), ("ReferenceToTracker", True)]
    with pytest.raises(LookupError, match="available"):
        find_transform_chain(["ProbeToTracker"], "Image", "Reference")


@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("detached", [False, True])
@pytest.mark.expect_log(r"frames left out")
def test_synthetic_sequence(tmp_path, compress, detached):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (4, 6, 7), dtype=np.uint8)
    p2t = probe_poses(4)
    r2t = np.tile(np.eye(4), (4, 1, 1))
    r2t[:, 0, 3] = 5.0
    stylus = np.tile(np.eye(4), (4, 1, 1))
    path = write_sequence(tmp_path / ("s.mhd" if detached else "s.igs.mha"), frames,
                          {"ProbeToTracker": p2t, "ReferenceToTracker": r2t, "StylusToTracker": stylus},
                          status={"ProbeToTracker": ["OK", "INVALID", "OK", "OK"],
                                  "StylusToTracker": ["INVALID"] * 4},
                          compress=compress, detached=detached)
    (tmp_path / "cfg.xml").write_text(CONFIG)
    sweep = read_plus_sweep(path, tmp_path / "cfg.xml")
    assert len(sweep) == 3  # the INVALID probe frame is left out; the stylus is not needed
    assert sweep.meta["plus_skipped"] == {"invalid_transform": 1, "invalid_image": 0}
    np.testing.assert_array_equal(sweep.meta["plus_frame_index"], [0, 2, 3])
    np.testing.assert_array_equal(sweep.frames, frames[[0, 2, 3]])
    assert sweep.meta["plus_transforms"] == ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"]
    i2p = read_plus_config(tmp_path / "cfg.xml").transforms["ImageToProbe"]
    want = np.linalg.inv(r2t[2]) @ p2t[2] @ i2p
    np.testing.assert_allclose(sweep.meta["image_to_reference"][1], want, atol=1e-12)
    assert sweep.mm_per_col == pytest.approx(0.2) and sweep.mm_per_row == pytest.approx(0.25)
    np.testing.assert_allclose(sweep.times_s, [10.0, 10.2, 10.3])
    # The Sweep pose puts every pixel where PLUS does (this calibration is a scaled rotation).
    m = image_to_reference_from_sweep(type(sweep)(frames=sweep.frames, times_s=sweep.times_s,
                                                  base_from_probe=sweep.base_from_probe,
                                                  mm_per_row=sweep.mm_per_row, mm_per_col=sweep.mm_per_col))
    np.testing.assert_allclose(m[:, :, [0, 1, 3]], sweep.meta["image_to_reference"][:, :, [0, 1, 3]], atol=1e-9)


def test_orientation_is_converted_to_mf(tmp_path):
    frames = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    for orient, expect in (("MF", frames), ("MN", frames[:, ::-1]), ("UF", frames[:, :, ::-1]),
                           ("UN", frames[:, ::-1, ::-1])):
        path = write_sequence(tmp_path / f"{orient}.mha", frames, {"ImageToReference": probe_poses(2)},
                              orientation=orient, kinds=False)
        seq = read_plus_sequence_file(path)
        np.testing.assert_array_equal(seq.frames, expect)
    path = write_sequence(tmp_path / "fm.mha", frames, {"ImageToReference": probe_poses(2)}, orientation="FM")
    with pytest.raises(PlusFormatError, match="FM is not supported"):
        read_plus_sequence_file(path)


def test_sequence_errors(tmp_path):
    frames = np.zeros((2, 3, 4), dtype=np.uint8)
    path = write_sequence(tmp_path / "s.mha", frames, {"ProbeToTracker": probe_poses(2)})
    with pytest.raises(PlusFormatError, match=r"ProbeToTracker.*ImageToProbe"):
        read_plus_sweep(path)  # no calibration: the message lists what the file has and where to get it
    raw = path.read_bytes()
    (tmp_path / "cut.mha").write_bytes(raw[:-5])
    with pytest.raises(PlusFormatError, match="truncated"):
        read_plus_sequence_file(tmp_path / "cut.mha")
    (tmp_path / "float.mha").write_bytes(raw.replace(b"MET_UCHAR", b"MET_FLOAT"))
    with pytest.raises(PlusFormatError, match="8-bit"):
        read_plus_sequence_file(tmp_path / "float.mha")
    bad = raw.replace(b"Seq_Frame0001_ProbeToTrackerTransform = 1", b"Seq_Frame0001_ProbeToTrackerTransform = x")
    (tmp_path / "badm.mha").write_bytes(bad)
    with pytest.raises(PlusFormatError, match="Seq_Frame0001_ProbeToTrackerTransform"):
        read_plus_sequence_file(tmp_path / "badm.mha")
    write_sequence(tmp_path / "d.mhd", frames, {"ProbeToTracker": probe_poses(2)}, detached=True)
    (tmp_path / "d.raw").unlink()
    with pytest.raises(PlusFormatError, match="missing"):
        read_plus_sequence_file(tmp_path / "d.mhd")
    with pytest.raises(PlusFormatError, match="does not exist"):
        read_plus_sequence_file(tmp_path / "nothing.mha")


def test_sheared_calibration_pose_is_the_nearest_rigid_one():
    m = np.eye(4)
    m[:3, 0] = [0.1, 0.0, 0.0]
    m[:3, 1] = [0.003, 0.0, 0.1]  # 1.7 degrees of shear
    pose, mm_row, mm_col, err = base_from_probe_from_image_to_reference(m[None], 100)
    r = pose[0, :3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert mm_col == pytest.approx(0.1) and mm_row == pytest.approx(np.hypot(0.003, 0.1))
    assert 0.05 < err < 0.5


# --- the real PLUS test data ---------------------------------------------------------------------------


def test_spine_phantom_sequence_and_config():
    d = plus_dir()
    cfg = read_plus_config(d / "PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml")
    r = cfg.reconstruction
    assert r is not None
    assert (r.interpolation, r.compounding, r.fill_holes) == ("NEAREST_NEIGHBOR", "MEAN", True)
    assert r.hole_filling[0].type == "STICK" and r.hole_filling[0].stick_length_limit == 9
    seq = read_plus_sequence_file(d / "SpinePhantomFreehand.igs.mha")
    assert seq.frames.shape == (21, 616, 820)
    assert seq.transform_names == ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"]
    sweep = read_plus_sweep(d / "SpinePhantomFreehand.igs.mha", cfg)
    assert len(sweep) == 21 and sweep.meta["plus_skipped"] == {"invalid_transform": 0, "invalid_image": 0}
    assert sweep.meta["plus_chain"] == ["ImageToProbe", "ProbeToTracker", "inv ReferenceToTracker"]
    want = np.linalg.inv(seq.transforms["ReferenceToTracker"][5]) @ seq.transforms["ProbeToTracker"][5] \
        @ cfg.transforms["ImageToProbe"]
    np.testing.assert_allclose(sweep.meta["image_to_reference"][5], want, atol=1e-12)
    assert 0.07 < sweep.mm_per_col < 0.09 and 0.07 < sweep.mm_per_row < 0.09


def test_other_plus_files():
    d = plus_dir()
    nwire = d / "NwirePhantomFreehand.igs.mha"
    if nwire.is_file():
        cfg = read_plus_config(d / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml")
        sw = read_plus_sweep(nwire, cfg)  # its StylusToTracker is INVALID throughout but not needed
        assert len(sw) == 97
    ustc = d / "USTC_FrameGrabber_ProbeTranslationData.igs.mha"
    if ustc.is_file():
        seq = read_plus_sequence_file(ustc)
        assert seq.orientation == "MN" and seq.frames.shape == (200, 480, 640)
        with pytest.raises(PlusFormatError, match="ProbeToReference"):
            read_plus_sweep(ustc)
