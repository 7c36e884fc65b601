"""CCA lumen segmentation with a small UNet: a bool mask the size of the input image.

The wrapper converts to grey, stretches the image to the network size, runs the UNet, resizes the logits back
to the input size (bilinear, so the outline is smooth at full resolution), thresholds them, and keeps the
largest connected region: there is one CCA in a transverse image, and a stray blob elsewhere (a jugular vein,
a dark fascial gap) is not it. Then, as the detector does, a second pass of the same network on a window
around the first mask gives the outline at about twice the resolution (the network is trained on both views):
the lumen is seen at the scale of training (its larger side ``1 / REFINE_SCALE`` of the network's size) in an
input ``REFINE_SIZE_SHARE`` of the network's size, i.e. a window 1.73 times the mask's side.

>>> seg = Segmenter.load()
>>> mask = seg(image)          # bool (H, W)
"""

from __future__ import annotations

import itertools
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
"""The second pass's scale: the first mask's larger side is shown to the network as ``size / REFINE_SCALE``
pixels (74 of 192; training's zoomed views showed it as 1/3.4 to 1/1.8 of the input)."""
REFINE_SIZE_SHARE = 2 / 3
"""The second pass's input side, a share of the network's size (rounded to 8 px: 128 of 192), so its window is
``REFINE_SCALE * REFINE_SIZE_SHARE`` = 1.73 times the mask's side. The lumen appears at the same scale as in a
full-size window 2.6 times its side, with less context around it, for 0.44 times the convolutions: measured on the
shipped weights, real held-out Dice 0.9503 either way, simulated test IoU 0.9230 -> 0.9226 (whole lumens 0.9340 ->
0.9335); a 144 px input (1.95 times) 0.9503 and 0.9229 (``docs/models.md``)."""

GREY_REFERENCE = (1.0, 183.0)
"""With ``Segmenter.normalise`` on, each frame's 5th and 99.5th grey percentiles are mapped affinely onto these
before the network sees it (the medians of the real momot training frames'), the gain kept within ``GREY_GAIN``:
a scanner set to a hazier or flatter display (a higher gain, a lower dynamic range, less contrast: affine changes
of the grey levels) then shows the network the display it was trained on. Measured
(``scripts/experiments/real_display.py --segment-each --normalise``, docs/models.md): the real held-out Dice as
shown 0.950 either way; under a haze of +30 grey 0.929 -> 0.950, at 0.8 contrast 0.934 -> 0.950."""
GREY_GAIN = (0.5, 2.0)
"""Bounds of that map's gain: a near-empty frame (lost contact) is not stretched into noise."""


def normalise_grey(gray: np.ndarray) -> np.ndarray:
    """``GREY_REFERENCE``'s affine map of a uint8 grey frame (percentiles from its histogram: about 0.9 ms
    on a 500 x 475 frame, one thread)."""
    g = np.asarray(gray)
    if g.dtype != np.uint8 or g.ndim != 2:
        raise ValueError(f"normalise_grey needs a uint8 (H, W) frame, got {g.dtype} {g.shape}")
    g = np.ascontiguousarray(g)
    cdf = np.cumsum(np.ravel(cv2.calcHist([g], [0], None, [256], [0, 256]))) / max(g.size, 1)
    lo, hi = float(np.searchsorted(cdf, 0.05)), float(np.searchsorted(cdf, 0.995))
    gain = float(np.clip((GREY_REFERENCE[1] - GREY_REFERENCE[0]) / max(hi - lo, 1.0), *GREY_GAIN))
    lut = np.clip(np.rint(GREY_REFERENCE[0] + (np.arange(256) - lo) * gain), 0, 255).astype(np.uint8)
    return cv2.LUT(g, lut)


NET_BATCH = 4
"""Patches per network call."""
TRACK_EVERY = 12
""":meth:`Segmenter.predict_sequence`: the whole-frame pass runs on every this many frames of a sequence (6 before
2026-12-18: 12 gives the same simulated CCA Dice within 0.0005 and the same Dice on the real momot sweeps,
0.9510 against 0.9498, for 0.5 s less of a 300-frame analysis; docs/analysis.md, Speed)."""
TRACK_CENTRE_SHIFT = 0.2
"""A tracked frame's mask whose box centre lies farther than this share of the window's side from the window
centre, or whose size differs from the interpolated one by more than ``TRACK_SIZE_RATIO``, is segmented again
with its own whole-frame pass."""
TRACK_SIZE_RATIO = 1.3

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


def _box_of(mask: np.ndarray) -> Box:
    """(x0, y0, x1, y1) pixel edges of a non-empty bool mask."""
    rr, cc = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return float(cc[0]), float(rr[0]), float(cc[-1] + 1), float(rr[-1] + 1)


def _boxes_agree(a: Box, b: Box) -> bool:
    """Whether two boxes are the same structure a few frames apart (near centres, similar sizes)."""
    sa, sb = max(a[2] - a[0], a[3] - a[1]), max(b[2] - b[0], b[3] - b[1])
    shift = float(np.hypot(0.5 * (a[0] + a[2] - b[0] - b[2]), 0.5 * (a[1] + a[3] - b[1] - b[3])))
    return shift <= 0.5 * min(sa, sb) and max(sa, sb) <= TRACK_SIZE_RATIO * min(sa, sb)


def _fits(mask: np.ndarray, box: Box, window: tuple[int, int, int], shape: tuple[int, int]) -> bool:
    """Whether a tracked frame's mask is what its window expected: non-empty, inside the window (not touching
    an edge of it that lies inside the image), centred and of the interpolated size."""
    if not mask.any():
        return False
    x0, y0, x1, y1 = _box_of(mask)
    wx, wy, ws = window
    h, w = shape
    if (x0 <= max(wx, 0) and wx > 0) or (y0 <= max(wy, 0) and wy > 0) \
            or (x1 >= min(wx + ws, w) and wx + ws < w) or (y1 >= min(wy + ws, h) and wy + ws < h):
        return False
    side, exp = max(x1 - x0, y1 - y0), max(box[2] - box[0], box[3] - box[1])
    shift = float(np.hypot(0.5 * (x0 + x1 - box[0] - box[2]), 0.5 * (y0 + y1 - box[1] - box[3])))
    return shift <= TRACK_CENTRE_SHIFT * ws and max(side, exp) <= TRACK_SIZE_RATIO * min(side, exp)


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
        self.refine_size = max(64, 8 * round(self.size * REFINE_SIZE_SHARE / 8))
        """The second pass's input side, pixels."""
        self.info: dict[str, Any] = dict(info or {})
        self.refine = bool(refine)
        self.normalise = False
        """Map each frame's grey levels onto ``GREY_REFERENCE`` first (:func:`normalise_grey`). Off by default:
        the shipped weights were trained on frames as given, and with it on the simulated presets' IMT and
        volumes came out worse (docs/models.md, "The display a frame is shown with")."""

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

    def _gray(self, image: np.ndarray) -> np.ndarray:
        """The frame as the network sees it: grey, then :func:`normalise_grey` unless ``normalise`` is off."""
        g = to_gray(image)
        return normalise_grey(g) if self.normalise else g

    def _logits(self, patches: list[np.ndarray]) -> np.ndarray:
        """Network logits (N, n, n) of square (n, n) uint8 patches, ``NET_BATCH`` at a time (the activations of
        a larger batch cost memory and no time on a CPU)."""
        n = patches[0].shape[0] if patches else self.size
        out = np.empty((len(patches), n, n), dtype=np.float32)
        with torch.inference_mode():
            for a in range(0, len(patches), NET_BATCH):
                x = torch.from_numpy(np.stack(patches[a:a + NET_BATCH]).astype(np.float32)
                                     * np.float32(1.0 / 255.0))[:, None]
                out[a:a + len(x)] = self.net(x.contiguous(memory_format=torch.channels_last))[:, 0].numpy()
        return out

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
        grays = [self._gray(im) for im in images]
        masks = self._whole(grays, hints)
        if not self.refine:
            return masks
        todo = [i for i, m in enumerate(masks) if m.any()]
        refined = self._refine([grays[i] for i in todo], [_box_of(masks[i]) for i in todo], [hints[i] for i in todo])
        for i, (m, _) in zip(todo, refined, strict=True):
            masks[i] = m
        return masks

    def predict_in_boxes(self, images: list[np.ndarray], boxes: list[Box | None]) -> list[np.ndarray]:
        """Lumen masks where a detector already found the CCA: the zoomed pass alone, its window on each box
        (input pixels), the region reaching into the box kept; an empty mask where the box is None.

        The first pass only finds where the lumen is, which the box already says: half the convolutions of
        :meth:`predict_batch`, and as accurate on the shipped weights with the detector's boxes (real held-out
        Dice 0.9514 against 0.9503 with both passes, simulated test IoU 0.9223 against 0.9226;
        ``docs/models.md``).
        """
        if len(boxes) != len(images):
            raise ValueError(f"got {len(boxes)} boxes for {len(images)} images")
        masks = [np.zeros(im.shape[:2], dtype=bool) for im in images]
        todo = [i for i, b in enumerate(boxes) if b is not None]
        if todo and self.refine:
            found = self._refine([self._gray(images[i]) for i in todo], [boxes[i] for i in todo],  # type: ignore[misc]
                                 [boxes[i] for i in todo])
            for i, (m, _) in zip(todo, found, strict=True):
                masks[i] = m
        elif todo:  # a network trained without the zoomed view: its whole-frame pass, the region in the box
            for i, m in zip(todo, self._whole([self._gray(images[i]) for i in todo], [boxes[i] for i in todo]),
                            strict=True):
                masks[i] = m
        return masks

    def _whole(self, grays: list[np.ndarray], hints: list[Box | None]) -> list[np.ndarray]:
        """The first pass: the whole (stretched) image, the largest region (or the one in the hint's box)."""
        masks = []
        for lg, g, hint in zip(self._logits([resize_to(g, self.size) for g in grays]), grays, hints, strict=True):
            h, w = g.shape
            full = cv2.resize(lg, (w, h), interpolation=cv2.INTER_LINEAR) > 0.0
            masks.append(largest_region(full, MIN_AREA_FRACTION * h * w, hint))
        return masks

    def _refine(self, grays: list[np.ndarray], boxes: list[Box], hints: list[Box | None]
                ) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
        """The second pass: a window ``REFINE_SCALE * refine_size / size`` times each box's larger side around
        it, resized to ``refine_size``; the masks and the windows (x0, y0, side) used."""
        windows, patches = [], []
        context = REFINE_SCALE * self.refine_size / self.size
        for g, (x0, y0, x1, y1) in zip(grays, boxes, strict=True):
            side = context * max(y1 - y0, x1 - x0)
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            patch, win = crop_square(g, cx - side / 2, cy - side / 2, side, self.refine_size)
            patches.append(patch)
            windows.append(win)
        out_masks = []
        if patches:
            for g, lg, (wx, wy, ws), hint in zip(grays, self._logits(patches), windows, hints, strict=True):
                h, w = g.shape
                up = cv2.resize(lg, (ws, ws), interpolation=cv2.INTER_LINEAR) > 0.0
                out = np.zeros((h, w), dtype=bool)
                ax0, ay0, ax1, ay1 = max(wx, 0), max(wy, 0), min(wx + ws, w), min(wy + ws, h)
                if ax1 > ax0 and ay1 > ay0:
                    # The regions are found in the window alone (all is empty outside it): the same region as
                    # on the whole frame, for a fraction of the pixels.
                    local = None if hint is None else (hint[0] - ax0, hint[1] - ay0, hint[2] - ax0, hint[3] - ay0)
                    out[ay0:ay1, ax0:ax1] = largest_region(up[ay0 - wy:ay1 - wy, ax0 - wx:ax1 - wx],
                                                           MIN_AREA_FRACTION * h * w, local)
                out_masks.append(out)
        return list(zip(out_masks, windows, strict=True))

    def predict_sequence(self, images: list[np.ndarray], *, every: int = TRACK_EVERY) -> list[np.ndarray]:
        """Lumen masks of consecutive frames of one sweep, as :meth:`predict_batch` gives them, at about half
        the cost: the whole-frame pass runs on every ``every``-th frame (and the last) only, and the frames
        between take their zoomed window from the whole-frame boxes of the two around them, interpolated (the
        CCA moves little from frame to frame). A frame whose window cannot be trusted (a neighbour without a
        CCA, neighbours whose boxes disagree) or whose mask does not fit it (empty, off the window's centre,
        another size, touching its edge) gets its own whole-frame pass, i.e. exactly :meth:`predict_batch`.
        """
        n = len(images)
        if n == 0:
            return []
        if not self.refine or every <= 1 or n <= 2:
            return self.predict_batch(images)
        grays = [self._gray(im) for im in images]
        keys = sorted({*range(0, n, every), n - 1})
        coarse = dict(zip(keys, self._whole([grays[k] for k in keys], [None] * len(keys)), strict=True))
        key_boxes = {k: _box_of(m) if m.any() else None for k, m in coarse.items()}
        boxes: dict[int, Box] = {}
        for a, b in itertools.pairwise(keys):
            ba, bb = key_boxes[a], key_boxes[b]
            if ba is None or bb is None or not _boxes_agree(ba, bb):
                continue  # frames between are segmented on their own
            for i in range(a + 1, b):
                w = (i - a) / (b - a)
                boxes[i] = ((1 - w) * ba[0] + w * bb[0], (1 - w) * ba[1] + w * bb[1], (1 - w) * ba[2] + w * bb[2],
                            (1 - w) * ba[3] + w * bb[3])
        for k in keys:
            if key_boxes[k] is not None:
                boxes[k] = key_boxes[k]  # type: ignore[assignment]
        masks: list[np.ndarray | None] = [None] * n
        for k in keys:
            if key_boxes[k] is None:
                masks[k] = coarse[k]  # empty: as predict_batch leaves it
        order = sorted(boxes)
        refined = self._refine([grays[i] for i in order], [boxes[i] for i in order], [None] * len(order))
        for i, (m, win) in zip(order, refined, strict=True):
            if i in coarse or _fits(m, boxes[i], win, grays[i].shape):
                masks[i] = m
        again = [i for i in range(n) if masks[i] is None]
        if again:
            for i, m in zip(again, self.predict_batch([images[i] for i in again]), strict=True):
                masks[i] = m
        return [m for m in masks if m is not None]

    def __call__(self, image: np.ndarray, box: Box | None = None) -> np.ndarray:
        """The lumen mask of one uint8 image (H, W) or (H, W, 3): bool (H, W). Without ``box``, both passes
        (:meth:`predict_batch`); with a detector's box, the zoomed pass there (:meth:`predict_in_boxes`)."""
        if box is None:
            return self.predict_batch([image])[0]
        return self.predict_in_boxes([image], [box])[0]
