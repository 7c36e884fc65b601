"""device.jit: numba's njit as the project compiles (cached), never refused where no cache is writable."""

from __future__ import annotations

import numba
import pytest

from device import jit


def test_compiled_where_numba_cannot_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    # An installation whose source folder and user cache are read-only: numba finds no cache locator and
    # refuses cache=True; the kernel is then compiled in the process instead of failing.
    import numba.core.caching as caching

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])

    def twice(x):  # type: ignore[no-untyped-def]
        return 2 * x

    with pytest.raises(RuntimeError, match="no locator"):
        numba.njit(cache=True)(twice)  # what numba does without the fallback
    assert jit.njit(twice)(21) == 42
    assert jit.njit(nogil=False)(twice)(4) == 8


def test_both_forms_keep_the_lock_as_asked() -> None:
    def three(x):  # type: ignore[no-untyped-def]
        return 3 * x

    assert jit.njit(three).targetoptions["nogil"] is True
    assert jit.njit(nogil=False)(three).targetoptions["nogil"] is False
