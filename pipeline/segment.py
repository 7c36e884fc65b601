"""CCA lumen segmentation with a small UNet: a bool mask the size of the input image.

The wrapper converts to grey, stretches the image to the network size, runs the UNet, resizes the logits back
to the input size (bilinear, so the outline is smooth at full resolution), thresholds them, and keeps the
largest connected region: there is one CCA in a transverse image, and a stray blob elsewhere (a jugular vein,
a dark fascial gap) is not it. Then, as the detector does, a second pass of the same network on a window
``REFINE_SCALE`` times the first mask's size around it gives the outline at about twice the resolution (the
network is trained on both views).

>>> seg = Segmenter.load()
>>> mask = seg(image)          # bool (H, W)
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from pipeline.models.nets import UNet, fuse_conv_bn
from pipeline.models.preprocess import crop_square, resize_to, to_gray
from pipeline.models.weights import load_weights

log = logging.getLogger(__name__)

MIN_AREA_FRACTION = 2e-4
"""A largest region smaller than this share of the image is noise, not a CCA: the mask is then empty."""
REFINE_SCALE = 2.6
"""Side of the second pass's window, in multiples of the first mask's larger side (training: 1.8-3.4)."""


Box = tuple[float, float, float, float]


def largest_region(mask: np.ndarray, min_area_px: float = 0.0, box: Box | None = None) -> np.ndarray:
    """The largest 8-connected region of a bool mask (empty if it is smaller than ``min_area_px``).

    With ``box`` (x0, y0, x1, y1, pixel edges: where a detector found the CCA), the region with the most pixels
    inside the box instead; empty if no region reaches into it (a dark region elsewhere is not that CCA).
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, dtype=bool)
    if box is None:
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    else:
        h, w = mask.shape
        x0, y0 = min(max(int(np.floor(box[0])), 0), w), min(max(int(np.floor(box[1])), 0), h)
        x1, y1 = min(max(int(np.ceil(box[2])), 0), w), min(max(int(np.ceil(box[3])), 0), h)
        inside = np.bincount(labels[y0:y1, x0:x1].ravel(), minlength=n)[1:]
        if not inside.any():
            return np.zeros(mask.shape, dtype=bool)
        k = 1 + int(np.argmax(inside))
    if stats[k, cv2.CC_STAT_AREA] < min_area_px:
        return np.zeros(mask.shape, dtype=bool)
    return labels == k


class Segmenter:
    """Runs a :class:`UNet` on images of any size; see the module docstring.

    Parameters
    ----------
    net : the network (weights loaded).
    size : square network input size, pixels (a multiple of 8).
    info : metadata of the weights (training version, checksum, data, metrics).
    """

    def __init__(self, net: UNet, *, size: int, info: dict[str, Any] | None = None, refine: bool = True) -> None:
        if size % 8 or not 64 <= size <= 1024:
            raise ValueError(f"segmenter input size must be a multiple of 8 within 64..1024, got {size}")
        # channels-last: oneDNN runs these convolutions 1.6-1.9 times faster on the CPU than in NCHW.
        net.eval().to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # (in place)
        self.net = net
        self.size = int(size)
        self.info: dict[str, Any] = dict(info or {})
        self.refine = bool(refine)

    @classmethod
    def load(cls, path: str | Path | None = None, *, fuse: bool = True) -> Segmenter:
        """The shipped segmenter, or the weights file at ``path`` (read with ``weights_only=True``)."""
        payload = load_weights(None if path is None else Path(path), "segmenter")
        arch = payload["arch"]
        net = UNet(base=int(arch["base"]))
        net.load_state_dict(payload["state_dict"])
        net.eval()
        if fuse:
            fuse_conv_bn(net)
        return cls(net, size=int(arch["size"]), info=dict(payload["info"]), refine=bool(arch.get("refine", False)))

    def _logits(self, patches: list[np.ndarray]) -> np.ndarray:
        """Network logits (N, size, size) of (size, size) uint8 patches."""
        x = torch.from_numpy(np.stack(patches).astype(np.float32) * np.float32(1.0 / 255.0))[:, None]
        with torch.inference_mode():
            return self.net(x.contiguous(memory_format=torch.channels_last))[:, 0].contiguous().numpy()

    def predict_batch(self, images: list[np.ndarray], boxes: list[Box | None] | None = None) -> list[np.ndarray]:
        """Lumen masks, bool (H, W) the size of each input image.

        ``boxes`` (optional, one per image, input pixels): where a detector found the CCA; the mask is then the
        region reaching into that box rather than the largest one (None for an image: the largest region).
        """
        if not images:
            return []
        if boxes is not None and len(boxes) != len(images):
            raise ValueError(f"got {len(boxes)} boxes for {len(images)} images")
        hints: list[Box | None] = list(boxes) if boxes is not None else [None] * len(images)
        grays = [to_gray(im) for im in images]
        masks = []
        for lg, g, hint in zip(self._logits([resize_to(g, self.size) for g in grays]), grays, hints, strict=True):
            h, w = g.shape
            full = cv2.resize(lg, (w, h), interpolation=cv2.INTER_LINEAR) > 0.0
            masks.append(largest_region(full, MIN_AREA_FRACTION * h * w, hint))
        if not self.refine:
            return masks
        todo = [i for i, m in enumerate(masks) if m.any()]
        windows, patches = [], []
        for i in todo:
            rr, cc = np.flatnonzero(masks[i].any(axis=1)), np.flatnonzero(masks[i].any(axis=0))
            side = REFINE_SCALE * max(rr[-1] + 1 - rr[0], cc[-1] + 1 - cc[0])
            cx, cy = 0.5 * (cc[0] + cc[-1] + 1), 0.5 * (rr[0] + rr[-1] + 1)
            patch, win = crop_square(grays[i], cx - side / 2, cy - side / 2, side, self.size)
            patches.append(patch)
            windows.append(win)
        if patches:
            for i, lg, (wx, wy, ws) in zip(todo, self._logits(patches), windows, strict=True):
                h, w = grays[i].shape
                up = cv2.resize(lg, (ws, ws), interpolation=cv2.INTER_LINEAR) > 0.0
                out = np.zeros((h, w), dtype=bool)
                ax0, ay0, ax1, ay1 = max(wx, 0), max(wy, 0), min(wx + ws, w), min(wy + ws, h)
                out[ay0:ay1, ax0:ax1] = up[ay0 - wy:ay1 - wy, ax0 - wx:ax1 - wx]
                masks[i] = largest_region(out, MIN_AREA_FRACTION * h * w, hints[i])
        return masks

    def __call__(self, image: np.ndarray, box: Box | None = None) -> np.ndarray:
        """The lumen mask of one uint8 image (H, W) or (H, W, 3): bool (H, W); ``box``: see ``predict_batch``."""
        return self.predict_batch([image], None if box is None else [box])[0]
