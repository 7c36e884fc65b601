"""A bank of training frames at one storage size: images, lumen masks and how much lumen makes a "visible" CCA.

Simulated and real frames are both stored resized (stretched) to ``STORE_SHAPE``, close to the aspect of the
simulator's default frame (500 x 475) and of the momot images (749 x 709), so one augmentation pipeline serves
both; the networks see stretched frames at inference too (see ``pipeline.models.preprocess``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

STORE_SHAPE = (384, 368)
"""Default (rows, cols) of stored training frames."""

VISIBLE_FRACTION = 0.2
"""A CCA counts as present (a box is expected) when at least this share of its cross-section is in view:
the simulator's ``truth.visible`` rule, applied to crops of real frames too."""


@dataclass
class FrameBank:
    """Frames of one split. ``full_area`` is the whole lumen cross-section in stored pixels (0: no CCA)."""

    images: np.ndarray  # uint8 (N, rows, cols)
    masks: np.ndarray  # packed bits of bool (N, rows, cols), see ``mask``
    full_area: np.ndarray  # float32 (N,)
    group: np.ndarray  # str (N,): subject seed ("sim:12") or recording id ("real:2022...VAS")
    source: np.ndarray  # str (N,): "sim" or "real"

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def mask(self, i: int) -> np.ndarray:
        rows, cols = self.images.shape[1:]
        return np.unpackbits(self.masks[i])[: rows * cols].reshape(rows, cols).astype(bool)

    @staticmethod
    def concat(banks: list[FrameBank]) -> FrameBank:
        banks = [b for b in banks if len(b)]
        if not banks:
            return empty_bank()
        return FrameBank(*(np.concatenate([getattr(b, k) for b in banks]) for k in
                           ("images", "masks", "full_area", "group", "source")))

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez_compressed(tmp, images=self.images, masks=self.masks, full_area=self.full_area,
                            group=self.group.astype(str), source=self.source.astype(str))
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> FrameBank:
        with np.load(path) as z:
            return FrameBank(z["images"], z["masks"], z["full_area"], z["group"], z["source"])


def empty_bank() -> FrameBank:
    rows, cols = STORE_SHAPE
    nbytes = (rows * cols + 7) // 8
    return FrameBank(np.zeros((0, rows, cols), np.uint8), np.zeros((0, nbytes), np.uint8),
                     np.zeros(0, np.float32), np.zeros(0, dtype="<U40"), np.zeros(0, dtype="<U8"))


def to_store(image: np.ndarray, mask: np.ndarray, shape: tuple[int, int] = STORE_SHAPE
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """Resize one frame and its mask to ``shape``; returns (image, packed mask, area scale factor)."""
    rows, cols = shape
    img = cv2.resize(image, (cols, rows), interpolation=cv2.INTER_AREA)
    m = cv2.resize(mask.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA) >= 0.5
    scale = (rows * cols) / float(image.shape[0] * image.shape[1])
    return img, np.packbits(m.ravel()), scale


def make_bank(images: list[np.ndarray], masks: list[np.ndarray], full_area_px: list[float], groups: list[str],
              source: str, shape: tuple[int, int] = STORE_SHAPE) -> FrameBank:
    """A bank from full-size frames stored at ``shape``; ``full_area_px`` is in the input frames' pixels."""
    if not images:
        return empty_bank()
    out_i, out_m, out_a = [], [], []
    for img, m, a in zip(images, masks, full_area_px, strict=True):
        si, sm, scale = to_store(img, m, shape)
        out_i.append(si)
        out_m.append(sm)
        out_a.append(a * scale)
    return FrameBank(np.stack(out_i), np.stack(out_m), np.asarray(out_a, np.float32),
                     np.asarray(groups), np.asarray([source] * len(images)))
