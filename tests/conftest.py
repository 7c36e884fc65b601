"""Shared fixtures. Tests that need the real data in ../shared/data skip with a reason where it is absent.

Every test fails when our packages' loggers (``device``, ``pipeline``, ``console``, ``layouts``) write a WARNING
or ERROR it did not declare, as PLUS's tests do: a warning is a message to an operator, so a test that makes
one on purpose says so, ``@pytest.mark.expect_log(r"pattern", ...)`` (the records it may write: a regular
expression searched in each message; none given: any). Records from setup and teardown count too.
"""

from __future__ import annotations

import logging
import os
import re

import pytest

OUR_LOGGERS = ("device", "pipeline", "console", "layouts")
HOST_LOAD = (r"its reader was late",)
"""Warnings about the test host, not the code: allowed in every test (a loaded 2-core machine delays threads)."""


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "expect_log(*patterns): the test may log WARNING or ERROR records from our packages whose "
        "message matches one of the regular expressions (any, when none is given); others fail it")


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture(autouse=True)
def _no_unexpected_log_warnings(request: pytest.FixtureRequest):
    handler = _Collect()
    loggers = [logging.getLogger(name) for name in OUR_LOGGERS]
    for lg in loggers:
        lg.addHandler(handler)
    try:
        yield
    finally:
        for lg in loggers:
            lg.removeHandler(handler)
    patterns = [*HOST_LOAD, *(p for m in request.node.iter_markers("expect_log") for p in m.args)]
    allow_any = any(not m.args for m in request.node.iter_markers("expect_log"))
    if allow_any:
        return
    unexpected = [r for r in handler.records if not any(re.search(p, r.getMessage()) for p in patterns)]
    if unexpected:
        lines = "\n".join(f"  {r.levelname} {r.name}: {r.getMessage()[:300]}" for r in unexpected[:10])
        pytest.fail(f"{len(unexpected)} unexpected WARNING/ERROR log record(s) from our packages (declare the ones "
                    f"the test means with @pytest.mark.expect_log(pattern)):\n{lines}", pytrace=False)

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


@pytest.fixture(scope="session")
def momot_dir():
    from console.paths import momot_dir as find

    path = find()
    if path is None:
        pytest.skip("real images not available: ../shared/data/momot is absent")
    return path
