"""``carotid review FILE.rrd``: reopen a recording in the Rerun viewer with the review layout.

``--screenshot PNG`` renders the viewer headless instead (under Xvfb, started here when no display is set)
and writes a screenshot.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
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


def _middle_frame(rec: Path) -> int:
    from console.scan_report import _column, _table
    from pipeline import recording as schema

    t = _table(rec)
    if schema.SCAN in t:
        start = _column(t[schema.SCAN], "start_frame")[-1]
        end = _column(t[schema.SCAN], "end_frame")[-1]
        start = start[0] if isinstance(start, list) else start
        end = end[0] if isinstance(end, list) else end
        if start is not None and end is not None and end >= start >= 0:
            return int((start + end) // 2)
    frames = [f for f in _column(t.get(schema.BMODE, []), schema.TIMELINE_FRAME) if f is not None]
    return int(frames[len(frames) // 2]) if frames else 0


def _screenshot_headless(rec: Path, png: Path, window_size: str) -> None:
    """The viewer's own headless mode: open the recording, go to the scan's middle frame, save a PNG."""
    import socket

    from rerun.experimental import ViewerClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    frame = _middle_frame(rec)
    # Started here rather than by ViewerClient.spawn so that it listens on loopback only (recordings are
    # patient data) and its log stays out of the console.
    proc = subprocess.Popen([_rerun(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
                             "--hide-welcome-screen", "--window-size", window_size],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        v = None
        deadline = time.monotonic() + 30.0
        while v is None:
            try:
                v = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                v.get_state()
            except Exception:
                v = None
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("the headless viewer did not start (is software Vulkan installed?)") from None
                time.sleep(0.3)
        from layouts.blueprints import REVIEW_RBL, save_all

        if not REVIEW_RBL.exists():
            save_all()
        v.open([str(REVIEW_RBL), str(rec.resolve())])  # the review layout (first: the recording stays active)
        deadline = time.monotonic() + 60.0
        while True:
            try:
                v.set_time("frame", sequence=frame, play_state="paused")
                break
            except ConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        time.sleep(3.0)  # let the views fetch and paint the data at that frame
        v.save_screenshot(str(png.resolve()))
    finally:
        # .venv/bin/rerun is a launcher whose child is the viewer: end the whole process group.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
    if not png.exists():
        raise RuntimeError("the headless viewer wrote no screenshot")


def run(args: argparse.Namespace) -> int:
    from console.scan_report import _table
    from layouts.blueprints import REVIEW_RBL, save_all

    rec = args.recording
    if not rec.is_file():
        raise FileNotFoundError(f"{rec}: no such recording")
    _table(rec)  # fails with a clear message on a corrupt file (and says how to repair a killed one)
    if not REVIEW_RBL.exists():
        save_all()
    # Loopback only, everywhere: the viewer's own default is every interface, and a recording is patient data.
    cmd = [_rerun(), "--new", "--bind", "127.0.0.1", str(rec), str(REVIEW_RBL)]
    if args.screenshot is None:
        from console.commands.demo import has_display
        from console.stream import spawn_viewer

        if not has_display():
            raise RuntimeError("no display (DISPLAY is not set): the viewer cannot open a window here; use "
                               "--screenshot PNG to render the review headless")
        try:
            url, _ = spawn_viewer(_rerun(), args=(str(rec), str(REVIEW_RBL)), settle_s=2.0)
        except RuntimeError as exc:
            raise RuntimeError(f"the viewer did not open {rec}: {exc}") from None
        print(f"opened {rec} in the Rerun viewer (review layout; listening on {url.split('/')[2]} only)")
        return 0
    args.screenshot.parent.mkdir(parents=True, exist_ok=True)
    try:
        _screenshot_headless(rec, args.screenshot, args.window_size)
        print(f"screenshot: {args.screenshot}")
        return 0
    except Exception as exc:  # no software Vulkan, an older viewer...: fall back to a window under Xvfb
        print(f"headless viewer unavailable ({str(exc).splitlines()[0][:120]}); trying Xvfb", file=sys.stderr)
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
