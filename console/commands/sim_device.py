"""``carotid sim-device``: the simulated robot as a standalone device on a pseudo-terminal.

For a program other than the console (a host written from ``docs/protocol.md``, ``carotid device-check``, a
serial monitor): the simulated firmware (``device/sim/firmware.py``) runs on a pty whose path is printed as
the first line of stdout, until Ctrl-C or SIGTERM. Open the path in raw mode, send 0x00 and a HELLO, and the
device speaks protocol v1 exactly as a board would. ``--violate NAME`` makes it break one conformance clause
on purpose (to see what ``carotid device-check`` says about it); ``--faults SPEC`` damages the link
(``device/sim/faults.py``; the SPEC is in the README).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType

HELP = "the simulated robot on a pseudo-terminal, for another program to talk to"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true",
                       help="a fresh pseudo-terminal in a private temporary folder (the default)")
    where.add_argument("--port", type=Path, metavar="PATH",
                       help="also make PATH a symlink to the pty (must not exist; removed at exit)")
    parser.add_argument("--telemetry-hz", type=float, default=250.0, help="telemetry rate, Hz (default 250)")
    parser.add_argument("--subject", type=int, default=None, metavar="N",
                        help="press on simulated subject N's neck (contact force); default: touch nothing")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    parser.add_argument("--violate", action="append", default=[], metavar="NAME",
                        help="break one conformance clause on purpose (repeatable); NAME: "
                             + ", ".join(_violations()))
    parser.add_argument("--faults", default="", metavar="SPEC",
                        help="damage the link on purpose, e.g. 'drop=1%%,corrupt=1%%,h2d.dup=0.5%%,"
                             "delay=1%%:30ms,pull=5s+300ms,seed=1' (README: link faults)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: run until Ctrl-C or SIGTERM)")


def _violations() -> list[str]:
    from device.sim.firmware import VIOLATIONS

    return list(VIOLATIONS)


def run(args: argparse.Namespace) -> int:
    from device import protocol
    from device.sim.faults import FaultSpec
    from device.sim.firmware import FirmwareConfig
    from device.sim.robot import SimRobot, SimRobotConfig

    faults = FaultSpec.parse(args.faults) if args.faults else None  # a ValueError names the bad part
    config = SimRobotConfig(
        subject=args.subject,
        firmware=FirmwareConfig(telemetry_hz=args.telemetry_hz, seed=args.seed,
                                violations=tuple(args.violate)),
        faults=faults,
    )
    link: Path | None = args.port
    if link is not None and (link.exists() or link.is_symlink()):
        raise ValueError(f"--port {link} already exists; give a path that does not (it becomes a symlink)")
    if link is not None and not link.parent.is_dir():
        raise ValueError(f"--port {link}: folder {link.parent} does not exist")

    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = signal.signal(signal.SIGTERM, _on_signal)
    try:
        with SimRobot(config) as sim:
            path = sim.port
            if link is not None:
                os.symlink(os.path.realpath(sim.port), link)
                path = str(link)
            try:
                print(path, flush=True)
                print(f"carotid sim-device: simulated robot on {path} (pty {os.path.realpath(sim.port)}), "
                      f"protocol v{protocol.PROTOCOL_MAJOR}.{protocol.PROTOCOL_MINOR}, "
                      f"{args.telemetry_hz:g} Hz telemetry"
                      + (f", violating {', '.join(args.violate)}" if args.violate else "")
                      + (f", link faults: {faults.describe()}" if faults else "")
                      + "; Ctrl-C or SIGTERM stops it", file=sys.stderr, flush=True)
                deadline = None if args.duration is None else time.monotonic() + args.duration
                try:
                    while not stop.is_set():
                        left = None if deadline is None else deadline - time.monotonic()
                        if left is not None and left <= 0:
                            break
                        stop.wait(0.5 if left is None else min(0.5, left))
                except KeyboardInterrupt:
                    pass
                fw = sim.firmware
                if fw is not None:
                    s = fw.stats
                    print(f"carotid sim-device: stopped; {s.packets_in} packets in ({s.decoder.frames_bad} bad "
                          f"frames), {s.packets_out} out ({s.telemetry_sent} telemetry)"
                          + (f"; link faults: {sim.fault_summary()}" if faults else ""),
                          file=sys.stderr, flush=True)
            finally:
                if link is not None and link.is_symlink():
                    link.unlink()
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0
