"""A stop during the analysis keeps the finished scan: reset returns to ANALYZE, or REVIEW when it is done."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from console.inputs import Action
from console.session import Session, State
from device.control import ScanPhase


class _Quiet:
    """A streamer (or anything) whose every method does nothing."""

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: None


class _Robot(_Quiet):
    lost = False

    def state(self) -> Any:
        return SimpleNamespace(base_from_probe=np.eye(4), force_n=5.0)


def _session(gate: threading.Event) -> Session:
    def analyse(record: Any) -> dict[str, str]:
        gate.wait(5.0)
        return {"ok": "yes"}

    s = Session(_Robot(), _Quiet(), None, _Quiet(), mm_per_col=0.08, on_scan_done=analyse)  # type: ignore[arg-type]
    s.sm.go(State.TELEOP, "test")
    s.sm.go(State.AUTO_SCAN, "test")
    s.scan = SimpleNamespace(phase=ScanPhase.DONE)  # type: ignore[assignment]
    s._finish_scan()
    assert s.state in (State.ANALYZE, State.REVIEW)  # REVIEW at once if the analysis is quick
    return s


def _wait(pred: Any, timeout_s: float = 3.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.01)
    return False


@pytest.mark.expect_log(r"FAULT: link lost")
def test_fault_while_analysing_then_reset_goes_back_to_analyze_then_review() -> None:
    gate = threading.Event()
    s = _session(gate)
    s._fault("link lost")
    assert s.state is State.FAULT
    s._handle(Action.RESET)
    assert s.state is State.ANALYZE
    gate.set()
    assert _wait(lambda: s.state is State.REVIEW)
    assert s.analysis_summary == {"ok": "yes"}


@pytest.mark.expect_log(r"FAULT: link lost")
def test_fault_after_the_analysis_finished_resets_to_review_and_a_new_scan_clears_it() -> None:
    gate = threading.Event()
    gate.set()
    s = _session(gate)
    assert _wait(lambda: s.state is State.REVIEW)
    s._fault("link lost")
    s._handle(Action.RESET)
    assert s.state is State.REVIEW
    s._handle(Action.START_SCAN)  # from REVIEW: back to teleoperation for a new scan
    assert s.state is State.TELEOP
    s._fault("link lost")
    s._handle(Action.RESET)
    assert s.state is State.TELEOP
