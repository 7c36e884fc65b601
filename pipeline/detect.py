"""CCA detector: one box and a confidence per image, or None when no CCA is in view.

A compact anchor-free grid detector in the spirit of YOLO (``pipeline.models.nets.DetectorNet``): a stride-8
grid predicts objectness and the distances to the box edges; the best cell's box, fused with its overlapping
neighbours, is the detection. Two passes of the same network: the whole frame (presence, score and a first
box), then windows ``REFINE_VIEWS`` around it (2.6 times the box's size, seen directly and mirrored), resized
to the network size, for a box at about twice the resolution (the network is trained on both views). The
wrapper does all preprocessing (grey conversion, resizing) and returns boxes in the input image's pixels,
pixel-edge convention (the box covers columns x0..x1).

>>> det = Detector.load()                 # the shipped weights
>>> d = det(image)                        # uint8 (H, W) or (H, W, 3), any size
>>> None if d is None else d.centre       # (x, y) pixels
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.detection import Detection
from pipeline.models.boxes import best_boxes, decode_grid, pairwise_iou
from pipeline.models.nets import DetectorNet, fuse_conv_bn
from pipeline.models.preprocess import crop_square, resize_to, to_gray
from pipeline.models.weights import load_weights

log = logging.getLogger(__name__)

DEFAULT_THRESHOLD = 0.5
REFINE_VIEWS: tuple[tuple[float, bool], ...] = ((2.6, False), (2.6, True))
"""The second pass's views, batched: (window side in multiples of the first box's larger side (training:
1.8-3.4), mirrored left-right). Their boxes are averaged: the lateral walls are faint in a B-mode, and the
mirrored view's error there is partly independent."""
REFINE_MIN_SCORE = 0.05
"""First-pass boxes scoring below this are not refined (there is nothing there to refine)."""
REFINE_MIN_IOU = 0.5
"""A refined box that overlaps the first one less than this is a different object: the first box stands."""


class Detector:
    """Runs a :class:`DetectorNet` on images of any size; see the module docstring.

    Parameters
    ----------
    net : the network (its weights loaded).
    size : square network input size, pixels (a multiple of 32).
    threshold : detections scoring below it are reported as "no CCA" (None).
    info : metadata of the weights (training version, checksum, data, metrics).
    """

    def __init__(self, net: DetectorNet, *, size: int, threshold: float = DEFAULT_THRESHOLD,
                 info: dict[str, Any] | None = None, refine: bool = True) -> None:
        if size % 32 or not 64 <= size <= 1024:
            raise ValueError(f"detector input size must be a multiple of 32 within 64..1024, got {size}")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be within 0..1 (exclusive), got {threshold}")
        self.net = net.eval()
        self.size = int(size)
        self.threshold = float(threshold)
        self.info: dict[str, Any] = dict(info or {})
        self.refine = bool(refine)

    @classmethod
    def load(cls, path: str | Path | None = None, *, threshold: float | None = None, fuse: bool = True) -> Detector:
        """The shipped detector, or the weights file at ``path`` (read with ``weights_only=True``)."""
        payload = load_weights(None if path is None else Path(path), "detector")
        arch = payload["arch"]
        net = DetectorNet(width=int(arch["width"]))
        net.load_state_dict(payload["state_dict"])
        net.eval()
        if fuse:
            fuse_conv_bn(net)
        info = dict(payload["info"])
        thr = float(info.get("threshold", DEFAULT_THRESHOLD)) if threshold is None else threshold
        return cls(net, size=int(arch["size"]), threshold=thr, info=info, refine=bool(arch.get("refine", True)))

    def _forward(self, patches: list[np.ndarray]) -> tuple[list[float], list[list[float]]]:
        """Scores and boxes (network pixels) of (size, size) uint8 patches."""
        x = torch.from_numpy(np.stack(patches).astype(np.float32) * np.float32(1.0 / 255.0))[:, None]
        with torch.inference_mode():
            logits, boxes = decode_grid(self.net(x), self.net.stride)
            scores, best = best_boxes(logits, boxes)
        return scores.tolist(), best.tolist()

    def raw(self, images: list[np.ndarray]) -> list[Detection]:
        """The best box of every image whatever its score (for average precision and for tuning)."""
        if not images:
            return []
        grays = [to_gray(im) for im in images]
        scores, first = self._forward([resize_to(g, self.size) for g in grays])
        boxes = [[b[0] * g.shape[1] / self.size, b[1] * g.shape[0] / self.size, b[2] * g.shape[1] / self.size,
                  b[3] * g.shape[0] / self.size] for g, b in zip(grays, first, strict=True)]
        if self.refine:
            todo = [i for i, (s, b) in enumerate(zip(scores, boxes, strict=True))
                    if s >= REFINE_MIN_SCORE and b[2] > b[0] and b[3] > b[1]]
            windows, patches = [], []
            for i in todo:
                b = boxes[i]
                cx, cy = 0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])
                for scale, mirror in REFINE_VIEWS:
                    side = max(scale * max(b[2] - b[0], b[3] - b[1]), 16.0)
                    patch, win = crop_square(grays[i], cx - side / 2, cy - side / 2, side, self.size)
                    patches.append(patch[:, ::-1] if mirror else patch)
                    windows.append((*win, mirror))
            if patches:
                _, second = self._forward(patches)
                n_views = len(REFINE_VIEWS)
                for k, i in enumerate(todo):
                    views = []
                    for (wx, wy, ws, mirror), b in zip(windows[k * n_views:(k + 1) * n_views],
                                                       second[k * n_views:(k + 1) * n_views], strict=True):
                        f = ws / self.size
                        x0, x1 = (self.size - b[2], self.size - b[0]) if mirror else (b[0], b[2])
                        views.append([wx + x0 * f, wy + b[1] * f, wx + x1 * f, wy + b[3] * f])
                    refined = np.mean(views, axis=0).tolist()
                    if float(pairwise_iou(torch.tensor(refined), torch.tensor(boxes[i]))) >= REFINE_MIN_IOU:
                        boxes[i] = refined
        out = []
        for g, s, b in zip(grays, scores, boxes, strict=True):
            h, w = g.shape
            x0, y0 = min(max(b[0], 0.0), w), min(max(b[1], 0.0), h)
            x1, y1 = min(max(b[2], 0.0), w), min(max(b[3], 0.0), h)
            out.append(Detection(x0, y0, x1, y1, float(s)))
        return out

    def detect_batch(self, images: list[np.ndarray]) -> list[Detection | None]:
        """Detections of several images (one forward pass); None where no CCA scores above the threshold."""
        return [d if d.score >= self.threshold and d.x1 > d.x0 and d.y1 > d.y0 else None for d in self.raw(images)]

    def __call__(self, image: np.ndarray) -> Detection | None:
        """The CCA in one uint8 image (H, W) or (H, W, 3), or None when there is none."""
        return self.detect_batch([image])[0]
