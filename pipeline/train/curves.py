"""Training curves drawn with OpenCV (no plotting library needed): one panel per group of series."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

_COLOURS = [(200, 80, 30), (40, 160, 40), (30, 30, 220), (160, 40, 160), (20, 150, 190), (90, 90, 90)]


def _panel(series: dict[str, list[tuple[int, float]]], title: str, w: int, h: int, log_y: bool) -> np.ndarray:
    img = np.full((h, w, 3), 255, np.uint8)
    pts = {k: np.array(v, dtype=np.float64) for k, v in series.items() if len(v)}
    cv2.putText(img, title, (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if not pts:
        return img
    xs = np.concatenate([p[:, 0] for p in pts.values()])
    ys = np.concatenate([p[:, 1] for p in pts.values()])
    ys = ys[np.isfinite(ys)]
    if log_y:
        ys = np.log10(np.clip(ys, 1e-4, None))
    x_lo, x_hi = float(xs.min()), float(max(xs.max(), xs.min() + 1))
    y_lo, y_hi = (float(ys.min()), float(ys.max())) if ys.size else (0.0, 1.0)
    if y_hi - y_lo < 1e-6:
        y_lo, y_hi = y_lo - 0.5, y_hi + 0.5
    left, right, top, bottom = 60, w - 10, 30, h - 30
    cv2.rectangle(img, (left, top), (right, bottom), (0, 0, 0), 1)
    for frac in (0.0, 0.5, 1.0):
        tick = y_lo + frac * (y_hi - y_lo)
        yy = int(bottom - frac * (bottom - top))
        label = f"{10 ** tick:.3g}" if log_y else f"{tick:.3g}"
        cv2.putText(img, label, (2, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{int(x_lo)}", (left, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{int(x_hi)} iterations", (right - 110, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    for k, (name, p) in enumerate(pts.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        yv = np.log10(np.clip(p[:, 1], 1e-4, None)) if log_y else p[:, 1]
        u = left + (p[:, 0] - x_lo) / (x_hi - x_lo) * (right - left)
        v = bottom - (yv - y_lo) / (y_hi - y_lo) * (bottom - top)
        poly = np.stack([u, v], -1).round().astype(np.int32)
        ok = np.isfinite(yv)
        if ok.sum() > 1:
            cv2.polylines(img, [poly[ok]], False, colour, 1, cv2.LINE_AA)
        elif ok.any():
            cv2.circle(img, tuple(int(c) for c in poly[ok][0]), 3, colour, -1)
        cv2.putText(img, name, (left + 8, top + 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return img


def save_curves(path: Path, history: dict[str, list[tuple[int, float]]], title: str) -> None:
    """Training losses (log scale, left) and validation metrics (right) side by side, as a PNG."""
    losses = {k: v for k, v in history.items() if k.startswith("train_")}
    metrics = {k: v for k, v in history.items() if not k.startswith("train_")}
    img = np.hstack([_panel(losses, f"{title}: training loss", 560, 360, True),
                     _panel(metrics, f"{title}: validation", 560, 360, False)])
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")
