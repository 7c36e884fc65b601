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
    with pytest.raises(ValueError, match="norm"):
        frames.rotation_from_quat([[0, 0, 0, 1], [0, 0, 0, 0]])
    with pytest.raises(ValueError, match="norm"):
        frames.rotation_from_quat([0, 0, np.nan, 1])


def _random_rotations(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = [frames.rotation_from_rotvec(rng.normal(size=3) * 1.5) for _ in range(n)]
    # every branch of Shepperd's method, and angles of pi (where q and -q are both near w = 0)
    out += [frames.rotation_from_rotvec(np.array(a) * math.pi) for a in ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
    out += [np.diag([1.0, -1.0, -1.0]) @ frames.rotation_from_rotvec([0.1, 0.0, 0.0])]
    return np.stack(out)


def test_a_batch_converts_as_one_matrix_at_a_time() -> None:
    """The batch path (scipy) and the single-matrix path (closed form) are one conversion: equal to rounding,
    ``qw >= 0`` both, and back to the same matrices."""
    R = _random_rotations(200)
    q = frames.quat_from_rotation(R)
    assert q.shape == (len(R), 4)
    single = np.stack([frames.quat_from_rotation(r) for r in R])
    w_zero = np.abs(q[:, 3]) < 1e-9  # at pi the sign is free: compare up to it
    assert np.allclose(q[~w_zero], single[~w_zero], atol=1e-12)
    assert np.allclose(np.abs(q[w_zero]), np.abs(single[w_zero]), atol=1e-12)
    assert np.all(q[:, 3] >= 0) and np.all(single[:, 3] >= 0)
    assert np.allclose(frames.rotation_from_quat(q), R, atol=1e-12)
    assert np.allclose(np.stack([frames.rotation_from_quat(x) for x in q]), R, atol=1e-12)
    assert frames.quat_from_rotation(R.reshape(2, -1, 3, 3)[:, :3]).shape == (2, 3, 4)
    assert frames.quat_from_rotation(np.zeros((0, 3, 3))).shape == (0, 4)
    with pytest.raises(ValueError, match="3, 3"):
        frames.quat_from_rotation(np.eye(4))


def test_pose_from_quat_on_a_batch() -> None:
    R = _random_rotations(10)
    t = np.arange(len(R) * 3, dtype=float).reshape(-1, 3)
    T = frames.pose_from_quat(t, frames.quat_from_rotation(R))
    assert T.shape == (len(R), 4, 4)
    assert np.allclose(T[:, :3, :3], R, atol=1e-12) and np.allclose(T[:, :3, 3], t)
    assert np.all(T[:, 3] == (0, 0, 0, 1))


def test_slerp_on_a_batch_matches_one_pair_at_a_time() -> None:
    rng = np.random.default_rng(3)
    q0 = frames.quat_from_rotation(_random_rotations(30, seed=4))
    q1 = frames.quat_from_rotation(_random_rotations(30, seed=5))
    q1[0] = q0[0]  # identical: the nlerp branch
    q1[1] = -q0[1]  # the same rotation, the other sign: shortest path is no motion
    u = rng.uniform(size=len(q0))
    batch = frames.slerp(q0, q1, u)
    for k in range(len(q0)):
        assert np.allclose(batch[k], frames.slerp(q0[k], q1[k], float(u[k])), atol=1e-12)
    assert np.allclose(np.abs(batch[1]), np.abs(q0[1]), atol=1e-12)


def test_slerp_is_uniform_in_angle() -> None:
    """Halfway in u is halfway in angle, also for a large turn (nlerp is not: it lags towards the middle)."""
    q0 = frames.quat_from_rotvec([0.0, 0.0, 0.0])
    q1 = frames.quat_from_rotvec([0.0, 0.0, 2.0])
    for u in (0.1, 0.25, 0.5, 0.9):
        assert np.allclose(frames.rotvec_from_quat(frames.slerp(q0, q1, u)), [0, 0, 2.0 * u], atol=1e-12)


def test_interpolate_pose_on_a_batch() -> None:
    A = frames.transform(frames.rotation_from_rotvec([0, 0, 0.0]), [0, 0, 0])
    B = frames.transform(frames.rotation_from_rotvec([0, 0, 0.8]), [10, -4, 2])
    u = np.array([0.0, 0.25, 1.0])
    M = frames.interpolate_pose(np.stack([A] * 3), np.stack([B] * 3), u)
    assert M.shape == (3, 4, 4)
    for k in range(3):
        assert np.allclose(M[k], frames.interpolate_pose(A, B, float(u[k])), atol=1e-12)
    assert np.allclose(M[1, :3, 3], [2.5, -1.0, 0.5])


def test_rotation_from_tilt_deg_turns_about_x_then_y_then_z() -> None:
    assert np.allclose(frames.rotation_from_tilt_deg((0, 0, 0)), np.eye(3))
    tilt = (10.0, -5.0, 30.0)
    want = (frames.rotation_from_rotvec([0, 0, math.radians(30)]) @ frames.rotation_from_rotvec(
        [0, math.radians(-5), 0]) @ frames.rotation_from_rotvec([math.radians(10), 0, 0]))
    assert np.allclose(frames.rotation_from_tilt_deg(tilt), want, atol=1e-12)


def test_the_pixel_to_probe_mapping() -> None:
    """Column (cols - 1) / 2 is on z_E, row 0 on the face; probe_from_pixel is the same map as a matrix."""
    assert frames.centre_col(5) == 2.0 and frames.centre_col(4) == 1.5
    assert np.allclose(frames.lateral_mm([0, 2, 4], 5, 0.1), [-0.2, 0.0, 0.2])
    S = frames.probe_from_pixel(5, 0.2, 0.1)
    col, row = 4.0, 3.0
    assert np.allclose(S @ [col, row, 0.0, 1.0], [frames.lateral_mm(col, 5, 0.1), 0.0, row * 0.2, 1.0])


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 1e-3, 0.3, 1.5, 3.0, math.pi - 1e-6, math.pi])
def test_rotation_angle_is_accurate_at_every_angle(angle: float) -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = frames.rotation_from_rotvec(axis * angle)
    assert frames.rotation_angle(R) == pytest.approx(angle, abs=1e-12 if angle < 1e-3 else 1e-9)
