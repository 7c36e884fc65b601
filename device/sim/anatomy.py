"""Seeded neck anatomy in the patient frame, with exact geometry for ground truth.

Patient frame (tissue at rest, undeformed): origin on the skin surface under the probe's home position,
x across the neck (positive lateral, away from the midline), y along the neck (positive cranial), z into the
neck (depth below the skin), all in mm. Structures run roughly along y, so a transverse image (the probe's
x-z plane at some y) cuts them across.

Layers, from the skin down: epidermis and dermis, subcutaneous fat with fibrous septa, the
sternocleidomastoid muscle (a lens, striated), the carotid sheath with the common carotid artery (CCA: lumen,
intima, media, adventitia) and the internal jugular vein (IJV, lateral, compressible), the thyroid lobe
(medial), the deep longus colli muscle and the bright anterior surface of a cervical transverse process with
its acoustic shadow.

``tissue_properties`` returns, for points given in the *reference* (diastolic, uncompressed) configuration,
the echogenicity (scattering amplitude relative to muscle) and the acoustic attenuation. Deformations by
heartbeat and probe pressure are applied by the caller (``device.sim.neck``) by mapping current positions back
to reference positions, so speckle stays attached to the tissue.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from device.sim.kernels import interp_uniform

F32 = np.float32
ECHO_EXPONENT = 2.6
"""Perceptual echo values -> scattering amplitudes: weak scatterers (fat, muscle) fall far below the fascia."""
CLUTTER = 0.2
"""Reverberation and side-lobe haze, an amplitude added everywhere (the floor of anechoic regions)."""
COHERENT_GAIN = 5.0
"""Specular interfaces also return a coherent echo (amplitude COHERENT_GAIN x line^2, no speckle)."""
LINE_WIDTH_SCALE = 0.8
"""Interface lines are this share of the widths written below (real fascia echoes are thin)."""
ADVENTITIA_ECHO = (0.25, 3.8)
"""The adventitia's echo value: a + b cos^2 of the angle between the wall's normal and the beam."""


@dataclass(frozen=True, kw_only=True)
class SubjectParams:
    """One simulated subject's anatomy (mm unless stated). Draw with :meth:`from_seed`."""

    subject: int
    # CCA: centreline x_c(y) = x0 + ax sin(2 pi y / lam_x + px), z_c(y) = z0 + slope y + az sin(...)
    cca_x0_mm: float
    cca_z0_mm: float
    cca_ax_mm: float
    cca_az_mm: float
    cca_lambda_x_mm: float
    cca_lambda_z_mm: float
    cca_phase_x: float
    cca_phase_z: float
    cca_slope: float
    lumen_radius_mm: float  # diastolic lumen radius
    imt_mm: float  # intima-media thickness (diastolic), mean along the artery
    imt_variation: float  # fractional variation of IMT along y
    intima_mm: float  # thickness of the bright lumen-intima echo layer
    adventitia_mm: float
    cca_compliance_per_n: float  # vertical flattening of the CCA per newton of contact force
    # IJV: centre offset from the CCA centre, semi-axes at rest, collapse force
    ijv_dx_mm: float
    ijv_dz_mm: float
    ijv_a_mm: float
    ijv_b_mm: float
    ijv_collapse_n: float
    # thyroid lobe (medial)
    thyroid_dx_mm: float
    thyroid_dz_mm: float
    thyroid_a_mm: float
    thyroid_b_mm: float
    thyroid_y0_mm: float
    thyroid_y1_mm: float
    # layers
    dermis_mm: float
    fat_mm: float
    scm_thickness_mm: float
    scm_centre_x_mm: float
    scm_half_width_mm: float
    bone_depth_below_cca_mm: float
    bone_x_mm: float
    bone_half_width_mm: float
    # contact mechanics: F = k (exp(indentation / d0) - 1)
    contact_k_n: float
    contact_d0_mm: float
    compression_depth_mm: float  # decay length of probe-induced tissue displacement
    texture_phases: tuple[float, ...]
    fascia: tuple[tuple[float, ...], ...] = ()
    """Extra fascial planes: (depth, a1, k1, p1, a2, k2, p2, gap_k, gap_p) of z = depth + a1 sin(k1 x + p1) + ..."""
    blobs: tuple[tuple[float, ...], ...] = ()
    """Small structures beside the vessels (vagus nerve, lymph nodes, small veins):
    (dx, dz, a, b, y0, y1, inside_echo, rim_echo, dots) relative to the CCA centre, mm."""

    @staticmethod
    def from_seed(subject: int) -> SubjectParams:
        if not isinstance(subject, int | np.integer) or subject < 0:
            raise ValueError(f"subject must be a non-negative integer seed, got {subject!r}")
        rng = np.random.default_rng([int(subject), 0xCA207])
        u = rng.uniform
        radius = u(2.75, 4.0)
        depth = u(15.5, 22.0)
        ijv_a = u(4.5, 7.0)
        thy_a = u(7.0, 10.0)
        d0 = u(3.0, 4.2)
        # Choose k so that a normal indentation of about 5 mm gives 4..9 N.
        target_n = u(4.5, 8.0)
        k = target_n / (np.exp(5.0 / d0) - 1.0)
        return SubjectParams(
            subject=int(subject),
            cca_x0_mm=u(-7.0, 7.0),
            cca_z0_mm=depth,
            cca_ax_mm=u(0.5, 2.5),
            cca_az_mm=u(0.3, 1.5),
            cca_lambda_x_mm=u(70.0, 140.0),
            cca_lambda_z_mm=u(60.0, 120.0),
            cca_phase_x=u(0, 2 * np.pi),
            cca_phase_z=u(0, 2 * np.pi),
            cca_slope=u(-0.04, 0.02),
            lumen_radius_mm=radius,
            imt_mm=u(0.4, 1.3),
            imt_variation=u(0.03, 0.10),
            intima_mm=u(0.10, 0.14),
            adventitia_mm=u(0.5, 0.9),
            cca_compliance_per_n=u(0.002, 0.006),
            ijv_dx_mm=radius + ijv_a + u(0.5, 2.5),
            ijv_dz_mm=-u(1.0, 4.0),
            ijv_a_mm=ijv_a,
            ijv_b_mm=u(3.0, 5.0),
            ijv_collapse_n=u(5.0, 11.0),
            thyroid_dx_mm=-(radius + thy_a + u(1.0, 3.0)),
            thyroid_dz_mm=u(-2.0, 1.5),
            thyroid_a_mm=thy_a,
            thyroid_b_mm=u(5.5, 8.5),
            thyroid_y0_mm=u(-60.0, -20.0),
            thyroid_y1_mm=u(15.0, 50.0),
            dermis_mm=u(1.2, 2.0),
            fat_mm=u(1.5, 4.5),
            scm_thickness_mm=u(5.0, 9.0),
            scm_centre_x_mm=u(2.0, 10.0),
            scm_half_width_mm=u(16.0, 24.0),
            bone_depth_below_cca_mm=u(9.0, 14.0),
            bone_x_mm=u(-2.0, 6.0),
            bone_half_width_mm=u(6.0, 10.0),
            contact_k_n=float(k),
            contact_d0_mm=d0,
            compression_depth_mm=u(5.0, 9.0),
            texture_phases=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, size=16)),
            **_extra_structures(int(subject), radius, depth, ijv_a),
        )

    def __post_init__(self) -> None:
        if not 2.75 - 1e-9 <= self.lumen_radius_mm <= 4.0 + 1e-9:
            raise ValueError(f"lumen diameter must be 5.5..8 mm, got {2 * self.lumen_radius_mm:.2f} mm")
        if not 0.25 - 1e-9 <= self.imt_mm <= 1.5 + 1e-9:
            raise ValueError(f"IMT must be 0.25..1.5 mm, got {self.imt_mm:.3f} mm")
        if self.intima_mm >= self.imt_mm:
            raise ValueError("the intima echo layer must be thinner than the intima-media complex")

    # --- CCA geometry --------------------------------------------------------------------------------
    def cca_centre(self, y_mm: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """CCA centreline (x, z) in mm at position(s) ``y_mm`` along the neck."""
        y = np.asarray(y_mm, dtype=np.float64)
        x = self.cca_x0_mm + self.cca_ax_mm * np.sin(2 * np.pi * y / self.cca_lambda_x_mm + self.cca_phase_x)
        z = (
            self.cca_z0_mm
            + self.cca_slope * y
            + self.cca_az_mm * np.sin(2 * np.pi * y / self.cca_lambda_z_mm + self.cca_phase_z)
        )
        return x, z

    def cca_centre_f32(self, y_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`cca_centre` for float32 arrays, by interpolation in a 0.05 mm table (fast, < 1 um error)."""
        y0, dy, centre, _ = self._tables()
        cx, cz = interp_uniform(y_mm, y0, dy, centre)
        return cx, cz

    def imt_at_f32(self, y_mm: np.ndarray) -> np.ndarray:
        """:meth:`imt_at` for float32 arrays, by table interpolation."""
        y0, dy, _, imt = self._tables()
        return interp_uniform(y_mm, y0, dy, imt)[0]

    def _tables(self) -> tuple[float, float, np.ndarray, np.ndarray]:
        """The tables' first y and step (mm), the centre's (x, z) and the IMT along y, float64."""
        cached = self.__dict__.get("_tab")
        if cached is None:
            n = 8001  # -200 .. +200 mm every 0.05 mm
            ty = -200.0 + 0.05 * np.arange(n)
            cx, cz = self.cca_centre(ty)
            cached = (-200.0, 0.05, np.stack([cx, cz]), np.asarray(self.imt_at(ty))[None, :])
            object.__setattr__(self, "_tab", cached)  # a cache on a frozen dataclass
        return cached

    def imt_at(self, y_mm: np.ndarray | float) -> np.ndarray:
        """Diastolic IMT (mm) at position(s) ``y_mm`` along the artery."""
        y = np.asarray(y_mm, dtype=np.float64)
        return self.imt_mm * (1.0 + self.imt_variation * np.sin(2 * np.pi * y / 47.0 + self.texture_phases[0]))

    def ijv_semi_axes(self, force_n: float) -> tuple[float, float]:
        """IJV semi-axes (lateral, depth) in mm under a contact force: the vein flattens, then collapses."""
        squeeze = float(np.clip(1.0 - force_n / self.ijv_collapse_n, 0.04, 1.0))
        return self.ijv_a_mm * (1.0 + 0.25 * (1.0 - squeeze)), self.ijv_b_mm * squeeze

    def contact_force_n(self, indentation_mm: np.ndarray | float) -> np.ndarray:
        """Contact pressure-equivalent force (N) for a probe indentation (mm); 0 when not touching."""
        d = np.clip(np.asarray(indentation_mm, dtype=np.float64), 0.0, None)
        return self.contact_k_n * (np.exp(d / self.contact_d0_mm) - 1.0)


def _extra_structures(subject: int, radius: float, depth: float, ijv_a: float) -> dict[str, tuple]:
    """Fascial planes and small structures, from their own random stream (the main draw stays unchanged)."""
    rng = np.random.default_rng([subject, 0xA17])
    u = rng.uniform
    fascia = tuple(
        (u(3.0, depth - radius - 1.5), u(0.3, 1.5), u(0.08, 0.25), u(0, 6.3), u(0.1, 0.6), u(0.3, 0.7), u(0, 6.3),
         u(0.15, 0.5), u(0, 6.3))
        for _ in range(int(rng.integers(2, 5)))
    )
    blobs = [
        # The vagus nerve: posterior, between the CCA and the IJV, hypoechoic with bright fascicles.
        (radius + u(0.8, 2.0), radius * u(0.5, 0.9), u(1.0, 1.5), u(0.9, 1.3), -200.0, 200.0, 0.25, 1.2, 1.0),
    ]
    for _ in range(int(rng.integers(1, 4))):  # lymph nodes and small veins in the fat around the sheath
        side = rng.choice([-1.0, 1.0])
        node = rng.random() < 0.6
        a, b = (u(2.0, 4.0), u(1.0, 2.0)) if node else (u(0.8, 1.8), u(0.6, 1.2))
        y0 = u(-60, 20)
        blobs.append((side * u(radius + 2.0, radius + ijv_a + 8.0), u(-radius - 6.0, -radius - 1.0), a, b, y0,
                      y0 + u(8, 40), 0.18 if node else 0.06, 1.6 if node else 1.0, 0.0))
    return {"fascia": fascia, "blobs": tuple(blobs)}


def _window(x: np.ndarray, z: np.ndarray, x0: float, x1: float, z0: float, z1: float
            ) -> tuple[slice, ...] | None:
    """Rows and columns of a (rows, lines) sample grid that can hold the box x0..x1, z0..z1 (mm).

    Found along the middle line and the middle row, widened by the largest change across the grid (the probe
    may be tilted), so nothing inside the box is missed.
    """
    if x.ndim != 2:
        return (slice(None),) * x.ndim
    rows, cols = x.shape
    zc, xr = z[:, cols // 2], x[rows // 2, :]
    dz = float(abs(z[rows // 2, -1] - z[rows // 2, 0])) / 2 + 0.5
    dx = float(abs(x[-1, cols // 2] - x[0, cols // 2])) / 2 + 0.5
    r_ok = np.nonzero((zc >= z0 - dz) & (zc <= z1 + dz))[0]
    c_ok = np.nonzero((xr >= x0 - dx) & (xr <= x1 + dx))[0]
    if r_ok.size == 0 or c_ok.size == 0:
        return None
    return slice(int(r_ok[0]), int(r_ok[-1]) + 1), slice(int(c_ok[0]), int(c_ok[-1]) + 1)


def _box(x: np.ndarray, z: np.ndarray, xc: np.ndarray, zc: np.ndarray, half_x: float, half_z: float,
         where: np.ndarray | None = None) -> tuple[slice, ...] | None:
    """The bounding rows and columns of the samples within ``half_x`` / ``half_z`` (mm) of a centre that may
    vary per sample (``xc``, ``zc`` broadcast against ``x``, ``z``), optionally only where ``where``; None when
    there are none. Conservative (every such sample is inside the window): found on every 4th row and column
    with the box widened by the largest spacing between those samples, then widened by 4 rows and columns."""
    xc = np.broadcast_to(xc, x.shape)
    zc = np.broadcast_to(zc, z.shape)
    if x.ndim != 2 or min(x.shape) < 16:
        inside = (np.abs(x - xc) < half_x) & (np.abs(z - zc) < half_z)
        if where is not None:
            inside &= np.broadcast_to(where, x.shape)
        if x.ndim != 2:
            return (slice(None),) * x.ndim if inside.any() else None
        rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
        if rows.size == 0:
            return None
        return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)
    k = 4
    xs, zs, xcs, zcs = x[::k, ::k], z[::k, ::k], xc[::k, ::k], zc[::k, ::k]
    # The largest step between neighbouring coarse samples, in x - xc and in z - zc, bounds how far a fine
    # sample can be from the nearest coarse one.
    u, v = xs - xcs, zs - zcs
    grow_x = max(float(np.abs(np.diff(u, axis=0)).max(initial=0.0)), float(np.abs(np.diff(u, axis=1)).max(initial=0.0)))
    grow_z = max(float(np.abs(np.diff(v, axis=0)).max(initial=0.0)), float(np.abs(np.diff(v, axis=1)).max(initial=0.0)))
    inside = (np.abs(u) < half_x + grow_x) & (np.abs(v) < half_z + grow_z)
    if where is not None:
        inside &= np.broadcast_to(where, x.shape)[::k, ::k]
    rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
    if rows.size == 0:
        return None
    return (slice(max(int(rows[0]) * k - k, 0), min(int(rows[-1]) * k + k + 1, x.shape[0])),
            slice(max(int(cols[0]) * k - k, 0), min(int(cols[-1]) * k + k + 1, x.shape[1])))


def _line(dist: np.ndarray, width_mm: float) -> np.ndarray:
    q = dist * F32(1.0 / (width_mm * LINE_WIDTH_SCALE))
    return np.exp(-(q * q))


def _stripes(u: np.ndarray, period_mm: float, width: float) -> np.ndarray:
    """Thin periodic lines along u: 1 on a line, 0 between (``width`` is a fraction of the period)."""
    q = u * F32(1.0 / period_mm)
    q -= np.floor(q)
    v = np.abs(q - F32(0.5)) * F32(2.0)  # 0 mid-period, 1 at the line
    out = np.clip((v - F32(1.0 - width)) * F32(1.0 / width), 0.0, 1.0)
    return out * out


@dataclass(frozen=True)
class TissueState:
    """What varies with time and force in the reference-configuration anatomy."""

    force_n: float = 5.0


def tissue_properties(
    s: SubjectParams, x: np.ndarray, y: np.ndarray, z: np.ndarray, state: TissueState,
    centre: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Echogenicity, attenuation and coherent interface echo at reference-configuration points.

    Parameters
    ----------
    s : the subject.
    x, y, z : float32 arrays of the same shape, reference (diastolic, uncompressed) patient coordinates, mm.
    state : force-dependent shape changes (IJV collapse).
    centre : ``s.cca_centre_f32(y)`` where the caller has it already (the deformation computes it).

    Returns
    -------
    echo : float32 array, scattering amplitude relative to muscle (blood ~0.03, bright fascia ~3).
    atten : float32 array, attenuation in dB/(cm MHz), one way.
    coherent : float32 array, the coherent (specular, speckle-free) echo amplitude of interfaces.
    """
    ph = s.texture_phases
    xf = x.astype(F32, copy=False)
    yf = y.astype(F32, copy=False)
    zf = z.astype(F32, copy=False)
    echo = np.full(xf.shape, 0.30, dtype=F32)  # fibro-fatty connective tissue of the carotid sheath region
    atten = np.full(xf.shape, 0.7, dtype=F32)
    lines = np.zeros(xf.shape, dtype=F32)  # specular interfaces (perceptual scale), also coherent below

    wav = (
        0.7 * np.sin(0.31 * xf + 0.11 * yf + ph[1])
        + 0.45 * np.sin(0.83 * xf - 0.27 * yf + ph[2])
        + 0.25 * np.sin(1.9 * xf + 0.4 * yf + ph[3])
    ).astype(F32)

    # Slowly varying heterogeneity of the connective tissue.
    hetero = 1.0 + 0.45 * np.sin(0.45 * xf + 0.6 * zf + ph[4]) * np.sin(0.37 * zf - 0.5 * xf + 0.2 * yf + ph[5])
    echo *= hetero.astype(F32)

    # --- skin and subcutaneous fat --------------------------------------------------------------------
    z_dermis = s.dermis_mm + 0.15 * wav
    dash = np.sin(1.3 * xf + 2.0 * np.sin(0.4 * xf + 0.3 * zf + ph[10]) + 0.5 * yf) > 0.1
    # Skin, fat, the SCM and the strap muscles lie above z_top (|wav| <= 1.4; their interface lines fall below
    # 1e-19 of their peak 1.5 mm away): only the rows that reach above it are evaluated.
    z_top = (s.dermis_mm + 0.21 + 1.18 * s.fat_mm + 0.42 + max(s.scm_thickness_mm + 0.35, 3.56) + 1.5)
    shallow = np.flatnonzero((zf < z_top).any(axis=-1)) if zf.ndim == 2 else None
    if shallow is None or shallow.size:
        sw = (slice(int(shallow[0]), int(shallow[-1]) + 1), slice(None)) if shallow is not None else (slice(None),)
        x_, y_, z_, wav_, zd_, dash_ = xf[sw], yf[sw], zf[sw], wav[sw], z_dermis[sw], dash[sw]
        e, at = echo[sw], atten[sw]
        z_fat = zd_ + s.fat_mm * (1.0 + 0.18 * np.sin(0.13 * x_ + 0.05 * y_ + ph[6])) + 0.3 * wav_
        in_dermis = z_ < zd_
        in_fat = (z_ >= zd_) & (z_ < z_fat)
        e = np.where(in_dermis, 0.25 + 0.2 * np.sin(3.1 * x_ + ph[7]) ** 2, e)
        e = np.where(z_ < 0.25, 1.0, e)
        septa = _stripes(z_ + 0.9 * wav_, 1.3, 0.15) * (np.sin(0.7 * x_ + 1.5 * np.sin(0.23 * x_ + ph[8])) > -0.2)
        e = np.where(in_fat, 0.08 + 0.9 * septa, e)
        at = np.where(in_fat, 0.55, at)

        # --- sternocleidomastoid (lens between the fat and the carotid sheath) and the strap muscles -------
        xs = (x_ - s.scm_centre_x_mm) / s.scm_half_width_mm
        scm_thk = s.scm_thickness_mm * np.clip(1.0 - xs**2, 0.0, None) ** 0.6
        z_scm_bottom = z_fat + scm_thk + 0.25 * wav_
        in_scm = (z_ >= z_fat) & (z_ < z_scm_bottom)
        # Perimysium: broken bright dashes roughly parallel to the muscle's surfaces (the striated look).
        u_m = z_ - z_fat + 0.35 * np.sin(0.5 * x_ + 0.2 * y_ + ph[9])
        stri = _stripes(u_m, 0.85, 0.18) * dash_
        e = np.where(in_scm, 0.13 + 0.6 * stri, e)
        at = np.where(in_scm, 1.0, at)
        ln = (1.44 * _line(z_ - z_fat, 0.22)  # superficial cervical fascia
              + 1.2 * _line(z_ - zd_, 0.18)  # dermis-fat interface (platysma)
              + 3.4 * _line(z_ - z_scm_bottom, 0.22) * (scm_thk > 0.3)).astype(F32)  # SCM deep fascia
        e = e + ln
        lines[sw] = ln

        # Strap muscles over the thyroid, medially (thin, striated).
        strap_bottom = z_fat + 3.0 + 0.4 * wav_
        in_strap = (x_ < s.scm_centre_x_mm - s.scm_half_width_mm * 0.55) & (z_ >= z_fat) & (z_ < strap_bottom)
        e = np.where(in_strap & ~in_scm, 0.25 + 0.8 * _stripes(z_ - z_fat, 0.7, 0.18) * dash_, e)
        echo[sw] = e
        atten[sw] = at
    cx, cz = s.cca_centre_f32(yf) if centre is None else centre

    # Extra fascial planes above the carotid sheath: thin, wavy, broken bright lines (evaluated only in the
    # rows and lines that can hold them: small structures must not cost a full-image pass each).
    # Where the small structures' windows are sought (each window has a 1 mm margin): the median over every 4th
    # row and line, as the centre moves by microns across a frame and the whole frame's median cost a millisecond.
    sub = (slice(None, None, 4),) * cx.ndim
    c_mid = (float(np.median(cx[sub])), float(np.median(cz[sub])))
    for depth, a1, k1, p1, a2, k2, p2, gk, gp in s.fascia:
        w = _window(xf, zf, -1e9, 1e9, depth - a1 - a2 - 1.0, depth + a1 + a2 + 1.0)
        if w is None:
            continue
        x_, y_, z_ = xf[w], yf[w], zf[w]
        zl = depth + a1 * np.sin(k1 * x_ + p1 + 0.02 * y_) + a2 * np.sin(k2 * x_ + p2) + 0.2 * wav[w]
        on = np.sin(gk * x_ + gp + 0.03 * y_) > -0.4
        ln = (2.6 * _line(z_ - zl, 0.13) * on * (z_ > z_dermis[w])).astype(F32)
        echo[w] += ln
        lines[w] += ln

    # Small structures near the vessels: the vagus nerve, lymph nodes, small veins.
    for bdx, bdz, ba, bb, by0, by1, inside, rim, dots in s.blobs:
        bxc, bzc = c_mid[0] + bdx, c_mid[1] + bdz
        w = _window(xf, zf, bxc - ba - 1.0, bxc + ba + 1.0, bzc - bb - 1.0, bzc + bb + 1.0)
        if w is None:
            continue
        x_, y_, z_ = xf[w], yf[w], zf[w]
        bx = (x_ - (cx[w] + bdx)) / ba
        bz = (z_ - (cz[w] + bdz)) / bb
        brho = np.sqrt(bx * bx + bz * bz)
        present = (y_ > by0) & (y_ < by1)
        inner = (brho < 1.0) & present
        fill = inside + dots * 1.5 * (np.sin(9.0 * x_) * np.sin(9.0 * z_) > 0.6)
        echo[w] = np.where(inner, fill, echo[w])
        lines[w] = np.where(inner, F32(0.0), lines[w])  # what a structure's inside replaces, it replaces whole
        echo[w] += (rim * _line((brho - 1.0) * bb, 0.12) * present).astype(F32)

    # --- thyroid lobe (medial to the CCA) -----------------------------------------------------------
    # Evaluated only where it or its rim can be (beyond 1.2 mm from the lobe the rim line is below 1e-27):
    # the lobe, the vein and the artery are small, and a full-image pass each would cost as much as the rest.
    yt_all = np.clip(np.minimum(yf - s.thyroid_y0_mm, s.thyroid_y1_mm - yf) / 8.0, 0.0, 1.0)
    thy_rows: tuple[slice, ...] | None = None
    w = _box(xf, zf, cx + s.thyroid_dx_mm, cz + s.thyroid_dz_mm,
             s.thyroid_a_mm * (1.0 + 1.2 / s.thyroid_b_mm), s.thyroid_b_mm + 1.2, yt_all > 0)
    if w is not None:
        x_, z_, yt = xf[w], zf[w], yt_all[w]
        ta = s.thyroid_a_mm * (0.35 + 0.65 * yt)
        tb = s.thyroid_b_mm * (0.35 + 0.65 * yt)
        tdx = (x_ - (cx[w] + s.thyroid_dx_mm)) / ta
        tdz = (z_ - (cz[w] + s.thyroid_dz_mm)) / tb
        trho = (np.abs(tdx) ** 2.6 + np.abs(tdz) ** 2.6) ** (1 / 2.6)
        in_thy = (trho < 1.0) & (yt > 0)
        echo[w] = np.where(in_thy, 0.8 + 0.12 * np.sin(2.3 * x_ + 1.7 * z_ + ph[11]), echo[w])
        atten[w] = np.where(in_thy, 0.8, atten[w])
        lines[w] = np.where(in_thy, F32(0.0), lines[w])
        thy_rows = w if zf.ndim == 2 else None
        ln = (1.6 * _line((trho - 1.0) * tb, 0.15) * (yt > 0)).astype(F32)
        echo[w] += ln
        lines[w] += ln

    # --- deep muscle, prevertebral fascia, bone and its shadow --------------------------------------
    # All of it lies below z_start (|wav| <= 1.4; the fascia line is below 1e-29 of its peak 1.5 mm away).
    z_start = float(np.min(cz)) + s.lumen_radius_mm + min(3.0 - 0.84, s.bone_depth_below_cca_mm - 1.2 - 0.35) - 1.5
    deep_rows = np.flatnonzero((zf > z_start).any(axis=-1)) if zf.ndim == 2 else None
    if deep_rows is None or deep_rows.size:
        dw = (slice(int(deep_rows[0]), int(deep_rows[-1]) + 1), slice(None)) if deep_rows is not None \
            else (slice(None),)
        x_, y_, z_, cz_, wav_ = xf[dw], yf[dw], zf[dw], cz[dw], wav[dw]
        z_bone = cz_ + s.lumen_radius_mm + s.bone_depth_below_cca_mm + 1.2 * np.sin(0.2 * x_ + ph[12])
        z_deep = cz_ + s.lumen_radius_mm + 3.0 + 0.6 * wav_
        in_deep = (z_ > z_deep) & (z_ < z_bone)
        deep_u = z_ - z_deep + 0.9 * wav_ + 0.5 * np.sin(0.9 * x_ - 0.7 * z_ + ph[13])
        e = np.where(in_deep, 0.4 + 0.8 * _stripes(deep_u, 1.7, 0.2) * dash[dw], echo[dw])
        if thy_rows is not None:  # only the thyroid's capsule can reach down here (the deep muscle replaces it)
            r0, r1 = max(thy_rows[0].start or 0, dw[0].start or 0), min(thy_rows[0].stop, dw[0].stop or zf.shape[0])
            if r1 > r0:
                sub = (slice(r0 - (dw[0].start or 0), r1 - (dw[0].start or 0)), thy_rows[1])
                tw = (slice(r0, r1), thy_rows[1])
                lines[tw] = np.where(in_deep[sub], F32(0.0), lines[tw])
        ln = (2.0 * _line(z_ - z_deep, 0.18)).astype(F32)
        e = e + ln
        lines[dw] += ln
        bone_x = np.abs(x_ - s.bone_x_mm) < s.bone_half_width_mm * (1.0 + 0.1 * np.sin(0.3 * y_))
        echo[dw] = np.where(bone_x & (np.abs(z_ - z_bone) < 0.35), 2.0, e)
        atten[dw] = np.where(bone_x & (z_ > z_bone), 60.0, atten[dw])

    # --- internal jugular vein (lateral; compressible) --------------------------------------------------
    ja, jb = s.ijv_semi_axes(state.force_n)
    jz_off = s.ijv_dz_mm + (s.ijv_b_mm - jb)  # the vein flattens from the top (pressed down)
    w = _box(xf, zf, cx + s.ijv_dx_mm, cz + jz_off, ja * (1.0 + 1.0 / jb), jb + 1.0)
    if w is not None:
        jdx = (xf[w] - (cx[w] + s.ijv_dx_mm)) / ja
        jdz = (zf[w] - (cz[w] + jz_off)) / jb
        jrho = np.sqrt(jdx**2 + jdz**2)
        in_ijv = jrho < 1.0
        echo[w] = np.where(in_ijv, 0.09, echo[w])
        atten[w] = np.where(in_ijv, 0.18, atten[w])
        lines[w] = np.where(in_ijv, F32(0.0), lines[w])
        ln = (1.8 * _line((jrho - 1.0) * jb, 0.12) * (np.abs(jdz) > 0.5)).astype(F32)
        echo[w] += ln
        lines[w] += ln

    # --- CCA: lumen, intima, media, adventitia (reference = diastolic geometry) ----------------------
    R = F32(s.lumen_radius_mm)
    # (the IMT's largest value anywhere along the artery: the window is a bound, and a pass over the frame for
    # the largest in view cost more than the few rows it would save)
    reach = float(s.lumen_radius_mm + s.imt_mm * (1.0 + abs(s.imt_variation)) + s.adventitia_mm + 0.8) + 0.01
    w = _box(xf, zf, cx, cz, reach, reach)
    if w is not None:
        yw = yf[w]
        dx = xf[w] - cx[w]
        dz = zf[w] - cz[w]
        r = np.sqrt(dx * dx + dz * dz)
        imt = s.imt_at_f32(yw)
        spec = np.abs(dz) / np.maximum(r, 1e-3)  # |cos| of the angle between the wall normal and the beam
        spec2 = spec * spec
        in_lumen = r < R
        in_intima = (r >= R) & (r < R + s.intima_mm)
        in_media = (r >= R + s.intima_mm) & (r < R + imt)
        adv_out = R + imt + s.adventitia_mm
        in_adv = (r >= R + imt) & (r < adv_out)
        e = echo[w]
        # Blood: a faint haze of its own, strongest near the wall (slow flow, partial volume) and on the near side
        # (reverberation of the near wall), none at the far wall's lumen-intima interface.
        inv_r = F32(1.0 / s.lumen_radius_mm)
        q = r * inv_r
        q2 = q * q
        near_side = np.clip(F32(0.5) - dz * inv_r, 0.0, 1.0)
        e = np.where(in_lumen, 0.32 + 0.75 * q2 * q2 * near_side, e)
        atten[w] = np.where(in_lumen, 0.35, atten[w])
        e = np.where(in_intima, 0.15 + 2.6 * spec2 * spec2, e)
        e = np.where(in_media, 0.12 + 0.1 * spec2, e)
        e = np.where(in_adv, F32(ADVENTITIA_ECHO[0]) + F32(ADVENTITIA_ECHO[1]) * spec2, e)
        sheath = (r >= adv_out) & (r < adv_out + 0.8)
        echo[w] = np.where(sheath, e * (1.0 + 0.5 * spec2) + 0.3, e)  # the fibrous carotid sheath
        lines[w] = np.where(r < adv_out, F32(0.0), lines[w])  # fascia do not cross the artery
    # The values above are on a perceptual scale; backscatter amplitudes spread wider (fat and muscle are
    # weak scatterers, fascia and adventitia specular reflectors), which this exponent restores. The
    # interfaces' coherent part (smooth, speckle-free) grows as the square of their line strength.
    base = np.maximum(echo, F32(1e-3)).astype(F32, copy=False)
    scattered = cv2.pow(base.reshape(-1, base.shape[-1]) if base.ndim else base.reshape(1, 1),
                        ECHO_EXPONENT).reshape(base.shape)  # cv2.pow: a fifth of np.power's time
    # Reverberation and side-lobe clutter: a weak haze, the floor of anechoic regions and of weak scatterers.
    echo = (scattered + F32(CLUTTER)).astype(F32, copy=False)
    coherent = lines * lines * F32(COHERENT_GAIN)
    return echo.astype(F32, copy=False), atten.astype(F32, copy=False), coherent
