"""One retract (device.safety.retract_target and DEFAULT_RETRACT_MM): the envelope's force stop and the session's
e-stop back the probe off the same way and by the same default distance."""

from __future__ import annotations

import numpy as np

from device import frames
from device.safety import DEFAULT_RETRACT_MM, SafetyLimits, retract_target


def test_both_stops_share_the_default_distance() -> None:
    from console.session import SessionConfig

    assert SafetyLimits().retract_mm == SessionConfig().retract_mm == DEFAULT_RETRACT_MM == 5.0


def test_the_retract_is_along_the_probes_own_minus_z() -> None:
    pose = frames.transform(frames.rotation_from_rotvec([0.3, -0.2, 0.1]), [1.0, 2.0, 30.0])
    back = retract_target(pose, 5.0)
    assert np.allclose(back[:3, :3], pose[:3, :3])
    assert np.allclose(back[:3, 3] - pose[:3, 3], -5.0 * pose[:3, 2])  # 5 mm along -z_E, in B
