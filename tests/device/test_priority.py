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
            policy.append(os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert got and (got[0] == "normal" or got[0].startswith(("real-time", "nice")))
    if got[0].startswith("real-time"):
        assert policy == [os.SCHED_FIFO]
    # Only that thread changed: this one keeps the normal policy.
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_threads_started_by_a_raised_thread_run_at_normal_priority() -> None:
    """The analysis thread is started from the control loop: it must not inherit a real-time priority."""
    seen: list[tuple[str, int]] = []

    def child() -> None:
        if hasattr(os, "sched_getscheduler"):
            seen.append(("child", os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)))
            seen.append(("child nice", os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))

    def parent() -> None:
        raise_thread_priority("a test thread", fifo_priority=5)
        t = threading.Thread(target=child)
        t.start()
        t.join()

    t = threading.Thread(target=parent)
    t.start()
    t.join()
    if seen:
        assert seen[0] == ("child", os.SCHED_OTHER)
        assert seen[1][1] >= 0
