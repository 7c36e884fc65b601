"""``carotid batch analyze INPUT... --out DIR``: re-analyse a whole study on Dask distributed, on this machine
or a cluster; ``carotid batch compare OLD_DIR NEW_DIR``: what changed between two such runs.

Each input (recording, sweep folder, PLUS .mha, DICOM cine loop, or folders and globs of them) is one task
running ``carotid analyze`` into DIR/<name>/, written atomically; DIR/study.csv has one row per input. A rerun
skips what is complete and was made by the same software, models and settings. See ``docs/batch.md``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

HELP = "analyse a whole study (local cluster or Dask cluster) and compare two runs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="batch_command", metavar="{analyze,compare}")
    a = sub.add_parser("analyze", help="analyse every input into its own folder of --out",
                       description="Analyse every input with carotid analyze, as one task each, on a local "
                                   "cluster (default) or the Dask cluster at --scheduler.")
    a.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="recordings (.rrd), sweep folders, PLUS .mha files, DICOM files, or folders or globs of them")
    a.add_argument("--out", type=Path, required=True, help="study output folder (DIR/<name>/ per input, "
                                                           "DIR/study.csv)")
    a.add_argument("--workers", type=int, default=None,
                   help="local cluster: worker processes (default: the CPU cores, one thread each)")
    a.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://host:8786, tls://...) instead of a local cluster")
    a.add_argument("--tls-ca", type=Path, default=None, help="with a tls:// scheduler: the CA certificate")
    a.add_argument("--tls-cert", type=Path, default=None, help="with a tls:// scheduler: this client's certificate")
    a.add_argument("--tls-key", type=Path, default=None, help="with a tls:// scheduler: this client's key")
    a.add_argument("--memory-per-worker", default=None, metavar="SIZE",
                   help="local cluster: each worker's memory budget, e.g. 4GB (default: the machine's memory "
                        "divided by the workers); a worker past it is restarted and its task retried")
    a.add_argument("--timeout-s", type=float, default=None,
                   help="a task running longer is cancelled, reported as timed out, and its worker restarted")
    a.add_argument("--retries", type=int, default=2,
                   help="times a task is retried when its worker is lost (default 2); a failed input never is")
    a.add_argument("--masks", default="model", help="as carotid analyze: model (default), truth, recorded or a "
                                                    "folder")
    a.add_argument("--flow", choices=("dis", "deepflow"), default="dis", help="as carotid analyze")
    a.add_argument("--cutoff-hz", type=float, default=None, help="as carotid analyze")
    a.add_argument("--slice-mm", type=float, default=None, help="as carotid analyze")
    a.add_argument("--paper-roi", action="store_true", help="as carotid analyze")
    a.add_argument("--no-rrd", action="store_true", help="as carotid analyze: no analysis.rrd per input")
    a.add_argument("--plus-config", type=Path, default=None,
                   help="PLUS device-set XML for every .mha input (default: an .xml of the same name beside each)")
    a.add_argument("--frame-spacing-mm", type=float, default=None, help="as carotid analyze (DICOM cine loops)")
    c = sub.add_parser("compare", help="per-input IMT and volume differences and a Bland-Altman summary",
                       description="Compare two batch runs (e.g. two model versions): per-input IMT and lumen "
                                   "volume, new - old, and the Bland-Altman bias and limits of agreement of IMT.")
    c.add_argument("old", type=Path, metavar="OLD_DIR")
    c.add_argument("new", type=Path, metavar="NEW_DIR")
    c.add_argument("--csv", type=Path, default=None, help="also write the per-input differences to this CSV")


def run(args: argparse.Namespace) -> int:
    if args.batch_command == "compare":
        return _compare(args)
    if args.batch_command != "analyze":
        raise ValueError("carotid batch needs a command: analyze or compare (see carotid batch --help)")
    return _analyze(args)


def _analyze(args: argparse.Namespace) -> int:
    from console.batch import AnalyzeSettings, expand_inputs, local_cluster, run_batch

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.retries < 0:
        raise ValueError(f"--retries must be >= 0, got {args.retries}")
    if args.timeout_s is not None and args.timeout_s <= 0:
        raise ValueError(f"--timeout-s must be > 0 s, got {args.timeout_s}")
    if args.scheduler and (args.workers is not None or args.memory_per_worker):
        raise ValueError("--workers and --memory-per-worker set up a local cluster; with --scheduler the cluster's "
                         "own workers run the tasks")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if args.plus_config is not None and not args.plus_config.is_file():
        raise ValueError(f"--plus-config {args.plus_config} does not exist")
    inputs = expand_inputs(args.inputs, out_dir=out, plus_config=args.plus_config)
    settings = AnalyzeSettings(masks=args.masks, flow=args.flow, cutoff_hz=args.cutoff_hz, slice_mm=args.slice_mm,
                               paper_roi=args.paper_roi, rrd=not args.no_rrd, frame_spacing_mm=args.frame_spacing_mm)
    import importlib.util
    import logging

    import distributed  # its import sets its loggers' levels: quieten them after it

    if getattr(args, "verbose", 0) < 1:  # the engine's own INFO lines (workers starting, closing) only with -v
        logging.getLogger(distributed.__name__).setLevel(logging.WARNING)
    cluster = None
    if args.scheduler:
        client = _connect(args)
        where = f"the cluster at {args.scheduler} ({len(client.scheduler_info()['workers'])} workers)"
    else:
        workers = args.workers or os.cpu_count() or 1
        cluster, client = local_cluster(workers, memory_limit=args.memory_per_worker)
        where = f"a local cluster of {workers} workers (scheduler {cluster.scheduler_address})"
    try:
        if importlib.util.find_spec("bokeh") is not None:
            where += f"; dashboard {client.dashboard_link}"
        elif cluster is not None:
            where += "; no dashboard (it needs bokeh: pip install bokeh)"
        print(f"analysing {len(inputs)} inputs into {out} on {where}")
        report = run_batch(inputs, out, settings, client=client, retries=args.retries, timeout_s=args.timeout_s)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    counts = ", ".join(f"{n} {s}" for s, n in sorted(report.counts.items()))
    rate = f", {report.ran / report.seconds * 60:.1f} scans/min" if report.ran and report.seconds > 0 else ""
    print(f"done in {report.seconds:.1f} s: {counts} ({report.skipped} reused from an earlier run, {report.ran} "
          f"run{rate}); table {out / 'study.csv'}")
    return 0 if all(r["status"] == "ok" for r in report.rows) else 1


def _connect(args: argparse.Namespace) -> Any:
    from distributed import Client
    from distributed.security import Security

    security = None
    if args.tls_ca or args.tls_cert or args.tls_key:
        for name in ("tls_ca", "tls_cert", "tls_key"):
            p = getattr(args, name)
            if p is None or not p.is_file():
                raise ValueError(f"--{name.replace('_', '-')} {p or '(missing)'}: TLS needs the CA, the client "
                                 "certificate and its key, all three readable files")
        security = Security(tls_ca_file=str(args.tls_ca), tls_client_cert=str(args.tls_cert),
                            tls_client_key=str(args.tls_key), require_encryption=True)
    try:
        return Client(args.scheduler, security=security, timeout=30)
    except OSError as exc:
        raise ValueError(f"--scheduler {args.scheduler}: cannot reach the Dask scheduler ({exc})") from exc


def _compare(args: argparse.Namespace) -> int:
    import csv

    from console.batch import compare_studies, format_comparison

    c = compare_studies(args.old, args.new)
    print(format_comparison(c, args.old, args.new), end="")
    if args.csv is not None:
        with open(args.csv, "w", newline="") as f:
            keys = list(c.rows[0]) if c.rows else ["name"]
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in c.rows)
        print(f"wrote {args.csv}")
    return 0
