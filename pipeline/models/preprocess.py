"""Preprocessing shared by training and inference: any uint8 gray or RGB image -> a fixed-size network input.

The image is converted to grey (RGB/BGR by channel mean, which is what a grey B-mode stored as colour holds),
resized (stretched) to the network size with area averaging, and scaled to 0..1 as float32. Intensities are
not normalised per image: the gain and time-gain augmentations in training make the networks robust to them,
and an all-black frame (probe in the air) stays all black.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) -> uint8 (H, W)."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"images must be uint8 grey levels, got dtype {a.dtype}; convert with "
                         "np.clip(x, 0, 255).astype(np.uint8) after scaling to 0..255")
    if a.ndim == 3 and a.shape[2] in (1, 3, 4):
        a = a[..., 0] if a.shape[2] == 1 else a[..., :3].mean(axis=2).round().astype(np.uint8)
    if a.ndim != 2:
        raise ValueError(f"images must be (H, W) grey or (H, W, 3) colour, got shape {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise ValueError(f"images must be at least 8 x 8 pixels, got {a.shape[0]} x {a.shape[1]}")
    return a


def resize_to(gray: np.ndarray, size: int) -> np.ndarray:
    """Stretch a grey image to (size, size); area averaging when shrinking, linear when enlarging."""
    h, w = gray.shape
    interp = cv2.INTER_AREA if (h >= size and w >= size) else cv2.INTER_LINEAR
    return cv2.resize(gray, (size, size), interpolation=interp)


def batch_tensor(images: list[np.ndarray], size: int) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """A (N, 1, size, size) float tensor in 0..1 and each input's (rows, cols)."""
    grays = [to_gray(im) for im in images]
    arr = np.stack([resize_to(g, size) for g in grays]).astype(np.float32) * np.float32(1.0 / 255.0)
    return torch.from_numpy(arr)[:, None], [(int(g.shape[0]), int(g.shape[1])) for g in grays]


def crop_square(gray: np.ndarray, x0: float, y0: float, side: float, size: int
                ) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The square window (x0, y0, side; input pixels, pixel edges) of a grey image resized to (size, size),
    zero outside the image; returns it and the integer window (x0, y0, side) actually used."""
    ix0, iy0, s = int(np.floor(x0)), int(np.floor(y0)), max(int(np.ceil(side)), 8)
    h, w = gray.shape
    patch = np.zeros((s, s), np.uint8)
    ax0, ay0, ax1, ay1 = max(ix0, 0), max(iy0, 0), min(ix0 + s, w), min(iy0 + s, h)
    if ax1 > ax0 and ay1 > ay0:
        patch[ay0 - iy0:ay1 - iy0, ax0 - ix0:ax1 - ix0] = gray[ay0:ay1, ax0:ax1]
    return resize_to(patch, size), (ix0, iy0, s)
