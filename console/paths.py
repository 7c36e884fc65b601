"""Where things are: the shared real data set and the recordings folder."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path | None:
    """``$CAROTID_SHARED_DATA``, else ``../shared/data`` beside the repository; None when absent."""
    env = os.environ.get("CAROTID_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates += [REPO_ROOT.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"]
    for c in candidates:
        if c.is_dir():
            return c
    return None


def momot_dir() -> Path | None:
    """The real transverse CCA images with expert masks (``shared/data/momot``), or None."""
    base = shared_data_dir()
    if base is None or not (base / "momot" / "images").is_dir():
        return None
    return base / "momot"
