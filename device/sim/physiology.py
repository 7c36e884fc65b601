"""Seeded physiology of the simulated patient: heartbeat, breathing, swallowing and slow drift.

Everything is a deterministic function of simulation time ``t_s`` (seconds since the simulated session
started) and the subject's seed, so the same subject at the same time always looks the same, whatever order
frames are rendered in.

Patient displacement is the rigid motion of the neck tissue relative to the robot base, in the patient frame
(mm): x across the neck, y along it (cranial positive), z into the neck.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Beats are pre-drawn over this horizon; beyond it the sequence repeats (a sweep lasts well under this).
_HORIZON_S = 1200.0


@dataclass(frozen=True, kw_only=True)
class PhysiologyConfig:
    """Which physiological motions are simulated, and how strongly. Defaults are a calm supine patient."""

    heartbeat: bool = True
    breathing: bool = True
    drift: bool = True
    swallow_times_s: tuple[float, ...] | None = None
    """Start times of swallows. ``None``: drawn from the seed at about one per ``swallow_interval_s``."""
    swallow_interval_s: float = 30.0
    swallow_duration_s: float = 1.0

    def __post_init__(self) -> None:
        if self.swallow_interval_s <= 0:
            raise ValueError(f"swallow_interval_s must be > 0 s, got {self.swallow_interval_s}")
        if not 0.2 <= self.swallow_duration_s <= 5.0:
            raise ValueError(f"swallow_duration_s must be within 0.2..5 s, got {self.swallow_duration_s}")
        if self.swallow_times_s is not None and any(t < 0 for t in self.swallow_times_s):
            raise ValueError("swallow_times_s must be >= 0 s")


@dataclass(frozen=True, kw_only=True)
class PhysiologyParams:
    """Per-subject physiological constants, drawn from the subject seed."""

    heart_rate_bpm: float
    rr_variability: float  # beat-to-beat standard deviation of the RR interval, as a fraction
    distension: float  # systolic diameter increase over diastolic, fraction (0.05..0.12)
    breath_rate_hz: float
    breath_amplitude_mm: float
    breath_direction: tuple[float, float, float]
    swallow_amplitude_mm: float
    swallow_direction: tuple[float, float, float]
    drift_amplitude_mm: float

    @staticmethod
    def draw(rng: np.random.Generator) -> PhysiologyParams:
        bd = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5), 1.0])
        sd = np.array([rng.uniform(-0.3, 0.3), 1.0, rng.uniform(-0.6, 0.6)])
        return PhysiologyParams(
            heart_rate_bpm=float(rng.uniform(50, 100)),
            rr_variability=float(rng.uniform(0.02, 0.06)),
            distension=float(rng.uniform(0.05, 0.12)),
            breath_rate_hz=float(rng.uniform(0.2, 0.3)),
            breath_amplitude_mm=float(rng.uniform(0.5, 2.0)),
            breath_direction=tuple(float(v) for v in bd / np.linalg.norm(bd)),  # type: ignore[arg-type]
            swallow_amplitude_mm=float(rng.uniform(3.0, 6.0)),
            swallow_direction=tuple(float(v) for v in sd / np.linalg.norm(sd)),  # type: ignore[arg-type]
            drift_amplitude_mm=float(rng.uniform(0.2, 0.8)),
        )


def distension_waveform(phase: np.ndarray | float) -> np.ndarray:
    """Normalised CCA diameter waveform over one beat: 0 at end-diastole, 1 at the systolic peak.

    A systolic upstroke over the first 12 % of the beat, a dicrotic notch near 38 %, then a diastolic decay
    back to 0 at the next beat (the shape of a carotid distension curve measured by wall tracking).
    """
    if np.ndim(phase) == 0:  # one instant (the firmware's force at 250 Hz, each frame): scalar maths, 30x faster
        return np.asarray(_distension_scalar(float(phase)))
    p = np.mod(np.asarray(phase, dtype=np.float64), 1.0)
    rise = 0.5 * (1.0 - np.cos(np.pi * np.clip(p / 0.12, 0.0, 1.0)))
    tau = 0.28
    q = np.clip(p - 0.12, 0.0, None)
    end = np.exp(-0.88 / tau)
    decay = (np.exp(-q / tau) - end) / (1.0 - end)
    notch = -0.10 * np.exp(-(((p - 0.36) / 0.025) ** 2)) + 0.06 * np.exp(-(((p - 0.42) / 0.04) ** 2))
    out = np.where(p < 0.12, rise, decay + notch * np.sin(np.pi * np.clip(q / 0.88, 0, 1)))
    return np.clip(out, 0.0, 1.0)


def _distension_scalar(phase: float) -> float:
    """``distension_waveform`` for one phase, the same formula in Python floats."""
    p = phase % 1.0
    if p < 0.12:
        out = 0.5 * (1.0 - math.cos(math.pi * min(max(p / 0.12, 0.0), 1.0)))
    else:
        tau = 0.28
        q = max(p - 0.12, 0.0)
        end = math.exp(-0.88 / tau)
        decay = (math.exp(-q / tau) - end) / (1.0 - end)
        notch = -0.10 * math.exp(-(((p - 0.36) / 0.025) ** 2)) + 0.06 * math.exp(-(((p - 0.42) / 0.04) ** 2))
        out = decay + notch * math.sin(math.pi * min(max(q / 0.88, 0.0), 1.0))
    return min(max(out, 0.0), 1.0)


class Physiology:
    """Heartbeat, breathing, swallowing and drift of one subject, as functions of time."""

    def __init__(self, params: PhysiologyParams, config: PhysiologyConfig, seed: int) -> None:
        self.params = params
        self.config = config
        rng = np.random.default_rng([seed, 0x9E7])
        rr_mean = 60.0 / params.heart_rate_bpm
        n = int(_HORIZON_S / rr_mean * 1.3) + 2
        # Respiratory sinus arrhythmia plus random beat-to-beat variability.
        rr = rr_mean * (1.0 + params.rr_variability * rng.standard_normal(n))
        onsets = np.concatenate([[0.0], np.cumsum(rr)])
        rsa = 0.03 * rr_mean * np.sin(2 * np.pi * params.breath_rate_hz * onsets)
        self._onsets = onsets + rsa - rng.uniform(0, rr_mean)
        self._breath_phase = float(rng.uniform(0, 2 * np.pi))
        self._drift_f = rng.uniform(0.004, 0.02, size=(3, 3))
        self._drift_phase = rng.uniform(0, 2 * np.pi, size=(3, 3))
        self._drift_dir = np.array([0.6, 0.6, 0.4])
        if config.swallow_times_s is not None:
            self.swallow_times_s = np.asarray(config.swallow_times_s, dtype=np.float64)
        else:
            gaps = rng.exponential(config.swallow_interval_s, size=int(_HORIZON_S / config.swallow_interval_s) * 2)
            self.swallow_times_s = np.cumsum(gaps + 3.0) - rng.uniform(0, config.swallow_interval_s * 0.5)
            self.swallow_times_s = self.swallow_times_s[self.swallow_times_s > 2.0]

    # --- heartbeat -----------------------------------------------------------------------------------
    def cardiac_phase(self, t_s: float) -> float:
        """Fraction (0..1) of the current beat elapsed at ``t_s``; 0 at end-diastole (the beat's onset)."""
        t = float(t_s) % _HORIZON_S
        i = int(np.searchsorted(self._onsets, t, side="right")) - 1
        i = min(max(i, 0), len(self._onsets) - 2)
        return min(max(float((t - self._onsets[i]) / (self._onsets[i + 1] - self._onsets[i])), 0.0), 1.0 - 1e-9)

    def distension(self, t_s: float) -> float:
        """Lumen diameter relative to diastole minus one (0 at end-diastole, ``params.distension`` at peak)."""
        if not self.config.heartbeat:
            return 0.0
        return float(self.params.distension * distension_waveform(self.cardiac_phase(t_s)))

    # --- patient motion ------------------------------------------------------------------------------
    def swallow_progress(self, t_s: float) -> float:
        """0 outside a swallow, rising to 1 mid-swallow and back (raised cosine over the duration)."""
        d = self.config.swallow_duration_s
        k = np.searchsorted(self.swallow_times_s, t_s, side="right") - 1
        if k < 0:
            return 0.0
        u = (t_s - self.swallow_times_s[k]) / d
        if not 0.0 <= u <= 1.0:
            return 0.0
        return float(0.5 * (1.0 - np.cos(2 * np.pi * u)))

    def displacement_mm(self, t_s: float) -> np.ndarray:
        """Rigid displacement of the neck tissue relative to the robot base at ``t_s`` (patient frame, mm)."""
        p = self.params
        d = np.zeros(3)
        if self.config.breathing:
            s = np.sin(2 * np.pi * p.breath_rate_hz * t_s + self._breath_phase)
            d += p.breath_amplitude_mm * 0.5 * s * np.asarray(p.breath_direction)
        if self.config.drift:
            w = np.sin(2 * np.pi * self._drift_f * t_s + self._drift_phase) - np.sin(self._drift_phase)
            d += p.drift_amplitude_mm * self._drift_dir * w.mean(axis=1)
        if self.swallow_times_s.size:
            d += p.swallow_amplitude_mm * self.swallow_progress(t_s) * np.asarray(p.swallow_direction)
        return d
