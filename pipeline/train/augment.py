"""Augmentation that matters for ultrasound, applied to a stored frame to make one network-size sample.

Geometry (one affine warp): zoom and aspect (the depth and width settings of the scanner; zooming out with the
skin line kept at the top adds black below, as a deeper setting with attenuated echoes does), crop and
translation (the CCA anywhere, sometimes cut by the edge or out of the window), small rotations (probe rocked in
plane) and left-right flips (left or right neck). No up-down flips: the skin is always at the top of a B-mode.

Intensity: overall gain and contrast (log-compressed grey levels shift and scale with gain and dynamic range),
optionally a haze lifting the dark end (``haze``),
a random smooth time-gain curve over depth, gamma, multiplicative speckle of random grain size, blur or
sharpening (scanner smoothing), electronic noise, and now and then a side of the probe losing contact
(a black band, which also removes any lumen under it from the truth).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.train.frames import VISIBLE_FRACTION


@dataclass(frozen=True, kw_only=True)
class AugmentConfig:
    zoom: tuple[float, float] = (0.72, 1.4)
    """Window scale: > 1 zooms in (crop), < 1 zooms out (padding)."""
    aspect: tuple[float, float] = (0.85, 1.18)
    top_anchor_p: float = 0.6
    rotate_p: float = 0.3
    rotate_deg: float = 6.0
    flip_p: float = 0.5
    negative_crop_p: float = 0.0
    """Share of samples cropped away from the lumen on purpose (real frames hold a CCA in every image)."""
    focus_p: float = 0.0
    """Share of samples zoomed onto the lumen: a window ``focus_scale`` times the lumen's size around it, as
    the detector's second, refining pass sees it (``pipeline.detect``)."""
    focus_scale: tuple[float, float] = (1.8, 3.4)
    focus_shift: float = 0.2
    """Window centre jitter, as a share of the window side (the first pass's box is off by about this)."""
    gain: float = 0.3
    offset: tuple[float, float] = (-10.0, 6.0)
    haze: float = 0.0
    """Largest lift of the dark end in grey levels (g -> g + h (1 - g / 255), h drawn in 0..haze): a higher
    gain or a lower dynamic range greys a scanner's lumen and flattens its contrast, which ``offset`` alone
    (at most +6) never shows. 0 (the shipped training) draws nothing."""
    tgc: float = 0.3
    gamma: float = 0.35
    speckle: float = 0.3
    blur_p: float = 0.3
    sharpen_p: float = 0.15
    noise: float = 4.0
    side_dropout_p: float = 0.05

    def __post_init__(self) -> None:
        if not 0.2 <= self.zoom[0] <= self.zoom[1] <= 5.0:
            raise ValueError(f"zoom must be an increasing pair within 0.2..5, got {self.zoom}")
        for name in ("top_anchor_p", "rotate_p", "flip_p", "negative_crop_p", "focus_p", "blur_p", "sharpen_p",
                     "side_dropout_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability within 0..1, got {getattr(self, name)}")
        if not 0.0 <= self.haze <= 100.0:
            raise ValueError(f"haze must be within 0..100 grey levels, got {self.haze}")


NO_AUGMENT = AugmentConfig(zoom=(1.0, 1.0), aspect=(1.0, 1.0), top_anchor_p=1.0, rotate_p=0.0, flip_p=0.0,
                           gain=0.0, offset=(0.0, 0.0), tgc=0.0, gamma=0.0, speckle=0.0, blur_p=0.0,
                           sharpen_p=0.0, noise=0.0, side_dropout_p=0.0)


@dataclass
class Sample:
    image: np.ndarray  # float32 (S, S), 0..1
    mask: np.ndarray  # bool (S, S)
    box: tuple[float, float, float, float] | None  # net pixels, pixel edges; None: no CCA expected
    visible: bool


def _window(rows: int, cols: int, mask: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
            ) -> tuple[float, float, float, float]:
    """Source window (x0, y0, w, h) in stored pixels."""
    if cfg.negative_crop_p and rng.uniform() < cfg.negative_crop_p and mask.any():
        rr, cc = np.nonzero(mask)
        for _ in range(10):  # a zoomed window that misses the lumen
            z = rng.uniform(1.5, 2.5)
            w, h = cols / z, rows / z
            x0, y0 = rng.uniform(0, cols - w), rng.uniform(0, rows - h)
            inside = (cc >= x0) & (cc < x0 + w) & (rr >= y0) & (rr < y0 + h)
            if inside.mean() < 0.05:
                return x0, y0, w, h
    z = float(np.exp(rng.uniform(np.log(cfg.zoom[0]), np.log(cfg.zoom[1]))))
    a = float(np.exp(rng.uniform(np.log(cfg.aspect[0]), np.log(cfg.aspect[1]))))
    if cfg.focus_p and rng.uniform() < cfg.focus_p and mask.any():
        rr, cc = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        side = rng.uniform(*cfg.focus_scale) * max(rr[-1] + 1 - rr[0], cc[-1] + 1 - cc[0])
        w, h = side * np.sqrt(a), side / np.sqrt(a)
        cx = 0.5 * (cc[0] + cc[-1] + 1) + rng.uniform(-cfg.focus_shift, cfg.focus_shift) * w
        cy = 0.5 * (rr[0] + rr[-1] + 1) + rng.uniform(-cfg.focus_shift, cfg.focus_shift) * h
        return float(cx - w / 2), float(cy - h / 2), float(w), float(h)
    w, h = cols / z * np.sqrt(a), rows / z / np.sqrt(a)
    x0 = rng.uniform(min(0.0, cols - w), max(0.0, cols - w))
    y0 = 0.0 if rng.uniform() < cfg.top_anchor_p or h >= rows else rng.uniform(0.0, rows - h)
    return float(x0), float(y0), float(w), float(h)


def _warp(src: np.ndarray, x0: float, y0: float, w: float, h: float, out: int, flip: bool, angle_deg: float,
          interp: int) -> np.ndarray:
    """Resample the source window (x0, y0, w, h; pixel edges) onto an (out, out) grid.

    Scale first (area averaging when shrinking, so speckle does not alias), then translate, flip and rotate
    at about one source pixel per output pixel. cv2 works in pixel-centre coordinates, hence the half pixels.
    """
    sx, sy = out / w, out / h
    rows, cols = src.shape
    nw, nh = max(round(cols * sx), 1), max(round(rows * sy), 1)
    shrink = nw < cols or nh < rows
    scaled = cv2.resize(src, (nw, nh), interpolation=cv2.INTER_AREA if shrink else interp)
    kx, ky = sx / (nw / cols), sy / (nh / rows)
    m = np.array([[kx, 0.0, 0.5 * kx - 0.5 - x0 * sx], [0.0, ky, 0.5 * ky - 0.5 - y0 * sy]])
    if flip:
        m[0] = [-m[0, 0], 0.0, out - 1.0 - m[0, 2]]
    if angle_deg:
        r = cv2.getRotationMatrix2D(((out - 1) / 2.0, (out - 1) / 2.0), angle_deg, 1.0)
        m = r @ np.vstack([m, [0.0, 0.0, 1.0]])
    return cv2.warpAffine(scaled, m, (out, out), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _tgc_curve(n: int, strength: float, rng: np.random.Generator) -> np.ndarray:
    knots = rng.normal(0.0, strength, size=6)
    curve = np.interp(np.linspace(0, 5, n), np.arange(6), knots)
    return np.exp(cv2.GaussianBlur(curve[:, None].astype(np.float32), (1, 0), sigmaX=0, sigmaY=n / 12)[:, 0])


def augment(image: np.ndarray, mask: np.ndarray, full_area: float, size: int, rng: np.random.Generator,
            cfg: AugmentConfig) -> Sample:
    """One augmented (size x size) sample from a stored frame; box and visibility follow the warped mask."""
    rows, cols = image.shape
    x0, y0, w, h = _window(rows, cols, mask, cfg, rng)
    flip = rng.uniform() < cfg.flip_p
    angle = float(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg)) if rng.uniform() < cfg.rotate_p else 0.0
    img = _warp(image, x0, y0, w, h, size, flip, angle, cv2.INTER_LINEAR).astype(np.float32)
    # The mask at twice the output size, for box edges to half a network pixel.
    m2 = _warp(mask.astype(np.uint8) * np.uint8(255), x0, y0, w, h, 2 * size, flip, angle, cv2.INTER_LINEAR) >= 128
    if cfg.side_dropout_p and rng.uniform() < cfg.side_dropout_p:
        band = int(rng.uniform(0.1, 0.45) * size)
        left = rng.uniform() < 0.5
        cols_out = slice(0, band) if left else slice(size - band, size)
        img[:, cols_out] = 0.0
        m2[:, slice(0, 2 * band) if left else slice(2 * (size - band), 2 * size)] = False
    m = cv2.resize(m2.astype(np.uint8) * np.uint8(255), (size, size), interpolation=cv2.INTER_AREA) >= 128
    area_scale = (size / w) * (size / h)
    visible = bool(full_area > 0 and m.sum() >= VISIBLE_FRACTION * full_area * area_scale)
    box = None
    if visible:
        rr, cc = np.flatnonzero(m2.any(axis=1)), np.flatnonzero(m2.any(axis=0))
        box = (cc[0] / 2.0, rr[0] / 2.0, (cc[-1] + 1) / 2.0, (rr[-1] + 1) / 2.0)
    img = _intensity(img, cfg, rng)
    return Sample(image=img, mask=m, box=box, visible=visible)


def _intensity(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    n = img.shape[0]
    if cfg.tgc:
        img = img * _tgc_curve(n, cfg.tgc, rng)[:, None]
    if cfg.gain:
        img = img * np.float32(np.exp(rng.uniform(-cfg.gain, cfg.gain))) + np.float32(rng.uniform(*cfg.offset))
    img = np.clip(img, 0.0, 255.0)
    if cfg.haze:
        h = np.float32(rng.uniform(0.0, cfg.haze))
        img = img + h * (np.float32(1.0) - img * np.float32(1.0 / 255.0))
    if cfg.gamma:
        g = np.float32(np.exp(rng.uniform(-cfg.gamma, cfg.gamma)))
        img = np.float32(255.0) * cv2.pow(img * np.float32(1.0 / 255.0), float(g))
    if cfg.speckle:
        grain = rng.uniform(0.4, 1.5)
        field = cv2.GaussianBlur(rng.standard_normal((n, n), dtype=np.float32), (0, 0), grain)
        field = field * np.float32(1.0 / max(float(field.std()), 1e-6))
        img = img * np.clip(1.0 + np.float32(rng.uniform(0.0, cfg.speckle)) * field, 0.0, None)
    u = rng.uniform()
    if u < cfg.blur_p:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.2)))
    elif u < cfg.blur_p + cfg.sharpen_p:
        soft = cv2.GaussianBlur(img, (0, 0), 1.0)
        img = img + np.float32(rng.uniform(0.2, 0.8)) * (img - soft)
    if cfg.noise:
        img = img + np.float32(rng.uniform(0.0, cfg.noise)) * rng.standard_normal(img.shape, dtype=np.float32)
    return (np.clip(np.round(img), 0.0, 255.0) * np.float32(1.0 / 255.0)).astype(np.float32)
