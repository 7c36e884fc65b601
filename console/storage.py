"""Where a session's recording goes, and the rules that keep it: never overwritten, never on a disk too full.

A recording is the only copy of a patient's scan, so:

* its file is **claimed exclusively** (``O_CREAT | O_EXCL``) before anything is written: an existing file is
  refused (unless the operator passes ``--overwrite``) and two sessions can never share one;
* default names are unique: the time to the millisecond plus a short random suffix, and a **pseudonymous
  subject id** (``SUBJECT_ID_RULE``), never a name;
* the free space is checked **before** the session (``required_bytes``: what the planned scan needs at the
  source's nominal rate plus positioning time, plus ``RESERVE_BYTES``) and watched during it by the
  ``Streamer`` (``console.stream``), which stops the recording cleanly, footer included, when the free space
  falls to the reserve.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import time
from pathlib import Path

RESERVE_BYTES = 64 * 1024 * 1024
"""Free space kept back while recording: enough to close the recording (its footer) and to write the
analysis outputs of a scan; the recording stops when the free space falls to it."""
POSITIONING_S = 120.0
"""Recording time allowed for finding the artery before the scan, in the space check before a session."""
BYTES_PER_PIXEL = 1.1
"""A recorded frame: the raw 8-bit image, a JPEG for the 3D view every third frame, pose, force and box."""

SUBJECT_ID_RULE = "1 to 32 letters, digits, '-' or '_', with at least one digit (a study code such as P-017)"
_SUBJECT_ID = re.compile(r"^(?=.*\d)[A-Za-z0-9_-]{1,32}$")


class InsufficientSpaceError(OSError):
    """Not enough free space for a session's recording."""


def check_subject_id(subject_id: str) -> str:
    """A pseudonymous subject id, or a ValueError that says what one looks like. A patient's name has no digit,
    so it is refused here instead of ending up in a file name."""
    if not _SUBJECT_ID.match(subject_id):
        raise ValueError(f"--subject-id {subject_id!r} is not a pseudonymous id: use {SUBJECT_ID_RULE}; never a "
                         "patient's name")
    return subject_id


def new_subject_id() -> str:
    """A fresh pseudonym for a session started without ``--subject-id``."""
    return f"anon-{secrets.token_hex(3)}"


def default_recording_path(subject_id: str, folder: Path | str = "recordings", *, now: float | None = None) -> Path:
    """``recordings/<YYYYmmdd-HHMMSS.mmm>_<subject id>_<4 hex>.rrd``: unique even for sessions started in the same
    millisecond (the random suffix), and claimed exclusively when opened (``claim``)."""
    t = time.time() if now is None else now
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(t)) + f".{int(t * 1000) % 1000:03d}"
    return Path(folder) / f"{stamp}_{subject_id}_{secrets.token_hex(2)}.rrd"


def check_out_free(path: Path, *, overwrite: bool = False) -> None:
    """Refuse an existing recording before any work starts (the file itself is claimed by ``claim``)."""
    if os.path.lexists(path) and not overwrite:
        raise FileExistsError(f"{path} exists (a recording is never overwritten); choose another --out or pass "
                              "--overwrite")
    if path.exists() and path.is_dir():
        raise IsADirectoryError(f"--out {path} is a folder; give a file name ending in .rrd")


def claim(path: Path, *, overwrite: bool = False) -> None:
    """Create ``path`` empty with ``O_EXCL``: the session that gets it is the only writer. With ``overwrite`` an
    existing file is removed first (the operator asked for it)."""
    check_out_free(path, overwrite=overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    if overwrite and os.path.lexists(path):
        os.unlink(path)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except FileExistsError:
        raise FileExistsError(f"{path} was just created by another session; choose another --out") from None
    os.close(fd)


def required_bytes(rows: int, cols: int, frame_rate_hz: float, seconds: float) -> int:
    """Recording space for ``seconds`` at ``frame_rate_hz`` of ``rows`` x ``cols`` frames, plus the reserve."""
    return int(rows * cols * BYTES_PER_PIXEL * frame_rate_hz * seconds) + RESERVE_BYTES


def free_bytes(path: Path) -> int:
    """Free space for an unprivileged writer on the file system that holds ``path`` (or its nearest parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free


def check_space(path: Path, *, rows: int, cols: int, frame_rate_hz: float, scan_s: float) -> int:
    """Before a session: enough free space for the planned scan (``scan_s``) and ``POSITIONING_S`` of finding the
    artery at the source's nominal rate, plus ``RESERVE_BYTES``. Returns the bytes needed; raises
    ``InsufficientSpaceError`` with one line that says how much is needed, why, and how much there is."""
    seconds = scan_s + POSITIONING_S
    need = required_bytes(rows, cols, frame_rate_hz, seconds)
    free = free_bytes(path)
    if free < need:
        raise InsufficientSpaceError(
            f"not enough free space for the recording {path}: {free / 1e6:.0f} MB free, {need / 1e6:.0f} MB "
            f"needed ({seconds:.0f} s at {frame_rate_hz:g} frames/s of {cols}x{rows}: the scan and "
            f"{POSITIONING_S:.0f} s of positioning, plus a {RESERVE_BYTES / 2**20:.0f} MiB reserve); free some "
            "space or choose another --out")
    return need
