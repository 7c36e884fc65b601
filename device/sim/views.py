"""Simulated longitudinal views of the CCA (the clinical IMT view) with exact truth, and what scanners burn in.

The probe is turned 90 degrees about its axis so the image runs along the neck, centred on the CCA within a few
tenths of a millimetre, at a random cardiac phase and indentation, optionally rocked heel to toe and with
other scanner presets. :func:`annotate` draws what scanners and sonographers add to the image: labels, a
depth scale, caliper crosses and a dotted line. Used by ``carotid simulate --view longitudinal`` and
``carotid evaluate-imt``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _ry(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def random_scanner(rng: np.random.Generator) -> dict[str, Any]:
    """Scanner presets drawn across what real machines are set to (``ImageConfig`` keyword arguments)."""
    return {
        "gain_db": float(rng.uniform(-26.0, -15.0)),
        "dynamic_range_db": float(rng.uniform(40.0, 62.0)),
        "tgc_fraction": float(rng.uniform(0.3, 0.9)),
        "speckle_reduction": float(rng.uniform(0.1, 0.8)),
        "frequency_mhz": float(rng.uniform(6.0, 12.0)),
        "axial_fwhm_mm": float(rng.uniform(0.25, 0.5)),
        "lateral_fwhm_mm": float(rng.uniform(0.5, 1.1)),
        "noise_db": float(rng.uniform(-52.0, -38.0)),
        "mm_per_row": float(rng.uniform(0.055, 0.09)),
    }


def simulate_longitudinal(seed: int, *, view: int = 0, lateral_sd_mm: float = 0.4,
                          imt_mm: float | None = None, scanner: dict[str, Any] | None = None,
                          tilt_deg: float = 0.0) -> dict[str, Any]:
    """A simulated longitudinal view of subject ``seed`` with its truth.

    ``imt_mm`` replaces the subject's drawn wall thickness (0.25..1.5 mm), ``scanner`` the default scanner
    settings (``ImageConfig`` keywords, e.g. :func:`random_scanner`), and ``tilt_deg`` rocks the probe heel to
    toe by up to that angle (the artery then runs across the image at a slant, and one end of the probe may
    lose contact, as on real scans).

    Returns a dict: ``image`` uint8 (rows, cols), ``im_mask`` and ``lumen_mask`` bool, ``imt_mm`` (truth along
    the lumen's centroid column), ``mm_per_row``, ``mm_per_col``.
    """
    import dataclasses

    from device.sim.bmode import ImageConfig
    from device.sim.neck import NeckConfig, SimNeck

    rng = np.random.default_rng([seed, view])
    image = ImageConfig() if scanner is None else ImageConfig(
        **{**scanner, "mm_per_col": scanner.get("mm_per_col", scanner.get("mm_per_row", 0.08))})
    neck = SimNeck(seed, NeckConfig(image=image))
    if imt_mm is not None:
        neck.subject = dataclasses.replace(neck.subject, imt_mm=float(imt_mm))
    tilt = float(rng.uniform(-tilt_deg, tilt_deg)) if tilt_deg > 0 else 0.0
    pose = neck.home_pose(float(rng.uniform(3.0, 7.0)) + 19.0 * abs(np.sin(np.radians(tilt))))
    pose[:3, :3] = pose[:3, :3] @ _rz(90.0 + float(rng.uniform(-3.0, 3.0))) @ _ry(tilt)
    y = float(rng.uniform(-10.0, 10.0))
    cx, _cz = neck.subject.cca_centre(y)
    offset = float(rng.normal(0.0, lateral_sd_mm))
    pose[:3, 3] += neck.base_from_patient[:3, :3] @ np.array([float(cx) + offset, y, 0.0])
    frame = neck.render(pose, float(rng.uniform(0.2, 5.0)))
    return {"image": frame.image, "im_mask": frame.truth.im_mask, "lumen_mask": frame.truth.lumen_mask,
            "imt_mm": float(frame.truth.imt_mm), "mm_per_row": neck.mm_per_row, "mm_per_col": neck.mm_per_col,
            "lateral_offset_mm": offset, "tilt_deg": tilt}


def annotate(image: np.ndarray, rng: np.random.Generator, wall_row: float | None = None) -> np.ndarray:
    """Burn in what scanners and sonographers draw: labels, a depth scale, caliper crosses and a dotted line."""
    import cv2

    img = image.copy()
    rows, cols = img.shape
    font = cv2.FONT_HERSHEY_SIMPLEX
    labels = ["CCA LONG", "L12-5 7.5MHz", f"IMT 0.{int(rng.integers(40, 99)):02d} mm", "Gn 54  DR 50", "R CCA"]
    for i, text in enumerate(rng.choice(labels, size=3, replace=False)):
        cv2.putText(img, str(text), (int(rng.integers(5, max(6, cols // 3))), 18 + 18 * i), font, 0.45, 255, 1,
                    cv2.LINE_AA)
    cv2.putText(img, str(int(rng.integers(1, 60))), (cols - 28, rows - 12), font, 0.5, 230, 1, cv2.LINE_AA)
    for r in range(0, rows, max(1, rows // 8)):  # depth ticks on the right edge
        cv2.line(img, (cols - 6, r), (cols - 1, r), 255, 1)
    if wall_row is not None and np.isfinite(wall_row):
        for _ in range(2):  # caliper crosses on the far wall
            x = int(rng.integers(cols // 5, 4 * cols // 5))
            y = int(wall_row + rng.normal(0, 4))
            cv2.drawMarker(img, (x, y), 255, cv2.MARKER_CROSS, 9, 1)
        y = int(wall_row - 25)
        for x in range(int(cols * 0.3), int(cols * 0.6), 6):  # a dotted measurement line in the lumen
            cv2.line(img, (x, y), (x + 2, y), 255, 1)
    return img


def truth_contours(im_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The far-wall intima-media band's LI and MA contours, (n, 2) ``x y`` pixels, one point per column.

    LI is the band's top edge (its first row), MA its bottom edge (last row + 1), so ``MA - LI`` is the
    band's thickness in rows on each column; columns without band are left out.
    """
    m = np.asarray(im_mask, dtype=bool)
    cols = np.flatnonzero(m.any(axis=0))
    top = np.argmax(m[:, cols], axis=0).astype(np.float64)
    bottom = (m.shape[0] - np.argmax(m[::-1, cols], axis=0)).astype(np.float64)
    x = cols.astype(np.float64)
    return np.stack([x, top], axis=1), np.stack([x, bottom], axis=1)
