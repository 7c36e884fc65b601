"""``carotid batch``: a local Dask cluster of 2 workers on small simulated sweeps (truth masks, no .rrd: fast).

Identical results to ``carotid analyze``; a rerun skips what is done; an interrupted run resumes; a corrupt
input, a killed worker and a task past its time limit do not stop the others."""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path

import pytest

from console.batch import (
    RECORD,
    TMP_PREFIX,
    AnalyzeSettings,
    BatchError,
    TaskSpec,
    analyze_task,
    compare_studies,
    expand_inputs,
    format_comparison,
    local_cluster,
    run_batch,
    write_study,
)
from console.cli import main

SETTINGS = AnalyzeSettings(masks="truth", rrd=False)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("study")
    for i in (0, 1):
        assert main(["simulate", "--frames", "36", "--length-mm", "5", "--subject", str(i + 3),
                     "--out", str(root / f"s{i}")]) == 0
    (root / "corrupt.rrd").write_bytes(os.urandom(4096))
    return root


@pytest.fixture(scope="module")
def client():
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test tasks below travel to the workers
    cluster, c = local_cluster(2)
    try:
        yield c
    finally:
        c.close()
        cluster.close()


def _rows(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "study.csv", newline="") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def test_expand_inputs(tmp_path: Path) -> None:
    for sub in ("a/sweep", "b/sweep"):
        (tmp_path / sub).mkdir(parents=True)
        (tmp_path / sub / "meta.json").write_text("{}")
    (tmp_path / "c.rrd").write_bytes(b"")
    (tmp_path / "d.mha").write_bytes(b"")
    (tmp_path / "d.xml").write_text("<x/>")
    (tmp_path / "notes.txt").write_text("")
    found = expand_inputs([tmp_path, str(tmp_path / "*.rrd")])  # c.rrd named twice: once
    assert sorted(i.name for i in found) == ["a_sweep", "b_sweep", "c", "d"]
    assert next(i for i in found if i.name == "d").plus_config == tmp_path / "d.xml"
    with pytest.raises(BatchError, match="does not exist"):
        expand_inputs([tmp_path / "missing"])
    with pytest.raises(BatchError, match="matches no file"):
        expand_inputs([str(tmp_path / "*.nothing")])


def test_local_cluster_listens_on_localhost_only(client) -> None:
    import psutil

    assert client.scheduler.address.startswith("tcp://127.0.0.1:")
    assert "127.0.0.1" in client.dashboard_link
    pids = list(client.run(os.getpid).values())
    assert len(pids) == 2
    ports = {int(client.scheduler.address.rsplit(":", 1)[1]), int(client.dashboard_link.split(":")[2].split("/")[0])}
    listening = [c for c in psutil.Process().net_connections("inet")
                 if c.status == psutil.CONN_LISTEN and c.laddr.port in ports]
    for pid in pids:  # the workers' own listeners, all of them
        listening += [c for c in psutil.Process(pid).net_connections("inet") if c.status == psutil.CONN_LISTEN]
    assert len(listening) >= 4
    assert {c.laddr.ip for c in listening} == {"127.0.0.1"}
    assert set(client.run(lambda: __import__("torch").get_num_threads()).values()) == {1}
    # not Dask's MALLOC_TRIM_THRESHOLD_: with it the analysis runs twice as slow (console.batch.ENGINE_CONFIG)
    assert set(client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_")).values()) == {None}


def test_batch_matches_analyze_resumes_and_isolates_failures(study: Path, client, tmp_path: Path) -> None:
    out = tmp_path / "out"
    inputs = expand_inputs([study])
    assert [i.name for i in inputs] == ["corrupt", "s0", "s1"]
    lines: list[str] = []
    rep = run_batch(inputs, out, SETTINGS, client=client, echo=lines.append)
    rows = _rows(out)
    assert {n: r["status"] for n, r in rows.items()} == {"corrupt": "failed", "s0": "ok", "s1": "ok"}
    assert "corrupt.rrd" in rows["corrupt"]["error"] and rows["corrupt"]["attempts"] == "1"  # never retried
    assert rep.ran == 3 and rep.skipped == 0
    assert any(line.startswith("[3/3]") for line in lines)
    assert float(rows["s0"]["peak_mb"]) > 50 and float(rows["s0"]["seconds"]) > 0
    assert rows["s0"]["subject"] == "3" and rows["s1"]["frames"] == "36"
    # the same outputs as carotid analyze on the same input
    ref = tmp_path / "ref"
    assert main(["analyze", str(study / "s0"), "--out", str(ref), "--masks", "truth", "--no-rrd"]) == 0
    for name in ("frames.csv", "volume.mha", "volume_mask.nrrd", "longitudinal.png"):
        assert (out / "s0" / name).read_bytes() == (ref / name).read_bytes(), name
    a, b = (json.loads((d / "summary.json").read_text()) for d in (out / "s0", ref))
    for s in (a, b):
        s.pop("timings_s")
        s.pop("input")
    assert a == b
    assert float(rows["s0"]["imt_mean_mm"]) == pytest.approx(b["imt_mm"]["mean"], abs=1e-4)
    if (out / "study.parquet").exists() or __import__("importlib.util").util.find_spec("pyarrow") is not None:
        import pyarrow.parquet as pq

        assert pq.read_table(out / "study.parquet").num_rows == 3

    # a rerun redoes nothing that is done (the corrupt input fails again, with its reason)
    rep = run_batch(inputs, out, SETTINGS, client=client, echo=lines.append)
    assert rep.skipped == 2 and rep.ran == 1
    rows = _rows(out)
    assert rows["s0"]["reused"] == rows["s1"]["reused"] == "1" and rows["s0"]["status"] == "ok"

    # an interrupted run: s1 half-written (no batch.json), a killed task's temporary folder left behind;
    # s0 made with other settings (as by another model version)
    (out / "s1" / RECORD).unlink()
    (out / f"{TMP_PREFIX}s0-deadbeef").mkdir()
    rec = json.loads((out / "s0" / RECORD).read_text())
    rec["identity"]["settings"]["flow"] = "deepflow"
    (out / "s0" / RECORD).write_text(json.dumps(rec))
    rep = run_batch(inputs[1:], out, SETTINGS, client=client, echo=lines.append)
    assert rep.ran == 2 and rep.skipped == 0
    assert not list(out.glob(f"{TMP_PREFIX}*")) and not list(out.glob(".batch-old-*"))
    assert json.loads((out / "s0" / RECORD).read_text())["identity"]["settings"]["flow"] == "dis"
    rep = run_batch(inputs[1:], out, SETTINGS, client=client, echo=lines.append)
    assert rep.ran == 0 and rep.skipped == 2

    # comparing a run with itself: no difference
    c = compare_studies(out, out)
    assert c.n == 2 and c.bias_mm == 0 and c.loa_mm == (0, 0)


def _dies_once(spec: TaskSpec, threads: int) -> dict:
    if spec.attempt == 1:
        os._exit(3)  # the worker process dies mid-task, as when killed or out of memory
    return analyze_task(spec, threads)


def test_killed_worker_is_retried(study: Path, client, tmp_path: Path) -> None:
    inputs = [i for i in expand_inputs([study]) if i.name == "s0"]
    lines: list[str] = []
    rep = run_batch(inputs, tmp_path / "out", SETTINGS, client=client, task_fn=_dies_once, echo=lines.append)
    assert rep.rows[0]["status"] == "ok" and rep.rows[0]["attempts"] == 2, lines
    assert any("retrying" in line for line in lines)
    rep = run_batch(inputs, tmp_path / "out0", SETTINGS, client=client, task_fn=_dies_once, retries=0,
                    echo=lines.append)
    assert rep.rows[0]["status"] == "lost worker" and "lost 1 times" in rep.rows[0]["error"]


def _hangs_or_fails(spec: TaskSpec, threads: int) -> dict:
    if spec.inp.name == "s0":
        time.sleep(600)
    return {"status": "failed", "error": "bad input", "attempts": spec.attempt, "name": spec.inp.name}


def test_task_past_its_time_limit_is_reported_and_the_others_go_on(study: Path, client, tmp_path: Path) -> None:
    inputs = [i for i in expand_inputs([study]) if i.name != "corrupt"]
    t0 = time.monotonic()
    rep = run_batch(inputs, tmp_path / "out", SETTINGS, client=client, task_fn=_hangs_or_fails, timeout_s=2,
                    echo=lambda s: None)
    assert time.monotonic() - t0 < 120
    status = {r["name"]: (r["status"], r["error"]) for r in rep.rows}
    assert status["s0"][0] == "timed out" and "--timeout-s 2" in status["s0"][1]
    assert status["s1"] == ("failed", "bad input")
    # the restarted worker is back and takes work
    deadline = time.monotonic() + 60
    while len(client.scheduler_info()["workers"]) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert len(client.scheduler_info()["workers"]) == 2


def test_compare_prints_differences_and_bland_altman(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for d, imts in (("old", (0.60, 0.70, 0.80)), ("new", (0.62, 0.71, 0.83))):
        (tmp_path / d).mkdir()
        with open(tmp_path / d / "study.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["name", "subject", "status", "imt_mean_mm", "lumen_volume_mm3"])
            w.writeheader()
            for k, v in enumerate(imts):
                w.writerow({"name": f"s{k}", "subject": k, "status": "ok", "imt_mean_mm": v,
                            "lumen_volume_mm3": 200 + (k if d == "new" else 0)})
    c = compare_studies(tmp_path / "old", tmp_path / "new")
    assert c.n == 3 and c.bias_mm == pytest.approx(0.02)
    assert c.sd_mm == pytest.approx(0.01)
    assert c.loa_mm == pytest.approx((0.02 - 1.96 * 0.01, 0.02 + 1.96 * 0.01))
    assert "bias +0.0200 mm" in format_comparison(c, tmp_path / "old", tmp_path / "new")
    assert main(["batch", "compare", str(tmp_path / "old"), str(tmp_path / "new"), "--csv",
                 str(tmp_path / "d.csv")]) == 0
    assert "limits of agreement" in capsys.readouterr().out
    assert (tmp_path / "d.csv").read_text().count("\n") == 4
    assert main(["batch", "compare", str(tmp_path / "old"), str(tmp_path / "nope")]) == 1
    assert "has no study.csv" in capsys.readouterr().err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "study.csv").write_text("foo,bar\n1,2\n")
    assert main(["batch", "compare", str(tmp_path / "old"), str(tmp_path / "bad")]) == 1
    assert "has no 'name' column" in capsys.readouterr().err
    (tmp_path / "bad" / "study.csv").write_bytes(b"\xff\xfe\x00bad")
    assert main(["batch", "compare", str(tmp_path / "bad"), str(tmp_path / "old")]) == 1
    assert "cannot be read as a study table" in capsys.readouterr().err


def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["batch", "analyze", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    assert main(["batch", "analyze", str(tmp_path), "--out", str(tmp_path / "o"), "--workers", "0"]) == 1
    assert "--workers must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_batch_benchmark_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "batch", "--inputs", "1", "--frames", "12", "--length-mm", "2", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "in-process loop" in out and "scans/min" in out and "overhead against the loop" in out


def test_existing_scheduler(study: Path, client, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["batch", "analyze", str(study / "s1"), "--out", str(out), "--scheduler", client.scheduler.address,
                 "--masks", "truth", "--no-rrd"]) == 0
    text = capsys.readouterr().out
    assert f"on the cluster at {client.scheduler.address} (2 workers)" in text and "[1/1] s1: ok" in text
    assert _rows(out)["s1"]["status"] == "ok"
    assert main(["batch", "analyze", str(study / "s1"), "--out", str(out), "--scheduler", client.scheduler.address,
                 "--workers", "2"]) == 1
    assert "--workers and --memory-per-worker set up a local cluster" in capsys.readouterr().err


def test_a_session_recording_gets_its_scan_quality_in_the_study_table(tmp_path: Path) -> None:
    from console.batch import SCAN_QUALITY, BatchInput, scan_quality, study_row

    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"frames": 10, "cca_frames": 9, "positive_frames": 8,
                                                     "imt_mm": {"mean": 0.6, "sd": 0.05, "count": 8}}))
    (folder / SCAN_QUALITY).write_text(json.dumps({"complete": True, "force_rms_n": 0.25, "force_max_n": 0.85,
                                                   "centre_rms_mm": 0.2, "centre_max_mm": 0.5}))
    row = study_row(BatchInput(tmp_path / "rec.rrd", "rec"), tmp_path, {"status": "ok"}, reused=False)
    assert row["scan_complete"] == 1 and row["force_rms_n"] == "0.250" and row["centre_max_mm"] == "0.500"
    assert scan_quality(tmp_path / "sweep") is None  # not a recording: no scan quality
    (tmp_path / "broken.rrd").write_bytes(b"not a recording")
    assert scan_quality(tmp_path / "broken.rrd") is None


def test_study_parquet_never_outlives_the_csv_it_copies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A run where pyarrow is not importable writes study.csv alone: an older run's study.parquet must not stay
    # beside it looking current.
    (tmp_path / "study.parquet").write_bytes(b"an older run's table")
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow raises ImportError
    assert write_study([], tmp_path) == [tmp_path / "study.csv"]
    assert not (tmp_path / "study.parquet").exists()
