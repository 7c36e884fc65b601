"""``carotid device-check``: the conformance check a firmware author runs against a board.

Speaks the protocol of ``docs/protocol.md`` with its own minimal host and prints one line per numbered
clause (C1..C21): PASS or FAIL with what was seen. Exit status 0 when every clause checked passes, 1 when any
fails. It moves the motors by up to 1.3 rad, to the end of their range: run it on a mechanism that touches
nothing. Try it on the simulated device: ``carotid sim-device`` in one terminal, ``carotid device-check --port
PATH`` with the path it printed in another.
"""

from __future__ import annotations

import argparse
import sys

HELP = "check a device (a board, or carotid sim-device) against the numbered clauses of docs/protocol.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True, metavar="PATH",
                        help="the device's serial port (e.g. /dev/ttyACM0, or the path carotid sim-device printed)")
    parser.add_argument("--baud", type=int, default=921_600, help="baud rate (default 921600; USB CDC ignores it)")
    parser.add_argument("--only", nargs="+", metavar="CLAUSE",
                        help="check only these clauses (e.g. C3 C13); the steps they need still run")
    parser.add_argument("--slack", type=float, default=1.0, metavar="FACTOR",
                        help="multiply the host-side latency limits (answers within 50 ms) for a slow host "
                             "(default 1)")


def run(args: argparse.Namespace) -> int:
    from device.conformance import CheckLimits, DeviceCheck

    if args.baud <= 0:
        raise ValueError(f"--baud must be > 0, got {args.baud}")
    only = None if args.only is None else [c.upper() for c in args.only]
    check = DeviceCheck(args.port, baudrate=args.baud, limits=CheckLimits(latency_slack=args.slack), only=only,
                        progress=lambda step: print(f"  ... {step}", file=sys.stderr, flush=True))
    check.open()  # a port that does not open: one line naming it and what to do (cli), exit 1
    print(f"carotid device-check: {args.port}", flush=True)
    verdicts = check.run()
    for v in verdicts:
        print(v.line(), flush=True)
    failed = [v.clause for v in verdicts if v.passed is False]
    passed = sum(v.passed is True for v in verdicts)
    fw = f", firmware {check.hello.firmware!r} v{check.hello.major}.{check.hello.minor}" if check.hello else ""
    print(f"{len(verdicts)} clauses: {passed} PASS, {len(failed)} FAIL"
          + (f" ({' '.join(failed)})" if failed else "") + fw, flush=True)
    return 1 if failed else 0
