"""The public sweep folder format: round trip, interrupted writers, and clear errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from device.frames import pose_from_quat, quat_from_rotation
from pipeline.sweep import Sweep, SweepFormatError, SweepWriter, read_sweep, write_sweep


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def _sweep(n: int = 4, truth: bool = True) -> Sweep:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(n, 30, 20), dtype=np.uint8)
    poses = np.stack([pose_from_quat(rng.normal(size=3) * 10, quat_from_rotation(_rotation(rng))) for _ in range(n)])
    masks = rng.random((n, 30, 20)) > 0.5
    cols = {"frame": np.arange(n, dtype=float), "imt_mm": rng.random(n), "visible": np.ones(n)}
    return Sweep(
        frames=frames, times_s=np.arange(n) / 30.0, base_from_probe=poses, mm_per_row=0.08, mm_per_col=0.09,
        force_n=rng.random(n) * 5, lumen_masks=masks if truth else None, im_masks=~masks if truth else None,
        truth=cols if truth else None, meta={"frame_rate_hz": 30.0, "source": {"kind": "test"}},
    )


def test_round_trip(tmp_path: Path) -> None:
    s = _sweep()
    write_sweep(s, tmp_path / "s")
    r = read_sweep(tmp_path / "s")
    assert np.array_equal(r.frames, s.frames)
    assert np.allclose(r.times_s, s.times_s, atol=1e-6)
    assert np.allclose(r.base_from_probe, s.base_from_probe, atol=1e-5)
    assert np.allclose(r.force_n, s.force_n, atol=1e-6)
    assert r.lumen_masks is not None and np.array_equal(r.lumen_masks, s.lumen_masks)
    assert r.truth is not None and np.allclose(r.truth["imt_mm"], s.truth["imt_mm"], atol=1e-6)  # type: ignore[index]
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    assert meta["rows"] == 30 and meta["cols"] == 20 and meta["frames"] == 4 and meta["mm_per_col"] == 0.09


def test_interrupted_writer_leaves_a_readable_sweep(tmp_path: Path) -> None:
    s = _sweep(truth=False)
    w = SweepWriter(tmp_path / "s", mm_per_row=0.1, mm_per_col=0.1, frame_rate_hz=30, source={"kind": "test"})
    for i in range(3):
        w.add(s.frames[i], time_s=float(s.times_s[i]), base_from_probe=s.base_from_probe[i])
    # No close(): as if the process died here.
    r = read_sweep(tmp_path / "s")
    assert len(r) == 3 and np.array_equal(r.frames, s.frames[:3])


def test_writer_refuses_to_overwrite(tmp_path: Path) -> None:
    write_sweep(_sweep(), tmp_path / "s")
    with pytest.raises(FileExistsError, match="not empty"):
        write_sweep(_sweep(), tmp_path / "s")


def test_errors_name_the_file_and_the_problem(tmp_path: Path) -> None:
    with pytest.raises(SweepFormatError, match="not a folder"):
        read_sweep(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SweepFormatError, match=r"meta\.json is missing"):
        read_sweep(tmp_path / "empty")
    root = write_sweep(_sweep(), tmp_path / "s")
    (root / "frames" / "000002.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(SweepFormatError, match=r"000002\.png is not a readable image"):
        read_sweep(root)
    root = write_sweep(_sweep(), tmp_path / "t")
    (root / "frames" / "000003.png").unlink()
    with pytest.raises(SweepFormatError, match=r"3 PNG files but poses\.csv lists 4"):
        read_sweep(root)
    root = write_sweep(_sweep(), tmp_path / "u")
    text = (root / "poses.csv").read_text().splitlines()
    text[2] = text[2].replace(text[2].split(",")[2], "abc", 1)
    (root / "poses.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(SweepFormatError, match="line 3: tx_mm='abc' is not a number"):
        read_sweep(root)
    root = write_sweep(_sweep(), tmp_path / "v")
    (root / "meta.json").write_text("{not json")
    with pytest.raises(SweepFormatError, match="not valid JSON"):
        read_sweep(root)


def test_sweep_validates_shapes() -> None:
    with pytest.raises(ValueError, match="uint8"):
        Sweep(frames=np.zeros((2, 3, 3)), times_s=[0, 1], base_from_probe=np.tile(np.eye(4), (2, 1, 1)),
              mm_per_row=0.1, mm_per_col=0.1)
    with pytest.raises(ValueError, match="increasing"):
        Sweep(frames=np.zeros((2, 3, 3), np.uint8), times_s=[1, 0], base_from_probe=np.tile(np.eye(4), (2, 1, 1)),
              mm_per_row=0.1, mm_per_col=0.1)
