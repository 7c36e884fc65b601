"""The scan's analysis in its own process (console.analysis_worker): same results, and a fallback."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from console.analysis_worker import (
    CLOSE_GRACE_S,
    SHARED_MIN_BYTES,
    AnalysisWorker,
    has_abandoned_workers,
    pack,
    release,
    run_analysis,
    unpack,
)
from console.cli import main
from pipeline.sweep import read_sweep


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("worker") / "sweep"
    assert main(["simulate", "--subject", "2", "--frames", "24", "--length-mm", "5", "--out", str(out),
                 "--depth-mm", "30", "--width-mm", "24", "--mm-per-px", "0.1"]) == 0
    return read_sweep(out, with_truth=False)


def test_worker_process_gives_the_in_process_result(sweep, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    worker = AnalysisWorker()
    worker.start()
    try:
        t0 = time.monotonic()
        while worker.status == "starting" and time.monotonic() - t0 < 60:
            time.sleep(0.1)
        assert worker.status == "ready"
        result, summary = worker.run(sweep, tmp_path / "a", "test")
    finally:
        worker.close()
    assert worker.in_process_runs == 0
    assert not [n for n in _blocks_left() if n.startswith(f"carotid_{os.getpid()}_")]  # the sweep's, taken
    assert (tmp_path / "a" / "summary.json").exists() and summary["folder"] == str(tmp_path / "a")
    here, _ = run_analysis(sweep, str(tmp_path / "b"), "test")
    assert np.array_equal(result.cca_masks, here.cca_masks)
    assert np.allclose(result.imt_mm, here.imt_mm, equal_nan=True)


def _blocks_left() -> list[str]:
    return sorted(n for n in os.listdir("/dev/shm") if n.startswith("carotid_")) if os.path.isdir("/dev/shm") else []


def test_large_arrays_cross_through_shared_memory_not_the_pickle() -> None:
    """pack: the big arrays go out of band into shared-memory blocks (the pickle copies them holding the
    interpreter lock, which stopped the console's control loop for 55-150 ms); unpack gives the same object and
    unlinks them; release unlinks blocks nobody took."""
    before = _blocks_left()
    obj = {"frames": np.random.default_rng(0).integers(0, 255, (20, 300, 240), dtype=np.uint8),
           "small": np.arange(10.0), "name": "sweep", "nested": [np.ones((600, 600), np.float32)]}
    data, blocks = pack(obj)
    assert len(blocks) == 2 and all(size >= SHARED_MIN_BYTES for _, size in blocks)
    assert len(data) < 10_000  # the arrays' bytes are not in the pickle
    assert sorted(set(_blocks_left()) - set(before)) == sorted(name for name, _ in blocks)
    back = unpack(data, blocks)
    assert _blocks_left() == before
    assert np.array_equal(back["frames"], obj["frames"]) and np.array_equal(back["small"], obj["small"])
    assert back["name"] == "sweep" and np.array_equal(back["nested"][0], obj["nested"][0])
    data, blocks = pack(obj)
    release(blocks)  # the receiver never came (a worker that died)
    assert _blocks_left() == before
    release(blocks)  # twice is harmless


def test_without_room_in_shared_memory_the_arrays_stay_in_the_pickle(monkeypatch: pytest.MonkeyPatch) -> None:
    """A container's small /dev/shm: writing past it would kill the process (SIGBUS); the data goes in the pickle."""
    import console.analysis_worker as aw

    monkeypatch.setattr(aw, "shm_room", lambda nbytes, **kw: False)
    obj = {"frames": np.zeros((20, 300, 240), np.uint8)}
    before = _blocks_left()
    data, blocks = pack(obj)
    assert blocks == [] and len(data) > obj["frames"].nbytes and _blocks_left() == before
    assert np.array_equal(unpack(data, blocks)["frames"], obj["frames"])
    assert aw.shm_room(1, where="/nonexistent/shm") is False


def test_where_no_shared_memory_can_be_made_the_arrays_stay_in_the_pickle(monkeypatch: pytest.MonkeyPatch) -> None:
    """A system that refuses the blocks (permissions, limits): nothing is left behind, the data goes in the pickle."""
    import device.lifeline

    made: list[str] = []
    real = device.lifeline.new_shared_memory

    def second_refused(size: int):  # type: ignore[no-untyped-def]
        if made:
            raise PermissionError("shared memory refused")
        shm = real(size)
        made.append(shm.name)
        return shm

    monkeypatch.setattr(device.lifeline, "new_shared_memory", second_refused)
    before = _blocks_left()
    obj = {"a": np.ones((1200, 1000), np.uint8), "b": np.zeros((1100, 1000), np.uint8)}
    data, blocks = pack(obj)
    assert blocks == [] and made and _blocks_left() == before  # the first block, made, is gone again
    back = unpack(data, blocks)
    assert np.array_equal(back["a"], obj["a"]) and np.array_equal(back["b"], obj["b"])


def test_without_a_worker_process_the_analysis_runs_here(sweep, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    worker = AnalysisWorker()  # never started: as if the process could not be spawned
    result, _ = worker.run(sweep, tmp_path / "c", "test")
    assert worker.in_process_runs == 1 and worker.status == "in-process"
    assert len(result) == len(sweep.frames)


def test_closing_a_busy_worker_stops_it_at_once() -> None:
    worker = AnalysisWorker()
    worker.start()
    pool = worker._pool
    assert pool is not None
    busy = worker._submit(time.sleep, 60.0)  # an analysis that would keep the program from exiting
    t0 = time.monotonic()
    while not busy.running() and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    procs = list(pool._processes.values())
    assert busy.running() and procs
    t0 = time.monotonic()
    worker.close()
    # The pool's own management thread reaps the terminated processes too; a join here can lose that race
    # (waitpid answers ECHILD and the Process still reads as alive for an instant), so poll instead.
    while any(p.is_alive() for p in procs) and time.monotonic() - t0 < 5.0:
        time.sleep(0.02)
    assert not any(p.is_alive() for p in procs), "a worker process outlived close() by 5 s"
    assert time.monotonic() - t0 < CLOSE_GRACE_S + 3.0
    assert has_abandoned_workers()  # console.cli.main then exits with os._exit: no join of a stuck pipe reader
    import console.analysis_worker as aw

    aw._ABANDONED.clear()  # (this process goes on running tests)
    with pytest.raises(RuntimeError, match="closing"):
        _run_after_close(worker)


def _run_after_close(worker: AnalysisWorker) -> None:
    """A run whose worker was stopped under it is abandoned, not redone in this process."""
    worker._pool = _Broken()  # type: ignore[assignment]
    try:
        worker.run(None, Path("/nonexistent"), "test")
    finally:
        assert worker.in_process_runs == 0


class _Broken:
    def submit(self, *a: object, **k: object) -> object:
        from concurrent.futures.process import BrokenProcessPool

        raise BrokenProcessPool("stopped")


def test_closing_lets_a_job_that_is_about_to_finish_hand_its_result_back() -> None:
    """A result half-way through the pool's pipe when the worker is terminated leaves the pool's reader
    waiting forever (and the program's exit with it): close() gives an in-flight job CLOSE_GRACE_S first."""
    import console.analysis_worker as aw

    worker = AnalysisWorker()
    worker.start()
    assert worker._pool is not None
    worker._ready.result(timeout=120)  # type: ignore[union-attr]
    job = worker._submit(time.sleep, 0.8)
    t0 = time.monotonic()
    while not job.running() and time.monotonic() - t0 < 60:  # (a job not yet started is cancelled by close)
        time.sleep(0.01)
    before = len(aw._ABANDONED)
    worker.close()
    assert job.done() and not job.cancelled()
    assert len(aw._ABANDONED) == before
