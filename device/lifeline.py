"""Child processes die with the console, and what a dead console left behind is reclaimed at the next start.

A session starts helper processes (the simulated firmware, the simulated scanner, the analysis worker). If the
console is killed (SIGKILL, an out-of-memory kill, a crash) none of its own clean-up runs, so:

* each child calls ``die_with_parent(parent_pid)`` first: on Linux the kernel sends it SIGKILL when its parent
  ends (``prctl(PR_SET_PDEATHSIG)``), and a watchdog thread also checks the parent's pid twice a second (other
  systems, or a child whose parent died before the ``prctl``);
* shared-memory blocks are named ``carotid_<owner pid>_<random>`` (``new_shared_memory``) and the simulated
  robot's temporary folders ``carotid-sim-*`` hold its pseudo-terminal link; ``reclaim_stale()`` (run when a
  session starts) removes the blocks whose owner is gone and the folders whose terminal is gone.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import re
import secrets
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1
SHM_PREFIX = "carotid_"
SIM_DIR_PREFIX = "carotid-sim-"
_SHM_NAME = re.compile(rf"^{SHM_PREFIX}(\d+)_[0-9a-f]+$")
WATCH_S = 0.5


def die_with_parent(parent_pid: int, *, on_parent_death: Callable[[], None] | None = None) -> str:
    """In a child process: end when ``parent_pid`` ends. Returns how ("pdeathsig+watchdog" or "watchdog")."""
    how = "watchdog"
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
                how = "pdeathsig+watchdog"
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the prctl took effect
        _end(on_parent_death)

    def watch() -> None:
        while True:
            time.sleep(WATCH_S)
            if os.getppid() != parent_pid:
                _end(on_parent_death)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()
    return how


def _end(on_parent_death: Callable[[], None] | None) -> None:
    if on_parent_death is not None:
        with contextlib.suppress(Exception):
            on_parent_death()
    os._exit(0)  # quietly: no traceback, no half-finished output (outputs are written atomically)


def new_shared_memory(size: int) -> SharedMemory:
    """A shared-memory block named after this process (``reclaim_stale`` can tell when its owner is gone)."""
    for _ in range(10):
        try:
            return SharedMemory(create=True, size=size, name=f"{SHM_PREFIX}{os.getpid()}_{secrets.token_hex(4)}")
        except FileExistsError:
            continue
    return SharedMemory(create=True, size=size)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def reclaim_stale(*, shm_dir: str | Path = "/dev/shm", tmp_dir: str | Path | None = None,
                  min_age_s: float = 30.0) -> list[str]:
    """Remove what sessions that did not close left behind: shared-memory blocks of dead owners and
    ``carotid-sim-*`` folders whose pseudo-terminal is gone (older than ``min_age_s``, so that a session
    starting now is never touched). Returns what was removed."""
    removed: list[str] = []
    shm = Path(shm_dir)
    if shm.is_dir():
        for entry in shm.iterdir():
            m = _SHM_NAME.match(entry.name)
            if m and not _alive(int(m.group(1))):
                with contextlib.suppress(OSError):
                    entry.unlink()
                    removed.append(str(entry))
    tmp = Path(tmp_dir or tempfile.gettempdir())
    now = time.time()
    for folder in tmp.glob(f"{SIM_DIR_PREFIX}*"):
        try:
            if not folder.is_dir() or now - folder.stat().st_mtime < min_age_s:
                continue
            tty = folder / "robot.tty"
            if tty.exists():  # a live session's link (a dangling one does not exist)
                continue
        except OSError:
            continue
        shutil.rmtree(folder, ignore_errors=True)
        if not folder.exists():
            removed.append(str(folder))
    if removed:
        log.warning("removed %d leftover(s) of a session that did not close: %s", len(removed),
                    ", ".join(removed[:4]) + (" ..." if len(removed) > 4 else ""))
    return removed
