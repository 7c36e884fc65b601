"""The simulated neck: renders B-mode frames with exact ground truth for any probe pose and time.

Frames involved (all mm):

* B, the robot base (see ``device.frames``): the probe pose arrives as ``base_from_probe`` (4x4).
* The patient frame (see ``device.sim.anatomy``): origin on the resting skin surface under the probe's home
  position, axes parallel to B. ``base_from_patient`` places it; :func:`patient_placement` computes it from
  the robot's home pose so that the probe at home indents the skin by a normal amount.
* The probe end frame E: the image lies in its x-z plane, pixel (row, col) at
  ``x_e = (col - (cols - 1) / 2) * mm_per_col``, ``y_e = 0``, ``z_e = row * mm_per_row`` (the public sweep
  format's convention, ``docs/sweep-format.md``).

Tissue moves relative to the base by the patient's displacement (breathing, swallowing, drift); under the
probe it is compressed by the indentation (displacement decaying with depth); around the CCA it is displaced
radially by the heartbeat's distension, area-preservingly (an incompressible wall thins in systole). Each
image sample is mapped back to its reference (resting, diastolic) position, where the anatomy and the
tissue-fixed scatterers are evaluated. The same mapping produces the ground truth, so truth and image agree
by construction.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from device.frames import lateral_mm
from device.sim.anatomy import SubjectParams, TissueState, tissue_properties
from device.sim.bmode import ImageConfig, form_image, sample_scatterers
from device.sim.physiology import Physiology, PhysiologyConfig, PhysiologyParams

log = logging.getLogger(__name__)
F32 = np.float32

FAR_WALL_HALF_ANGLE_DEG = 45.0
"""The far-wall intima-media truth mask spans this angle either side of straight below the lumen centre."""


@dataclass(frozen=True, kw_only=True)
class NeckConfig:
    """Simulation settings: the probe/scanner image and the physiology."""

    image: ImageConfig = field(default_factory=ImageConfig)
    physiology: PhysiologyConfig = field(default_factory=PhysiologyConfig)
    noise_seed: int = 0
    """Seed of the per-frame electronic noise (the anatomy and speckle depend on the subject only)."""
    render_threads: int = 2
    """Row blocks rendered in parallel; the image is identical for any count."""

    def __post_init__(self) -> None:
        if not 1 <= self.render_threads <= 16:
            raise ValueError(f"render_threads must be 1..16, got {self.render_threads}")


@dataclass(frozen=True, kw_only=True)
class FrameTruth:
    """Exact ground truth of one simulated frame. Pixel coordinates are (col, row) = (x, y) of the image.

    Boxes use pixel edges: ``box = (x0, y0, x1, y1)`` covers columns x0..x1-1 and rows y0..y1-1; empty
    (all -1) when the CCA is not visible.
    """

    lumen_mask: np.ndarray  # bool (rows, cols): CCA lumen
    im_mask: np.ndarray  # bool (rows, cols): far-wall intima-media complex
    visible: bool  # the lumen is in the image and the probe couples over it
    box: tuple[int, int, int, int]
    centroid_rc: tuple[float, float]  # lumen centroid (row, col) in pixels; NaN when not visible
    area_px: int
    area_mm2: float
    imt_mm: float  # IMT at the far wall as seen in this image (along the image column through the centre)
    imt_anatomical_mm: float  # the wall's IMT at this slice, at rest (diastole), normal to the wall
    lumen_diameter_mm: float  # current lumen diameter (heartbeat included)
    cardiac_phase: float
    distension: float
    displacement_mm: tuple[float, float, float]
    force_n: float
    indentation_mm: float
    ijv_depth_axis_mm: float  # current IJV depth (minor) semi-axis: small when compressed
    slice_y_mm: float  # patient y of the image centre (the scan position along the neck)


@dataclass(frozen=True)
class SimFrame:
    image: np.ndarray  # uint8 (rows, cols)
    truth: FrameTruth
    t_s: float


@lru_cache(maxsize=4)
def _pool(workers: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sim-render")


def patient_placement(home_base_from_probe: np.ndarray, indentation_mm: float = 5.0) -> np.ndarray:
    """``base_from_patient`` that puts the resting skin ``indentation_mm`` above the probe tip at home."""
    home = np.asarray(home_base_from_probe, dtype=np.float64)
    if home.shape != (4, 4):
        raise ValueError(f"home_base_from_probe must be a 4x4 transform, got shape {home.shape}")
    if not 0.0 <= indentation_mm <= 15.0:
        raise ValueError(f"indentation_mm must be 0..15 mm, got {indentation_mm}")
    out = np.eye(4)
    out[:3, 3] = home[:3, 3] - np.array([0.0, 0.0, indentation_mm])
    return out


def _check_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"base_from_probe must be a finite 4x4 transform, got shape {pose.shape}")
    rot = pose[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(rot) - 1.0) > 1e-6:
        raise ValueError("base_from_probe's rotation part is not a rotation matrix")
    return pose


class SimNeck:
    """A seeded simulated subject under a linear probe.

    Parameters
    ----------
    subject : seed of the subject; different seeds differ in every anatomical and physiological parameter.
    config : image and physiology settings.
    base_from_patient : where the patient sits in the robot base frame (4x4, mm). Default: the patient
        frame coincides with B (the resting skin at z_B = 0).
    """

    def __init__(
        self,
        subject: int = 0,
        config: NeckConfig | None = None,
        base_from_patient: np.ndarray | None = None,
    ) -> None:
        self.subject = SubjectParams.from_seed(subject)
        self.config = config or NeckConfig()
        rng = np.random.default_rng([int(subject), 0x7E5])
        self.physiology = Physiology(PhysiologyParams.draw(rng), self.config.physiology, seed=int(subject))
        self._scatter_offset = (float(rng.uniform(0, 38)), float(rng.uniform(0, 38)), float(rng.uniform(0, 40)))
        self.base_from_patient = np.eye(4) if base_from_patient is None else _check_pose(base_from_patient)
        self._patient_from_base = np.linalg.inv(self.base_from_patient)
        cfg = self.config.image
        rows, cols = cfg.shape
        self.image_shape = (rows, cols)
        self.mm_per_row = cfg.mm_per_row
        self.mm_per_col = cfg.mm_per_col
        # Line positions chosen so that cv2.resize (pixel-centre aligned) scan-converts lines to columns exactly.
        lcol = (np.arange(cfg.n_lines) + 0.5) * cols / cfg.n_lines - 0.5
        self._line_x = lateral_mm(lcol, cols, cfg.mm_per_col).astype(F32)
        self._col_x = lateral_mm(np.arange(cols), cols, cfg.mm_per_col).astype(F32)
        self._row_z = (np.arange(rows) * cfg.mm_per_row).astype(F32)
        self._face_x = np.linspace(-cfg.width_mm / 2, cfg.width_mm / 2, 33)

    # --- poses and contact ------------------------------------------------------------------------
    def home_pose(self, indentation_mm: float = 5.0) -> np.ndarray:
        """A probe pose straight down on the resting skin, indenting it by ``indentation_mm``."""
        pose = np.array(self.base_from_patient)
        pose[:3, 3] = self.base_from_patient[:3, 3] + self.base_from_patient[:3, :3] @ [0, 0, indentation_mm]
        return pose

    def _tissue_from_probe(self, base_from_probe: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        pose = self._patient_from_base @ _check_pose(base_from_probe)
        disp = self.physiology.displacement_mm(t_s)
        pose[:3, 3] -= disp
        return pose, disp

    def _face_indentation(self, tissue_from_probe: np.ndarray, x_e: np.ndarray) -> np.ndarray:
        """Skin indentation (mm, negative: not touching) under probe-face points at lateral positions x_e."""
        return tissue_from_probe[2, 3] + np.asarray(x_e, dtype=np.float64) * tissue_from_probe[2, 0]

    def _force_from_pose(self, tissue_from_probe: np.ndarray, t_s: float) -> float:
        ind = self._face_indentation(tissue_from_probe, self._face_x)
        force = float(np.mean(self.subject.contact_force_n(ind)))
        # The carotid pulse pushes back on the probe a little.
        return force * (1.0 + 0.3 * self.physiology.distension(t_s))

    def force_n(self, base_from_probe: np.ndarray, t_s: float) -> float:
        """Contact force along z_e (N, >= 0) for the probe at ``base_from_probe`` at time ``t_s``."""
        pose, _ = self._tissue_from_probe(base_from_probe, t_s)
        return self._force_from_pose(pose, t_s)

    # --- deformation: current probe-frame samples -> reference tissue coordinates -------------------
    def _reference_coords(
        self, pose: np.ndarray, xe: np.ndarray, ze: np.ndarray, force_n: float, distension: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Reference coordinates (x, y, z), the radial CCA coordinate r, and the CCA's centre (x, z) at each y,
        for probe-plane samples.

        ``xe`` (lateral, cols) and ``ze`` (depth, rows) are 1-D; outputs are (rows, cols) float32.
        """
        s = self.subject
        R = pose[:3, :3].astype(F32)
        t = pose[:3, 3].astype(F32)
        xg = xe[None, :]
        zg = ze[:, None]
        x = t[0] + R[0, 0] * xg + R[0, 2] * zg
        y = t[1] + R[1, 0] * xg + R[1, 2] * zg
        z = t[2] + R[2, 0] * xg + R[2, 2] * zg
        # Probe-pressure compression: displacement delta * exp(-z_ref / L), delta = indentation at that line.
        delta = np.clip(self._face_indentation(pose, xe).astype(F32), 0.0, None)[None, :]
        inv_l = F32(1.0 / s.compression_depth_mm)
        zr = z - delta * np.exp(-np.clip(z - delta, 0.0, None) * inv_l)
        for _ in range(2):
            zr = z - delta * np.exp(-np.clip(zr, 0.0, None) * inv_l)
        # Heartbeat: area-preserving radial displacement about the CCA centre, plus flattening under force.
        cx, cz = s.cca_centre_f32(y)
        dx = x - cx
        dz = zr - cz
        r0 = np.sqrt(dx * dx + dz * dz)
        flat = 1.0 - s.cca_compliance_per_n * force_n
        w = np.exp(-np.clip(r0 - s.lumen_radius_mm, 0.0, None) * F32(0.4))
        fz = F32(1.0) + w * F32(1.0 / flat - 1.0)  # stretch depth back, near the artery only
        fx = F32(1.0) + w * F32(flat - 1.0)
        dx = dx * fx
        dz = dz * fz
        r = np.sqrt(dx * dx + dz * dz)
        rd = F32(s.lumen_radius_mm)
        rt = F32(s.lumen_radius_mm * (1.0 + distension))
        shift = rt * rt - rd * rd
        r_ref = np.where(r >= rt, np.sqrt(np.clip(r * r - shift, 0.0, None)), r * (rd / rt))
        scale = r_ref / np.maximum(r, F32(1e-4))
        x_ref = cx + dx * scale
        z_ref = cz + dz * scale
        return (x_ref.astype(F32, copy=False), y.astype(F32, copy=False), z_ref.astype(F32, copy=False),
                r_ref.astype(F32, copy=False), (cx, cz))

    # --- rendering --------------------------------------------------------------------------------
    def render(self, base_from_probe: np.ndarray, t_s: float) -> SimFrame:
        """The B-mode frame and its ground truth for the probe at ``base_from_probe`` at time ``t_s``."""
        image, (pose, force, distension, disp, r_line) = self._image(base_from_probe, t_s)
        truth = self._truth(pose, force, distension, disp, t_s, r_line)
        return SimFrame(image=image, truth=truth, t_s=float(t_s))

    def render_image(self, base_from_probe: np.ndarray, t_s: float) -> np.ndarray:
        """The B-mode frame alone (uint8), without its ground truth: what a scanner shows, at about nine tenths
        of :meth:`render`'s cost (the console's simulated scanner, ``device.sim.scanner``)."""
        return self._image(base_from_probe, t_s)[0]

    def _image(self, base_from_probe: np.ndarray, t_s: float
               ) -> tuple[np.ndarray, tuple[np.ndarray, float, float, np.ndarray, np.ndarray]]:
        if not np.isfinite(t_s) or t_s < 0:
            raise ValueError(f"t_s must be a finite time >= 0 s, got {t_s}")
        cfg = self.config.image
        pose, disp = self._tissue_from_probe(base_from_probe, t_s)
        force = self._force_from_pose(pose, t_s)
        distension = self.physiology.distension(t_s)
        state = TissueState(force_n=force)
        # The line maps are row-separable: render row blocks in parallel (numpy releases the GIL).
        n = self.config.render_threads
        rows = len(self._row_z)
        bounds = [(rows * i) // n for i in range(n + 1)]
        blocks = [slice(bounds[i], bounds[i + 1]) for i in range(n)]
        if n == 1:
            parts = [self._line_maps(pose, force, distension, state, blocks[0])]
        else:
            parts = list(_pool(n).map(lambda b: self._line_maps(pose, force, distension, state, b), blocks))
        echo, atten, coh, sre, sim, r_line = (np.concatenate([p[k] for p in parts], axis=0) for k in range(6))
        contact = self._face_indentation(pose, self._line_x) > 0.0
        noise_rng = np.random.default_rng([self.config.noise_seed, round(t_s * 1e6) & 0x7FFFFFFF])
        image = form_image(cfg, echo, atten, sre, sim, contact, noise_rng, coh)
        return image, (pose, force, distension, disp, r_line)

    def _line_maps(
        self, pose: np.ndarray, force: float, distension: float, state: TissueState, rows: slice
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        xr, yr, zr, r, centre = self._reference_coords(pose, self._line_x, self._row_z[rows], force, distension)
        echo, atten, coherent = tissue_properties(self.subject, xr, yr, zr, state, centre)
        sre, sim = sample_scatterers(xr, yr, zr, self._scatter_offset)
        return echo, atten, coherent, sre, sim, r

    def _truth(
        self, pose: np.ndarray, force: float, distension: float, disp: np.ndarray, t_s: float, r_line: np.ndarray
    ) -> FrameTruth:
        s = self.subject
        rows, cols = self.image_shape
        lumen = np.zeros((rows, cols), dtype=bool)
        im = np.zeros((rows, cols), dtype=bool)
        win = (slice(0, 0), slice(0, 0))  # where the masks can be non-zero
        # Exact masks at full resolution, but only in the window where the coarse line grid sees the wall.
        near = r_line < F32(s.lumen_radius_mm + 1.6 * s.imt_mm + 0.5)
        near_r, near_l = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
        if near_r.size:
            n_lines = r_line.shape[1]
            c0 = max(int(np.floor((near_l[0] + 0.5) * cols / n_lines - 0.5)) - 3, 0)
            c1 = min(int(np.ceil((near_l[-1] + 0.5) * cols / n_lines - 0.5)) + 4, cols)
            r0, r1 = max(int(near_r[0]) - 2, 0), min(int(near_r[-1]) + 3, rows)
            _, yr, zr, r, (_, cz) = self._reference_coords(pose, self._col_x[c0:c1], self._row_z[r0:r1], force,
                                                           distension)
            imt = s.imt_at_f32(yr)
            rd = F32(s.lumen_radius_mm)
            below = (zr - cz) > r * F32(np.cos(np.radians(FAR_WALL_HALF_ANGLE_DEG)))
            contact = (self._face_indentation(pose, self._col_x[c0:c1]) > 0.0)[None, :]
            lumen[r0:r1, c0:c1] = (r < rd) & contact
            im[r0:r1, c0:c1] = (r >= rd) & (r < rd + imt) & below & contact
            win = (slice(r0, r1), slice(c0, c1))
        y_centre = float(pose[1, 3])
        area = int(lumen[win].sum())
        ind = float(np.mean(self._face_indentation(pose, self._face_x)))
        _, jb = s.ijv_semi_axes(force)
        base = dict(
            imt_anatomical_mm=float(s.imt_at(y_centre)),
            lumen_diameter_mm=2.0 * s.lumen_radius_mm * (1.0 + distension),
            cardiac_phase=self.physiology.cardiac_phase(t_s),
            distension=distension,
            displacement_mm=(float(disp[0]), float(disp[1]), float(disp[2])),
            force_n=force,
            indentation_mm=ind,
            ijv_depth_axis_mm=jb,
            slice_y_mm=y_centre,
        )
        if area == 0:
            return FrameTruth(
                lumen_mask=lumen, im_mask=im, visible=False, box=(-1, -1, -1, -1),
                centroid_rc=(float("nan"), float("nan")), area_px=0, area_mm2=0.0,
                imt_mm=float("nan"), **base,  # type: ignore[arg-type]
            )
        rr, cc = np.nonzero(lumen[win])
        rr, cc = rr + win[0].start, cc + win[1].start
        box = (int(cc.min()), int(rr.min()), int(cc.max()) + 1, int(rr.max()) + 1)
        centroid = (float(rr.mean()), float(cc.mean()))
        # "Visible" (what a detector must find): at least a fifth of the lumen's cross-section is in view.
        full_px = np.pi * (s.lumen_radius_mm * (1.0 + distension)) ** 2 / (self.mm_per_row * self.mm_per_col)
        imt_img = self._imt_along_column(pose, centroid[1], force, distension)
        return FrameTruth(
            lumen_mask=lumen, im_mask=im, visible=bool(area >= 0.2 * full_px), box=box,
            centroid_rc=centroid, area_px=area, area_mm2=area * self.mm_per_row * self.mm_per_col,
            imt_mm=imt_img, **base,  # type: ignore[arg-type]
        )

    def _imt_along_column(self, pose: np.ndarray, col: float, force: float, distension: float) -> float:
        """Exact far-wall IMT in the image: the depth span, along one image column, of the IM layer.

        Sampled every 2 um: first every 80 um to bracket the two interfaces (below the lumen's centre both
        conditions hold from some depth on), then every 2 um inside each bracket; the same samples, and so
        the same answer, as a 2 um pass over the whole depth at a fortieth of the cost.
        """
        s = self.subject
        _rows, cols = self.image_shape
        xe = np.array([lateral_mm(col, cols, self.mm_per_col)], dtype=F32)
        step, coarse = 0.002, 40
        n = len(np.arange(0.0, self.config.image.depth_mm, step))
        rd = F32(s.lumen_radius_mm)

        def first(idx: np.ndarray) -> tuple[int, int]:
            """The first sample index (of ``idx``) inside the lumen wall and inside the IM layer's outer edge."""
            ze = (idx * step).astype(F32)
            _, yr, zr, r, (_, cz) = self._reference_coords(pose, xe, ze, force, distension)
            r, cz = r[:, 0], cz[:, 0]
            deep = zr[:, 0] > cz
            imt = s.imt_at_f32(yr[:, 0])
            inner = np.flatnonzero(deep & (r >= rd))
            outer = np.flatnonzero(deep & (r >= rd + imt))
            return (int(idx[inner[0]]) if inner.size else -1), (int(idx[outer[0]]) if outer.size else -1)

        ci, co = first(np.arange(0, n, coarse, dtype=np.int64))
        if ci < 0 or co < 0:
            return float("nan")
        fi = first(np.arange(max(ci - coarse + 1, 0), ci + 1, dtype=np.int64))[0]
        fo = first(np.arange(max(co - coarse + 1, 0), co + 1, dtype=np.int64))[1]
        return float((fo - fi) * step)
