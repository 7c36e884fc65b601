"""``carotid bench batch --inputs 8``: throughput of ``carotid batch analyze`` with 1 and 2 workers, and the
engine's overhead against a plain in-process loop over the same inputs.

``--inputs`` small sweeps (``--frames`` frames over ``--length-mm``, distinct subjects) are simulated into a
temporary folder (not timed). The loop runs :func:`console.batch.analyze_task` (the very task the workers
run: ``carotid analyze`` into an atomically renamed folder) once per input in this process, after one
untimed warm-up task, so imports and model loading are paid once. Then for each worker count a local cluster
is started (its start-up reported apart), every worker warmed up the same way, and the batch is timed from
the first submission to the last result. Reported: scans per minute, the engine's overhead against the loop
(same inputs, 1 worker), the speed-up with 2 workers, the mean per-task seconds and the bytes each task moves
through the scheduler (its description and its result; the images stay on the file system).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import pickle
import shutil
import tempfile
import time
from pathlib import Path


def _warm(masks: str) -> None:
    import console.commands.analyze  # noqa: F401
    import pipeline.analyze  # noqa: F401

    if masks == "model":
        from pipeline.segment import Segmenter

        Segmenter.load()


def run(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="carotid bench batch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--inputs", type=int, default=8, help="simulated sweeps (default 8)")
    p.add_argument("--frames", type=int, default=36, help="frames per sweep (default 36)")
    p.add_argument("--length-mm", type=float, default=5.0, help="scan length per sweep (default 5)")
    p.add_argument("--masks", default="truth", choices=("truth", "model"),
                   help="truth (default: the analysis without the segmenter) or model (the segmenter too)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    a = p.parse_args(argv)
    if a.inputs < 1 or a.frames < 2 or min(a.workers) < 1:
        raise ValueError("--inputs and --workers must be >= 1, --frames >= 2")

    import logging

    import distributed  # its import sets its loggers' levels: quieten them after it

    from console.batch import AnalyzeSettings, TaskSpec, analyze_task, expand_inputs, identity, local_cluster, run_batch
    from console.cli import main as cli

    logging.getLogger(distributed.__name__).setLevel(logging.WARNING)
    settings = AnalyzeSettings(masks=a.masks, rrd=False)
    with tempfile.TemporaryDirectory(prefix="carotid-bench-batch-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        for i in range(a.inputs + 1):  # one more: the warm-up input
            folder = root / ("warm" if i == a.inputs else "study") / f"s{i:02d}"
            folder.parent.mkdir(exist_ok=True)
            with contextlib.redirect_stdout(io.StringIO()):
                rc = cli(["simulate", "--frames", str(a.frames), "--length-mm", str(a.length_mm), "--subject",
                          str(i), "--out", str(folder)])
            if rc:
                raise RuntimeError("carotid simulate failed")
        print(f"simulated {a.inputs} sweeps of {a.frames} frames ({a.length_mm:g} mm) in "
              f"{time.perf_counter() - t0:.1f} s; masks: {a.masks}, no analysis.rrd; {os.cpu_count()} CPU cores "
              "(a shared machine: other work may run beside this)")
        inputs = expand_inputs([root / "study"])
        warm = expand_inputs([root / "warm"])[0]

        # The plain loop: same task, in this process, models and imports loaded once.
        exp = identity(settings, inputs[0])
        loop_out = root / "loop"
        loop_out.mkdir()
        _warm(a.masks)
        analyze_task(TaskSpec(warm, loop_out, settings, exp), 1)
        t0 = time.perf_counter()
        task_s = []
        moved = []
        for inp in inputs:
            spec = TaskSpec(inp, loop_out, settings, exp)
            res = analyze_task(spec, 1)
            if res["status"] != "ok":
                raise RuntimeError(f"{inp.name}: {res['error']}")
            task_s.append(res["seconds"])
            moved.append(len(pickle.dumps(spec)) + len(pickle.dumps(res)))
        t_loop = time.perf_counter() - t0
        rate_loop = a.inputs / t_loop * 60
        print(f"in-process loop (1 thread): {t_loop:.1f} s, {rate_loop:.1f} scans/min, "
              f"{sum(task_s) / len(task_s):.2f} s per scan; each task moves {sum(moved) / len(moved) / 1024:.1f} "
              "KiB through the scheduler (description + result)")
        times: dict[int, float] = {}
        for w in a.workers:
            t0 = time.perf_counter()
            cluster, client = local_cluster(w)
            t_start = time.perf_counter() - t0
            try:
                client.run(_warm, a.masks)
                out = root / f"engine-{w}"
                warm_out = root / f"warm-{w}"
                run_batch([warm] * 1, warm_out, settings, client=client, echo=lambda s: None)
                t0 = time.perf_counter()
                rep = run_batch(inputs, out, settings, client=client, echo=lambda s: None)
                times[w] = t = time.perf_counter() - t0
            finally:
                client.close()
                cluster.close()
            bad = [r for r in rep.rows if r["status"] != "ok"]
            if bad:
                raise RuntimeError(f"{bad[0]['name']}: {bad[0]['error']}")
            line = (f"Dask, {w} worker{'s' if w > 1 else ''}: {t:.1f} s, {a.inputs / t * 60:.1f} scans/min "
                    f"(cluster start-up {t_start:.1f} s, not counted)")
            if w == 1:
                line += f"; overhead against the loop {100 * (t - t_loop) / t_loop:+.1f} %"
            elif 1 in times:
                line += f"; speed-up over 1 worker {times[1] / t:.2f}x"
            print(line)
        shutil.rmtree(root / "loop", ignore_errors=True)
    return 0
