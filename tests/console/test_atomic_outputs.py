"""A failed run leaves nothing that looks complete, and the re-run needs no --overwrite (pipeline.atomic)."""

from __future__ import annotations

import errno
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from console.cli import main
from pipeline import atomic

SMALL = ["--depth-mm", "30", "--width-mm", "24", "--mm-per-px", "0.1"]


def test_staged_outputs_move_all_or_nothing(tmp_path: Path) -> None:
    out = tmp_path / "o"
    with pytest.raises(atomic.OutputWriteError, match=r"writing b\.txt into .* nothing of this run"), \
            atomic.staged_outputs(out) as stage:
        (stage / "a.txt").write_text("a")
        raise OSError(errno.ENOSPC, "No space left on device", str(stage / "b.txt"))
    assert out.is_dir() and list(out.iterdir()) == []
    order: list[str] = []
    with atomic.staged_outputs(out, last=("summary.json",)) as stage:
        for n in ("summary.json", "z.csv", "a.mha"):
            (stage / n).write_text(n)
    order = sorted(p.name for p in out.iterdir())
    assert order == ["a.mha", "summary.json", "z.csv"]


def test_a_killed_runs_staging_folder_is_removed_by_the_next_run(tmp_path: Path) -> None:
    import subprocess
    import sys

    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    left = tmp_path / f"{atomic.PARTIAL_PREFIX}{dead}-abc123"
    left.mkdir()
    (left / "volume.mha").write_text("half")
    assert not atomic.holds_outputs(tmp_path)  # a staging folder is not a result
    with atomic.staged_outputs(tmp_path) as stage:
        (stage / "x").write_text("x")
    assert not left.exists() and (tmp_path / "x").exists()


def test_segment_with_a_bad_image_leaves_nothing_and_the_retry_works(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "in"
    src.mkdir()
    rng = np.random.default_rng(0)
    for k in range(5):
        cv2.imwrite(str(src / f"img{k}.png"), rng.integers(0, 80, (200, 180), dtype=np.uint8))
    (src / "img9.png").write_bytes(b"not a png")  # sorted last: the first batches are written before it
    out = tmp_path / "out"
    assert main(["segment", str(src), "--out", str(out), "--batch", "2"]) == 1
    assert "cannot read" in capsys.readouterr().err
    assert not atomic.holds_outputs(out)  # no masks, no short detections.csv
    (src / "img9.png").unlink()
    assert main(["segment", str(src), "--out", str(out), "--batch", "2"]) == 0  # no --overwrite needed
    assert sorted(p.name for p in out.iterdir()) == ["detections.csv", *[f"img{k}.png" for k in range(5)]]
    assert len((out / "detections.csv").read_text().splitlines()) == 6


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("atomic") / "sweep"
    assert main(["simulate", "--subject", "2", "--frames", "24", "--length-mm", "5", "--out", str(out),
                 *SMALL]) == 0
    return out


def test_analyze_out_of_space_leaves_nothing_named_and_the_retry_works(
        sweep_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import pipeline.volumes as volumes

    real = volumes.write_metaimage

    def full_disk(path, volume, **kw):  # type: ignore[no-untyped-def]
        Path(path).write_bytes(b"ObjectType = Image\nNDims = 3\n")  # a valid-looking header, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(volumes, "write_metaimage", full_disk)
    out = tmp_path / "res"
    assert main(["analyze", str(sweep_dir), "--out", str(out), "--masks", "truth", "--no-rrd"]) == 1
    err = capsys.readouterr().err
    assert "volume.mha" in err and "No space left" in err and "nothing of this run" in err
    assert not atomic.holds_outputs(out)
    monkeypatch.setattr(volumes, "write_metaimage", real)
    assert main(["analyze", str(sweep_dir), "--out", str(out), "--masks", "truth", "--no-rrd"]) == 0
    assert (out / "summary.json").is_file() and (out / "volume.mha").stat().st_size > 1000
    # --out is checked before any work: a folder with results is refused at once, the input never read.
    import pipeline.load

    monkeypatch.setattr(pipeline.load, "load_input", lambda *a, **k: pytest.fail("the input was read"))
    t0 = time.monotonic()
    assert main(["analyze", str(sweep_dir), "--out", str(out)]) == 1
    assert "already holds analysis results" in capsys.readouterr().err and time.monotonic() - t0 < 5


def test_reconstruct_refuses_an_existing_volume_and_writes_atomically(
        sweep_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import pipeline.volumes as volumes

    out = tmp_path / "v.mha"
    real = volumes.write_volume

    def full_disk(path, volume, **kw):  # type: ignore[no-untyped-def]
        Path(path).write_bytes(b"ObjectType = Image\n")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(volumes, "write_volume", full_disk)
    assert main(["reconstruct", str(sweep_dir), "--out", str(out)]) == 1
    assert "v.mha" in capsys.readouterr().err and not atomic.holds_outputs(tmp_path)
    monkeypatch.setattr(volumes, "write_volume", real)
    assert main(["reconstruct", str(sweep_dir), "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert main(["reconstruct", str(sweep_dir), "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    assert main(["reconstruct", str(sweep_dir), "--out", str(out), "--overwrite"]) == 0
