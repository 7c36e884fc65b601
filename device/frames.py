"""Coordinate frames of the probe robot and SE(3) helpers.

This is the one place where every frame's unit, origin and axes are defined; everything else refers here.

Units
-----
Lengths in millimetres (mm), angles in radians (rad), time in seconds (s), forces in newtons (N).
Rigid transforms are 4x4 ``float64`` numpy arrays named ``a_from_b``: ``a_from_b @ p_b`` maps homogeneous
coordinates of a point given in frame b into frame a, so ``a_from_c = a_from_b @ b_from_c``.

Frames
------
B, base
    Fixed to the static platform. Origin at the centre of the plane through the six motor (crank) axes.
    ``z_B`` points from the static platform toward the patient, i.e. "down" into the neck; ``y_B`` is the scan
    axis along the neck; ``x_B`` runs across the neck; right-handed.
P, platform
    Fixed to the moving platform. Origin at the centre of the plane through the six platform joints; axes
    parallel to B's when the robot is at home. ``base_from_platform`` is computed from the motor angles
    (forward kinematics, ``device.kinematics``) with the IMU orientation as a prior.
E, probe end
    Fixed to the probe tip, on the skin: P translated by ``probe_length_mm`` along ``z_P``
    (``platform_from_probe``, a constant). The B-mode image lies in E's x-z plane, ``z_E`` pointing into
    tissue (image rows, axial) and ``x_E`` across the image (image columns, lateral); ``y_E`` is the
    out-of-plane (elevational) axis, the direction of a sweep. Eq. (1) of the paper:
    ``base_from_probe = base_from_platform @ platform_from_probe``.
    At home, ``base_from_probe`` is the pure translation ``(0, 0, home_z_E)``.
Image
    Pixel (row, col) = (axial, lateral), pixel centres at integer indices. Pixel (row, col) lies in E at
    ``x_E = (col - (cols - 1) / 2) * mm_per_col``, ``y_E = 0``, ``z_E = row * mm_per_row``: the image's origin is
    on the probe's face and its centre column on ``z_E`` (``centre_col``, ``lateral_mm``, ``probe_from_pixel``
    below, the one implementation of it); the spacing belongs to the image source (``mm_per_row``,
    ``mm_per_col`` of a frame).

Pose vectors and quaternions
----------------------------
Where an API takes a 6-vector it is ``(tx, ty, tz, rx, ry, rz)``: translation in mm and a rotation vector
(axis times angle, rad). Quaternions are ``(qx, qy, qz, qw)``, scalar last (the order of the sweep CSV
format), unit norm.

Time
----
Host time is ``time.monotonic()`` in seconds. Devices stamp their own clock (``device_t_s``); the host stamps
every sample when it arrives (``t_s``). A frame source carries a ``time_offset_s`` (temporal calibration) so
that the pose clock time of a frame is ``frame.t_s + time_offset_s`` (``device.timesync``).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_EPS = 1e-12


def as_transform(a: ArrayLike, *, name: str = "transform") -> Array:
    """Return ``a`` as a validated 4x4 float64 rigid transform (a copy is made only if needed).

    Raises ``ValueError`` naming ``name`` when the shape is wrong, the last row is not (0, 0, 0, 1), the
    values are not finite or the rotation block is not orthonormal with determinant +1 (tolerance 1e-6).
    """
    T = np.asarray(a, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or infinity")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise ValueError(f"{name} last row must be (0, 0, 0, 1), got {T[3]}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation block is not a proper rotation (orthonormal, det +1)")
    return T


def transform(rotation: ArrayLike | None = None, translation_mm: ArrayLike | None = None) -> Array:
    """Build a 4x4 transform from a 3x3 rotation (default identity) and a translation in mm (default 0)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = np.asarray(rotation, dtype=np.float64)
    if translation_mm is not None:
        T[:3, 3] = np.asarray(translation_mm, dtype=np.float64)
    return T


def translation(x_mm: float = 0.0, y_mm: float = 0.0, z_mm: float = 0.0) -> Array:
    """Pure translation by (x, y, z) mm."""
    return transform(None, (x_mm, y_mm, z_mm))


def invert(a_from_b: ArrayLike) -> Array:
    """Inverse of a rigid transform, ``b_from_a``, computed exactly (transpose of the rotation)."""
    T = np.asarray(a_from_b, dtype=np.float64)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def apply(a_from_b: ArrayLike, points_b: ArrayLike) -> Array:
    """Map points (..., 3) in frame b into frame a."""
    T = np.asarray(a_from_b, dtype=np.float64)
    p = np.asarray(points_b, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def skew(v: ArrayLike) -> Array:
    """3x3 cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_from_rotvec(rotvec: ArrayLike) -> Array:
    """Rodrigues' formula: 3x3 rotation for a rotation vector (axis times angle, rad).

    ``I + a K + b K^2`` with ``K = skew(w)``, written out in scalars: forward kinematics calls this twice per
    telemetry packet, and on 3-vectors Python arithmetic is several times faster than numpy's per-call cost.
    """
    x, y, z = (float(v) for v in np.asarray(rotvec, dtype=np.float64).reshape(3))
    t2 = x * x + y * y + z * z
    theta = math.sqrt(t2)
    if theta < 1e-8:
        a, b = 1.0, 0.5  # second-order series: orthonormal to ~1e-16 for tiny angles
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    # K^2 = w w^T - |w|^2 I
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array([
        [1.0 + b * (xx - t2), -a * z + b * xy, a * y + b * xz],
        [a * z + b * xy, 1.0 + b * (yy - t2), -a * x + b * yz],
        [-a * y + b * xz, a * x + b * yz, 1.0 + b * (zz - t2)],
    ])


def rotvec_from_rotation(R: ArrayLike) -> Array:
    """Rotation vector (rad) of a 3x3 rotation; the angle is in [0, pi]. Robust near 0 and near pi."""
    return rotvec_from_quat(quat_from_rotation(R))


def quat_from_rotation(R: ArrayLike) -> Array:
    """Unit quaternions ``(qx, qy, qz, qw)``, scalar last, ``qw >= 0``, of rotations (3, 3) or (..., 3, 3).

    The one conversion of the project. A batch goes through scipy's
    ``Rotation`` (about 15x faster than a loop over matrices); a single matrix takes Shepperd's closed form,
    because scipy's per-call overhead (tens of microseconds) would be felt where forward kinematics calls this
    in its iteration loop at 250 Hz. The two agree to rounding (``tests/device/test_se3_frames.py``).
    """
    m = np.asarray(R, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must be (3, 3) or (..., 3, 3), got shape {m.shape}")
    if m.ndim > 2:
        flat = m.reshape(-1, 3, 3)
        if flat.shape[0] == 0:
            return np.zeros((*m.shape[:-2], 4))
        from scipy.spatial.transform import Rotation  # here: the device's processes never need scipy

        q = Rotation.from_matrix(flat).as_quat(canonical=True)
        return q.reshape((*m.shape[:-2], 4))
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0.0 else -q


def rotation_from_quat(quat_xyzw: ArrayLike) -> Array:
    """Rotations (3, 3) or (..., 3, 3) of quaternions ``(qx, qy, qz, qw)`` (4,) or (..., 4), normalised first.

    Raises ``ValueError`` for a zero or non-finite quaternion.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(f"quaternion must have 4 components (qx, qy, qz, qw), got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < _EPS):
        bad = q if q.ndim == 1 else q.reshape(-1, 4)[np.flatnonzero(~(np.isfinite(n) & (n >= _EPS)))[0]]
        raise ValueError(f"quaternion {bad} has zero or non-finite norm")
    if q.ndim == 1:
        # One quaternion (the link reader's, 250 a second): the same formula in scalars, a tenth of the
        # batch path's cost on a 4-vector.
        inv = 1.0 / float(n[0])
        x, y, z, w = (float(v) * inv for v in q)
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_from_rotvec(rotvec: ArrayLike) -> Array:
    """Quaternion ``(qx, qy, qz, qw)`` of a rotation vector (rad)."""
    w = np.asarray(rotvec, dtype=np.float64)
    theta = float(np.sqrt(w @ w))
    if theta < 1e-8:
        q = np.array([0.5 * w[0], 0.5 * w[1], 0.5 * w[2], 1.0])
        return q / np.linalg.norm(q)
    s = np.sin(0.5 * theta) / theta
    return np.array([w[0] * s, w[1] * s, w[2] * s, np.cos(0.5 * theta)])


def rotvec_from_quat(quat_xyzw: ArrayLike) -> Array:
    """Rotation vector (rad, angle in [0, pi]) of a quaternion ``(qx, qy, qz, qw)``."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    v = q[:3]
    s = float(np.sqrt(v @ v))
    if s < 1e-12:
        return 2.0 * v  # first order; exact enough below 1e-12 rad
    angle = 2.0 * np.arctan2(s, q[3])
    return v * (angle / s)


def quat_multiply(a_xyzw: ArrayLike, b_xyzw: ArrayLike) -> Array:
    """Hamilton product ``a * b`` of two scalar-last quaternions (rotation b first, then a)."""
    ax, ay, az, aw = np.asarray(a_xyzw, dtype=np.float64)
    bx, by, bz, bw = np.asarray(b_xyzw, dtype=np.float64)
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def slerp(q0_xyzw: ArrayLike, q1_xyzw: ArrayLike, u: ArrayLike) -> Array:
    """Spherical linear interpolation between unit quaternions, ``u`` in [0, 1], shortest path.

    ``q0``, ``q1`` (..., 4) and ``u`` (...) broadcast: one pair, or a batch (``pipeline.recording`` interpolates a
    whole pose stream at once). The one pose interpolation of the project: constant angular velocity along the
    great arc, so a pose halfway in time is halfway in angle (nlerp, its linear cousin, is not).
    """
    q0 = np.asarray(q0_xyzw, dtype=np.float64)
    q1 = np.asarray(q1_xyzw, dtype=np.float64)
    uu = np.asarray(u, dtype=np.float64)[..., None]
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.abs(d)
    # Nearly parallel: normalised lerp is accurate to ~1e-8 there and avoids dividing by sin(~0).
    near = d > 0.9995
    omega = np.arccos(np.minimum(d, 1.0))
    so = np.where(near, 1.0, np.sin(omega))
    w0 = np.where(near, 1.0 - uu, np.sin((1.0 - uu) * omega) / so)
    w1 = np.where(near, uu, np.sin(uu * omega) / so)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_pose(a_from_b0: ArrayLike, a_from_b1: ArrayLike, u: ArrayLike) -> Array:
    """Pose(s) a fraction ``u`` (0..1) of the way from the first to the second: translation linear, rotation
    SLERP. ``a_from_b0``, ``a_from_b1`` (..., 4, 4) and ``u`` (...) broadcast."""
    T0 = np.asarray(a_from_b0, dtype=np.float64)
    T1 = np.asarray(a_from_b1, dtype=np.float64)
    uu = np.asarray(u, dtype=np.float64)
    q = slerp(quat_from_rotation(T0[..., :3, :3]), quat_from_rotation(T1[..., :3, :3]), uu)
    t = (1.0 - uu[..., None]) * T0[..., :3, 3] + uu[..., None] * T1[..., :3, 3]
    return pose_from_quat(t, q)


def pose_from_vector(pose: ArrayLike) -> Array:
    """4x4 transform of a pose vector ``(tx, ty, tz, rx, ry, rz)`` (mm, rotation vector in rad)."""
    v = np.asarray(pose, dtype=np.float64)
    if v.shape != (6,):
        raise ValueError(f"pose vector must be (tx, ty, tz, rx, ry, rz), got shape {v.shape}")
    return transform(rotation_from_rotvec(v[3:]), v[:3])


def vector_from_pose(a_from_b: ArrayLike) -> Array:
    """Pose vector ``(tx, ty, tz, rx, ry, rz)`` of a 4x4 transform."""
    T = np.asarray(a_from_b, dtype=np.float64)
    return np.concatenate([T[:3, 3], rotvec_from_rotation(T[:3, :3])])


def pose_from_quat(translation_mm: ArrayLike, quat_xyzw: ArrayLike) -> Array:
    """4x4 transform(s) (..., 4, 4) from translations (..., 3) mm and scalar-last quaternions (..., 4)."""
    t = np.asarray(translation_mm, dtype=np.float64)
    R = rotation_from_quat(quat_xyzw)
    out = np.zeros((*np.broadcast_shapes(t.shape[:-1], R.shape[:-2]), 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def rotation_from_tilt_deg(tilt_deg: ArrayLike) -> Array:
    """3x3 rotation ``Rz @ Ry @ Rx`` of tilts (about x, y, z; degrees): x first, about fixed axes.

    The probe tilts of the simulated sweeps (``device.sim.scan``) and of the training frames
    (``pipeline.train.simdata``).
    """
    ax, ay, az = np.radians(np.asarray(tilt_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def rotation_angle(R: ArrayLike) -> float:
    """Angle (rad, in [0, pi]) of a 3x3 rotation."""
    # atan2 of the skew part's norm (sin) and the trace (cos): accurate at every angle, no arccos near 0.
    m = np.asarray(R, dtype=np.float64)
    x, y, z = float(m[2, 1] - m[1, 2]), float(m[0, 2] - m[2, 0]), float(m[1, 0] - m[0, 1])
    c = (float(m[0, 0] + m[1, 1] + m[2, 2]) - 1.0) * 0.5
    return math.atan2(0.5 * math.sqrt(x * x + y * y + z * z), c)


def pose_error(a_from_b: ArrayLike, a_from_c: ArrayLike) -> tuple[float, float]:
    """Distance between two poses: (translation error in mm, rotation error in rad)."""
    A = np.asarray(a_from_b, dtype=np.float64)
    C = np.asarray(a_from_c, dtype=np.float64)
    dt = float(np.linalg.norm(A[:3, 3] - C[:3, 3]))
    dr = rotation_angle(A[:3, :3].T @ C[:3, :3])
    return dt, dr


def platform_from_probe(probe_length_mm: float) -> Array:
    """The constant ``platform_from_probe`` (``{}^P_E T`` of eq. 1): a translation along ``z_P``."""
    return translation(0.0, 0.0, probe_length_mm)


# ------------------------------------------------------------------------------------------ image pixels
# The one pixel-to-probe mapping (the Image frame of the module docstring): pixel (row, col) lies at
# x_E = (col - (cols - 1) / 2) * mm_per_col, y_E = 0, z_E = row * mm_per_row; pixel centres are at integer
# indices, the middle column (between two pixels for an even width) on z_E and row 0 on the probe's face.


def centre_col(cols: int) -> float:
    """The image column (pixel-centre coordinates) that lies on the probe's axis ``z_E``: ``(cols - 1) / 2``."""
    return (cols - 1) / 2.0


def lateral_mm(col: ArrayLike, cols: int, mm_per_col: float) -> Array:
    """``x_E`` (mm) of image column(s) ``col`` (fractional allowed) in an image ``cols`` pixels wide."""
    return (np.asarray(col, dtype=np.float64) - centre_col(cols)) * mm_per_col


def probe_from_pixel(cols: int, mm_per_row: float, mm_per_col: float) -> Array:
    """4x4 ``probe_from_pixel``: homogeneous pixel (col, row, 0, 1) (PLUS's (u, v, 0, 1)) to E, mm.

    The image's own third axis maps to nothing (column 2 is zero); a caller that needs an invertible matrix
    fills it (``pipeline.freehand`` puts it along ``y_E``).
    """
    s = np.zeros((4, 4))
    s[0, 0] = mm_per_col
    s[0, 3] = -centre_col(cols) * mm_per_col
    s[2, 1] = mm_per_row
    s[3, 3] = 1.0
    return s
