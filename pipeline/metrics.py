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

import cv2
import numpy as np
from scipy import signal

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


_COLOURS = [(200, 90, 30), (40, 140, 230), (60, 170, 60), (40, 40, 200), (160, 60, 160), (30, 160, 160),
            (120, 120, 120), (0, 100, 200)]


def bland_altman_plot(
    groups: Mapping[str, tuple[np.ndarray, np.ndarray]], *, title: str = "IMT: Bland-Altman",
    size: tuple[int, int] = (900, 640), path: str | Path | None = None,
) -> np.ndarray:
    """Draw a Bland-Altman plot (BGR uint8 (height, width, 3)) of ``{label: (pred, truth)}``, mm.

    Points are coloured by group; the bias and the 95 % limits of agreement over all pairs are drawn as
    lines. Written to ``path`` as PNG when given.
    """
    w, h = size
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    allp = np.concatenate([np.asarray(p, float) for p, _ in groups.values()]) if groups else np.zeros(0)
    allt = np.concatenate([np.asarray(t, float) for _, t in groups.values()]) if groups else np.zeros(0)
    ba = bland_altman(allp, allt)
    left, right, top, bottom = 90, 30, 50, 70
    if ba.mean.size:
        x_lo, x_hi = float(ba.mean.min()), float(ba.mean.max())
        pad = max(0.05 * (x_hi - x_lo), 0.05)
        x_lo, x_hi = x_lo - pad, x_hi + pad
        y_abs = max(float(np.abs(ba.diff).max()), abs(ba.lower), abs(ba.upper), 0.1) * 1.15
    else:
        x_lo, x_hi, y_abs = 0.0, 1.0, 0.2
    y_lo, y_hi = -y_abs, y_abs

    def px(x: float, y: float) -> tuple[int, int]:
        return (round(left + (x - x_lo) / (x_hi - x_lo) * (w - left - right)),
                round(h - bottom - (y - y_lo) / (y_hi - y_lo) * (h - top - bottom)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for x in _ticks(x_lo, x_hi):
        q = px(x, y_lo)
        cv2.line(img, q, (q[0], q[1] + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{x:.2f}", (q[0] - 18, q[1] + 22), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for y in _ticks(y_lo, y_hi):
        q = px(x_lo, y)
        cv2.line(img, (q[0] - 5, q[1]), q, (0, 0, 0), 1)
        cv2.line(img, (q[0] + 1, q[1]), (w - right - 1, q[1]), (235, 235, 235), 1)
        cv2.putText(img, f"{y:+.2f}", (q[0] - 60, q[1] + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for y, label, style in ((0.0, "", (150, 150, 150)), (ba.bias, f"bias {ba.bias:+.3f}", (0, 0, 0)),
                            (ba.lower, f"-1.96 SD {ba.lower:+.3f}", (0, 0, 200)),
                            (ba.upper, f"+1.96 SD {ba.upper:+.3f}", (0, 0, 200))):
        if not np.isfinite(y):
            continue
        a, b = px(x_lo, y), px(x_hi, y)
        cv2.line(img, a, b, style, 1, cv2.LINE_AA)
        if label:
            (tw, th), _ = cv2.getTextSize(label, font, 0.45, 1)
            org = (b[0] - tw - 6, b[1] - 6)
            cv2.rectangle(img, (org[0] - 2, org[1] - th - 2), (org[0] + tw + 2, org[1] + 3), (255, 255, 255), -1)
            cv2.putText(img, label, org, font, 0.45, style, 1, cv2.LINE_AA)
    for g, (_, (p_, t_)) in enumerate(groups.items()):
        grp = bland_altman(p_, t_)
        for m, d in zip(grp.mean, grp.diff, strict=True):
            cv2.circle(img, px(float(m), float(d)), 3, _COLOURS[g % len(_COLOURS)], -1, cv2.LINE_AA)
    if groups:
        legend_w = max(cv2.getTextSize(f"{n} (n=0000)", font, 0.45, 1)[0][0] for n in groups) + 34
        cv2.rectangle(img, (left + 4, top + 6), (left + 4 + legend_w, top + 10 + 20 * len(groups)), (255, 255, 255),
                      -1)
        cv2.rectangle(img, (left + 4, top + 6), (left + 4 + legend_w, top + 10 + 20 * len(groups)), (200, 200, 200),
                      1)
    for g, (name, (p_, _)) in enumerate(groups.items()):
        cv2.circle(img, (left + 14, top + 18 + 20 * g), 5, _COLOURS[g % len(_COLOURS)], -1, cv2.LINE_AA)
        n_pairs = int(np.isfinite(np.asarray(p_, float)).sum())
        cv2.putText(img, f"{name} (n={n_pairs})", (left + 26, top + 23 + 20 * g), font, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    scale = 0.6
    while scale > 0.35 and cv2.getTextSize(title, font, scale, 1)[0][0] > w - left - right:
        scale -= 0.05
    cv2.putText(img, title, (left, 32), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "mean of predicted and true IMT, mm", (w // 2 - 150, h - 20), font, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    ylab = np.full((24, 260, 3), 255, dtype=np.uint8)
    cv2.putText(ylab, "predicted - true IMT, mm", (4, 17), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    ylab = np.asarray(cv2.rotate(ylab, cv2.ROTATE_90_COUNTERCLOCKWISE), dtype=np.uint8)
    y0 = max((h - ylab.shape[0]) // 2, 0)
    img[y0:y0 + ylab.shape[0], 4:4 + ylab.shape[1]] = ylab[: h - y0]
    if path is not None and not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return img


def _ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    span = hi - lo
    step = 10 ** np.floor(np.log10(span / n))
    for m in (1, 2, 5, 10):
        if span / (m * step) <= n:
            step *= m
            break
    first = np.ceil(lo / step) * step
    return [float(v) for v in np.arange(first, hi + 1e-9, step)]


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
