"""Scheduling priority for the threads that keep time: the console's control loop and the serial link reader.

Python threads share one interpreter lock and, on a 2-core host, the CPU with detection, logging and (in the
demo) the simulated scanner. A thread that must run every 10 ms therefore asks the kernel for a higher
priority when it starts, best effort, in this order:

1. ``SCHED_FIFO`` real-time priority (needs ``CAP_SYS_NICE``, or an ``rtprio`` limit in
   ``/etc/security/limits.conf`` for the operator's account);
2. a negative nice value (the same permission; some systems grant it when 1 is refused);
3. nothing: the thread runs at normal priority and the loop's timing figures say what that costs.

The result is a short text for logs and summaries. Linux only; elsewhere the call reports "normal" and changes
nothing.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading

log = logging.getLogger(__name__)
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)

_warned: set[str] = set()


def raise_thread_priority(name: str, *, fifo_priority: int = 20, nice: int = -10) -> str:
    """Raise the calling thread's priority (see the module docstring); returns what it got.

    ``name`` says which thread it is in the one log line written when no higher priority is permitted.
    """
    if fifo_priority > 0 and hasattr(os, "sched_setscheduler"):
        try:
            lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
            prio = min(max(int(fifo_priority), lo), hi)
            # 0: this thread (Linux). Reset-on-fork: threads and processes it starts (the analysis after a
            # scan, torch's workers) run at normal priority and cannot starve the timed ones.
            os.sched_setscheduler(0, os.SCHED_FIFO | _RESET_ON_FORK, os.sched_param(prio))
            return f"real-time (SCHED_FIFO {prio})"
        except (OSError, AttributeError):
            pass
    if nice < 0 and hasattr(os, "setpriority"):
        try:
            with contextlib.suppress(OSError, AttributeError):  # children start at nice 0 (see above)
                os.sched_setscheduler(0, os.SCHED_OTHER | _RESET_ON_FORK, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), int(nice))
            return f"nice {int(nice)}"
        except (OSError, AttributeError):
            pass
    if name not in _warned:
        _warned.add(name)
        log.info("%s runs at normal priority (no permission to raise it: grant CAP_SYS_NICE or an rtprio limit "
                 "for tighter timing)", name)
    return "normal"

