"""``carotid report``: the page from an analysis folder, an analysis.rrd and a session recording, what it says
when data is missing, one clear line for a bad input, and the page in a real headless Chromium (and its PDF),
skipped with a reason where no Chromium is installed.

The inputs are small: a 30-frame simulated sweep analysed with its truth masks, and a session recording built
from it here (the entities the console logs: the scan marker, force telemetry, detections, state changes with a
fault, an operator pause), with the analysis folder beside it as the console leaves it.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from console.cli import main
from console.report import SECTIONS, build_report, chromium_command, find_chromium

SMALL = ["--depth-mm", "30", "--width-mm", "24", "--mm-per-px", "0.1"]


@pytest.fixture(scope="module")
def analysed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("report")
    assert main(["simulate", "--subject", "2", "--frames", "30", "--length-mm", "6", "--out", str(root / "sweep"),
                 "--swallow-at", "0.4", *SMALL]) == 0
    assert main(["analyze", str(root / "sweep"), "--out", str(root / "ana"), "--masks", "truth"]) == 0
    return root / "ana"


@pytest.fixture(scope="module")
def session_rrd(analysed: Path) -> Path:
    """A session recording as the console writes one (``console.stream``), with ``<stem>_analysis/`` beside it."""
    import dataclasses

    import rerun as rr

    from pipeline import recording as schema
    from pipeline.sweep import read_sweep

    sweep = read_sweep(analysed.parent / "sweep")
    # 6 s instead of 1 s: the scan's figures start after 2 s of settling (console.scan_report).
    sweep = dataclasses.replace(sweep, times_s=sweep.times_s * 6.0)
    out = analysed.parent / "session" / "20261217-120000.000_sim2_abcd.rrd"
    out.parent.mkdir()
    sweep.meta["subject_id"] = "sim-2"
    sweep.meta["software_version"] = "0.1.0"
    rec = schema.open_recording(out)
    schema.log_sweep(rec, sweep, truth=False)
    n = len(sweep)
    rec.log(schema.SCAN, rr.AnyValues(start_frame=0, end_frame=n - 1, target_force_n=6.0,
                                      x_desire_px=sweep.shape[1] / 2), static=True)
    t0 = float(sweep.times_s[0])

    def state(t: float, text: str, frame: int, level: str = "INFO") -> None:
        rec.reset_time()
        rec.set_time(schema.TIMELINE_TIME, duration=t)
        rec.set_time(schema.TIMELINE_FRAME, sequence=frame)
        rec.log(schema.SESSION_STATE, rr.TextLog(text, level=level))

    state(t0 - 1.0, "CONNECT -> TELEOP: robot and image source connected", 0)
    state(t0, "TELEOP -> AUTO_SCAN: operator: start scan (F_d = 6.00 N)", 0)
    rec.reset_time()
    rec.set_time(schema.TIMELINE_TIME, duration=t0 + 0.3)
    rec.log(schema.SESSION_EVENTS, rr.TextLog("scan paused by the operator", level="INFO"))
    state(t0 + 0.5, "AUTO_SCAN -> FAULT: robot on /tmp/x/robot.tty is lost: no telemetry for 104 ms", 10, "WARN")
    state(t0 + 0.6, "FAULT -> AUTO_SCAN: operator reset", 10)
    state(float(sweep.times_s[-1]) + 0.1, "AUTO_SCAN -> ANALYZE: scan complete", n - 1)
    state(float(sweep.times_s[-1]) + 0.2, "ANALYZE -> REVIEW: analysis finished", n - 1)
    for k, t in enumerate(np.arange(t0, float(sweep.times_s[-1]), 0.01)):
        rec.reset_time()
        rec.set_time(schema.TIMELINE_TIME, duration=float(t))
        rec.log(schema.ROBOT_FORCE, rr.Scalars(6.0 + 0.2 * np.sin(k / 5)))
    for i in range(n):
        rec.reset_time()
        rec.set_time(schema.TIMELINE_FRAME, sequence=i)
        rec.set_time(schema.TIMELINE_TIME, duration=float(sweep.times_s[i]))
        c = sweep.shape[1] / 2 + (2.0 if i % 2 else -2.0)
        rec.log(schema.DETECTION, rr.Boxes2D(array=[[c - 40, 50, c + 40, 130]], array_format=rr.Box2DFormat.XYXY))
    rec.flush()
    rec.disconnect()
    folder = out.with_name(out.stem + "_analysis")
    folder.mkdir()
    for p in analysed.iterdir():
        if p.name != "analysis.rrd" and p.is_file():
            shutil.copy(p, folder / p.name)
    return out


def _sections(page: str) -> dict[str, str]:
    """The HTML of each section, by id."""
    out = {}
    for sid in SECTIONS:
        m = re.search(rf'<section id="{sid}">(.*?)</section>', page, re.S)
        assert m, f"section {sid} missing"
        out[sid] = m.group(1)
    return out


def _self_contained(page: str) -> None:
    assert not re.search(r'(src|href)="(https?:)?//', page) and "<script" not in page and "<link" not in page
    assert all(src.startswith("data:image/png;base64,") for src in re.findall(r'<img[^>]*src="([^"]*)"', page))


def test_report_from_an_analysis_folder(analysed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    page_path = tmp_path / "r.html"
    assert main(["report", str(analysed), "--out", str(page_path)]) == 0
    assert f"wrote {page_path}" in capsys.readouterr().out
    page = page_path.read_text()
    _self_contained(page)
    sec = _sections(page)
    assert "mean ± SD" in sec["imt"] and "measured segment" in sec["imt"]
    assert sec["imt"].count("<img") == 1 and sec["area"].count("<img") == 1 and sec["volume"].count("<img") == 1
    assert sec["longitudinal"].count("<img") == 2  # compensated and uncompensated, side by side
    assert "<img" in sec["bland-altman"] and "far-wall IMT along the CCA centroid" in sec["bland-altman"]
    assert "segmenter weights" in sec["versions"] and "matplotlib" in sec["versions"]
    # No session recording beside a sweep folder's analysis: said, not a crash.
    assert "not available because no session recording" in sec["quality"]
    assert "swallows" in sec["quality"] and "coverage" in sec["quality"]


def test_the_imt_caption_says_when_frames_were_measured_with_their_neighbours(analysed: Path, tmp_path: Path) -> None:
    """Masks that are not exact are measured on far-wall profiles averaged along the scan (AnalysisConfig.
    profile_frames): the page says so, with the analysis' own settings; truth masks, per frame, get no such line."""
    import json
    import shutil

    page_path = tmp_path / "truth.html"
    assert main(["report", str(analysed), "--out", str(page_path)]) == 0
    assert "averaged with those of up to" not in _sections(page_path.read_text())["imt"]
    folder = tmp_path / "model"
    shutil.copytree(analysed, folder)
    summary = json.loads((folder / "summary.json").read_text())
    summary["mask_source"] = "model"
    summary["config"]["profile_frames"], summary["config"]["profile_window_mm"] = 2, 1.25
    (folder / "summary.json").write_text(json.dumps(summary))
    assert main(["report", str(folder), "--out", str(tmp_path / "model.html")]) == 0
    assert "averaged with those of up to 2 frames either side within 1.25 mm" in _sections(
        (tmp_path / "model.html").read_text())["imt"]
    # a summary whose settings are missing or odd (hand-edited, or older): no claim, and no crash
    summary["config"]["profile_window_mm"] = None
    (folder / "summary.json").write_text(json.dumps(summary))
    assert main(["report", str(folder), "--out", str(tmp_path / "odd.html")]) == 0
    assert "averaged with those of up to" not in _sections((tmp_path / "odd.html").read_text())["imt"]


def test_report_from_an_analysis_rrd_alone(analysed: Path, tmp_path: Path) -> None:
    lone = tmp_path / "copy" / "analysis.rrd"
    lone.parent.mkdir()
    shutil.copy(analysed / "analysis.rrd", lone)
    page_path, data = build_report(lone, tmp_path / "lone.html")
    assert data.input_kind == "analysis recording" and data.folder is None
    sec = _sections(page_path.read_text())
    assert sec["longitudinal"].count("<img") == 1 and "uncompensated longitudinal view: not available because" \
        in sec["longitudinal"]
    assert "<img" in sec["volume"] and "stacked" in sec["volume"]  # from the compensated frames it holds
    assert "<img" in sec["bland-altman"] and "<img" in sec["imt"] and "<img" in sec["area"]


def test_report_from_a_session_recording(session_rrd: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(session_rrd)]) == 0
    page_path = session_rrd.with_name(session_rrd.stem + "_analysis") / "report.html"  # the default place
    assert f"wrote {page_path}" in capsys.readouterr().out
    page = page_path.read_text()
    _self_contained(page)
    sec = _sections(page)
    assert "sim-2" in sec["subject"] and session_rrd.name in sec["subject"]
    q = sec["quality"]
    assert "contact force error" in q and "RMS 0.1" in q and "CCA centring error" in q and "RMS 0.20 mm" in q
    assert "no telemetry for 104 ms" in q and "/tmp/x" not in q  # the fault, without the temporary path
    assert "1 by the operator" in q and "mm of probe travel" in q
    assert sec["longitudinal"].count("<img") == 2 and "<img" in sec["volume"]


def test_a_session_without_analysis_says_why(session_rrd: Path, tmp_path: Path) -> None:
    bare = tmp_path / session_rrd.name
    shutil.copy(session_rrd, bare)  # without its _analysis folder
    page_path, _ = build_report(bare)
    assert page_path == tmp_path / (bare.stem + "_report.html")
    sec = _sections(page_path.read_text())
    assert "contact force error" in sec["quality"]
    for sid in ("imt", "area", "volume", "bland-altman"):
        assert "not available because" in sec[sid], sid
    assert "carotid analyze" in sec["imt"]


def test_bad_inputs_get_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"RRF2" + bytes(range(256)) * 8)
    empty = tmp_path / "empty"
    empty.mkdir()
    bad_json = tmp_path / "badjson"
    bad_json.mkdir()
    (bad_json / "summary.json").write_text("{not json")
    for path, words in ((junk, "not a readable Rerun recording"), (tmp_path / "nope.rrd", "does not exist"),
                        (empty, "no summary.json"), (bad_json, "not JSON"), (tmp_path, "no summary.json")):
        assert main(["report", str(path)]) == 1
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_pdf_without_chromium_says_what_to_install(analysed: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("console.report.find_chromium", lambda: None)
    assert main(["report", str(analysed), "--out", str(tmp_path / "r.html"), "--pdf"]) == 1
    err = capsys.readouterr().err
    assert "apt-get install chromium" in err and (tmp_path / "r.html").is_file()  # the page is made all the same


needs_chromium = pytest.mark.skipif(find_chromium() is None,
                                    reason="no Chromium on PATH (install it: apt-get install chromium)")


@needs_chromium
def test_the_page_in_headless_chromium(analysed: Path, tmp_path: Path) -> None:
    page_path, _ = build_report(analysed, tmp_path / "r.html")
    exe = find_chromium()
    assert exe is not None
    res = subprocess.run(chromium_command(exe, "--dump-dom", page_path.as_uri()), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr[-500:]
    dom = res.stdout
    for sid in SECTIONS:
        assert f'id="{sid}"' in dom, sid
    assert len(re.findall(r"<img[^>]+src=\"data:image/png;base64,", dom)) >= 6
    # Every image decoded and laid out (a broken one has no natural width), measured by the browser itself.
    probe = tmp_path / "probe.html"
    probe.write_text(page_path.read_text().replace(
        "</body>", "<script>document.title=[...document.images].filter(i=>i.complete&&i.naturalWidth>0).length+'/'"
                   "+document.images.length</script></body>"))
    res = subprocess.run(chromium_command(exe, "--dump-dom", probe.as_uri()), capture_output=True, text=True,
                         timeout=60)
    m = re.search(r"<title>(\d+)/(\d+)</title>", res.stdout)
    assert m and m.group(1) == m.group(2) and int(m.group(2)) >= 6, res.stdout[:300]


@needs_chromium
def test_pdf(analysed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(analysed), "--out", str(tmp_path / "r.html"), "--pdf"]) == 0
    pdf = (tmp_path / "r.pdf").read_bytes()
    assert pdf.startswith(b"%PDF-") and b"%%EOF" in pdf[-1024:] and len(pdf) > 50_000
    assert len(re.findall(rb"/Type\s*/Page[^s]", pdf)) >= 2  # the page prints on several A4/Letter sheets
    assert "wrote " + str(tmp_path / "r.pdf") in capsys.readouterr().out


def test_a_recording_still_being_written_is_read_up_to_its_last_chunk(session_rrd: Path, tmp_path: Path) -> None:
    """The console makes its report while its recording is still open: the scan's part is on disk, the end is
    not (here: the file cut short, as the console's open file looks to a reader)."""
    import json

    live = tmp_path / session_rrd.name
    data = session_rrd.read_bytes()
    live.write_bytes(data[: int(len(data) * 0.97)])
    folder = tmp_path / (live.stem + "_analysis")
    shutil.copytree(session_rrd.with_name(session_rrd.stem + "_analysis"), folder)
    summary = json.loads((folder / "summary.json").read_text())
    summary["input"] = str(live)
    (folder / "summary.json").write_text(json.dumps(summary))
    page_path, rep = build_report(folder)
    assert rep.session_rrd == live and "contact force error" in _sections(page_path.read_text())["quality"]


@pytest.mark.expect_log(r"the session's report was not written")
def test_the_console_writes_the_report_for_review(session_rrd: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """After the analysis the console writes report.html into the session's analysis folder (in a process of
    its own); in REVIEW the operator window names it."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from console.app import write_session_report
    from console.hud import Hud, HudModel, review_report

    folder = session_rrd.with_name(session_rrd.stem + "_analysis")
    (folder / "report.html").unlink(missing_ok=True)
    assert review_report(HudModel(state="REVIEW", recording=str(session_rrd))) is None
    page = write_session_report(folder)
    assert page == folder / "report.html" and 'id="quality"' in page.read_text()
    assert review_report(HudModel(state="REVIEW", recording=str(session_rrd))) == page
    assert review_report(HudModel(state="TELEOP", recording=str(session_rrd))) is None
    import pygame

    pygame.font.init()
    Hud().render(HudModel(state="REVIEW", recording=str(session_rrd)))  # draws the hint without error
    assert write_session_report(folder.parent / "nothing_here") is None  # a failure is a warning, not a crash


def test_the_report_is_written_beside_review_and_the_close_waits_for_it(session_rrd: Path) -> None:
    """The console starts the report as the analysis returns (REVIEW does not wait for it); closing the
    system's worker waits for it first (console.app._closer)."""
    from console import app

    folder = session_rrd.with_name(session_rrd.stem + "_analysis")
    (folder / "report.html").unlink(missing_ok=True)
    t = app.start_session_report(folder)
    closed: list[bool] = []

    class _Worker:  # closing it records whether the page (written by a child process here) was there by then
        def close(self) -> None:
            closed.append((folder / "report.html").is_file())

    app._closer(_Worker())()  # type: ignore[arg-type]
    assert closed == [True] and not t.is_alive() and not app._REPORTS


def test_the_analysis_worker_writes_the_report(session_rrd: Path) -> None:
    """With the session's analysis worker the report runs in its (warm) process; without one, None: the
    console then runs the command in a process of its own (above)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from console.analysis_worker import AnalysisWorker
    from console.app import write_session_report

    folder = session_rrd.with_name(session_rrd.stem + "_analysis")
    (folder / "report.html").unlink(missing_ok=True)
    worker = AnalysisWorker()
    assert worker.report(folder) is None  # not started
    worker._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    try:  # (a pool without the warm-up, which loads the segmenter: the report needs none of it)
        assert write_session_report(folder, worker) == folder / "report.html"
        assert worker.in_process_runs == 0 and 'id="imt"' in (folder / "report.html").read_text()
    finally:
        worker.close()


def test_damaged_outputs_in_a_folder_are_said_on_the_page(analysed: Path, tmp_path: Path) -> None:
    folder = tmp_path / "ana"
    shutil.copytree(analysed, folder, ignore=shutil.ignore_patterns("analysis.rrd"))
    (folder / "frames.csv").write_text("frame,detected\n0,1\n")
    (folder / "volume.mha").write_bytes(b"not a MetaImage")
    (folder / "longitudinal_uncompensated.png").unlink()
    page_path, _ = build_report(folder, tmp_path / "r.html")
    sec = _sections(page_path.read_text())
    assert "not available because" in sec["imt"] and "frames.csv lacks the columns" in sec["imt"]
    assert "not available because" in sec["area"] and "not available because" in sec["bland-altman"]
    assert "not available because" in sec["volume"] and "volume.mha" in sec["volume"]
    assert sec["longitudinal"].count("<img") == 1 and "uncompensated longitudinal view: not available" \
        in sec["longitudinal"]
