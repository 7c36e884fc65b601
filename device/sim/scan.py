"""Scripted probe sweeps over the simulated neck (no robot in the loop): the data behind ``carotid simulate``.

The probe moves along the neck (y) at a constant speed over a set length, centred over the CCA at the start.
Laterally it either follows the CCA centreline the way a perfect visual servo would (``follow``) or holds
its start position (``fixed``); vertically it holds the start indentation in the base frame, so the contact
force varies with breathing and swallowing the way it does under a position-controlled probe.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from device.frames import rotation_from_tilt_deg
from device.sim.neck import SimFrame, SimNeck


@dataclass(frozen=True, kw_only=True)
class SweepPlan:
    frames: int
    length_mm: float = 40.0
    start_y_mm: float | None = None
    """Patient y of the first frame; default: the sweep is centred on y = 0."""
    indentation_mm: float = 5.0
    lateral: str = "follow"
    lateral_offset_mm: float = 0.0
    """Probe offset from the CCA centre across the neck (the CCA then sits off the image centre)."""
    tilt_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Fixed probe tilt about x_e, y_e, z_e (degrees)."""
    t0_s: float = 0.0

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if self.frames > 100_000:
            raise ValueError(f"frames must be <= 100000, got {self.frames}")
        if not 0.0 <= self.length_mm <= 200.0:
            raise ValueError(f"length_mm must be 0..200 mm, got {self.length_mm}")
        if not 0.0 <= self.indentation_mm <= 12.0:
            raise ValueError(f"indentation_mm must be 0..12 mm, got {self.indentation_mm}")
        if self.lateral not in ("follow", "fixed"):
            raise ValueError(f"lateral must be 'follow' or 'fixed', got {self.lateral!r}")
        if any(abs(a) > 30.0 for a in self.tilt_deg):
            raise ValueError("tilts must be within +-30 degrees")
        if self.t0_s < 0:
            raise ValueError("t0_s must be >= 0 s")


def sweep_poses(neck: SimNeck, plan: SweepPlan) -> tuple[np.ndarray, np.ndarray]:
    """Frame times (N,) and ``base_from_probe`` poses (N, 4, 4) of a planned sweep."""
    rate = neck.config.image.frame_rate_hz
    n = plan.frames
    times = plan.t0_s + np.arange(n) / rate
    y0 = -plan.length_mm / 2.0 if plan.start_y_mm is None else plan.start_y_mm
    ys = y0 + (np.arange(n) / max(n - 1, 1)) * plan.length_mm
    cx, _ = neck.subject.cca_centre(ys if plan.lateral == "follow" else np.full(n, y0))
    home = neck.home_pose(plan.indentation_mm)
    rot = home[:3, :3] @ rotation_from_tilt_deg(plan.tilt_deg)
    poses = np.repeat(home[None], n, axis=0)
    poses[:, :3, :3] = rot
    offset = neck.base_from_patient[:3, :3] @ np.stack([cx + plan.lateral_offset_mm, ys, np.zeros(n)], -1).T
    poses[:, :3, 3] = home[:3, 3] + offset.T
    return times, poses


def simulate_sweep(neck: SimNeck, plan: SweepPlan) -> Iterator[tuple[np.ndarray, SimFrame]]:
    """Render a planned sweep frame by frame: yields (base_from_probe, SimFrame)."""
    times, poses = sweep_poses(neck, plan)
    for t, pose in zip(times, poses, strict=True):
        yield pose, neck.render(pose, float(t))


def truth_row(frame: SimFrame) -> dict[str, float]:
    """The per-frame truth as the sweep format's ``truth.csv`` columns."""
    t = frame.truth
    return {
        "visible": float(t.visible), "imt_mm": t.imt_mm, "imt_anatomical_mm": t.imt_anatomical_mm,
        "centroid_row": t.centroid_rc[0], "centroid_col": t.centroid_rc[1], "area_px": float(t.area_px),
        "area_mm2": t.area_mm2, "x0": float(t.box[0]), "y0": float(t.box[1]), "x1": float(t.box[2]),
        "y1": float(t.box[3]), "cardiac_phase": t.cardiac_phase, "distension": t.distension,
        "disp_x_mm": t.displacement_mm[0], "disp_y_mm": t.displacement_mm[1], "disp_z_mm": t.displacement_mm[2],
        "force_n": t.force_n, "indentation_mm": t.indentation_mm, "lumen_diameter_mm": t.lumen_diameter_mm,
        "slice_y_mm": t.slice_y_mm,
    }
