"""``carotid review FILE.rrd``: reopen a recording in the Rerun viewer with the review layout.

``--screenshot PNG`` renders the viewer headless instead (under Xvfb, started here when no display is set)
and writes a screenshot.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HELP = "reopen a recording in the viewer with the review layout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="a session recording (.rrd)")
    parser.add_argument("--screenshot", type=Path, default=None, help="render headless and save a PNG")
    parser.add_argument("--window-size", default="1400x900", help="viewer window size for the screenshot")


def _rerun() -> str:
    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not Path(exe).exists():
        raise FileNotFoundError("the rerun viewer executable was not found (it comes with rerun-sdk in .venv/bin)")
    return exe


def run(args: argparse.Namespace) -> int:
    from console.scan_report import _table
    from layouts.blueprints import REVIEW_RBL, save_all

    rec = args.recording
    if not rec.is_file():
        raise FileNotFoundError(f"{rec}: no such recording")
    _table(rec)  # fails with a clear message on a corrupt file (and says how to repair a killed one)
    if not REVIEW_RBL.exists():
        save_all()
    cmd = [_rerun(), "--new", str(rec), str(REVIEW_RBL)]
    if args.screenshot is None:
        subprocess.Popen(cmd)
        print(f"opened {rec} in the Rerun viewer (review layout)")
        return 0
    args.screenshot.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    xvfb = None
    if not env.get("DISPLAY"):
        if not shutil.which("Xvfb"):
            raise RuntimeError("no display and no Xvfb: install the xvfb package to render screenshots headless")
        display = ":97"
        xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1600x1000x24"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        env["DISPLAY"] = display
        time.sleep(1.0)
    try:
        proc = subprocess.run([*cmd, "--window-size", args.window_size, "--screenshot-to", str(args.screenshot)],
                              env=env, capture_output=True, text=True, timeout=180)
    finally:
        if xvfb is not None:
            xvfb.terminate()
    if proc.returncode != 0 or not args.screenshot.exists():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"the viewer could not render a screenshot: {' | '.join(tail)}")
    print(f"screenshot: {args.screenshot}")
    return 0
