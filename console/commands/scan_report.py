"""``carotid scan-report FILE.rrd``: force and centring errors of the automatic scan, from the recording."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "force and CCA-centring errors of a recorded automatic scan"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="a session recording (.rrd)")
    parser.add_argument("--settle-s", type=float, default=2.0, help="ignore this long after the scan starts")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    from console.scan_report import scan_report

    report = scan_report(args.recording, settle_s=args.settle_s)
    print(json.dumps(report.as_dict(), indent=2) if args.json else report.text())
    return 0
