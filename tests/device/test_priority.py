"""The best-effort thread priority of the timed threads (device.priority)."""

from __future__ import annotations

import os
import threading

from device.priority import raise_thread_priority


def test_raise_thread_priority_reports_what_it_got_and_never_raises() -> None:
    got: list[str] = []
    policy: list[int] = []

    def worker() -> None:
        got.append(raise_thread_priority("a test thread", fifo_priority=5))
        if hasattr(os, "sched_getscheduler"):
            policy.append(os.sched_getscheduler(0))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert got and (got[0] == "normal" or got[0].startswith(("real-time", "nice")))
    if got[0].startswith("real-time"):
        assert policy == [os.SCHED_FIFO]
    # Only that thread changed: this one keeps the normal policy.
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
