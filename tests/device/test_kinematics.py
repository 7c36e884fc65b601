"""6-RSU kinematics: the required workspace, IK/FK round trips, IMU-seeded FK, unreachable and singular poses."""

from __future__ import annotations

import itertools
import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device import frames
from device.base import ForwardKinematicsError, SingularPoseError, UnreachablePoseError
from device.kinematics import FKConfig, Geometry, Kinematics, paired_angles_deg, probe_offset

SETTINGS = settings(derandomize=True, deadline=None, max_examples=150)
TILT = math.radians(10.0)
BOX_LO = np.array([-10.0, -25.0, -10.0, -TILT, -TILT, -TILT])
BOX_HI = -BOX_LO

workspace_offsets = st.tuples(*[st.floats(float(lo), float(hi)) for lo, hi in zip(BOX_LO, BOX_HI, strict=True)]).map(
    np.array
)


def _platform_pose(kin: Kinematics, offset: np.ndarray) -> np.ndarray:
    return probe_offset(kin.home_base_from_probe, offset) @ kin.probe_from_platform


def test_home_pose_is_a_translation_along_z(kin: Kinematics) -> None:
    T = kin.home_base_from_probe
    assert np.allclose(T[:3, :3], np.eye(3))
    assert np.allclose(T[:3, 3], [0.0, 0.0, kin.geometry.home_height_mm + kin.geometry.probe_length_mm])
    assert np.allclose(kin.home_base_from_platform @ kin.platform_from_probe, T)
    assert np.all(np.abs(kin.home_motor_angles_rad) < math.radians(30))


def test_default_geometry_reaches_the_required_workspace_in_combination(kin: Kinematics) -> None:
    """Every corner of ±10 mm x_E, ±25 mm y_E, ±10 mm z_E, ±10° about each axis, and the axis extremes."""
    corners = list(itertools.product(*zip(BOX_LO, BOX_HI, strict=True)))
    axes = []
    for i in range(6):
        for s in (BOX_LO[i], BOX_HI[i]):
            v = np.zeros(6)
            v[i] = s
            axes.append(v)
    worst = 0.0
    for offset in [np.array(c) for c in corners] + axes:
        T = _platform_pose(kin, offset)
        detail = kin.inverse_detail(T)  # raises if unreachable
        worst = max(worst, kin.condition(T, detail.motor_angles_rad))
        assert np.all(np.minimum(detail.transmission_deg, 180 - detail.transmission_deg) >= 15.0)
    assert worst < 20.0, f"workspace is poorly conditioned (condition {worst:.1f})"


@SETTINGS
@given(workspace_offsets)
def test_fk_of_ik_returns_the_pose(offset: np.ndarray) -> None:
    kin = Kinematics()
    T = _platform_pose(kin, offset)
    angles = kin.inverse(T)
    fk = kin.forward(angles, seed_base_from_platform=kin.home_base_from_platform)
    dt, dr = frames.pose_error(T, fk.base_from_platform)
    assert dt < 1e-6 and dr < 1e-6
    assert fk.residual_mm < 1e-6
    assert np.allclose(fk.base_from_probe, fk.base_from_platform @ kin.platform_from_probe)
    # IK of the FK pose gives the motor angles back.
    assert np.allclose(kin.inverse(fk.base_from_platform), angles, atol=1e-9)


@SETTINGS
@given(workspace_offsets, st.integers(0, 2**31 - 1))
def test_fk_converges_with_realistic_imu_noise(offset: np.ndarray, seed: int) -> None:
    """IMU with 0.3° bias and 0.5° noise: the seed and prior help, and never bias the exact answer."""
    kin = Kinematics()
    rng = np.random.default_rng(seed)
    T = _platform_pose(kin, offset)
    angles = kin.inverse(T)
    err = frames.rotation_from_rotvec(rng.normal(0.0, math.radians(0.5), 3) + math.radians(0.3))
    q = frames.quat_from_rotation(err @ T[:3, :3])
    fk = kin.forward(angles, imu_quat_xyzw=q, seed_base_from_platform=kin.home_base_from_platform)
    dt, dr = frames.pose_error(T, fk.base_from_platform)
    assert dt < 1e-6 and dr < 1e-6
    assert fk.imu_disagreement_rad is not None and fk.imu_disagreement_rad < math.radians(5)


def test_fk_with_quantised_encoders_is_accurate_to_their_resolution(kin: Kinematics) -> None:
    rng = np.random.default_rng(7)
    step = 2 * math.pi / 16384
    worst_t = worst_r = 0.0
    for _ in range(100):
        T = _platform_pose(kin, rng.uniform(BOX_LO, BOX_HI))
        angles = np.round(kin.inverse(T) / step) * step
        q = frames.quat_from_rotation(frames.rotation_from_rotvec(rng.normal(0, 0.002, 3)) @ T[:3, :3])
        fk = kin.forward(angles, imu_quat_xyzw=q)
        dt, dr = frames.pose_error(T, fk.base_from_platform)
        worst_t, worst_r = max(worst_t, dt), max(worst_r, dr)
    assert worst_t < 0.05 and worst_r < 1e-3


def test_imu_picks_the_right_solution_from_a_bad_seed(kin: Kinematics) -> None:
    """Seeded 40° away (another basin), the IMU orientation brings FK back to the true pose."""
    T = _platform_pose(kin, np.array([5.0, -20.0, 5.0, 0.1, -0.1, 0.15]))
    angles = kin.inverse(T)
    bad_seed = T @ frames.transform(frames.rotation_from_rotvec([0.0, 0.0, math.radians(40)]))
    bad_seed[2, 3] -= 30.0
    fk = kin.forward(angles, imu_quat_xyzw=frames.quat_from_rotation(T[:3, :3]), seed_base_from_platform=bad_seed)
    dt, dr = frames.pose_error(T, fk.base_from_platform)
    assert dt < 1e-6 and dr < 1e-6


def test_fk_tracks_from_the_last_solution(kin: Kinematics) -> None:
    kin.reset_seed()
    iterations = []
    for y in np.linspace(-25, 25, 51):
        T = _platform_pose(kin, np.array([0.0, y, 0.0, 0.0, 0.0, 0.0]))
        fk = kin.forward(kin.inverse(T))
        iterations.append(fk.iterations)
        assert frames.pose_error(T, fk.base_from_platform)[0] < 1e-6
    assert max(iterations[1:]) <= 4  # 1 mm steps: Newton from the last pose converges in a few steps


far_outside = st.tuples(
    workspace_offsets,
    st.integers(0, 5),
    st.sampled_from([-1.0, 1.0]),
    st.floats(1.0, 2.5),
)
FAR = np.array([80.0, 100.0, 60.0, 0.9, 0.9, 1.5])


@SETTINGS
@given(far_outside)
def test_unreachable_poses_always_raise_naming_the_leg(case: tuple[np.ndarray, int, float, float]) -> None:
    offset, axis, sign, scale = case
    v = offset.copy()
    v[axis] = sign * FAR[axis] * (scale if axis < 3 else min(scale, 3.0 / FAR[axis]))
    kin = Kinematics()
    with pytest.raises(UnreachablePoseError) as info:
        kin.inverse_probe(probe_offset(kin.home_base_from_probe, v))
    assert info.value.leg in range(6)
    assert f"leg {info.value.leg}" in str(info.value)
    assert info.value.reason in {"rod cannot reach", "motor limit", "near singular", "joint range"}


@pytest.mark.parametrize(
    ("offset", "reason"),
    [
        ((0, 0, 200, 0, 0, 0), "rod cannot reach"),
        ((0, 75, 0, 0, 0, 0), "motor limit"),
        ((0, 0, -30, 0, 0, 0), "near singular"),
        ((0, 0, 0, 0.7, 0, 0), "joint range"),
    ],
)
def test_each_unreachable_reason(kin: Kinematics, offset: tuple[float, ...], reason: str) -> None:
    with pytest.raises(UnreachablePoseError) as info:
        kin.inverse_probe(probe_offset(kin.home_base_from_probe, np.array(offset, dtype=float)))
    assert info.value.reason == reason
    assert "leg" in str(info.value)


def test_bad_pose_matrix_raises(kin: Kinematics) -> None:
    with pytest.raises(UnreachablePoseError, match="4x4"):
        kin.inverse(np.eye(3))


def test_singular_geometry_is_detected() -> None:
    """Platform joints straight above their motors: legs exert no moment about z, a singular mechanism."""
    g = Geometry(platform_angles_deg=Geometry().base_angles_deg)
    kin = Kinematics(g)
    with pytest.raises(SingularPoseError, match="singular"):
        kin.forward(kin.home_motor_angles_rad)


@pytest.mark.expect_log(r"near a singular configuration")
def test_near_singular_pose_is_flagged_and_warned(caplog: pytest.LogCaptureFixture) -> None:
    base = Geometry().base_angles_deg
    g = Geometry(platform_angles_deg=paired_angles_deg((90.0, 210.0, 330.0), 20.2))
    assert g.base_angles_deg == base
    kin = Kinematics(g, FKConfig(condition_warn=200.0))
    with caplog.at_level(logging.WARNING, logger="device.kinematics"):
        fk = kin.forward(kin.home_motor_angles_rad)
        fk2 = kin.forward(kin.home_motor_angles_rad)
    assert fk.near_singular and fk.condition > 200.0 and fk2.near_singular
    warnings = [r for r in caplog.records if "singular" in r.getMessage()]
    assert len(warnings) == 1  # entering the region warns once, not per sample
    assert not Kinematics().forward(Kinematics().home_motor_angles_rad).near_singular


def test_fk_rejects_impossible_or_corrupt_angles(kin: Kinematics) -> None:
    with pytest.raises(ForwardKinematicsError):
        kin.forward(np.array([1.4, -1.4, 1.4, -1.4, 1.4, -1.4]) * 1.1)
    with pytest.raises(ForwardKinematicsError, match="finite"):
        kin.forward(np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0]))
    with pytest.raises(ForwardKinematicsError):
        kin.forward(np.zeros(5))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"crank_mm": 0.0}, "crank_mm"),
        ({"rod_mm": -1.0}, "rod_mm"),
        ({"rod_mm": 30.0}, "longer than crank"),
        ({"base_angles_deg": (0.0, 1.0)}, "6 finite angles"),
        ({"motor_min_rad": 1.0, "motor_max_rad": 0.5}, "below motor_max_rad"),
        ({"probe_length_mm": -5.0}, "probe_length_mm"),
        ({"min_transmission_deg": 95.0}, "min_transmission_deg"),
        ({"max_joint_deflection_deg": 0.0}, "max_joint_deflection_deg"),
    ],
)
def test_bad_geometry_raises(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Geometry(**kwargs)  # type: ignore[arg-type]


def test_unreachable_home_is_a_config_error() -> None:
    with pytest.raises(ValueError, match="home_height_mm"):
        Kinematics(Geometry(home_height_mm=400.0))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"max_iterations": 0}, "max_iterations"),
        ({"imu_weight_mm_per_rad": -1.0}, "imu_weight"),
        ({"condition_warn": 1e6}, "condition_warn"),
    ],
)
def test_bad_fk_config_raises(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FKConfig(**kwargs)  # type: ignore[arg-type]


def _numpy_newton(kin: Kinematics, T: np.ndarray, tips: np.ndarray, max_iterations: int):  # type: ignore[no-untyped-def]
    """The tracking path as it was written in numpy before it was compiled (device/kinematics_kernel.py)."""
    from device.kinematics import _retract

    f, J = kin._residuals_jacobian(T, tips)
    it = 0
    while it < max_iterations and float(np.max(np.abs(f))) >= kin.fk_config.tolerance_mm:
        step = -np.linalg.solve(J, f)
        if not np.all(np.isfinite(step)) or float(np.max(np.abs(step))) > 50.0:
            break
        T = _retract(T, step)
        f, J = kin._residuals_jacobian(T, tips)
        it += 1
    return T, f, J, it


@SETTINGS
@given(workspace_offsets, workspace_offsets)
def test_compiled_tracking_path_agrees_with_numpy(offset: np.ndarray, seed_offset: np.ndarray) -> None:
    """Newton, the crank tips and the condition number, compiled, give the numpy arithmetic's pose to rounding."""
    from device import kinematics_kernel

    kin = Kinematics()
    T = _platform_pose(kin, offset)
    seed = _platform_pose(kin, 0.2 * seed_offset + 0.8 * offset)
    angles = kin.inverse(T)
    tips = kinematics_kernel.crank_tips(angles, kin._b, kin._r, float(kin._a))
    np.testing.assert_allclose(tips, kin.crank_tips(angles), rtol=0, atol=1e-12)
    T1, f1, J1, it1 = kin._newton(seed, tips, 6)
    T0, f0, J0, it0 = _numpy_newton(kin, seed, tips, 6)
    assert it1 == it0
    np.testing.assert_allclose(T1, T0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(J1, J0, rtol=0, atol=1e-9)
    assert np.max(np.abs(f1)) < 1e-9 and np.max(np.abs(f0)) < 1e-9
    Js = J0.copy()
    Js[:, 3:] /= kin.geometry.platform_radius_mm
    s = np.linalg.svd(Js, compute_uv=False)
    assert kin._condition(J1) == pytest.approx(s[0] / s[-1], rel=1e-9)


def test_compiled_newton_stops_on_a_singular_jacobian() -> None:
    """A Jacobian with an exactly zero pivot is no step (numpy raised LinAlgError there): the seed comes back."""
    from device import kinematics_kernel

    J = np.zeros((6, 6))
    step = np.empty(6)
    assert not kinematics_kernel._solve6(J, np.ones(6), step)
    J = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])[[1, 0, 2, 3, 4, 5]]  # a permutation: pivoting needed
    assert kinematics_kernel._solve6(J, np.ones(6), step)
    np.testing.assert_allclose(step, -np.linalg.solve(J, np.ones(6)), rtol=1e-15)
