"""``carotid scan --port PORT --capture DEVICE``: the operator console on the real robot and probe.

``--port`` is the robot's serial device (e.g. /dev/ttyUSB0; the user needs to be in the dialout group),
``--capture`` the capture card (an index like 0, /dev/video0) or a video file. The pixel spacing of the
captured B-mode image must be given (``--mm-per-px``, from the scanner's depth setting or a calibration).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

HELP = "run the operator console on the real robot and ultrasound capture"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True, help="robot serial port, e.g. /dev/ttyUSB0")
    parser.add_argument("--capture", required=True, help="capture device index, /dev/videoN, or a video file")
    parser.add_argument("--mm-per-px", type=float, required=True, help="pixel spacing of the captured image, mm")
    parser.add_argument("--crop", type=int, nargs=4, metavar=("X", "Y", "W", "H"), default=None,
                        help="region of the captured frame holding the B-mode image")
    parser.add_argument("--subject-id", default=None,
                        help="pseudonymous subject id for the recording and its file name: 1-32 letters, digits, - "
                             "or _, with a digit (e.g. P-017); never a name (default: a fresh anon-XXXXXX)")
    parser.add_argument("--time-offset-s", type=float, default=0.0, help="temporal calibration of the capture")
    parser.add_argument("--out", type=Path, default=None,
                        help="recording (default recordings/<time to the ms>_<id>_<random>.rrd); an existing file "
                             "is refused")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out recording")
    parser.add_argument("--length-mm", type=float, default=30.0, help="scan length (default 30 mm)")
    parser.add_argument("--speed-mm-s", type=float, default=4.0, help="scan speed (default 4 mm/s)")
    parser.add_argument("--no-viewer", action="store_true", help="do not open the Rerun viewer")
    parser.add_argument("--loop-video", action="store_true",
                        help="--capture is a video file: start it again at its end (rehearsals); without it the "
                             "console says once that the source ended")


def run(args: argparse.Namespace) -> int:
    from console.app import default_recording_path, hardware_system, run_window
    from console.commands.demo import has_display
    from console.inputs import InputMapper
    from console.session import SessionConfig
    from device.control import ScanConfig

    if not has_display():
        raise RuntimeError("carotid scan needs a display for the operator window (no DISPLAY is set); "
                           "use carotid demo --headless to try the system without one")
    if not 0.01 <= args.mm_per_px <= 1.0:
        raise ValueError(f"--mm-per-px must be within 0.01..1 mm, got {args.mm_per_px}")
    from console.storage import check_out_free, check_subject_id, new_subject_id

    subject_id = new_subject_id() if args.subject_id is None else check_subject_id(args.subject_id)
    out = args.out or default_recording_path(subject_id)
    check_out_free(out, overwrite=args.overwrite)
    config = SessionConfig(scan=ScanConfig(length_mm=args.length_mm, speed_mm_s=args.speed_mm_s))
    rerun_exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    import pygame

    with hardware_system(port=args.port, capture=args.capture, mm_per_px=args.mm_per_px, subject_id=subject_id,
                         out=out, live=not args.no_viewer, config=config,
                         crop=tuple(args.crop) if args.crop else None, time_offset_s=args.time_offset_s,
                         rerun_executable=rerun_exe, overwrite=args.overwrite,
                         loop_video=args.loop_video) as system:
        pygame.init()
        try:
            run_window(system.session, InputMapper())
        finally:
            pygame.quit()
        failure = system.session.recording_failure or system.streamer.failure
    print(f"recording: {out}")
    failure = failure or system.streamer.failure
    if failure:
        print(f"carotid scan: error: {failure}", file=sys.stderr)
        return 1
    return 0
