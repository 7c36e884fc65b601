"""Benchmarks run by ``carotid bench NAME``: each module has ``run(args: list[str]) -> int`` and prints figures."""
