"""numba's ``njit`` as the project uses it: compiled once per machine and cached, never refused.

``cache=True`` keeps the machine code in ``__pycache__`` beside the module, or numba's user cache directory, or
``NUMBA_CACHE_DIR``; loading it back costs a fraction of a second beside numba's import. Where no cache location
is writable (a read-only install) the function is compiled in every process that uses it instead.

Pure plumbing with no hardware behind it, so ``pipeline`` may import it as it imports ``device.frames``
(docs/architecture.md, the layering rule).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


def njit(fn: Callable[..., Any] | None = None, *, nogil: bool = True) -> Any:
    """``numba.njit(cache=True, nogil=nogil)(fn)``, or the same without the on-disk cache where none is writable.

    ``@njit`` or ``@njit(nogil=False)``. Release the lock (the default) for kernels that run long; keep it for
    kernels of microseconds called from a busy thread: taking the lock back after each call waits for whichever
    thread took it meanwhile, up to the interpreter's 5 ms switch interval, far more than the call saved.
    """
    if fn is None:
        return lambda f: njit(f, nogil=nogil)
    import numba

    try:
        return numba.njit(cache=True, nogil=nogil)(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available" (read-only install)
        log.info("numba cannot cache %s (%s): compiling it in this process", fn.__name__, exc)
        return numba.njit(cache=False, nogil=nogil)(fn)
