"""``carotid report INPUT [--out FILE.html] [--pdf]``: a one-page report a physician reads in a minute.

INPUT is a session recording (``.rrd``; its ``<recording>_analysis/`` folder is used when it is beside it),
an ``analysis.rrd`` or a ``carotid analyze`` output folder. The page is self-contained HTML (every image and
plot embedded): subject and session, scan quality, IMT, the longitudinal views, the CCA area before and after
compensation, Bland-Altman against the truth where it is known, the 3-D volume and the versions. Whatever the
input does not hold is said so on the page. ``--pdf`` prints the same page with headless Chromium
(``docs/report.md``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "a self-contained HTML (or PDF) report of a session or an analysis, for the physician"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="session recording (.rrd), analysis.rrd or carotid analyze folder")
    parser.add_argument("--out", type=Path, default=None,
                        help="the HTML page (default report.html in the analysis folder, else INPUT_report.html "
                             "beside the input)")
    parser.add_argument("--pdf", action="store_true",
                        help="also print it to PDF (same name, .pdf) with headless Chromium")


def run(args: argparse.Namespace) -> int:
    from console.report import build_report, html_to_pdf

    page, data = build_report(args.input, args.out)
    t = data.timings_s
    print(f"wrote {page} ({page.stat().st_size / 1e6:.1f} MB) in {t['total']:.2f} s "
          f"(reading {t.get('read', 0):.2f} s, gathering {t.get('gather', 0):.2f} s, figures and page "
          f"{t.get('render', 0):.2f} s)")
    gaps = [k for k in ("quality", "analysis", "longitudinal_raw", "bland-altman", "volume") if k in data.missing]
    if gaps:
        print("not on the page: " + "; ".join(f"{k}: {data.missing[k]}" for k in gaps))
    if args.pdf:
        import time

        t0 = time.perf_counter()
        pdf = html_to_pdf(page, page.with_suffix(".pdf"))
        print(f"wrote {pdf} ({pdf.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.2f} s")
    return 0
