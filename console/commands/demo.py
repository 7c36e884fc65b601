"""``carotid demo``: the system on the simulated device and neck.

The operator console (teleoperation, automatic scan, live Rerun view) is not built yet; until it is, the demo
renders a simulated sweep of one subject, writes it in the public sweep format with its ground truth, and
writes a preview image (first, middle and last frame with the true CCA outline).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from console.commands import simulate

HELP = "run the system on the simulated device and neck"

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None,
                        help="sweep folder (default recordings/demo_<time>_subject<N>)")
    parser.add_argument("--frames", type=int, default=150, help="frames to simulate (default 150, 5 s)")
    parser.add_argument("--headless", action="store_true", help="accepted for forward compatibility")
    simulate.add_sim_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from pipeline.sweep import read_sweep

    out = args.out or Path("recordings") / f"demo_{time.strftime('%Y%m%d-%H%M%S')}_subject{args.subject}"
    print("carotid demo: the operator console is not built yet; rendering a simulated sweep instead.")
    sim_args = argparse.Namespace(**vars(args), length_mm=30.0, speed_mm_s=None, indentation_mm=5.0,
                                  lateral="follow", lateral_offset_mm=0.0, overwrite=False)
    sim_args.out = out
    simulate.run(sim_args)
    sweep = read_sweep(out)
    picks = [0, len(sweep) // 2, len(sweep) - 1]
    tiles = []
    for i in picks:
        tile = cv2.cvtColor(sweep.frames[i], cv2.COLOR_GRAY2BGR)
        if sweep.lumen_masks is not None:
            contours, _ = cv2.findContours(sweep.lumen_masks[i].astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(tile, contours, -1, (0, 200, 0), 1)
        if sweep.im_masks is not None:
            tile[sweep.im_masks[i]] = (0.5 * tile[sweep.im_masks[i]] + (0, 0, 127)).astype(np.uint8)
        cv2.putText(tile, f"frame {i}  t={sweep.times_s[i]:.2f}s", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    preview = out / "preview.png"
    cv2.imwrite(str(preview), np.hstack(tiles))
    print(f"preview (true lumen outline green, far-wall intima-media red): {preview}")
    return 0
