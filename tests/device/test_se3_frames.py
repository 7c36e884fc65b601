"""SE(3) helpers of device.frames: round trips, SLERP, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device import frames

SETTINGS = settings(derandomize=True, deadline=None, max_examples=200)
angle_vec = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
trans_vec = st.lists(st.floats(-500.0, 500.0), min_size=3, max_size=3).map(np.array)


@SETTINGS
@given(angle_vec)
def test_rotvec_rotation_round_trip(w: np.ndarray) -> None:
    R = frames.rotation_from_rotvec(w)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    R2 = frames.rotation_from_rotvec(frames.rotvec_from_rotation(R))
    assert np.allclose(R, R2, atol=1e-10)


@SETTINGS
@given(angle_vec)
def test_quaternion_round_trip_scalar_last(w: np.ndarray) -> None:
    q = frames.quat_from_rotvec(w)
    R = frames.rotation_from_quat(q)
    assert np.allclose(R, frames.rotation_from_rotvec(w), atol=1e-10)
    q2 = frames.quat_from_rotation(R)
    assert np.allclose(q2, q if q[3] >= 0 else -q, atol=1e-10)


def test_quaternion_is_scalar_last() -> None:
    q = frames.quat_from_rotvec([0.0, 0.0, math.pi / 2])
    assert np.allclose(q, [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    assert np.allclose(frames.rotation_from_quat([0, 0, 0, 1]), np.eye(3))


@SETTINGS
@given(trans_vec, angle_vec)
def test_invert_and_pose_vector(t: np.ndarray, w: np.ndarray) -> None:
    T = frames.transform(frames.rotation_from_rotvec(w), t)
    assert np.allclose(frames.invert(T) @ T, np.eye(4), atol=1e-9)
    v = frames.vector_from_pose(T)
    assert np.allclose(frames.pose_from_vector(v), T, atol=1e-9)


@SETTINGS
@given(angle_vec, angle_vec, st.floats(0.0, 1.0))
def test_slerp_endpoints_and_constant_speed(w0: np.ndarray, w1: np.ndarray, u: float) -> None:
    q0, q1 = frames.quat_from_rotvec(w0), frames.quat_from_rotvec(w1)
    assert frames.rotation_angle(frames.rotation_from_quat(frames.slerp(q0, q1, 0.0)).T
                                 @ frames.rotation_from_quat(q0)) < 1e-7
    assert frames.rotation_angle(frames.rotation_from_quat(frames.slerp(q0, q1, 1.0)).T
                                 @ frames.rotation_from_quat(q1)) < 1e-7
    R0, R1 = frames.rotation_from_quat(q0), frames.rotation_from_quat(q1)
    Ru = frames.rotation_from_quat(frames.slerp(q0, q1, u))
    total = frames.rotation_angle(R0.T @ R1)
    assert frames.rotation_angle(R0.T @ Ru) == pytest.approx(u * total, abs=1e-6)


def test_slerp_midpoint_about_one_axis() -> None:
    q0 = frames.quat_from_rotvec([0, 0, 0])
    q1 = frames.quat_from_rotvec([0, 0, 1.0])
    assert np.allclose(frames.rotvec_from_quat(frames.slerp(q0, q1, 0.5)), [0, 0, 0.5], atol=1e-12)


def test_probe_frame_is_translation_along_z() -> None:
    T = frames.platform_from_probe(60.0)
    assert np.allclose(T, frames.translation(0, 0, 60.0))
    assert frames.pose_error(T, frames.translation(0, 0, 61.0)) == pytest.approx((1.0, 0.0))


@pytest.mark.parametrize(
    ("matrix", "match"),
    [
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([1.0, 1.0, 1.0, 2.0]), "last row"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "proper rotation"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "proper rotation"),
    ],
)
def test_as_transform_rejects_bad_matrices(matrix: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        frames.as_transform(matrix, name="pose")


def test_rotation_from_quat_rejects_zero() -> None:
    with pytest.raises(ValueError, match="norm"):
        frames.rotation_from_quat([0, 0, 0, 0])


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 1e-3, 0.3, 1.5, 3.0, math.pi - 1e-6, math.pi])
def test_rotation_angle_is_accurate_at_every_angle(angle: float) -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = frames.rotation_from_rotvec(axis * angle)
    assert frames.rotation_angle(R) == pytest.approx(angle, abs=1e-12 if angle < 1e-3 else 1e-9)
