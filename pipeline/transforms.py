"""Old names of the quaternion helpers, kept for callers not yet moved: the one implementation is in
``device.frames`` (which ``pipeline`` may import; docs/architecture.md). Quaternions are (x, y, z, w).

* ``quat_to_matrix`` is :func:`device.frames.rotation_from_quat`,
* ``matrix_to_quat`` is :func:`device.frames.quat_from_rotation`,
* ``pose_matrix`` is :func:`device.frames.pose_from_quat`;

all three take one or a batch (``(..., 4)``, ``(..., 3, 3)``, ``(..., 3)``). New code imports ``device.frames``.
"""

from __future__ import annotations

from device.frames import pose_from_quat as pose_matrix
from device.frames import quat_from_rotation as matrix_to_quat
from device.frames import rotation_from_quat as quat_to_matrix

__all__ = ["matrix_to_quat", "pose_matrix", "quat_to_matrix"]
