"""DICOM in, end to end: ``carotid imt`` on single frames, ``carotid analyze`` and ``carotid segment`` on cine
loops (files written by the test itself), and one clear line for what is unsupported."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from console.cli import main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipeline"))
from test_analyze import small_sweep
from test_dicom import JPEG_BASELINE, REGION, write_dicom
from test_imt_longitudinal import MM, phantom


@pytest.mark.parametrize("kind", ["grey", "rgb-jpeg", "regions"])
def test_imt_on_a_single_frame_dicom(tmp_path, capsys, kind):
    img, _li, _ma = phantom(0.8, seed=11)
    if kind == "grey":
        p = write_dicom(tmp_path / "long.dcm", img[None], pixel_spacing=(MM, MM))
    elif kind == "rgb-jpeg":
        p = write_dicom(tmp_path / "long.dcm", np.stack([img] * 3, -1)[None], syntax=JPEG_BASELINE,
                        pixel_spacing=(MM, MM))
    else:
        rows, cols = img.shape
        region = dict(REGION, RegionLocationMaxX1=cols - 1, RegionLocationMaxY1=rows - 1, PhysicalDeltaX=MM / 10,
                      PhysicalDeltaY=MM / 10)
        p = write_dicom(tmp_path / "long.dcm", img[None], regions=[region])
    assert main(["imt", str(p), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["detected"] and abs(res["imt_mean_mm"] - 0.8) < 0.12
    assert res["mm_per_row"] == pytest.approx(MM) and res["mm_per_col"] == pytest.approx(MM)


def test_imt_refuses_what_it_cannot_measure(tmp_path, capsys):
    img, _li, _ma = phantom(0.8, seed=11)
    nosp = write_dicom(tmp_path / "nosp.dcm", img[None])
    loop = write_dicom(tmp_path / "loop.dcm", np.stack([img, img]), pixel_spacing=(MM, MM))
    bad = tmp_path / "bad.dcm"
    bad.write_bytes(b"\0" * 200)
    assert main(["imt", str(nosp)]) == 1
    assert main(["imt", str(loop)]) == 1
    assert main(["imt", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "gives no pixel spacing" in err and "--pixel-mm" in err
    assert "cine loop of 2 frames" in err and "not a DICOM file" in err
    assert "Traceback" not in err
    assert main(["imt", str(nosp), "--pixel-mm", str(MM), "--json"]) == 0  # the spacing given by hand


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    sweep = small_sweep(frames=12)
    d = tmp_path_factory.mktemp("dcm")
    rows, cols = sweep.shape
    region = dict(REGION, RegionLocationMaxX1=cols - 1, RegionLocationMaxY1=rows - 1,
                  PhysicalDeltaX=sweep.mm_per_col / 10, PhysicalDeltaY=sweep.mm_per_row / 10)
    p = write_dicom(d / "loop.dcm", sweep.frames, syntax=JPEG_BASELINE, regions=[region], frame_time_ms=33.3)
    masks = d / "masks"
    masks.mkdir()
    for i, m in enumerate(sweep.lumen_masks):
        cv2.imwrite(str(masks / f"{i:06d}.png"), m.astype(np.uint8) * 255)
    return p, masks, sweep


def test_analyze_a_dicom_cine_loop(loop, tmp_path, capsys):
    p, masks, sweep = loop
    out = tmp_path / "res"
    assert main(["analyze", str(p), "--frame-spacing-mm", "0.2", "--masks", str(masks), "--out", str(out),
                 "--no-rrd"]) == 0
    text = capsys.readouterr().out
    assert "DICOM cine loop, 12 frames" in text and "pose unknown: frames stacked along the frame index, 0.2 mm" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 12 and s["pixel_spacing_mm"]["row"] == pytest.approx(sweep.mm_per_row)
    assert s["pose_known"] is False and s["source"]["pose"].startswith("unknown: frames stacked along the frame index")
    assert s["volume"]["spacing_mm_xyz"][1] == pytest.approx(0.2) and s["volume"]["shape_zyx"][1] == 12  # 0.2 mm
    assert (out / "volume.mha").is_file()
    assert main(["analyze", str(p), "--masks", str(masks), "--out", str(tmp_path / "r2")]) == 1
    assert "--frame-spacing-mm" in capsys.readouterr().err


def test_segment_a_dicom_cine_loop(loop, tmp_path, capsys):
    p, _masks, sweep = loop
    out = tmp_path / "seg"
    assert main(["segment", str(p), "--out", str(out)]) == 0
    assert "segmented 12 image(s)" in capsys.readouterr().out
    assert _mask(out / "loop_0001.png").shape == sweep.shape and (out / "loop_0012.png").is_file()
    with open(out / "detections.csv") as fh:
        names = [r["name"] for r in csv.DictReader(fh)]
    assert names[0] == "loop.dcm#1" and names[-1] == "loop.dcm#12"


def _mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert m is not None
    return m
