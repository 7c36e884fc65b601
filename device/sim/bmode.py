"""B-mode image formation for a linear probe, by the convolution model of ultrasound speckle.

The received baseband (IQ) signal of a scan line is the tissue's complex scattering amplitude convolved with the
probe's point-spread function (PSF). Here:

* Scatterers are a fixed complex Gaussian field on a lattice in *tissue* coordinates, sampled by trilinear
  interpolation at each image sample's reference position. Because the field is attached to the tissue and the
  lattice is no finer than the image sampling, a probe shift of a fraction of a resolution cell shifts the
  speckle with it (optical flow on these images means something), while moving out of plane by more than the
  elevational cell decorrelates it, as a real slice thickness does.
* The PSF is a separable Gaussian: axial width from the pulse length at the centre frequency, lateral width
  from the beam, narrowest at the focal depth.
* Specular interfaces (fascia, the jugular vein's wall, the thyroid capsule) add a coherent echo to the
  speckle (a Rician rather than Rayleigh envelope): smooth bright lines, as on real scanners.
* Envelope detection is the modulus of the IQ signal; electronic noise is added before it.
* Attenuation accumulates along each beam (dB/(cm MHz), two way) and time-gain compensation (TGC) removes a
  nominal soft-tissue attenuation, so regions below the blood-filled lumen come out brighter (posterior
  enhancement) and regions below bone dark (shadow).
* Log compression maps a dynamic range (dB) to 8 bits.

The lines are computed at the probe's line density and scan-converted (interpolated) to the output columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from device.sim.kernels import sample_lattice

F32 = np.float32

# Scatterer lattice (mm): lateral, elevational, axial. The lattice is periodic over 38.4 x 38.4 x 40.3 mm.
_LATTICE_MM = (0.24, 0.30, 0.12)
_LATTICE_N = (160, 128, 336)
NEAR_FIELD_DEFOCUS = 0.3
"""Above the focus the beam widens this share of what it does below it (dynamic receive focusing with an
aperture that grows with depth keeps the near field's lateral resolution)."""


@dataclass(frozen=True, kw_only=True)
class ImageConfig:
    """Geometry and acquisition settings of the simulated probe and scanner."""

    depth_mm: float = 40.0
    width_mm: float = 38.0
    mm_per_row: float = 0.08
    mm_per_col: float = 0.08
    frequency_mhz: float = 7.5
    axial_fwhm_mm: float = 0.25
    """Axial resolution (PSF full width at half maximum): pulse length and the scanner's smoothing."""
    lateral_fwhm_mm: float = 0.55
    """Lateral resolution at the focal depth; the beam widens by up to half again below it (less above it)."""
    n_lines: int = 160
    focus_mm: float = 18.0
    dynamic_range_db: float = 50.0
    gain_db: float = -20.0
    tgc_fraction: float = 0.5
    """Share of the nominal soft-tissue attenuation that TGC compensates (real presets under-compensate)."""
    noise_db: float = -46.0
    """Electronic noise level relative to a muscle-level echo."""
    frame_rate_hz: float = 30.0
    speckle_reduction: float = 0.4
    """Strength (0..1) of the scanner's speckle-reduction filter."""
    black_level: int = 1
    """Grey level of no echo (the real frames of ``shared/data/momot`` show 1, not 0, wherever there is none)."""

    def __post_init__(self) -> None:
        checks = [
            (5.0 <= self.depth_mm <= 120.0, f"depth_mm must be 5..120 mm, got {self.depth_mm}"),
            (5.0 <= self.width_mm <= 80.0, f"width_mm must be 5..80 mm, got {self.width_mm}"),
            (0.02 <= self.mm_per_row <= 0.5, f"mm_per_row must be 0.02..0.5 mm, got {self.mm_per_row}"),
            (0.02 <= self.mm_per_col <= 0.5, f"mm_per_col must be 0.02..0.5 mm, got {self.mm_per_col}"),
            (5.0 <= self.frequency_mhz <= 18.0, f"frequency_mhz must be 5..18 MHz, got {self.frequency_mhz}"),
            (0.05 <= self.axial_fwhm_mm <= 2.0, f"axial_fwhm_mm must be 0.05..2 mm, got {self.axial_fwhm_mm}"),
            (0.1 <= self.lateral_fwhm_mm <= 4.0, f"lateral_fwhm_mm must be 0.1..4 mm, got {self.lateral_fwhm_mm}"),
            (32 <= self.n_lines <= 1024, f"n_lines must be 32..1024, got {self.n_lines}"),
            (20.0 <= self.dynamic_range_db <= 90.0, "dynamic_range_db must be 20..90 dB"),
            (0.0 <= self.tgc_fraction <= 1.2, "tgc_fraction must be 0..1.2"),
            (0.0 < self.frame_rate_hz <= 200.0, "frame_rate_hz must be within 0..200 Hz"),
            (0.0 <= self.speckle_reduction <= 1.0, "speckle_reduction must be 0..1"),
            (0 <= self.black_level <= 32, f"black_level must be 0..32, got {self.black_level}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @property
    def shape(self) -> tuple[int, int]:
        """Output image (rows, cols)."""
        return round(self.depth_mm / self.mm_per_row), round(self.width_mm / self.mm_per_col)

    @property
    def axial_sigma_mm(self) -> float:
        return self.axial_fwhm_mm / 2.355

    @property
    def lateral_sigma_mm(self) -> float:
        return self.lateral_fwhm_mm / 2.355


def scatterer_lattice() -> tuple[np.ndarray, np.ndarray]:
    """The shared complex scatterer field (real and imaginary planes, (x, y, z) order), drawn from a fixed seed."""
    rng = np.random.default_rng(0x5CA77E5)
    shape = _LATTICE_N
    re = rng.standard_normal(shape, dtype=np.float32)
    im = rng.standard_normal(shape, dtype=np.float32)
    return re, im


@lru_cache(maxsize=1)
def _lattice_planes() -> np.ndarray:
    """The lattice as elevational planes of two-channel images: (y, z, x, re/im) float32, built once (55 MB)."""
    re, im = scatterer_lattice()
    planes = np.empty((_LATTICE_N[1], _LATTICE_N[2], _LATTICE_N[0], 2), dtype=np.float32)
    planes[..., 0] = re.transpose(1, 2, 0)
    planes[..., 1] = im.transpose(1, 2, 0)
    return planes


def sample_scatterers(x: np.ndarray, y: np.ndarray, z: np.ndarray, offset: tuple[float, float, float]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Trilinearly interpolated complex scatterer amplitude at tissue points (mm), periodic lattice.

    Each point from the eight lattice nodes around it, normalised by the local weight energy (trilinear
    interpolation lowers the variance between nodes; the normalisation keeps the speckle statistics stationary,
    with no faint lattice pattern). One compiled pass over the points (:func:`device.sim.kernels.sample_lattice`),
    whatever the probe's tilt out of the plane.
    """
    return sample_lattice(x, y, z, offset, _LATTICE_MM, _lattice_planes())


_NOISE_BANK_ROWS = 4096


@lru_cache(maxsize=4)
def _noise_bank(lines: int) -> np.ndarray:
    """White Gaussian noise, (2, 4096, lines) float32, drawn once: each frame takes its two planes from a random
    row offset and column roll of it (drawing 2 x rows x lines normals per frame costs more than the rest of
    the image formation's arithmetic)."""
    return np.random.default_rng(0x0015E).standard_normal((2, _NOISE_BANK_ROWS, lines), dtype=F32)


def _noise_planes(rng: np.random.Generator, rows: int, lines: int) -> tuple[np.ndarray, np.ndarray]:
    """This frame's electronic noise (real, imaginary): white, unit variance, chosen by ``rng``."""
    if rows > _NOISE_BANK_ROWS // 2:
        return rng.standard_normal((rows, lines), dtype=F32), rng.standard_normal((rows, lines), dtype=F32)
    bank = _noise_bank(lines)
    r0, r1 = (int(v) for v in rng.integers(0, _NOISE_BANK_ROWS - rows, size=2))
    c0, c1 = (int(v) for v in rng.integers(0, lines, size=2))
    return np.roll(bank[0, r0:r0 + rows], c0, axis=1), np.roll(bank[1, r1:r1 + rows], c1, axis=1)


def form_image(
    cfg: ImageConfig,
    echo: np.ndarray,
    atten_db_cm_mhz: np.ndarray,
    scat_re: np.ndarray,
    scat_im: np.ndarray,
    contact: np.ndarray,
    noise_rng: np.random.Generator,
    coherent: np.ndarray | None = None,
) -> np.ndarray:
    """Beamformed lines -> 8-bit B-mode image.

    Parameters
    ----------
    echo, atten_db_cm_mhz, scat_re, scat_im : float32 (rows, lines) maps at the line sample positions.
    contact : bool (lines,) whether each line's element couples to the skin (no coupling: no echoes).
    noise_rng : generator for the electronic noise of this frame.
    coherent : float32 (rows, lines), optional: the specular interfaces' coherent echo amplitude, added in
        phase (no speckle) before the PSF, so fascia come out as smooth bright lines.

    Returns
    -------
    uint8 (rows, cols) image, scan-converted to ``cfg.shape``.
    """
    rows, lines = echo.shape
    dz_mm = cfg.depth_mm / rows
    dx_mm = cfg.width_mm / lines
    # Attenuation along the beam, two way, minus the nominal soft-tissue part that TGC compensates.
    alpha = atten_db_cm_mhz * F32(cfg.frequency_mhz * 2.0 * dz_mm / 10.0)
    loss_db = np.cumsum(alpha, axis=0)
    tgc_db = (np.arange(rows, dtype=F32) * F32(cfg.tgc_fraction * 0.7 * cfg.frequency_mhz * 2.0 * dz_mm / 10.0))
    gain = cv2.exp((tgc_db[:, None] - loss_db) * F32(np.log(10.0) / 20.0))
    gain = gain * contact[None, :].astype(F32)
    amp = echo * gain
    iq_re = amp * scat_re
    iq_im = amp * scat_im
    sig_z = cfg.axial_sigma_mm / dz_mm
    sig_x = cfg.lateral_sigma_mm / dx_mm
    # The PSF's blur lowers the speckle power by its area; restore a unit mean power for a unit echo.
    norm = F32(np.sqrt(2.0 * np.sqrt(np.pi) * max(sig_x, 0.3) * 2.0 * np.sqrt(np.pi) * max(sig_z, 0.3)) / np.sqrt(2.0))
    if coherent is not None:
        iq_re += coherent * gain * F32(1.0 / norm)
    iq_re = cv2.GaussianBlur(iq_re, (0, 0), sigmaX=max(sig_x, 0.3), sigmaY=max(sig_z, 0.3))
    iq_im = cv2.GaussianBlur(iq_im, (0, 0), sigmaX=max(sig_x, 0.3), sigmaY=max(sig_z, 0.3))
    # Out of focus the beam is wider: blend in a laterally wider blur with depth distance from the focus.
    depth = (np.arange(rows, dtype=F32) + 0.5) * F32(dz_mm)
    defocus = np.clip(np.abs(depth - F32(cfg.focus_mm)) / F32(cfg.focus_mm), 0.0, 1.0)
    defocus = np.where(depth < F32(cfg.focus_mm), defocus * F32(NEAR_FIELD_DEFOCUS), defocus)[:, None]
    wide_re = cv2.GaussianBlur(iq_re, (0, 0), sigmaX=max(sig_x * 1.5, 0.3), sigmaY=0.3)
    wide_im = cv2.GaussianBlur(iq_im, (0, 0), sigmaX=max(sig_x * 1.5, 0.3), sigmaY=0.3)
    iq_re = iq_re + defocus * (wide_re - iq_re)
    iq_im = iq_im + defocus * (wide_im - iq_im)
    noise = F32(10.0 ** (cfg.noise_db / 20.0))
    noise_re, noise_im = _noise_planes(noise_rng, rows, lines)
    iq_re = iq_re * norm + noise * noise_re
    iq_im = iq_im * norm + noise * noise_im
    env = cv2.magnitude(iq_re, iq_im)
    # Log compression: a muscle-level echo (amplitude ~1) sits ~20 dB below the top of the display range.
    db = cv2.log(env + F32(1e-6)) * F32(20.0 / np.log(10.0)) + F32(cfg.gain_db)
    top = F32(14.0)
    img = (db - (top - F32(cfg.dynamic_range_db))) * F32(255.0 / cfg.dynamic_range_db)
    # The scanner's speckle-reduction smoothing on the log image (removes the deep one-pixel speckle nulls).
    img = cv2.GaussianBlur(img, (0, 0), sigmaX=0.6, sigmaY=max(0.6 * cfg.axial_sigma_mm / dz_mm, 0.5))
    # Speckle reduction lowers speckle contrast without coarsening it: blend with a smoother version.
    smooth = cv2.GaussianBlur(img, (0, 0), sigmaX=1.5, sigmaY=max(3.0 * cfg.axial_sigma_mm / dz_mm, 1.0))
    img = img + F32(cfg.speckle_reduction) * (smooth - img)
    img = np.clip(img, 0, 255).astype(F32)
    out_rows, out_cols = cfg.shape
    img = cv2.resize(img, (out_cols, out_rows), interpolation=cv2.INTER_LINEAR)
    return np.clip(img + 0.5, cfg.black_level, 255).astype(np.uint8)
