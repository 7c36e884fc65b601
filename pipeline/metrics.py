"""Accuracy measures of the analysis: IMT errors and recall, Bland-Altman, cardiac-band power, volume.

The Dice and IoU of masks are ``pipeline.metrics_detect.dice`` / ``iou`` (one rule for empty masks, in
docs/analysis.md).

All functions take plain arrays; NaN marks "no value" (a frame without an IMT).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)

CARDIAC_BAND_HZ = (0.8, 2.0)
"""Default cardiac band when the heart rate is unknown (48-120 bpm)."""


@dataclass(frozen=True)
class ImtStats:
    """IMT accuracy over frames (the columns of the paper's Table I and more). Errors are predicted - true, mm.

    ``recall`` is the share of truly positive frames the method also calls positive; the error statistics are
    over frames positive for both.
    """

    frames: int
    truth_positive: int
    predicted_positive: int
    both_positive: int
    recall: float
    precision: float
    truth_mean_mm: float
    truth_sd_mm: float
    pred_mean_mm: float
    pred_sd_mm: float
    bias_mm: float
    mae_mm: float
    mse_mm2: float
    sd_error_mm: float
    max_abs_error_mm: float
    share_below_0_1_mm: float

    def as_dict(self) -> dict[str, float]:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def imt_stats(pred_mm: np.ndarray, truth_mm: np.ndarray, pred_positive: np.ndarray,
              truth_positive: np.ndarray) -> ImtStats:
    """IMT statistics for (N,) predicted and true IMT (mm) and positive flags."""
    pred = np.asarray(pred_mm, dtype=np.float64)
    truth = np.asarray(truth_mm, dtype=np.float64)
    pp = np.asarray(pred_positive, dtype=bool)
    tp = np.asarray(truth_positive, dtype=bool)
    if not (pred.shape == truth.shape == pp.shape == tp.shape):
        raise ValueError(f"shapes differ: pred {pred.shape}, truth {truth.shape}, flags {pp.shape} {tp.shape}")
    pp = pp & np.isfinite(pred)
    tp = tp & np.isfinite(truth)
    both = pp & tp
    err = pred[both] - truth[both]
    nan = float("nan")

    def stat(f: object, x: np.ndarray) -> float:
        return float(f(x)) if x.size else nan  # type: ignore[operator]

    return ImtStats(
        frames=int(pred.size), truth_positive=int(tp.sum()), predicted_positive=int(pp.sum()),
        both_positive=int(both.sum()), recall=float(both.sum() / tp.sum()) if tp.any() else nan,
        precision=float(both.sum() / pp.sum()) if pp.any() else nan,
        truth_mean_mm=stat(np.mean, truth[tp]), truth_sd_mm=stat(np.std, truth[tp]),
        pred_mean_mm=stat(np.mean, pred[pp]), pred_sd_mm=stat(np.std, pred[pp]), bias_mm=stat(np.mean, err),
        mae_mm=stat(np.mean, np.abs(err)), mse_mm2=stat(np.mean, err**2), sd_error_mm=stat(np.std, err),
        max_abs_error_mm=stat(np.max, np.abs(err)), share_below_0_1_mm=stat(np.mean, np.abs(err) < 0.1),
    )


@dataclass(frozen=True)
class BlandAltman:
    """Bland-Altman statistics: per-pair mean and difference (pred - truth), bias and 95 % limits."""

    mean: np.ndarray
    diff: np.ndarray
    bias: float
    sd: float
    lower: float
    upper: float


def bland_altman(pred: np.ndarray, truth: np.ndarray) -> BlandAltman:
    """Bland-Altman of paired measurements (NaN pairs dropped)."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    ok = np.isfinite(p) & np.isfinite(t)
    mean = (p[ok] + t[ok]) / 2.0
    diff = p[ok] - t[ok]
    bias = float(diff.mean()) if diff.size else float("nan")
    sd = float(diff.std(ddof=1)) if diff.size > 1 else float("nan")
    return BlandAltman(mean=mean, diff=diff, bias=bias, sd=sd, lower=bias - 1.96 * sd, upper=bias + 1.96 * sd)


_COLOURS = ["#1e5ac8", "#e68c28", "#3caa3c", "#c82828", "#a03ca0", "#1ea0a0", "#787878", "#c86400"]


def bland_altman_axes(ax: Any, groups: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                      title: str = "IMT: Bland-Altman") -> BlandAltman:
    """Draw a Bland-Altman plot of ``{label: (pred, truth)}`` (mm) into a matplotlib ``Axes``: points coloured
    by group, the bias and the 95 % limits of agreement over all pairs as lines. Returns the statistics over
    all pairs."""
    allp = np.concatenate([np.asarray(p, float) for p, _ in groups.values()]) if groups else np.zeros(0)
    allt = np.concatenate([np.asarray(t, float) for _, t in groups.values()]) if groups else np.zeros(0)
    ba = bland_altman(allp, allt)
    for g, (name, (p_, t_)) in enumerate(groups.items()):
        grp = bland_altman(p_, t_)
        ax.scatter(grp.mean, grp.diff, s=10, color=_COLOURS[g % len(_COLOURS)], label=f"{name} (n={grp.diff.size})",
                   zorder=3)
    ax.axhline(0.0, color="#999999", lw=0.8)
    for y, label, colour, style in ((ba.bias, "bias", "black", "-"), (ba.lower, "-1.96 SD", "#c00000", "--"),
                                    (ba.upper, "+1.96 SD", "#c00000", "--")):
        if np.isfinite(y):
            ax.axhline(y, color=colour, lw=1, ls=style)
            ax.annotate(f"{label} {y:+.3f}", xy=(1.0, y), xycoords=("axes fraction", "data"), xytext=(-4, 3),
                        textcoords="offset points", ha="right", va="bottom", fontsize=8, color=colour)
    if ba.diff.size:
        y_abs = max(float(np.abs(ba.diff).max()), abs(ba.lower) if np.isfinite(ba.lower) else 0.0,
                    abs(ba.upper) if np.isfinite(ba.upper) else 0.0, 0.1) * 1.15
        ax.set_ylim(-y_abs, y_abs)
    ax.set_xlabel("mean of predicted and true IMT, mm")
    ax.set_ylabel("predicted - true IMT, mm")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if groups:
        ax.legend(fontsize=8, loc="upper left", framealpha=0.9)
    return ba


def bland_altman_plot(
    groups: Mapping[str, tuple[np.ndarray, np.ndarray]], *, title: str = "IMT: Bland-Altman",
    size: tuple[int, int] = (900, 640), path: str | Path | None = None,
) -> np.ndarray:
    """A Bland-Altman plot (BGR uint8 (height, width, 3)) of ``{label: (pred, truth)}``, mm, drawn with
    matplotlib (:func:`bland_altman_axes`, Agg backend). Written to ``path`` as PNG when given."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    bland_altman_axes(fig.add_subplot(), groups, title=title)
    fig.tight_layout()
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    img = np.ascontiguousarray(rgba[..., 2::-1])
    if path is not None and not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return img


def heart_rate_hz(cardiac_phase: np.ndarray, times_s: np.ndarray) -> float:
    """Mean heart rate from a per-frame cardiac phase (0..1, wrapping at each beat's onset); NaN if < 2 beats."""
    phase = np.asarray(cardiac_phase, dtype=np.float64)
    t = np.asarray(times_s, dtype=np.float64)
    ok = np.isfinite(phase)
    phase, t = phase[ok], t[ok]
    if phase.size < 3:
        return float("nan")
    unwrapped = np.unwrap(phase * 2 * np.pi) / (2 * np.pi)
    beats = unwrapped[-1] - unwrapped[0]
    duration = t[-1] - t[0]
    return float(beats / duration) if duration > 0 and beats >= 1.0 else float("nan")


def cardiac_band(heart_rate: float | None) -> tuple[float, float]:
    """The band around the heart rate used for cardiac power: 0.7-2.5 times the rate (fundamental and second
    harmonic, clear of breathing at 0.2-0.3 Hz), or :data:`CARDIAC_BAND_HZ` when the rate is unknown."""
    if heart_rate is None or not np.isfinite(heart_rate) or heart_rate <= 0:
        return CARDIAC_BAND_HZ
    return 0.7 * heart_rate, 2.5 * heart_rate


def band_power(values: np.ndarray, rate_hz: float, band_hz: tuple[float, float]) -> float:
    """Power of a (detrended) series in a frequency band, from Welch's power spectral density."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 8:
        return float("nan")
    from scipy import signal  # here: importing scipy.signal takes a second, and most callers never need it

    f, p = signal.welch(x, fs=rate_hz, nperseg=min(x.size, 128), detrend="linear")
    m = (f >= band_hz[0]) & (f <= band_hz[1])
    return float(np.trapezoid(p[m], f[m])) if m.sum() > 1 else float(p[m].sum() * (f[1] - f[0]))


def power_removed(original: np.ndarray, compensated: np.ndarray, rate_hz: float,
                  band_hz: tuple[float, float]) -> float:
    """Share of the original series' power in ``band_hz`` that the compensated series no longer has."""
    p0 = band_power(original, rate_hz, band_hz)
    p1 = band_power(compensated, rate_hz, band_hz)
    return 1.0 - p1 / p0 if p0 > 0 else float("nan")


def relative_error(value: float, reference: float) -> float:
    """(value - reference) / reference."""
    return (value - reference) / reference if reference else float("nan")


def table(rows: Sequence[Sequence[str]], header: Sequence[str]) -> str:
    """A plain text table (Markdown pipe syntax) of strings."""
    cols = [list(header)] + [list(r) for r in rows]
    widths = [max(len(r[i]) for r in cols) for i in range(len(header))]
    lines = ["| " + " | ".join(c.ljust(wd) for c, wd in zip(r, widths, strict=True)) + " |" for r in cols]
    lines.insert(1, "|" + "|".join("-" * (wd + 2) for wd in widths) + "|")
    return "\n".join(lines)
