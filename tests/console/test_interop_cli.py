"""``carotid reconstruct``, ``carotid imt``, ``carotid evaluate-imt`` and ``carotid bench reconstruct`` end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from console.cli import main
from pipeline.freehand import ReconstructionConfig, output_geometry
from pipeline.volumes import make_volume, read_metaimage, read_nrrd, write_metaimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipeline"))
from test_imt_longitudinal import MM, phantom
from test_plus import CONFIG, probe_poses, write_sequence


def plus_dir() -> Path | None:
    from console.paths import shared_data_dir

    base = shared_data_dir()
    d = None if base is None else base / "plus"
    return d if d is not None and (d / "SpinePhantomFreehand.igs.mha").is_file() else None


@pytest.mark.expect_log(r"frames left out")
def test_reconstruct_synthetic_plus_sequence(tmp_path, capsys):
    rng = np.random.default_rng(0)
    frames = rng.integers(1, 256, (5, 12, 14), dtype=np.uint8)
    p2t = probe_poses(5)
    seq = write_sequence(tmp_path / "s.igs.mha", frames, {"ProbeToTracker": p2t,
                                                           "ReferenceToTracker": np.tile(np.eye(4), (5, 1, 1))},
                         status={"ProbeToTracker": ["OK", "OK", "INVALID", "OK", "OK"]}, compress=True)
    cfg = tmp_path / "cfg.xml"
    cfg.write_text(CONFIG.replace('FillHoles="ON"', 'FillHoles="OFF"').replace('SkipInterval="2"', "")
                   .replace('FanAnglesDeg="-20 25"', ""))
    out = tmp_path / "vol.mha"
    rc = main(["reconstruct", str(seq), "--plus-config", str(cfg), "--out", str(out),
               "--accumulation-out", str(tmp_path / "acc.nrrd"), "--preview", str(tmp_path / "p.png")])
    text = capsys.readouterr().out
    assert rc == 0
    assert "ProbeToTracker, ReferenceToTracker" in text and "ImageToProbe" in text
    assert "left out: 1 frame(s) with an INVALID" in text
    vol = read_metaimage(out)
    acc = read_nrrd(tmp_path / "acc.nrrd")
    assert acc.data.dtype == np.uint16 and acc.data.shape == vol.data.shape
    np.testing.assert_allclose(acc.origin_mm, vol.origin_mm)
    assert vol.data.any() and (tmp_path / "p.png").is_file()
    # the grid is PLUS's, from the valid frames and the XML's spacing and clip rectangle
    from pipeline.plus import read_plus_sweep

    sw = read_plus_sweep(seq, cfg)
    rc_cfg = ReconstructionConfig(output_spacing_mm=(0.5, 0.6, 0.7), clip_rectangle_origin=(1, 2),
                                  clip_rectangle_size=(5, 4))
    origin, dims = output_geometry(sw.meta["image_to_reference"], (12, 14), rc_cfg)
    assert vol.size == dims
    np.testing.assert_allclose(vol.origin_mm, origin)
    np.testing.assert_allclose(vol.spacing_mm, [0.5, 0.6, 0.7])
    # overrides from the command line win over the XML
    rc = main(["reconstruct", str(seq), "--plus-config", str(cfg), "--out", str(tmp_path / "v2.nrrd"),
               "--spacing-mm", "1.0", "--interpolation", "NEAREST_NEIGHBOR", "--fill-holes", "ON"])
    assert rc == 0
    v2 = read_nrrd(tmp_path / "v2.nrrd")
    np.testing.assert_allclose(v2.spacing_mm, [1, 1, 1])
    assert "NEAREST_NEIGHBOR" in capsys.readouterr().out


def test_reconstruct_errors_are_one_line(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path / "nope.mha"), "--out", str(tmp_path / "v.mha")]) == 1
    assert "does not exist" in capsys.readouterr().err
    seq = write_sequence(tmp_path / "s.mha", np.zeros((2, 4, 4), np.uint8), {"ProbeToTracker": probe_poses(2)})
    assert main(["reconstruct", str(seq), "--out", str(tmp_path / "v.mha")]) == 1
    err = capsys.readouterr().err
    assert "ProbeToTracker" in err and "ImageToProbe" in err and "Traceback" not in err
    assert main(["reconstruct", str(seq), "--out", str(tmp_path / "v.png")]) == 1
    assert ".mha" in capsys.readouterr().err


def test_simulated_longitudinal_views_in_the_cubs_layout(tmp_path, capsys):
    """carotid simulate --view longitudinal writes what carotid evaluate-imt --images reads back."""
    out = tmp_path / "views"
    assert main(["simulate", "--view", "longitudinal", "--subject", "1001", "--frames", "2", "--annotate", "1",
                 "--imt-mm", "0.6", "--out", str(out)]) == 0
    names = sorted(p.stem for p in out.glob("*.png"))
    assert names == ["subject1001_view000", "subject1001_view001"]
    for n in names:
        assert (out / f"{n}-LI.txt").is_file() and (out / f"{n}-MA.txt").is_file()
        assert float((out / f"{n}_CF.txt").read_text()) == pytest.approx(0.08)
    assert (out / "truth.csv").read_text().count("\n") == 3
    capsys.readouterr()
    assert main(["evaluate-imt", "--images", str(out), "--contours", str(out), "--calibration", str(out),
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["images"] == 2 and s["detected"] == 2 and s["mae_mm"] < 0.12
    # a second run into the same folder is refused rather than mixed in
    assert main(["simulate", "--view", "longitudinal", "--subject", "1001", "--frames", "1", "--out", str(out)]) == 1


@pytest.mark.needs_data
def test_reconstruct_spine_phantom_as_plus(tmp_path, capsys):
    d = plus_dir()
    if d is None:
        pytest.skip("PLUS data not available: ../shared/data/plus is absent")
    out = tmp_path / "nn.mha"
    rc = main(["reconstruct", str(d / "SpinePhantomFreehand.igs.mha"), "--plus-config",
               str(d / "PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml"), "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    vol = read_metaimage(out)
    assert vol.size == (147, 106, 105)  # PLUS's reference volume's grid (issue 17)
    np.testing.assert_allclose(vol.spacing_mm, 0.5)
    np.testing.assert_allclose(vol.origin_mm, [-74.5217, 165.5734, 29.0720], atol=1e-4)
    assert "holes filled" in text
    assert vol.meta["AnatomicalOrientation"] == "RAI"


def test_imt_command_longitudinal(tmp_path, capsys):
    img, _li, _ma = phantom(0.8, seed=11, text=True)
    png = tmp_path / "long.png"
    cv2.imwrite(str(png), img)
    out = tmp_path / "res"
    assert main(["imt", str(png), "--pixel-mm", str(MM), "--view", "longitudinal", "--out", str(out)]) == 0
    line = capsys.readouterr().out
    assert "IMT 0." in line and "max" in line
    li = np.loadtxt(out / "long-LI.txt")
    ma = np.loadtxt(out / "long-MA.txt")
    assert li.shape[1] == 2 and len(li) == len(ma) > 100
    assert np.all(ma[:, 1] > li[:, 1]) and (out / "long_imt.png").is_file()
    # JSON, and a 2-D MetaImage that carries its own spacing
    mha = tmp_path / "long.mha"
    write_metaimage(mha, make_volume(img, (MM, MM)))
    assert main(["imt", str(mha), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["detected"] and abs(res["imt_mean_mm"] - 0.8) < 0.12
    assert res["mm_per_row"] == pytest.approx(MM) and len(res["li"]) == res["columns"]


def test_imt_command_errors(tmp_path, capsys):
    png = tmp_path / "x.png"
    cv2.imwrite(str(png), np.zeros((50, 50), np.uint8))
    assert main(["imt", str(png)]) == 1
    assert "--pixel-mm is required" in capsys.readouterr().err
    assert main(["imt", str(png), "--pixel-mm", "0.1", "--json"]) == 1  # nothing found: exit status 1
    res = json.loads(capsys.readouterr().out)
    assert res["detected"] is False and res["imt_mean_mm"] is None and res["reason"]
    assert main(["imt", str(tmp_path / "missing.png"), "--pixel-mm", "0.1"]) == 1


def test_evaluate_imt_on_held_out_simulated_views(tmp_path, capsys):
    rc = main(["evaluate-imt", "--seeds", "1000", "1002", "--annotate", "1.0", "--out", str(tmp_path), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["images"] == 2 and s["detected"] == 2 and s["wrong_wall"] == 0
    assert s["mae_mm"] < 0.15
    assert (tmp_path / "results.csv").is_file() and (tmp_path / "subject1000-LI.txt").is_file()


def test_evaluate_imt_on_real_layout(tmp_path, capsys):
    # the CUBS-like layout: images/NAME.png, contours/NAME-LI.txt and NAME-MA.txt, calibration/NAME_CF.txt
    (tmp_path / "images").mkdir()
    (tmp_path / "contours").mkdir()
    (tmp_path / "cal").mkdir()
    for k, imt in enumerate((0.6, 0.9)):
        img, li, ma = phantom(imt, seed=20 + k)
        cv2.imwrite(str(tmp_path / "images" / f"img{k}.png"), img)
        x = np.arange(100, 400)
        np.savetxt(tmp_path / "contours" / f"img{k}-LI.txt", np.stack([x, li[x]], 1))
        np.savetxt(tmp_path / "contours" / f"img{k}-MA.txt", np.stack([x, ma[x]], 1))
        (tmp_path / "cal" / f"img{k}_CF.txt").write_text(f"{MM}\n")
    rc = main(["evaluate-imt", "--images", str(tmp_path / "images"), "--contours", str(tmp_path / "contours"),
               "--calibration", str(tmp_path / "cal"), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["images"] == 2 and s["detected"] == 2 and s["mae_mm"] < 0.12


@pytest.mark.needs_data
def test_bench_reconstruct_prints_geometry(capsys):
    if plus_dir() is None:
        pytest.skip("PLUS data not available: ../shared/data/plus is absent")
    assert main(["bench", "reconstruct", "--repeat", "1", "--config", "SpinePhantom_LN_MAXI",
                 "SonixRP_TRUS_D70mm_NN_LATE"]) == 0
    text = capsys.readouterr().out
    assert "dimensions 147 106 105 (PLUS reference 147 106 105: same)" in text
    assert "origin -74.521700 165.573424 29.071965" in text
    assert "dimensions 80 93 98 (PLUS reference 80 93 98: same)" in text and "2 of 2 grids" in text


def test_imt_command_transverse_finds_the_interface_near_a_drawn_mask(tmp_path, capsys):
    """A drawn mask (or the segmenter's) does not follow the lumen-intima interface to the pixel: `carotid imt
    --view transverse` finds it on the image, as `carotid analyze` does for such masks, so a mask 0.1 mm short
    of the wall measures what the wall's own outline measures (it added 0.1 mm before)."""
    from test_intima import MM as TMM
    from test_intima import phantom as transverse_phantom

    img, exact = transverse_phantom(0.6, speckle_seed=3)
    rr, cc = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    short = np.hypot((rr - 110.3) * TMM, (cc - 120.6) * TMM) < 3.1  # the wall begins at 3.2 mm
    cv2.imwrite(str(tmp_path / "t.png"), img)
    imts = []
    for name, m in (("exact", exact), ("short", short)):
        cv2.imwrite(str(tmp_path / f"{name}.png"), m.astype(np.uint8) * 255)
        assert main(["imt", str(tmp_path / "t.png"), "--pixel-mm", str(TMM), "--view", "transverse",
                     "--mask", str(tmp_path / f"{name}.png"), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["detected"] and abs(res["imt_mean_mm"] - 0.6) < 0.08, res
        imts.append(res["imt_mean_mm"])
    assert abs(imts[1] - imts[0]) < 0.03, imts  # 0.017 when written; 0.103 on the mask's own boundary
