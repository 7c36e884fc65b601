"""``carotid``: the single entry point.

Every sub-command lives in its own module, listed in ``COMMANDS`` (an explicit table: what the program can do
reads in one place); a command's heavy imports happen inside its ``run``, so building the parser stays fast.
Errors a user can cause are printed as one clear line (with ``--debug`` for the traceback), never as a
traceback by default.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

log = logging.getLogger(__name__)
SWITCH_INTERVAL_S = 0.001

# The sub-commands, in the order of the help listing: command name -> module in console/commands. Each module
# has HELP (one line), ``add_arguments(parser)`` and ``run(args) -> int``, and is imported only to build the
# parser. Adding a command is adding its module and its line here (a test fails on a module not listed).
COMMANDS: tuple[tuple[str, str], ...] = (
    ("demo", "demo"),
    ("scan", "scan"),
    ("review", "review"),
    ("report", "report"),
    ("analyze", "analyze"),
    ("segment", "segment"),
    ("imt", "imt"),
    ("reconstruct", "reconstruct"),
    ("simulate", "simulate"),
    ("train", "train"),
    ("evaluate", "evaluate"),
    ("evaluate-imt", "evaluate_imt"),
    ("evaluate-models", "evaluate_models"),
    ("realism", "realism"),
    ("scan-report", "scan_report"),
    ("batch", "batch"),
    ("sim-device", "sim_device"),
    ("device-check", "device_check"),
    ("bench", "bench"),
)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP: shut down exactly as Ctrl-C does (the recording closed, the devices stopped)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def _shutdown_signals() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP interrupt the main thread once (``KeyboardInterrupt`` / ``Terminated``), so
    every ``finally`` runs: the recording gets its footer, the robot and the helper processes are stopped. A
    second signal during that clean-up is reported and ignored rather than cutting it short (SIGKILL still
    ends the program; its children end with it, see ``device.lifeline``)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        if fired:
            print(f"carotid: {signal.Signals(signum).name} again: still closing the recording; SIGKILL forces "
                  "an exit", file=sys.stderr)
            return
        fired.append(signum)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)

    names = [n for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n)]
    old = {n: signal.signal(getattr(signal, n), handler) for n in names}
    try:
        yield
    finally:
        for n, h in old.items():
            signal.signal(getattr(signal, n), h)


def _commands() -> list[str]:
    return [name for name, _ in COMMANDS]


def _version() -> str:
    """The installed package's version (the console's ``SOFTWARE_VERSION`` where it is not installed)."""
    try:
        from importlib.metadata import version

        return version("carotid-console")
    except Exception:
        return "0.1.0 (not installed)"


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="carotid",
        description="Operator console for robot-assisted 3D ultrasound of the common carotid artery.",
        allow_abbrev=False,  # --headles must not pass for --headless
    )
    parser.add_argument("--version", action="version", version=f"carotid {_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS:
        module = importlib.import_module(f"console.commands.{module_name}")
        help_text = getattr(module, "HELP", (module.__doc__ or name).strip().splitlines()[0])
        p = sub.add_parser(name, help=help_text, description=module.__doc__, allow_abbrev=False,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.set_defaults(_module=module.__name__)
        module.add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    worker = sys.modules.get("console.analysis_worker")
    abandoned_before = worker.abandoned_count() if worker is not None else 0
    rc = _main(argv)
    stream = sys.modules.get("console.stream")
    worker = sys.modules.get("console.analysis_worker")
    if (stream is not None and stream.has_abandoned_streams()) or (  # a recording met a write error: see there
            worker is not None and worker.abandoned_count() > abandoned_before):  # a worker stopped mid-job
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        logging.shutdown()
        os._exit(rc)
    return rc


def _main(argv: Sequence[str] | None = None) -> int:
    # The control loop and the serial reader run as threads beside numpy-heavy work; the interpreter's switch
    # interval bounds how long they wait for it (the simulated firmware has its own process).
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    parser = _build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    run: Callable[[argparse.Namespace], int] = importlib.import_module(args._module).run
    try:
        with _shutdown_signals():
            return int(run(args) or 0)
    except Terminated as exc:
        print(f"carotid: terminated ({exc}); shut down cleanly", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("carotid: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # the one place that turns any failure into a message, not a traceback
        if args.debug:
            raise
        name = type(exc).__name__
        print(f"carotid {args.command}: error: {exc}", file=sys.stderr)
        if not isinstance(exc, ValueError | OSError | LookupError | RuntimeError):  # ours say what to do
            print(f"  ({name}; rerun with --debug for the traceback and report it)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
