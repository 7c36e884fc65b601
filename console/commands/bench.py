"""``carotid bench NAME``: run one benchmark from ``console.benchmarks`` and print its figures."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import console.benchmarks

HELP = "run a benchmark and print measured figures"

def _available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(console.benchmarks.__path__))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help=f"which benchmark: {', '.join(_available()) or '(none yet)'}")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options passed to the benchmark")


def run(args: argparse.Namespace) -> int:
    if args.name not in _available():
        raise ValueError(f"no benchmark named {args.name!r}; available: {', '.join(_available())}")
    module = importlib.import_module(f"console.benchmarks.{args.name}")
    return int(module.run(list(args.rest)) or 0)
