"""Shared fixtures. Tests that need the real data in ../shared/data skip with a reason where it is absent."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


@pytest.fixture(scope="session")
def momot_dir():
    from console.paths import momot_dir as find

    path = find()
    if path is None:
        pytest.skip("real images not available: ../shared/data/momot is absent")
    return path
