"""The best-effort thread priority of the timed threads (device.priority): what it promises, per permission.

What the OS permits is read independently of the code under test: ``CAP_SYS_NICE`` in the effective
capabilities (``/proc/self/status``), else the ``RLIMIT_RTPRIO`` / ``RLIMIT_NICE`` limits (sched(7),
setrlimit(2)). A case that needs a permission this host does not give is skipped, saying so.
"""

from __future__ import annotations

import logging
import os
import resource
import sys
import threading
from collections.abc import Callable
from typing import Any

import pytest

from device.priority import raise_thread_priority

CAP_SYS_NICE = 23
RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux") or not hasattr(os, "sched_setscheduler"),
                                reason="thread scheduling policies are Linux-only (elsewhere the call does nothing)")


def _cap_sys_nice() -> bool:
    try:
        with open("/proc/self/status") as f:
            caps = next(line for line in f if line.startswith("CapEff:"))
    except (OSError, StopIteration):
        return False
    return bool(int(caps.split()[1], 16) >> CAP_SYS_NICE & 1)


def _may_fifo(prio: int) -> bool:
    return _cap_sys_nice() or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= prio


def _may_nice(nice: int) -> bool:
    return _cap_sys_nice() or 20 - resource.getrlimit(resource.RLIMIT_NICE)[0] <= nice


def _in_thread(fn: Callable[[], Any]) -> Any:
    out: list[Any] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def _mine() -> tuple[int, int, int]:
    """This thread's (policy without flags, reset-on-fork flag, nice)."""
    p = os.sched_getscheduler(0)
    return p & ~RESET_ON_FORK, p & RESET_ON_FORK, os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@linux_only
def test_real_time_when_permitted_in_that_thread_only() -> None:
    if not _may_fifo(5):
        pytest.skip("the OS forbids SCHED_FIFO here (no CAP_SYS_NICE, RLIMIT_RTPRIO < 5)")
    before = _mine()

    def worker() -> tuple[str, tuple[int, int, int], int]:
        got = raise_thread_priority("a test thread", fifo_priority=5)
        return got, _mine(), os.sched_getparam(0).sched_priority

    got, (policy, reset, _nice), prio = _in_thread(worker)
    assert got == "real-time (SCHED_FIFO 5)"
    assert policy == os.SCHED_FIFO and prio == 5
    assert reset == RESET_ON_FORK  # what it starts runs at normal priority (see the children test)
    assert _mine() == before  # only that thread changed


@linux_only
def test_the_real_time_priority_is_clamped_to_the_policy_range() -> None:
    hi = os.sched_get_priority_max(os.SCHED_FIFO)
    if not _may_fifo(hi):
        pytest.skip(f"the OS forbids SCHED_FIFO {hi} here (no CAP_SYS_NICE, RLIMIT_RTPRIO < {hi})")
    assert _in_thread(lambda: raise_thread_priority("a test thread", fifo_priority=1000)) \
        == f"real-time (SCHED_FIFO {hi})"


@linux_only
def test_a_negative_nice_when_real_time_is_not_asked_for() -> None:
    if not _may_nice(-10):
        pytest.skip("the OS forbids a negative nice value here (no CAP_SYS_NICE, RLIMIT_NICE < 30)")

    def worker() -> tuple[str, tuple[int, int, int]]:
        return raise_thread_priority("a test thread", fifo_priority=0, nice=-10), _mine()

    got, (policy, reset, nice) = _in_thread(worker)
    assert got == "nice -10"
    assert policy == os.SCHED_OTHER and reset == RESET_ON_FORK and nice == -10


@linux_only
def test_without_permission_the_thread_is_left_as_it_was_and_it_says_so_once(
        caplog: pytest.LogCaptureFixture) -> None:
    """Neither asked nor permitted: "normal", nothing changed, one INFO line per thread name (not a warning:
    the loop's timing figures say what it costs). Asking for neither is the case every host can run; where the
    OS forbids both, the default call takes the same path (next test)."""
    caplog.set_level(logging.INFO, logger="device.priority")

    def worker() -> tuple[list[str], tuple[int, int, int], tuple[int, int, int]]:
        before = _mine()
        got = [raise_thread_priority("the unprivileged test thread", fifo_priority=0, nice=0) for _ in range(3)]
        return got, before, _mine()

    got, before, after = _in_thread(worker)
    assert got == ["normal"] * 3 and after == before
    lines = [r for r in caplog.records if "the unprivileged test thread runs at normal priority" in r.getMessage()]
    assert len(lines) == 1 and lines[0].levelno == logging.INFO


@linux_only
def test_the_default_call_gets_the_best_the_os_permits() -> None:
    got = _in_thread(lambda: raise_thread_priority("a test thread"))
    if _may_fifo(20):
        assert got == "real-time (SCHED_FIFO 20)"
    elif _may_nice(-10):
        assert got == "nice -10"
    else:
        assert got == "normal"


@linux_only
@pytest.mark.parametrize("fifo", [5, 0], ids=["real-time parent", "nice parent"])
def test_threads_started_by_a_raised_thread_run_at_normal_priority(fifo: int) -> None:
    """The analysis thread is started from the control loop: it must not inherit a raised priority."""
    if fifo and not _may_fifo(fifo):
        pytest.skip("the OS forbids SCHED_FIFO here (no CAP_SYS_NICE, RLIMIT_RTPRIO < 5)")
    if not fifo and not _may_nice(-10):
        pytest.skip("the OS forbids a negative nice value here (no CAP_SYS_NICE, RLIMIT_NICE < 30)")
    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def parent() -> tuple[str, tuple[int, int, int]]:
        got = raise_thread_priority("a test thread", fifo_priority=fifo, nice=-10)
        return got, _in_thread(_mine)

    got, (policy, _reset, nice) = _in_thread(parent)
    assert got != "normal"
    assert policy == os.SCHED_OTHER
    assert nice == max(main_nice, 0)
