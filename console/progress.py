"""A small progress line on stderr for long work (only when stderr is a terminal or ``force``)."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, label: str, *, force: bool = False, every_s: float = 0.5) -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.enabled = force or sys.stderr.isatty()
        self.every_s = every_s
        self._t0 = time.perf_counter()
        self._last = 0.0

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < self.every_s and done < self.total:
            return
        self._last = now
        rate = done / max(now - self._t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        sys.stderr.write(f"\r{self.label}: {done}/{self.total} ({rate:.1f}/s, {eta:.0f} s left)   ")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()
