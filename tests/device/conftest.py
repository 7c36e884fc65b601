"""Fixtures for the device tests: a kinematics model, a simulated robot on a pty and a connected robot."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from device.kinematics import Kinematics
from device.serial import SerialRobot
from device.sim.firmware import FirmwareConfig
from device.sim.robot import SimRobot, SimRobotConfig


class FlatSkin:
    """A flat elastic surface at ``skin_z_mm`` in B: force grows exponentially with indentation (fake neck)."""

    def __init__(self, skin_z_mm: float, *, k_n: float = 2.0, d0_mm: float = 3.0) -> None:
        self.skin_z_mm = skin_z_mm
        self.k_n = k_n
        self.d0_mm = d0_mm

    def force_n(self, base_from_probe: np.ndarray, t_s: float) -> float:
        d = float(base_from_probe[2, 3]) - self.skin_z_mm
        return 0.0 if d <= 0 else self.k_n * (np.exp(d / self.d0_mm) - 1.0)


@pytest.fixture
def kin() -> Kinematics:
    return Kinematics()


@pytest.fixture
def skin() -> FlatSkin:
    home_z = Kinematics().home_base_from_probe[2, 3]
    return FlatSkin(home_z - 5.0)  # 5 mm indentation at home: ~8 N, like the simulated neck


@pytest.fixture
def sim(skin: FlatSkin) -> Iterator[SimRobot]:
    """A simulated robot without the neck (fast), pressing on a flat elastic skin."""
    with SimRobot(SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=1)), contact=skin) as s:
        yield s


@pytest.fixture
def robot(sim: SimRobot) -> Iterator[SerialRobot]:
    """A robot on the simulated device with a 0.3 s watchdog.

    The machines these tests run on are shared and small: under full CPU load a Python process can stall for
    ~100 ms, which the default 100 ms watchdog rightly calls a lost robot. Tests of other behaviour use this
    tolerant robot; the watchdog's own tests use ``strict_robot`` (the defaults).
    """
    with SerialRobot(sim.serial_config(watchdog_s=0.3, write_timeout_s=0.5)) as r:
        yield r


@pytest.fixture
def strict_robot(sim: SimRobot) -> Iterator[SerialRobot]:
    """A robot with the default configuration (100 ms watchdog)."""
    with SerialRobot(sim.serial_config()) as r:
        yield r


@pytest.fixture
def wait_until() -> Callable[..., bool]:
    def _wait(predicate: Callable[[], bool], timeout_s: float = 2.0, period_s: float = 0.005) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(period_s)
        return bool(predicate())

    return _wait
