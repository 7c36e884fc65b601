"""Outputs written atomically: a run that fails (an error, a full disk, a kill) leaves nothing that looks complete.

Every command that writes results (``carotid analyze``, ``segment``, ``reconstruct``, ``imt``, the console's
analysis folder) writes them into a hidden staging folder *inside the destination folder* (same file system,
so the final step is a rename), ``.partial-<pid>-<random>/``, under their final names; only when every file
is written are they renamed into place, the ones named in ``last`` (the file that marks a run complete, e.g.
``summary.json``, or a volume's header after its data file) last. A failure removes the staging folder; a
killed run's staging folder is removed by the next run into the same folder. Nothing is renamed into place
before everything is written, so a re-run after a failure needs no ``--overwrite``.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

PARTIAL_PREFIX = ".partial-"
_PARTIAL = re.compile(rf"^{re.escape(PARTIAL_PREFIX)}(\d+)-[0-9a-f]+$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(folder: Path) -> list[Path]:
    """Staging folders in ``folder`` left by runs that were killed (their process is gone)."""
    removed = []
    if folder.is_dir():
        for entry in folder.iterdir():
            m = _PARTIAL.match(entry.name)
            if m and entry.is_dir() and not _alive(int(m.group(1))):
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry)
    return removed


def holds_outputs(folder: Path) -> bool:
    """Whether ``folder`` holds anything but staging folders (which are not results)."""
    return folder.is_dir() and any(not _PARTIAL.match(p.name) for p in folder.iterdir())


class OutputWriteError(OSError):
    """Writing an output failed; nothing of the run was put in place."""


@contextlib.contextmanager
def staged_outputs(folder: str | Path, *, last: Sequence[str] = ()) -> Iterator[Path]:
    """Yield a staging folder; on success move its files into ``folder`` (``last`` last), on failure remove it.

    An ``OSError`` while writing (ENOSPC, EIO) is re-raised as ``OutputWriteError`` naming the destination
    and saying that nothing was put in place."""
    dest = Path(folder)
    dest.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(dest)
    stage = dest / f"{PARTIAL_PREFIX}{os.getpid()}-{secrets.token_hex(3)}"
    stage.mkdir()
    try:
        yield stage
    except OSError as exc:
        shutil.rmtree(stage, ignore_errors=True)
        if isinstance(exc, OutputWriteError):
            raise
        where = exc.filename if getattr(exc, "filename", None) else None
        name = Path(where).name if where else "an output"
        raise OutputWriteError(f"writing {name} into {dest} failed ({exc.strerror or exc}); nothing of this run was "
                               f"put in place, so the run can simply be repeated") from exc
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    names = sorted(os.listdir(stage), key=lambda n: (n in last, list(last).index(n) if n in last else 0, n))
    try:
        for n in names:
            os.replace(stage / n, dest / n)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """One text file, written atomically (a temporary name in the same folder, then a rename)."""
    p = Path(path)
    with staged_outputs(p.parent) as stage:
        (stage / p.name).write_text(text)
    return p
