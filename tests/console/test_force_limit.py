"""The host's force limit has one default (``device.safety.DEFAULT_FORCE_LIMIT_N``): the envelope enforces it,
the session passes it on and the HUD draws it."""

from __future__ import annotations

import inspect

from console.hud import HudModel
from console.session import Session
from device.safety import DEFAULT_FORCE_LIMIT_N, SafetyLimits


def test_one_force_limit_default() -> None:
    assert SafetyLimits().force_limit_n == DEFAULT_FORCE_LIMIT_N
    assert inspect.signature(Session).parameters["force_limit_n"].default == DEFAULT_FORCE_LIMIT_N
    assert HudModel().force_limit_n == DEFAULT_FORCE_LIMIT_N
