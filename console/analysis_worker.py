"""The scan's analysis in a process of its own, started (and warmed up) with the session.

In the console's process the analysis would share the interpreter lock with the 100 Hz control loop, the
serial reader and the recording: every one of the segmenter's ~100 operations per frame would wait for the
lock behind them, and the analysis ran at a third of its speed. A worker process has its own interpreter. It
is spawned when the session starts, imports the pipeline and loads the segmenter's weights while the operator
is still positioning the probe, and then waits (no CPU) until a scan is finished.

The worker gets the sweep (frames, poses, times), runs ``pipeline.analyze.analyze_sweep`` and
``write_results`` (the ``<recording>_analysis/`` folder), and returns the result, which the console logs
into its recording. Should the process not start or die, the analysis runs in the console's process instead,
with a warning: the result is the same, only slower.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import pickle
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

TORCH_THREADS = 2
"""Threads for the segmenter in the worker: after the scan it may use both cores."""
CLOSE_GRACE_S = 2.0
"""How long ``close`` lets a job that is still in flight finish (its result may be half-way through the pipe)
before it terminates the worker."""
_ABANDONED: list[str] = []


def has_abandoned_workers() -> bool:
    """Whether a worker was terminated with a job in flight. Its result may have been half-written into the
    pool's pipe, where the pool's management thread then waits forever for the rest, and the interpreter's exit
    joins that thread: ``console.cli.main`` then ends the process with ``os._exit`` (everything that matters,
    the recording included, is closed by then)."""
    return bool(_ABANDONED)


def abandoned_count() -> int:
    """How many workers so far were terminated with a job in flight (``has_abandoned_workers``)."""
    return len(_ABANDONED)


def _die_with_parent(parent_pid: int) -> None:
    """The worker's initializer: it ends with the console, even a killed one (``device.lifeline``), instead of
    finishing an analysis nobody waits for."""
    from device.lifeline import die_with_parent

    die_with_parent(parent_pid)


def _warm_up() -> str:
    """In the worker: import the pipeline and load the segmenter once, so the first analysis starts at once."""
    import torch

    torch.set_num_threads(TORCH_THREADS)
    import pipeline.analyze  # noqa: F401  (the import is the point)
    from pipeline.segment import Segmenter

    try:
        Segmenter.load()
    except Exception as exc:  # no weights: the analysis will say so when it runs
        return f"segmenter unavailable: {exc}"
    try:  # the report after the analysis (console.report: matplotlib with its Agg backend)
        import console.report
        console.report._mpl()
    except Exception as exc:  # the report will say so when it runs
        log.warning("the report's plotting did not load in the analysis worker: %s", exc)
    return "ready"


def run_analysis(sweep: Any, out_dir: str, input_name: str) -> tuple[Any, dict[str, Any]]:
    """The analysis of one sweep and its output folder; returns (result, summary). Runs in either process."""
    import torch

    from pipeline.analyze import analyze_sweep
    from pipeline.outputs import write_results

    torch.set_num_threads(TORCH_THREADS)
    result = analyze_sweep(sweep)
    write_results(result, sweep, Path(out_dir), overwrite=True, rrd=False, input_name=input_name)
    summary = result.summary()
    summary["folder"] = str(out_dir)
    return result, summary


SHARED_MIN_BYTES = 1 << 20
"""Buffers of at least this size cross between the processes through shared memory (``pack``), the rest inside
the pickle."""


def pack(obj: Any) -> tuple[bytes, list[tuple[str, int]]]:
    """``obj`` pickled with its large buffers (numpy arrays of ``SHARED_MIN_BYTES`` or more) out of band, each
    copied into a shared-memory block: (the pickle, the blocks' names and sizes). ``unpack`` takes them back.

    Why: ``pickle`` copies an array's bytes into its stream, and out of it, holding the interpreter lock all the
    while (55 ms for a 240-frame sweep's 57 MB on the 2-core machine, 150 ms for the analysis' result): the
    console's control loop and link reader stopped that long when a scan went to the worker and its result came
    back (the demo's "host's reader late ... 163 ms"). Here the big bytes move by numpy's copy, which lets the
    lock go. The blocks are named after this process (``device.lifeline``: a crash leaves nothing behind that
    the next session does not reclaim); the receiver unlinks them, and ``release`` those it never took. Where the
    shared-memory file system lacks room (``shm_room``: a container's 64 MB /dev/shm), everything stays in the
    pickle, as before: slower for the other threads, never a crash."""
    from device.lifeline import new_shared_memory

    views: list[memoryview] = []

    def out_of_band(buf: pickle.PickleBuffer) -> bool:
        raw = buf.raw()
        if raw.nbytes < SHARED_MIN_BYTES:
            return True  # in the stream
        views.append(raw)
        return False

    data = pickle.dumps(obj, protocol=5, buffer_callback=out_of_band)
    if views and not shm_room(sum(v.nbytes for v in views)):
        # A small /dev/shm (a container's 64 MB): writing past it would kill the process (SIGBUS). In the pickle.
        log.info("shared memory too small for %.0f MB; the analysis' data goes through the pipe",
                 sum(v.nbytes for v in views) / 1e6)
        return pickle.dumps(obj, protocol=5), []
    blocks: list[tuple[str, int]] = []
    try:
        for raw in views:
            shm = new_shared_memory(raw.nbytes)
            _untrack(shm)  # its life is ours to end (unpack or release), not the resource tracker's
            blocks.append((shm.name, raw.nbytes))
            np.copyto(np.ndarray((raw.nbytes,), np.uint8, shm.buf), np.frombuffer(raw, np.uint8))
            shm.close()
    except OSError as exc:  # no shared memory to be had (permissions, limits): the pipe, as before
        release(blocks)
        log.info("shared memory unavailable (%s); the analysis' data goes through the pipe", exc)
        return pickle.dumps(obj, protocol=5), []
    except BaseException:
        release(blocks)
        raise
    return data, blocks


def shm_room(nbytes: int, *, where: str = "/dev/shm") -> bool:
    """Whether ``where`` (the shared-memory file system) has room for ``nbytes`` with half of it to spare."""
    try:
        st = os.statvfs(where)
    except OSError:
        return False
    return nbytes <= 0.5 * st.f_bavail * st.f_frsize


def unpack(data: bytes, blocks: list[tuple[str, int]]) -> Any:
    """The object ``pack`` made, its blocks copied out and unlinked."""
    buffers = []
    try:
        for name, size in blocks:
            shm = SharedMemory(name=name)  # (attaching registers it with the resource tracker, unlink unregisters)
            try:
                out = np.empty(size, np.uint8)
                np.copyto(out, np.ndarray((size,), np.uint8, shm.buf))
            finally:
                shm.close()
                with contextlib.suppress(FileNotFoundError):
                    shm.unlink()
            buffers.append(out)
    finally:
        release(blocks)  # (a block not reached because another failed)
    return pickle.loads(data, buffers=buffers)


def release(blocks: list[tuple[str, int]]) -> None:
    """Unlink ``pack``'s blocks that are still there (the receiver did not take them)."""
    for name, _ in blocks:
        with contextlib.suppress(FileNotFoundError, OSError):
            shm = SharedMemory(name=name)
            shm.close()
            shm.unlink()


def _untrack(shm: SharedMemory) -> None:
    with contextlib.suppress(Exception):
        from multiprocessing import resource_tracker

        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]


def run_analysis_shared(data: bytes, blocks: list[tuple[str, int]], out_dir: str, input_name: str
                        ) -> tuple[bytes, list[tuple[str, int]]]:
    """In the worker: ``run_analysis`` on a sweep that came by ``pack``; its (result, summary) go back the same
    way."""
    return pack(run_analysis(unpack(data, blocks), out_dir, input_name))


def run_report(folder: str) -> str:
    """``carotid report`` of an analysis folder into ``folder/report.html``; returns the command's line."""
    from console.report import build_report

    page, data = build_report(folder, Path(folder) / "report.html")
    t = data.timings_s
    return (f"wrote {page} ({page.stat().st_size / 1e6:.1f} MB) in {t['total']:.2f} s (reading {t.get('read', 0):.2f}"
            f" s, gathering {t.get('gather', 0):.2f} s, figures and page {t.get('render', 0):.2f} s)")


class AnalysisWorker:
    """One spawned worker process for the analyses of a session (see the module docstring)."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._ready: Future[str] | None = None
        self._closed = False
        self._inflight: list[Future[Any]] = []
        self.in_process_runs = 0
        """Analyses that ran in the console's process because the worker was not available."""

    def start(self) -> None:
        """Spawn the worker and start warming it up; returns at once."""
        try:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_die_with_parent, initargs=(os.getpid(),))
            self._ready = self._pool.submit(_warm_up)
        except (OSError, RuntimeError) as exc:
            log.warning("analysis worker did not start (%s); analyses will run in the console's process", exc)
            self._pool = None

    def run(self, sweep: Any, out_dir: Path, input_name: str) -> tuple[Any, dict[str, Any]]:
        """Analyse ``sweep`` (blocking; call it off the control loop): (result, summary)."""
        if self._pool is not None:
            data, blocks = pack(sweep)
            try:
                back = self._submit(run_analysis_shared, data, blocks, str(out_dir), input_name).result()
                return unpack(*back)  # type: ignore[no-any-return]
            except BrokenProcessPool as exc:  # the worker died (killed, out of memory): do it here
                if self._closed:
                    raise RuntimeError("the analysis was stopped: the console is closing") from exc
                log.warning("analysis worker failed (%s); analysing in the console's process", exc)
                self.close()
                self._closed = False
            finally:
                release(blocks)  # (what the worker did not take: it died before, or the call failed)
        self.in_process_runs += 1
        return run_analysis(sweep, str(out_dir), input_name)

    def report(self, folder: Path) -> str | None:
        """``carotid report`` of ``folder`` in the worker's process (its imports are warm; the plotting stays off
        the console's interpreter lock): the command's line, or None when there is no worker to run it (the
        caller then runs the command in a process of its own). Errors are the report's own."""
        if self._pool is None:
            return None
        try:
            return self._submit(run_report, str(folder)).result()
        except BrokenProcessPool:
            if self._closed:  # the console is closing: nobody waits for the page
                raise RuntimeError("the report was stopped: the console is closing") from None
            log.warning("analysis worker failed while writing the report; writing it in a process of its own")
            return None

    def _submit(self, fn: Any, *args: Any) -> Future[Any]:
        assert self._pool is not None
        future = self._pool.submit(fn, *args)
        self._inflight = [f for f in self._inflight if not f.done()] + [future]
        return future

    @property
    def status(self) -> str:
        """'starting', 'ready', 'in-process' or the warm-up's complaint."""
        if self._pool is None or self._ready is None:
            return "in-process"
        if not self._ready.done():
            return "starting"
        try:
            return self._ready.result()
        except Exception as exc:
            return f"warm-up failed: {exc}"

    def close(self) -> None:
        """Stop the worker; an analysis still running is abandoned (the recording has the scan: rerun it with
        ``carotid analyze``) rather than keeping the program from exiting until it ends."""
        self._closed = True
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list(getattr(pool, "_processes", {}).values())  # no public way to stop a busy worker (< 3.14)
        pool.shutdown(wait=False, cancel_futures=True)
        busy = [f for f in self._inflight if not f.done()]
        if busy:  # a job about to hand its result back is let finish; one that is not is abandoned
            from concurrent.futures import wait

            wait(busy, timeout=CLOSE_GRACE_S)
            if any(not f.done() for f in busy):
                _ABANDONED.append("analysis worker")
                log.info("closing: the analysis worker's job is abandoned (rerun it with carotid analyze)")
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
