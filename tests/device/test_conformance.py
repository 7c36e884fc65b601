"""``device.conformance``: the check passes on the simulated device and names the clause a broken one breaks."""

from __future__ import annotations

import pytest

from device.conformance import CLAUSES, CheckLimits, DeviceCheck
from device.sim.firmware import VIOLATIONS, FirmwareConfig
from device.sim.robot import SimRobot, SimRobotConfig

# The test machines are small and shared: host-side latencies get twice the clause's limit.
LOADED = CheckLimits(latency_slack=2.0)


def test_the_simulated_device_passes_every_clause() -> None:
    """C1..C21 on the simulated firmware in its own process, as a board is."""
    config = SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=2), separate_process=True)
    with SimRobot(config) as sim:
        verdicts = DeviceCheck(sim.port, limits=LOADED).run()
    assert [v.clause for v in verdicts] == list(CLAUSES)
    failed = [v.line() for v in verdicts if not v.passed]
    assert not failed, "\n".join(failed)


# Each violation breaks one clause; three devices carry three each (they do not touch each other's clauses),
# to keep the test short.
BROKEN = [
    ({"violations": ("moves-after-bad-version", "no-joint-limits", "answers-device-types")}, ["C3", "C10", "C19"]),
    ({"violations": ("no-hello-needed", "no-clip", "estop-not-held")}, ["C4", "C8", "C14"]),
    ({"violations": ("bad-crc", "never-host-lost"), "telemetry_hz": 120.0}, ["C1", "C13", "C6"]),
]


def test_every_violation_is_tested() -> None:
    assert {v for kw, _ in BROKEN for v in kw.get("violations", ())} == set(VIOLATIONS)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("firmware", "clauses"), BROKEN, ids=["-".join(c) for _, c in BROKEN])
@pytest.mark.expect_log(r"HELLO for protocol v\d+ refused", r"setpoint \d+ refused: no platform pose",
                        r"true pose unavailable")
def test_a_broken_device_fails_the_clauses_it_breaks(firmware: dict[str, object], clauses: list[str]) -> None:
    config = SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=3, **firmware))  # type: ignore[arg-type]
    with SimRobot(config) as sim:
        verdicts = DeviceCheck(sim.port, limits=LOADED, only=clauses).run()
    assert sorted(v.clause for v in verdicts) == sorted(clauses)
    for v in verdicts:
        assert v.passed is False, v.line()
        assert v.seen and "not checked" not in v.seen, v.line()


@pytest.mark.expect_log(r"HELLO for protocol v\d+ refused")
def test_the_same_clause_passes_on_a_sound_device() -> None:
    """The only= runs above fail because of the violation, not because of the subset: C3 and C13 pass alone."""
    with SimRobot(SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=3))) as sim:
        verdicts = DeviceCheck(sim.port, limits=LOADED, only=["C3", "C13"]).run()
    assert sorted(v.clause for v in verdicts) == ["C13", "C3"]  # not vacuously true of an empty list
    assert all(v.passed is True for v in verdicts), [v.line() for v in verdicts]


def test_no_device_on_the_port_fails_every_clause_with_the_reason(tmp_path: object) -> None:
    verdicts = DeviceCheck("/nonexistent/tty").run()
    assert all(v.passed is False and "cannot open /nonexistent/tty" in v.seen for v in verdicts)


def test_an_unknown_clause_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown clause C99"):
        DeviceCheck("/dev/null", only=["C99"])


def test_a_1_0_device_is_not_held_to_what_1_1_added() -> None:
    """docs/protocol.md section 8, *Versions*: on a device that answers v1.0, C4 and C12 (the bits 1.1 added)
    are SKIP, "not required of a v1.0 device", not FAIL, and C13 passes without the session's end."""
    config = SimRobotConfig(subject=None, firmware=FirmwareConfig(seed=4, protocol_minor=0))
    with SimRobot(config) as sim:
        verdicts = {v.clause: v for v in DeviceCheck(sim.port, limits=LOADED, only=["C4", "C12", "C13", "C5"]).run()}
    for clause in ("C4", "C12"):
        assert verdicts[clause].passed is None and "not required of a v1.0 device" in verdicts[clause].seen, \
            verdicts[clause].line()
    assert verdicts["C13"].passed is True and verdicts["C5"].passed is True, [v.line() for v in verdicts.values()]
