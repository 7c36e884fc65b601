"""``carotid segment``: one 0/255 PNG mask per input, same name and size, and detections.csv."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from console.cli import main


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, f"{path} was not written"
    return img


def test_segment_writes_masks_and_detections(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from device.sim.neck import SimNeck

    neck = SimNeck(2005)
    frame = neck.render(neck.home_pose(5.0), 0.2).image
    src = tmp_path / "in"
    src.mkdir()
    cv2.imwrite(str(src / "sim.png"), frame)
    cv2.imwrite(str(src / "small_colour.png"), cv2.cvtColor(cv2.resize(frame, (250, 240)), cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(src / "black.png"), np.zeros((300, 200), np.uint8))
    (src / "notes.txt").write_text("not an image")
    out = tmp_path / "out"
    assert main(["segment", str(src), "--out", str(out)]) == 0
    assert "segmented 3 image(s)" in capsys.readouterr().out
    for name, shape in (("sim.png", frame.shape), ("small_colour.png", (240, 250)), ("black.png", (300, 200))):
        mask = _read(out / name)
        assert mask.shape == shape and set(np.unique(mask)) <= {0, 255}
    assert not _read(out / "black.png").any()
    assert int((_read(out / "sim.png") > 0).sum()) > 1000
    with open(out / "detections.csv") as fh:
        rows = {r["name"]: r for r in csv.DictReader(fh)}
    assert list(next(iter(rows.values()))) == ["name", "x0", "y0", "x1", "y1", "score"]
    assert rows["black.png"]["x0"] == "" and rows["black.png"]["score"] == ""
    x0, y0, x1, y1 = (float(rows["sim.png"][k]) for k in ("x0", "y0", "x1", "y1"))
    rows_px, cols_px = frame.shape
    assert 0 <= x0 < x1 <= cols_px and 0 <= y0 < y1 <= rows_px and float(rows["sim.png"]["score"]) >= 0.5
    # a second run into the same folder needs --overwrite; a missing input is one clear error
    assert main(["segment", str(src / "sim.png"), "--out", str(out)]) == 1
    assert main(["segment", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")]) == 1
    err = capsys.readouterr().err
    assert "not empty" in err and "does not exist" in err


def test_no_detection_gives_an_empty_mask_unless_no_gate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The segmenter runs in the detector's box only: where the detector finds nothing, the mask is empty;
    ``--no-gate`` segments such an image with both passes (the largest dark region)."""
    from device.sim.neck import SimNeck
    from pipeline.detect import Detector

    neck = SimNeck(2005)
    frame = neck.render(neck.home_pose(5.0), 0.2).image
    src = tmp_path / "in"
    src.mkdir()
    cv2.imwrite(str(src / "sim.png"), frame)
    monkeypatch.setattr(Detector, "detect_batch", lambda self, images: [None] * len(images))
    assert main(["segment", str(src), "--out", str(tmp_path / "gated")]) == 0
    assert not _read(tmp_path / "gated" / "sim.png").any()
    assert main(["segment", str(src), "--out", str(tmp_path / "open"), "--no-gate"]) == 0
    assert int((_read(tmp_path / "open" / "sim.png") > 0).sum()) > 1000
