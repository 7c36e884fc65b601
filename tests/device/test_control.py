"""Scan control (eq. 2 admittance, eq. 3 servo, linear sweep) and teleoperation integration, on models."""

from __future__ import annotations

import numpy as np
import pytest

from device.control import (
    AdmittanceConfig,
    ScanConfig,
    ScanController,
    ScanPhase,
    ServoConfig,
    TeleopCommand,
    TeleopController,
)


def _run(cfg: ScanConfig, *, stiffness_n_mm: float = 1.5, f0: float = 5.0, x_cca_px: float = 260.0,
         seconds: float = 12.0, lose_between: tuple[float, float] | None = None, hz: float = 100.0):
    ctl = ScanController(cfg, start_base_from_probe=np.eye(4), target_force_n=f0 + 1.0, x_desire_px=237.0,
                         mm_per_col=0.08)
    log = []
    for k in range(int(seconds * hz)):
        t = k / hz
        force = f0 + stiffness_n_mm * ctl.z + 0.3 * np.sin(2 * np.pi * 0.25 * t)  # breathing disturbance
        box_x = x_cca_px - ctl.x / 0.08  # the image moves opposite to the probe
        seen = not (lose_between and lose_between[0] <= t < lose_between[1])
        step = ctl.step(1 / hz, force_n=force, box_centre_x_px=box_x if seen else None)
        log.append((t, force, box_x, step.phase, step.offset_mm))
        if ctl.finished:
            break
    return ctl, log


def test_admittance_tracks_the_target_force_and_servo_centres_the_cca() -> None:
    ctl, log = _run(ScanConfig(speed_mm_s=4.0, length_mm=40.0))
    after = [r for r in log if r[0] > 2.0]
    force_err = np.array([r[1] - 6.0 for r in after])
    assert np.sqrt(np.mean(force_err**2)) < 0.2
    assert abs(log[-1][2] - 237.0) < 2.0  # centred within 2 px
    assert ctl.phase is ScanPhase.DONE and log[-1][4][1] == pytest.approx(40.0)


@pytest.mark.expect_log(r"scan paused: no CCA detected")
def test_scan_pauses_while_the_cca_is_lost_and_resumes() -> None:
    cfg = ScanConfig(lost_timeout_s=0.3, settle_s=0.5)
    _, log = _run(cfg, lose_between=(2.0, 4.0), seconds=4.5)
    phases = {round(t, 2): p for t, _, _, p, _ in log}
    assert phases[2.1] is ScanPhase.SCANNING
    assert phases[3.0] is ScanPhase.PAUSED_LOST
    y_at = {round(t, 2): off[1] for t, _, _, _, off in log}
    assert y_at[3.9] == pytest.approx(y_at[2.35], abs=1e-9)  # no progress along the neck while lost
    assert phases[4.4] is ScanPhase.SCANNING


def test_pause_resume_abort() -> None:
    ctl = ScanController(ScanConfig(settle_s=0.0), start_base_from_probe=np.eye(4), target_force_n=5.0,
                         x_desire_px=100.0, mm_per_col=0.1)
    ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    ctl.pause()
    y = ctl.y
    for _ in range(50):
        ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert ctl.phase is ScanPhase.PAUSED and ctl.y == y
    ctl.resume()
    ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert ctl.phase is ScanPhase.SCANNING and ctl.y > y
    ctl.abort()
    assert ctl.finished and ctl.phase is ScanPhase.ABORTED


def test_offsets_stay_within_their_limits() -> None:
    cfg = ScanConfig(admittance=AdmittanceConfig(max_offset_mm=2.0), servo=ServoConfig(max_offset_mm=1.0))
    ctl = ScanController(cfg, start_base_from_probe=np.eye(4), target_force_n=8.0, x_desire_px=0.0, mm_per_col=0.1)
    for _ in range(1000):
        ctl.step(0.01, force_n=0.0, box_centre_x_px=500.0)  # no contact and the CCA far to one side
    # Driven to the limits, and held there (<= alone holds for a controller that never moves).
    assert abs(ctl.z) == pytest.approx(2.0) and abs(ctl.x) == pytest.approx(1.0)


@pytest.mark.parametrize("make", [
    lambda: ScanConfig(speed_mm_s=0),
    lambda: ScanConfig(length_mm=500),
    lambda: AdmittanceConfig(mass=0),
    lambda: ServoConfig(gain_per_s=-1),
    lambda: ScanController(ScanConfig(), start_base_from_probe=np.eye(4), target_force_n=0.1, x_desire_px=0,
                           mm_per_col=0.1),
])
def test_bad_configuration_raises(make) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError):
        make()


def test_teleop_integrates_in_the_probe_frame_with_ramped_velocity() -> None:
    start = np.eye(4)
    start[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])  # probe rotated 90 degrees about z
    t = TeleopController(start, max_accel_mm_s2=1000.0)
    for _ in range(100):
        pose = t.step(0.01, TeleopCommand(vx_mm_s=2.0))
    # +x in the probe frame is +y in the base frame here.
    assert pose[1, 3] == pytest.approx(2.0, abs=0.05) and abs(pose[0, 3]) < 1e-9
    slow = TeleopController(np.eye(4), max_accel_mm_s2=10.0)
    p = slow.step(0.01, TeleopCommand(vz_mm_s=5.0))
    assert p[2, 3] == pytest.approx(10.0 * 0.01 * 0.01)  # the first step only reaches 0.1 mm/s


def test_a_held_scan_keeps_its_progress_and_resumes_from_the_measured_pose() -> None:
    """A lost link holds the scan (no step moves it); resuming takes the offsets of the pose the robot holds,
    settles with y_e fixed, then sweeps on from there."""
    start = np.eye(4)
    start[:3, 3] = (5.0, -15.0, 100.0)
    ctl = ScanController(ScanConfig(settle_s=0.0, speed_mm_s=4.0, length_mm=10.0), start_base_from_probe=start,
                         target_force_n=5.0, x_desire_px=100.0, mm_per_col=0.1)
    for _ in range(100):  # 1 s: 4 mm along y_e
        ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert ctl.y == pytest.approx(4.0, abs=0.05)
    ctl.hold()
    held = ctl.step(0.01, force_n=3.0, box_centre_x_px=100.0)
    assert ctl.held and held.phase is ScanPhase.PAUSED_LINK and held.offset_mm[1] == pytest.approx(ctl.y)
    before = (ctl.x, ctl.y, ctl.z, ctl.elapsed_s)
    for _ in range(30):
        ctl.step(0.01, force_n=3.0, box_centre_x_px=120.0)
    assert (ctl.x, ctl.y, ctl.z, ctl.elapsed_s) == before and not ctl.finished
    # The robot stopped 0.4 mm short of the host's last setpoint (those into the dead cable never arrived).
    measured = start @ np.array([[1, 0, 0, 0.0], [0, 1, 0, 3.6], [0, 0, 1, 0.2], [0, 0, 0, 1]])
    assert ctl.offsets_of(measured) == pytest.approx((0.0, 3.6, 0.2))
    x, y, z = ctl.resume_from(measured, settle_s=0.5)
    assert (x, y, z) == pytest.approx((0.0, 3.6, 0.2)) and not ctl.held
    first = ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert first.phase is ScanPhase.RESUMING
    assert np.allclose(first.base_from_probe, measured, atol=1e-6)  # the first setpoint is where it is
    for _ in range(45):
        ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert ctl.phase is ScanPhase.RESUMING and ctl.y == pytest.approx(3.6)
    for _ in range(10):
        ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert ctl.phase is ScanPhase.SCANNING and ctl.y > 3.6
    while not ctl.finished:
        ctl.step(0.01, force_n=5.0, box_centre_x_px=100.0)
    assert ctl.phase is ScanPhase.DONE and ctl.y == pytest.approx(10.0)


def test_an_aborted_held_scan_is_finished() -> None:
    ctl = ScanController(ScanConfig(), start_base_from_probe=np.eye(4), target_force_n=5.0, x_desire_px=100.0,
                         mm_per_col=0.1)
    ctl.hold()
    ctl.abort()
    assert ctl.finished and not ctl.held and ctl.phase is ScanPhase.ABORTED
